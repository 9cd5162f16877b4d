"""``heart-tracker rig import|export`` and ``heart-tracker assemble``: bringing a lab's rig.

- ``rig import FILE [FILE ...] --out rig.json [--from FMT] [--size WxH] [--units-mm F]
  [--names A,B,C] [--cameras A,B,C]``: another tool's calibration (anipose
  ``calibration.toml``, OpenCV FileStorage YAML/XML, 3x4 P matrices, a ``rig.json`` or a
  recording's ``recording.json``) as a ``rig.json``;
- ``rig export rig.json --to anipose|opencv|p-matrices --out FILE``;
- ``assemble --rig rig.json --video NAME=PATH ... --signals DAQ.csv --out REC``: a
  recording folder from the rig, the videos and the DAQ's CSV, validated as ``info`` does.

The work is in :mod:`core.data.rig`, :mod:`core.data.rig_formats` and
:mod:`core.data.assemble`; this module parses options and prints.
"""

from __future__ import annotations

import argparse
import math
import re
from typing import Any

from core.errors import HeartTrackerError

_SIZE = re.compile(r"\s*(\d{1,6})\s*[xX]\s*(\d{1,6})\s*")


def _size(text: str) -> tuple[int, int]:
    m = _SIZE.fullmatch(text)
    if not m:
        raise argparse.ArgumentTypeError(f"{text!r}: write the image size as WIDTHxHEIGHT, "
                                         "e.g. 640x480")
    return int(m.group(1)), int(m.group(2))


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _positive(text: str) -> float:
    v = _number(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number")
    return v


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(","))
    if not all(names):
        raise argparse.ArgumentTypeError(f"{text!r}: write the names separated by commas, "
                                         "e.g. cam0,cam1,cam2")
    return names


