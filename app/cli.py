"""The ``heart-tracker`` command line.

``heart-tracker`` with no arguments serves the app on the bundled sample recording at
http://127.0.0.1:8080. Subcommands:

- ``serve [REC] [--host H] [--port P] [--root DIR ...]``: the browser app;
- ``info REC``: validate a recording and print a summary;
- ``synth OUT --scenario NAME --seed N``: write a synthetic recording;
- ``track REC --out DIR [--occlude A:B ...] [--horizon K]``: track a recording;
- ``paper-sim [--json] [--plot PNG]``: the paper's simulation and Table 1;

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
    from app.progress import ProgressBar
    from core.data.synth import SCENARIOS, write_scenario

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


def _cmd_track(args: argparse.Namespace) -> int:
    import json

    from app.progress import ProgressBar
    from core.data import load_recording
    from core.data.estimates import write_estimates
    from core.experiments.tracking_run import run_recording
    from core.tracking.config import TrackingConfig
    from core.tracking.occlusion import FrameRange

    out = Path(args.out)
    targets = [out / "estimates.npz", out / "metrics.json", out / "initialization.json"]
    if not args.overwrite:
        for t in targets:
            if t.exists():
                raise HeartTrackerError(f"{t}: already exists; choose another --out folder or "
                                        "pass --overwrite")
    if args.horizon < 0 or args.horizon > 60:
        raise HeartTrackerError(f"--horizon must lie in 0..60 frames, got {args.horizon}")
    occl = [FrameRange.parse(o) for o in args.occlude]
    rec = load_recording(args.recording)
    try:
        for r in occl:
            if r.stop > rec.frame_count:
                raise HeartTrackerError(f"--occlude {r}: the recording has {rec.frame_count} "
                                        f"frames (0..{rec.frame_count - 1})")
        config = TrackingConfig(horizon=args.horizon)
        bar = ProgressBar("track")
        print("initializing ...", file=sys.stderr)
        try:
            result = run_recording(rec, config, occlusions=occl, progress=bar)
        finally:
            bar.close()
        out.mkdir(parents=True, exist_ok=True)
        write_estimates(targets[0], result.estimates, overwrite=args.overwrite)
        (targets[2]).write_text(json.dumps(result.report.summary(), indent=2) + "\n")
        print(f"wrote {targets[0]}")
        if result.metrics is not None:
            targets[1].write_text(json.dumps(result.metrics, indent=2) + "\n")
            m = result.metrics
            print(f"wrote {targets[1]}")
            print(f"landmarks {m['landmarks']} of {m['true_markers']} markers, "
                  f"{m['false_landmarks']} false; estimate error "
                  f"{m['estimate_error_mm']['mean']:.3f} mm mean; one-step prediction "
                  f"{m['one_step_prediction_error_mm']['mean']:.3f} mm; consistency "
                  f"{m['consistency_3sigma']:.3f}")
            if m["occluded_frames"]:
                print(f"occlusion bridging over {m['occluded_frames']} frames: "
                      f"{m['occlusion_bridging_error_mm']['mean']:.3f} mm mean")
            t = m["time_per_frame_ms"]["total"]
            print(f"time per frame {t['median']:.2f} ms median, {t['p99']:.2f} ms p99; "
                  f"initialization {m['initialization_s']:.2f} s")
    finally:
        rec.close()
    return 0


def _cmd_paper_sim(args: argparse.Namespace) -> int:
    import json

    from app.paper_sim_figure import write_figure
    from core.experiments.paper_sim import PaperSimConfig, run_paper_simulation

    result = run_paper_simulation(PaperSimConfig(), seed=args.seed)
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        print(result.table())
    if args.plot:
        plot = Path(args.plot)
        if plot.exists() and not args.overwrite:
            raise HeartTrackerError(f"{plot}: already exists; choose another --plot path or "
                                    "pass --overwrite")
        write_figure(result, plot)
        if not args.json:
            print(f"wrote {plot}")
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

    s = sub.add_parser("track", help="track a recording and write estimates.npz (and "
                                     "metrics.json when it has ground truth)")
    s.add_argument("recording", help="recording folder")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--occlude", action="append", default=[], metavar="A:B",
                   help="withhold all measurements of frames A..B-1 (repeatable)")
    s.add_argument("--horizon", type=int, default=0, metavar="K",
                   help="also predict K frames ahead, with covariance (default 0)")
    s.add_argument("--overwrite", action="store_true", help="replace existing output files")
    s.set_defaults(func=_cmd_track)

    s = sub.add_parser("paper-sim", help="the paper's simulation (Section 7.1): Table 1")
    s.add_argument("--json", action="store_true", help="print the results as one JSON object")
    s.add_argument("--plot", metavar="PNG", help="write a Fig. 7-style plot")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing plot")
    s.set_defaults(func=_cmd_paper_sim)
    return p


def _with_command(argv: Sequence[str]) -> list[str]:
    """``heart-tracker`` alone, or with only options (``heart-tracker --port 8081``), serves
    the app: ``serve`` is the default command."""
    argv = list(argv)
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        return ["serve", *argv]
    return argv


def main(argv: Sequence[str] | None = None) -> int:
    from core.blas import single_threaded_blas

    single_threaded_blas()
    parser = build_parser()
    args = parser.parse_args(_with_command(sys.argv[1:] if argv is None else argv))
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
