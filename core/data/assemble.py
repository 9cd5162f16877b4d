"""A recording folder made from a lab's own files: a rig, one video per camera, a DAQ's CSV.

The DAQ (the acquisition that samples heart pressure and ECG) runs on its own clock and at
its own rate. Frame ``k`` of the videos was taken at DAQ time ``offset_s + c_k``, where
``c_k`` is the frame's time on the cameras' clock: its timestamp from a frame times file, or
``k / fps`` (0 at the first frame; ``offset_s`` is then the DAQ clock's reading at frame 0).
Each signal is linearly interpolated from the DAQ's samples onto those times, and
``signals.csv`` gets the frame times on the DAQ clock. A frame whose two neighbouring samples
lie more than ``max_gap_s`` apart gets an empty field (a missing sample); frames outside the
DAQ's time span are refused.

Everything is written into a staging folder, then validated as ``heart-tracker info`` does
(:func:`core.data.recording.load_recording`), and only then moved into place, so a refused
input leaves nothing behind. The format is described in ``docs/recording-format.md``; the
command in ``docs/rig-format.md``.
"""

from __future__ import annotations

import errno
import math
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.data.calibration import CameraCalibration
from core.data.checks import FPS_RANGE, one_line, os_reason
from core.data.daq import (  # the DAQ's reading, used from here too
    SIGNAL_TARGETS,
    TIME_COLUMN_NAMES,
    TIME_UNITS,
    DaqSignals,
    DaqSpec,
    check_ranges,
    read_daq,
    read_frame_times,
    resample,
)
from core.data.frames import IMAGE_SUFFIXES, ImageFolderFrames, VideoFrames
from core.data.output import StagedOutput, json_safe, write_json
from core.data.recording import (
    DEFAULT_SIGNALS,
    FORMAT_NAME,
    FORMAT_VERSION,
    RECORDING_JSON,
    MarkerSpec,
    Recording,
    load_recording,
)
from core.data.rig import Rig
from core.data.signals import ECG_COLUMN, PRESSURE_COLUMN, Signals, write_signals
from core.errors import OutputError, RecordingError

_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


@dataclass(frozen=True, eq=False)
class FrameInput:
    """One camera's frames as the user gave them: a video file or a folder of images."""

    name: str
    path: Path
    frame_count: int
    fps: float | None
    width: int
    height: int


def probe_frames(name: str, path: Path | str) -> FrameInput:
    """Open ``path`` (a video or an image folder) and read its length, rate and frame size.

    Raises
    ------
    RecordingError
        An unreadable video or image, naming the file.
    """
    import cv2

    path = Path(path)
    if path.is_dir():
        src = ImageFolderFrames(path)
        img = src.read(0)
        fps = None
    elif not path.exists():
        raise RecordingError(path, f"camera {name!r}: no such video file or image folder")
    else:
        src = VideoFrames(path)
        img = src.read(0)
        cap = cv2.VideoCapture(str(path))
        try:
            f = float(cap.get(cv2.CAP_PROP_FPS))
        finally:
            cap.release()
        fps = f if math.isfinite(f) and FPS_RANGE[0] <= f <= FPS_RANGE[1] else None
        src.read(src.frame_count - 1)  # a truncated video fails here, naming the file
    count = src.frame_count
    src.close()
    return FrameInput(name, path, count, fps, int(img.shape[1]), int(img.shape[0]))


def check_names(rig: Rig, given: Sequence[str], rig_path: Path | str) -> None:
    """Refuse camera names (of ``--video``) that are not the rig's, or too many or few.

    Raises
    ------
    RecordingError
        Naming the rig file.
    """
    given = list(given)
    if len(set(given)) != len(given):
        raise RecordingError(None, f"--video names a camera twice: {given}")
    if set(given) != set(rig.names):
        raise RecordingError(rig_path, f"its cameras are {', '.join(rig.names)} but --video "
                                       f"names {', '.join(given)}; give one --video NAME=PATH "
                                       "per camera of the rig (rig import --cameras keeps a "
                                       "subset of a rig)")
    if not 2 <= len(given) <= 3:
        raise RecordingError(rig_path, f"a recording has 2 or 3 cameras, this rig has "
                                       f"{len(given)}; keep 2 or 3 of them with rig import "
                                       "--cameras")


def check_frames(rig: Rig, frames: Sequence[FrameInput]) -> None:
    """Refuse videos that do not fit the rig: frame sizes, numbers of frames.

    Raises
    ------
    RecordingError
        Naming the video at fault.
    """
    for f in frames:
        cam = rig.camera(f.name)
        if (f.width, f.height) != (cam.width, cam.height):
            raise RecordingError(f.path, f"camera {f.name!r}: frames are {f.width}x{f.height}, "
                                         f"but the rig calibrates {cam.width}x{cam.height} "
                                         "images")
    counts = {f.name: f.frame_count for f in frames}
    if len(set(counts.values())) > 1:
        shown = ", ".join(f"{n}: {c}" for n, c in counts.items())
        odd = next(f for f in frames if f.frame_count != frames[0].frame_count)
        raise RecordingError(odd.path, f"the videos hold different numbers of frames "
                                       f"({shown}); frame i of every camera must be taken at "
                                       "the same instant, so trim them to the same frames")