def _pair(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip() or not value:
        raise argparse.ArgumentTypeError(f"{text!r}: write it as NAME=VALUE")
    return name.strip(), value


def _hsv(text: str) -> tuple[int, int, int]:
    try:
        h, s, v = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: write it as H,S,V (three integers, "
                                         "OpenCV HSV: H 0..179, S and V 0..255)") from None
    return h, s, v


def _pairs(option: str, items: list[tuple[str, str]]) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in items:
        if k in out:
            raise HeartTrackerError(f"{option} names {k!r} twice")
        out[k] = v
    return out


def _cmd_rig_import(args: argparse.Namespace) -> int:
    import dataclasses

    from core.data.output import StagedOutput
    from core.data.rig import save_rig
    from core.data.rig_formats import ImportOptions, read_rig_files

    StagedOutput(args.out, option="--out file", kind="file", overwrite=args.overwrite).check()
    opts = ImportOptions(size=args.size, units_mm=args.units_mm, names=args.names)
    rig = read_rig_files(args.files, args.fmt, opts)
    if args.cameras:
        missing = [n for n in args.cameras if n not in rig.names]
        if missing:
            raise HeartTrackerError(f"--cameras: no camera {missing[0]!r} in "
                                    f"{', '.join(args.files)} (it has {', '.join(rig.names)})")
        rig = dataclasses.replace(rig, cameras=tuple(rig.camera(n) for n in args.cameras))
    save_rig(args.out, rig.cameras, calibration=rig.calibration, world_frame=rig.world_frame,
             overwrite=args.overwrite)
    _print_rig(rig)
    print(f"wrote {args.out}")
    return 0


def _print_rig(rig: Any) -> None:
    import numpy as np

    for c in rig.cameras:
        print(f"  {c.name:<8} {c.width}x{c.height}  f=({c.K[0, 0]:.1f}, {c.K[1, 1]:.1f}) px  "
              f"centre {np.array2string(c.center_world, precision=1)} mm  "
              f"dist {len(c.dist)} terms")
    if rig.world_frame:
        print(f"  world frame: {rig.world_frame}")


def _cmd_rig_export(args: argparse.Namespace) -> int:
    from core.data.rig import load_rig
    from core.data.rig_formats import export_rig

    rig = load_rig(args.rig)
    export_rig(rig, args.out, args.to, overwrite=args.overwrite)
    print(f"wrote {args.out} ({args.to}, {len(rig.cameras)} cameras, translations in mm)")
    return 0


def _cmd_assemble(args: argparse.Namespace) -> int:
    from app.cli import _print_warnings
    from core.data.assemble import DaqSpec, assemble_recording, check_output
    from core.data.recording import MarkerSpec
    from core.data.rig import load_rig

    check_output(args.out, args.overwrite)
    videos = _pairs("--video", args.video)
    columns = _pairs("--column", args.column)
    scales = {k: _scale(k, v) for k, v in _pairs("--scale", args.scale).items()}
    try:
        daq = DaqSpec(columns=columns, scales=scales, time_column=args.time_column,
                      time_unit=args.time_unit, offset_s=args.offset_s,
                      max_gap_s=args.max_gap_s)
        markers = MarkerSpec(args.marker_diameter_mm, args.marker_hsv_min, args.marker_hsv_max)
    except ValueError as e:
        raise HeartTrackerError(str(e)) from None
    _check_markers(markers)
    rig = load_rig(args.rig)
    rec = assemble_recording(args.out, rig, videos, args.signals, rig_path=args.rig, daq=daq,
                             fps=args.fps, frame_times=args.frame_times,
                             frame_times_unit=args.frame_times_unit, link=args.link,
                             markers=markers,
                             overwrite=args.overwrite)
    try:
        print(rec.summary())
        _print_warnings(rec.warnings)
    finally:
        rec.close()
    print(f"wrote {args.out}")
    return 0


def _scale(target: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v != 0):
        raise HeartTrackerError(f"--scale {target}={text}: the factor must be a finite, "
                                "non-zero number")
    return v


def _check_markers(m: Any) -> None:
    from core.data.checks import MARKER_DIAMETER_RANGE_MM

    lo, hi = MARKER_DIAMETER_RANGE_MM
    if not lo <= m.diameter_mm <= hi:
        raise HeartTrackerError(f"--marker-diameter-mm must lie in {lo:g}..{hi:g} mm, got "
                                f"{m.diameter_mm:g}")
    for option, v in (("--marker-hsv-min", m.hsv_min), ("--marker-hsv-max", m.hsv_max)):
        if not (0 <= v[0] <= 179 and 0 <= v[1] <= 255 and 0 <= v[2] <= 255):
            raise HeartTrackerError(f"{option} {','.join(map(str, v))}: H lies in 0..179, S "
                                    "and V in 0..255")
    if any(a > b for a, b in zip(m.hsv_min, m.hsv_max, strict=True)):
        raise HeartTrackerError(f"--marker-hsv-min {list(m.hsv_min)} exceeds --marker-hsv-max "
                                f"{list(m.hsv_max)}")


def add_parser(sub: Any) -> None:
    """Add ``rig`` (``import``, ``export``) and ``assemble`` to the subcommands ``sub``."""
    from core.data.assemble import TIME_COLUMN_NAMES, TIME_UNITS
    from core.data.recording import MarkerSpec
    from core.data.rig_formats import EXPORT_FORMATS, IMPORT_FORMATS

    r = sub.add_parser("rig", help="import another tool's calibration as rig.json, or export "
                                   "rig.json for another tool",
                       description="Convert camera calibrations between rig.json (the "
                                   "tracker's rig file, docs/rig-format.md) and other tools' "
                                   "files.")
    rsub = r.add_subparsers(dest="rig_command", metavar="ACTION", required=True)
    s = rsub.add_parser("import", help="another tool's calibration file -> rig.json",
                        description="Read an anipose calibration.toml, an OpenCV FileStorage "
                                    "YAML/XML (as stereoCalibrate results, or a single "
                                    "camera's calibration, are written), a text file of 3x4 P "
                                    "matrices, or a recording's recording.json, check every "
                                    "camera as a recording's, and write rig.json.")
    s.add_argument("files", nargs="+", metavar="FILE",
                   help="calibration file(s); several single-camera files make one rig")
    s.add_argument("--out", required=True, help="the rig file to write (rig.json)")
    s.add_argument("--from", dest="fmt", choices=IMPORT_FORMATS, default=None,
                   help="the file's format (default: from its suffix: .toml anipose, "
                        ".yml/.yaml/.xml opencv, .txt/.dat p-matrices, .json rig)")
    s.add_argument("--size", type=_size, default=None, metavar="WxH",
                   help="image size in pixels, for files that do not give it (P matrices, a "
                        "stereo file without image_width/image_height)")
    s.add_argument("--units-mm", type=_positive, default=1.0, metavar="F",
                   help="millimetres per unit of the file's translations (anipose and "
                        "OpenCV use the board's units: 1 if its squares were given in mm, "
                        "10 for cm, 1000 for m; default 1)")
    s.add_argument("--names", type=_names, default=None, metavar="A,B,C",
                   help="new camera names, in the file's order")
    s.add_argument("--cameras", type=_names, default=None, metavar="A,B,C",
                   help="keep only these cameras, in this order (a recording has 2 or 3)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    s.set_defaults(func=_cmd_rig_import)

    s = rsub.add_parser("export", help="rig.json -> another tool's calibration file",
                        description="Write rig.json as an anipose calibration.toml, an OpenCV "
                                    "FileStorage file (.yml/.yaml/.xml) or 3x4 P matrices; "
                                    "translations in mm.")
    s.add_argument("rig", help="the rig file (rig.json)")
    s.add_argument("--to", required=True, choices=EXPORT_FORMATS, help="the format to write")
    s.add_argument("--out", required=True, help="the file to write")
    s.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    s.set_defaults(func=_cmd_rig_export)

    d = MarkerSpec()
    s = sub.add_parser("assemble", help="make a recording folder from a rig, one video per "
                                        "camera and a DAQ's signals",
                       description="Make a recording folder (recording.json, signals.csv, "
                                   "the videos) from rig.json, one video file or image folder "
                                   "per camera and the DAQ's CSV, whose signals are "
                                   "interpolated onto the frame times; then validate it as "
                                   "'info' does and print its summary. Frame k was taken at "
                                   "DAQ time OFFSET + k / FPS, or OFFSET + its timestamp in "
                                   "--frame-times.")
    s.add_argument("--rig", required=True, help="the rig file (rig.json)")
    s.add_argument("--video", action="append", type=_pair, default=[], metavar="NAME=PATH",
                   required=True,
                   help="a camera of the rig and its video file or image folder (one per "
                        "camera)")
    s.add_argument("--signals", required=True, metavar="FILE",
                   help="the DAQ's CSV: a header row, a time column, value columns")
    s.add_argument("--column", action="append", type=_pair, default=[],
                   metavar="SIGNAL=NAME",
                   help="which DAQ column holds pressure_kpa or ecg_mv (repeatable; default: "
                        "columns of those names)")
    s.add_argument("--scale", action="append", type=_pair, default=[], metavar="SIGNAL=F",
                   help="multiply a signal by F to get kPa or mV, e.g. pressure_kpa=0.133322 "
                        "for mmHg (repeatable)")
    s.add_argument("--time-column", default=None, metavar="NAME",
                   help=f"the DAQ's time column (default: the first of "
                        f"{', '.join(TIME_COLUMN_NAMES)})")
    s.add_argument("--time-unit", choices=tuple(TIME_UNITS), default="s",
                   help="unit of the time column (default s)")
    s.add_argument("--frame-times", default=None, metavar="FILE",
                   help="the frames' own timestamps: a CSV with a time column and one row "
                        "per frame, on the cameras' clock (default: evenly spaced, k / FPS)")
    s.add_argument("--frame-times-unit", choices=tuple(TIME_UNITS), default="s",
                   help="unit of the frame times (default s)")
    s.add_argument("--offset-s", type=_number, default=0.0, metavar="S",
                   help="the DAQ's clock minus the cameras' clock, s; without --frame-times "
                        "the DAQ clock's reading at the first frame (default 0: both clocks "
                        "start together)")
    s.add_argument("--fps", type=_positive, default=None, metavar="F",
                   help="frame rate, frames/s (default: from --frame-times, else the "
                        "videos'; needed for image folders)")
    s.add_argument("--max-gap-s", type=_positive, default=None, metavar="S",
                   help="longest gap between DAQ samples bridged by interpolation; frames in "
                        "a longer one get no sample (default: ten sampling intervals)")
    s.add_argument("--link", action="store_true",
                   help="hard-link the videos into the recording instead of copying them (one "
                        "file system; a recording keeps its files inside its folder, so "
                        "symbolic links are not used)")
    s.add_argument("--marker-diameter-mm", type=_positive, default=d.diameter_mm, metavar="D",
                   help=f"physical marker diameter (default {d.diameter_mm:g} mm)")
    s.add_argument("--marker-hsv-min", type=_hsv, default=d.hsv_min, metavar="H,S,V",
                   help=f"marker colour range, lower end, OpenCV HSV (default "
                        f"{','.join(map(str, d.hsv_min))}: green)")
    s.add_argument("--marker-hsv-max", type=_hsv, default=d.hsv_max, metavar="H,S,V",
                   help=f"marker colour range, upper end (default "
                        f"{','.join(map(str, d.hsv_max))})")
    s.add_argument("--out", required=True, help="the recording folder to write")
    s.add_argument("--overwrite", action="store_true",
                   help="replace the files of an earlier recording in --out")
    s.set_defaults(func=_cmd_assemble)
