"""The ``heart-tracker`` command line.

``heart-tracker`` with no arguments serves the app on the bundled sample recording at
http://127.0.0.1:8080. Subcommands:

- ``serve [REC] [--host H] [--port P] [--root DIR ...]``: the browser app;
- ``info REC``: validate a recording and print a summary;
- ``synth OUT --scenario NAME --seed N``: write a synthetic recording;

Errors in the user's input end with one line on stderr (``heart-tracker: error: ...``) and a
non-zero exit status, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from core.errors import HeartTrackerError

REPO_ROOT = Path(__file__).resolve().parents[1]
SAMPLE_RECORDING = REPO_ROOT / "sample_data" / "standard"
EXIT_USER_ERROR = 2


def _cmd_serve(args: argparse.Namespace) -> int:
    from app.server import serve

    recording = Path(args.recording) if args.recording else None
    serve(recording, host=args.host, port=args.port, roots=[Path(r) for r in args.root])
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from core.data import load_recording

    rec = load_recording(args.recording)
    try:
        print(rec.summary())
        missing = rec.signals.missing_frames
        if missing.size:
            print(f"warning: {missing.size} frame(s) lack a pressure sample; the tracker "
                  "interpolates them", file=sys.stderr)
    finally:
        rec.close()
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from core.data.synth import SCENARIOS, write_scenario

    from app.progress import ProgressBar

    if args.scenario not in SCENARIOS:
        raise HeartTrackerError(f"unknown scenario {args.scenario!r}; choose one of "
                                f"{', '.join(sorted(SCENARIOS))}")
    if args.frames is not None and args.frames < 1:
        raise HeartTrackerError(f"--frames must be a positive integer, got {args.frames}")
    bar = ProgressBar(f"synth {args.scenario}")
    try:
        out = write_scenario(Path(args.out), args.scenario, args.seed, overwrite=args.overwrite,
                             progress=bar, frame_count=args.frames)
    finally:
        bar.close()
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="heart-tracker",
        description="Physics-based tracking of the beating heart's surface from a trinocular "
                    "camera rig. Without a command, serves the app on the bundled sample.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("serve", help="serve the browser app (default command)")
    s.add_argument("recording", nargs="?", help="recording folder (default: the bundled sample)")
    s.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1, this machine only)")
    s.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    s.add_argument("--root", action="append", default=[], metavar="DIR",
                   help="folder whose recordings the app may open (repeatable)")
    s.set_defaults(func=_cmd_serve)

    s = sub.add_parser("info", help="validate a recording and print a summary")
    s.add_argument("recording", help="recording folder")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("synth", help="write a synthetic recording")
    s.add_argument("out", help="output folder")
    s.add_argument("--scenario", default="standard",
                   help="standard, breathing, hard, stereo or fast (default standard)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--frames", type=int, default=None,
                   help="number of frames (default: the scenario's duration)")
    s.add_argument("--overwrite", action="store_true",
                   help="replace an existing recording in OUT")
    s.set_defaults(func=_cmd_synth)

    return p


def main(argv: Sequence[str] | None = None) -> int:
    from core.blas import single_threaded_blas

    single_threaded_blas()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        args = parser.parse_args(["serve", *(argv or [])])
    try:
        return int(args.func(args))
    except HeartTrackerError as e:
        print(f"heart-tracker: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("heart-tracker: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