def check_output(out: Path | str, overwrite: bool) -> None:
    """Refuse an ``out`` that exists (a file, or a folder with anything in it) unless
    ``overwrite``, and any other problem of the output place (:class:`StagedOutput`).

    Raises
    ------
    core.errors.OutputError
    """
    out = Path(out)
    StagedOutput(out, option="--out folder", overwrite=overwrite, files_only=False).check()
    if not overwrite and os.path.lexists(out):
        try:
            used = any(out.iterdir())
        except OSError as e:
            raise OutputError(out, f"cannot be read ({os_reason(e)})") from None
        if used:
            raise OutputError(out, "already exists; choose another --out folder or pass "
                                   "--overwrite")


def _frames_name(name: str, index: int, path: Path) -> str:
    stem = name if _SAFE_NAME.fullmatch(name) else f"cam{index}"
    return stem if path.is_dir() else stem + path.suffix.lower()


def assemble_recording(
    out: Path | str,
    rig: Rig,
    videos: Mapping[str, Path | str],
    signals_path: Path | str,
    *,
    rig_path: Path | str = "rig.json",
    daq: DaqSpec | None = None,
    fps: float | None = None,
    frame_times: Path | str | None = None,
    frame_times_unit: str = "s",
    link: bool = False,
    markers: MarkerSpec | None = None,
    overwrite: bool = False,
) -> Recording:
    """Make a recording folder from a rig, one video per camera and a DAQ's CSV.

    Parameters
    ----------
    out : Path or str
        The recording folder to write.
    rig : Rig
        The calibration; its camera names are the keys of ``videos``.
    videos : mapping of str to Path
        Camera name -> its video file or image folder.
    signals_path : Path or str
        The DAQ's CSV (see :func:`read_daq`).
    rig_path : Path or str
        Where ``rig`` came from, for messages.
    daq : DaqSpec, optional
        Columns, units and clock offset of the DAQ file.
    fps : float, optional
        Frame rate, frames/s; default: from ``frame_times``, else the videos' own (needed
        for image folders).
    frame_times : Path or str, optional
        The frames' own timestamps (see :func:`read_frame_times`), one per frame, on the
        cameras' clock: frame ``k`` was taken at DAQ time ``offset_s + frame_times[k]``.
        Default: evenly spaced, ``k / fps``.
    frame_times_unit : {"s", "ms", "us", "ns", "min"}
        Unit of the frame times.
    link : bool
        Hard-link the videos into the folder instead of copying them (same file system only).
    markers : MarkerSpec, optional
        The markers' appearance (default: green 5 mm disks, as ``synth`` writes).
    overwrite : bool
        Replace an earlier recording's files in ``out``.

    Returns
    -------
    Recording
        The written recording, loaded and validated as ``heart-tracker info`` loads it (the
        caller closes it).

    Raises
    ------
    RecordingError
        An input at fault, naming its file; nothing is written.
    core.errors.OutputError
        ``out`` cannot be written (exists without ``overwrite``, ...); nothing is written.
    """
    out = Path(out)
    daq = daq or DaqSpec()
    markers = markers or MarkerSpec()
    check_output(out, overwrite)
    check_names(rig, list(videos), rig_path)
    probes = [probe_frames(n, p) for n, p in videos.items()]
    order = {n: i for i, n in enumerate(rig.names)}
    check_frames(rig, probes)
    probes.sort(key=lambda f: order[f.name])
    frame_count = probes[0].frame_count
    stamps = None
    if frame_times is not None:
        stamps = read_frame_times(frame_times, time_unit=frame_times_unit)
        if stamps.size != frame_count:
            raise RecordingError(frame_times, f"holds {stamps.size} frame times, the videos "
                                              f"{frame_count} frames; give one time per frame")
        rate = _stamped_rate(stamps, fps, Path(frame_times))
    else:
        rate = _frame_rate(probes, fps)
    names = [_frames_name(f.name, i, f.path) for i, f in enumerate(probes)]
    if len(set(names)) != len(names):
        names = [f"cam{i}" + ("" if f.path.is_dir() else f.path.suffix.lower())
                 for i, f in enumerate(probes)]
    owned = (RECORDING_JSON, DEFAULT_SIGNALS, *names)
    need = 0 if link else sum(_size(f.path) for f in probes)
    staged = StagedOutput(out, option="--out folder", owned=owned, overwrite=overwrite,
                          need_bytes=int(need * 1.05), files_only=False)
    staged.check()
    signals_path = Path(signals_path)
    samples = read_daq(signals_path, daq)
    frame_time = daq.offset_s + (np.arange(frame_count) / rate if stamps is None else stamps)
    resampled = resample(samples, frame_time, max_gap_s=daq.max_gap_s, where=signals_path)
    check_ranges(resampled, samples.sources, signals_path)
    signals = Signals(frame=np.arange(frame_count, dtype=np.int64), time_s=frame_time,
                      pressure_kpa=resampled.get(PRESSURE_COLUMN,
                                                 np.full(frame_count, np.nan)),
                      ecg_mv=resampled.get(ECG_COLUMN))
    cameras = [_with_frames(rig.camera(f.name), n) for f, n in zip(probes, names, strict=True)]
    meta = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "units": "mm",
        "fps": rate, "frame_count": frame_count,
        "cameras": [c.to_json() for c in cameras],
        "signals": DEFAULT_SIGNALS,
        "markers": {"diameter_mm": markers.diameter_mm, "hsv_min": list(markers.hsv_min),
                    "hsv_max": list(markers.hsv_max)},
        "assembled": json_safe({
            "rig": Path(rig_path).name,
            "world_frame": rig.world_frame,
            "videos": {f.name: f.path.name for f in probes},
            "signals": signals_path.name,
            "columns": samples.sources,
            "scales": dict(daq.scales),
            "offset_s": daq.offset_s,
            "time_unit": daq.time_unit,
            "frame_times": None if frame_times is None else Path(frame_times).name,
        }),
    }
    with staged:
        for f, n in zip(probes, names, strict=True):
            _place(f.path, staged.path(n), link)
        write_signals(staged.path(DEFAULT_SIGNALS), signals)
        write_json(staged.path(RECORDING_JSON), meta)
        try:
            load_recording(staged.path()).close()  # validated as info does, before the move
        except RecordingError as e:
            raise RecordingError(_public(e.path, staged.path(), out), e.problem) from None
        staged.commit()
    return load_recording(out)


