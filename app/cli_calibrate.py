"""``heart-tracker calibrate``: a rig's ``rig.json`` from videos of a calibration board.

``calibrate VIDEO VIDEO [VIDEO] --board charuco --squares 7x5 --square-mm 8 --marker-mm 6
--dictionary DICT_5X5_100 --out rig.json [--names A,B,C] [--plot PNG]
[--free-principal-point] [--radial-terms N] [--tangential] [--overwrite]``: every VIDEO is a
video file or a folder of images, one per camera, frame i of each taken at the same
instant. The work is in :mod:`core.vision.rig_calibration`; this module parses options,
shows progress and prints the report. Also ``synth OUT --scenario calibration`` (the
board videos of a synthetic rig), which :mod:`app.cli` hands to :func:`cmd_synth_calibration`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from core.errors import ConfigError, HeartTrackerError


def add_parser(sub: Any) -> None:
    """Add ``calibrate`` to the subcommands ``sub``."""
    s = sub.add_parser(
        "calibrate", help="calibrate a rig of 2 or 3 cameras from videos of a calibration "
                          "board and write rig.json",
        description="Calibrate the cameras' intrinsics and poses from videos (or image "
                    "folders) of a ChArUco board or checkerboard, taken at the same instants "
                    "(frame i of each), and write rig.json (world frame = the first "
                    "camera's, mm). Prints the reprojection error per camera, the outlier "
                    "frames, the image coverage and the 3D residual of the board's corners.")
    s.add_argument("videos", nargs="+", metavar="VIDEO",
                   help="one video file or image folder per camera (2 or 3)")
    s.add_argument("--out", required=True, help="the rig file to write (rig.json)")
    s.add_argument("--board", choices=["charuco", "checkerboard"], default="charuco",
                   help="board type (default charuco)")
    s.add_argument("--squares", default="7x5", metavar="COLSxROWS",
                   help="squares across and down, e.g. 7x5 (default 7x5)")
    s.add_argument("--square-mm", type=float, default=8.0,
                   help="side of one square as printed, mm (sets the scale; default 8)")
    s.add_argument("--marker-mm", type=float, default=6.0,
                   help="ChArUco: side of one marker, mm (default 6)")
    s.add_argument("--dictionary", default="DICT_5X5_100",
                   help="ChArUco: the ArUco dictionary, OpenCV's name (default DICT_5X5_100)")
    s.add_argument("--names", default=None, metavar="A,B,C",
                   help="camera names (default: the file or folder stems)")
    s.add_argument("--plot", metavar="PNG", help="write the reprojection residuals per camera "
                                                 "as a PNG")
    s.add_argument("--free-principal-point", action="store_true",
                   help="estimate the principal point (default: fixed at the image centre, "
                        "where a rotation absorbs it; it is barely determined at long focal "
                        "lengths)")
    s.add_argument("--radial-terms", type=int, choices=[0, 1, 2, 3], default=1,
                   help="radial distortion terms estimated (default 1: k1; more only for "
                        "short focal lengths)")
    s.add_argument("--tangential", action="store_true",
                   help="also estimate the tangential distortion p1, p2")
    s.add_argument("--min-frames", type=int, default=8,
                   help="fewest frames in which each camera must see the board (default 8)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing --out and "
                                                            "--plot")
    s.set_defaults(func=cmd_calibrate)


def _board(args: argparse.Namespace) -> Any:
    from core.data.board import BoardSpec, parse_squares

    sx, sy = parse_squares(args.squares)
    return BoardSpec(kind=args.board, squares_x=sx, squares_y=sy, square_mm=args.square_mm,
                     marker_mm=args.marker_mm, dictionary=args.dictionary)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from app.calibration_plot import residual_figure, write_residual_figure
    from app.progress import ProgressBar
    from core.data.calibration_frames import CalibrationFrames
    from core.data.output import StagedOutput, staged_png
    from core.data.rig import save_rig
    from core.vision.bundle_adjustment import LensModel
    from core.vision.rig_calibration import (
        CameraViews,
        RigCalibrationConfig,
        calibrate_rig,
        detect_views,
        summary_lines,
    )

    if not 2 <= len(args.videos) <= 3:
        raise HeartTrackerError(f"calibrate takes 2 or 3 videos (one per camera), got "
                                f"{len(args.videos)}")
    board = _board(args)
    if args.min_frames < 3:
        raise ConfigError("--min-frames", f"must be at least 3, got {args.min_frames}")
    out = Path(args.out)
    StagedOutput(out, option="--out file", kind="file", overwrite=args.overwrite).check()
    staged_plot = staged_png(args.plot, overwrite=args.overwrite) if args.plot else None
    names = [n.strip() for n in args.names.split(",")] if args.names else None
    config = RigCalibrationConfig(
        lens=LensModel(fix_principal_point=not args.free_principal_point,
                       radial_terms=args.radial_terms, tangential=args.tangential),
        min_frames=args.min_frames)
    frames = CalibrationFrames(args.videos, names)
    try:
        bar = ProgressBar("detect board")
        try:
            views = detect_views(frames, board, progress=bar)
        finally:
            bar.close()
        cams = [CameraViews(frames.names[c], str(args.videos[c]), *frames.size(c), views[c])
                for c in range(frames.camera_count)]
    finally:
        frames.close()
    print("calibrating ...", file=sys.stderr)
    cal = calibrate_rig(cams, board, config)
    for line in summary_lines(cal):
        print(line)
    for w in cal.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if staged_plot is not None:
        with staged_plot:
            image = residual_figure([c.name for c in cams], [(c.width, c.height) for c in cams],
                                    cal.residuals)
            write_residual_figure(staged_plot.path(), image)
            save_rig(out, cal.cameras, calibration=cal.report,
                     world_frame=cal.report["world_frame"], overwrite=args.overwrite)
            staged_plot.commit()
        print(f"wrote {args.plot}")
    else:
        save_rig(out, cal.cameras, calibration=cal.report,
                 world_frame=cal.report["world_frame"], overwrite=args.overwrite)
    print(f"wrote {out} ({cal.report['time_s']:.1f} s)")
    return 0


def cmd_synth_calibration(args: argparse.Namespace) -> int:
    """``synth OUT --scenario calibration``: board videos of the standard rig, and its truth."""
    from app.progress import ProgressBar
    from core.data.synth.calibration import write_calibration_scenario

    if args.no_pressure:
        raise HeartTrackerError("--no-pressure is for recordings; the calibration scenario "
                                "writes board videos")
    bar = ProgressBar(f"synth {args.scenario}")
    try:
        out = write_calibration_scenario(Path(args.out), args.scenario, args.seed,
                                         overwrite=args.overwrite, progress=bar,
                                         frame_count=args.frames)
    except ConfigError as e:
        option = {"seed": "--seed", "frame_count": "--frames"}.get(e.name or "", e.name)
        raise ConfigError(option, e.problem) from None
    finally:
        bar.close()
    print(f"wrote {out} (board videos, true_rig.json, board.json)")
    return 0