def _public(path: Path | None, stage: Path, out: Path) -> Path | None:
    if path is None:
        return None
    try:
        return out / Path(path).relative_to(stage.resolve())
    except ValueError:
        return path


def _frame_rate(probes: Sequence[FrameInput], fps: float | None) -> float:
    if fps is not None:
        if not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
            raise RecordingError(None, f"--fps must lie in {FPS_RANGE[0]:g}..{FPS_RANGE[1]:g} "
                                       f"frames/s, got {fps:g}")
        return float(fps)
    rates = {f.name: f.fps for f in probes}
    lacking = [f for f in probes if f.fps is None]
    if lacking:
        raise RecordingError(lacking[0].path, f"camera {lacking[0].name!r}: gives no frame "
                                              "rate (an image folder, or a video without "
                                              "one); give it with --fps")
    values = [float(v) for v in rates.values() if v is not None]
    if max(values) - min(values) > 1e-3 * max(values):
        shown = ", ".join(f"{n}: {v:g}" for n, v in rates.items())
        raise RecordingError(probes[0].path, f"the videos have different frame rates "
                                             f"({shown}); give the true one with --fps")
    return values[0]


def _stamped_rate(stamps: np.ndarray, fps: float | None, where: Path) -> float:
    """The frame rate of timestamped frames: their mean rate, or ``fps`` if they agree."""
    from core.data.checks import FPS_TIME_TOLERANCE

    if stamps.size < 2:
        if fps is None:
            raise RecordingError(where, "one frame has no frame rate; give it with --fps")
        return _frame_rate([], fps)
    span = float(stamps[-1] - stamps[0])
    measured = (stamps.size - 1) / span
    if fps is None:
        if not FPS_RANGE[0] <= measured <= FPS_RANGE[1]:
            raise RecordingError(where, f"the frame times give {measured:g} frames/s; check "
                                        "their unit (--frame-times-unit)")
        return measured
    expected = (stamps.size - 1) / fps
    if abs(span - expected) > FPS_TIME_TOLERANCE * expected + 1.0 / fps:
        raise RecordingError(where, f"the frame times span {span:.6g} s over {stamps.size} "
                                    f"frames ({measured:.6g} fps), but --fps says {fps:g}; "
                                    "correct the one that is wrong")
    return _frame_rate([], fps)


def _with_frames(cam: CameraCalibration, frames: str) -> CameraCalibration:
    import dataclasses

    return dataclasses.replace(cam, frames=frames)


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
    return path.stat().st_size


def _place(src: Path, dst: Path, link: bool) -> None:
    """Copy (or hard-link) a video file or an image folder's images to ``dst``."""
    files = [src] if not src.is_dir() else sorted(
        p for p in src.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if src.is_dir():
        dst.mkdir()
    for f in files:
        target = dst if not src.is_dir() else dst / f.name
        if link:
            try:
                os.link(f, target)
            except OSError as e:
                if e.errno in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP):
                    raise OutputError(target, f"cannot hard-link {f} here "
                                              f"({one_line(e.strerror or str(e))}): --link "
                                              "needs the videos and --out on one file system; "
                                              "leave out --link to copy them") from None
                raise
        else:
            shutil.copyfile(f, target)


__all__ = ["SIGNAL_TARGETS", "TIME_COLUMN_NAMES", "TIME_UNITS", "DaqSignals", "DaqSpec",
           "FrameInput", "assemble_recording", "check_frames", "check_names", "check_output",
           "probe_frames", "read_daq", "read_frame_times", "resample"]
