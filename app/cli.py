"""The ``heart-tracker`` command line.

``heart-tracker`` with no arguments serves the app on the bundled sample recording at
http://127.0.0.1:8080. Subcommands:

- ``serve [REC] [--host H] [--port P] [--root DIR ...] [--allow-origin URL ...]
  [--token T]``: the browser app;
- ``info REC``: validate a recording and print a summary;
- ``synth OUT --scenario NAME --seed N``: write a synthetic recording;
- ``track REC --out DIR [--occlude A:B ...] [--horizon K] [--overwrite] [...]``: track a
  recording; every field of :class:`core.tracking.config.TrackingConfig` is an option
  (``--gate-probability``, ``--no-carrier-motion``, ...), generated with its docstring, unit
  and range by :func:`add_config_options`;
- ``paper-sim [--json] [--plot PNG]``: the paper's simulation and Table 1;

Errors in the user's input end with one line on stderr (``heart-tracker: error: ...``) and a
non-zero exit status (2), never a traceback. Every output path is checked before any work,
written into a staging folder beside it and moved into place only when the command
succeeded (:mod:`core.data.output`); JSON output is strict (no NaN tokens).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import signal
import sys
import threading
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, NoReturn, TypeVar

from core.config_fields import default_of, field_docs, field_types, optional_inner, setting_of
from core.errors import ConfigError, HeartTrackerError

T = TypeVar("T")

REPO_ROOT = Path(__file__).resolve().parents[1]
SAMPLE_RECORDING = REPO_ROOT / "sample_data" / "standard"
EXIT_USER_ERROR = 2


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number")
    return v


def _port(text: str) -> int:
    """argparse type of a TCP port: 0..65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a port: ports lie in 0..65535 "
                                         "(0: any free port)")
    return port


def _cmd_serve(args: argparse.Namespace) -> int:
    from app.server import serve

    recording = Path(args.recording) if args.recording else None
    serve(recording, host=args.host, port=args.port, roots=[Path(r) for r in args.root],
          allow_origins=args.allow_origin, token=args.token, tracks_fps=args.fps)
    return 0


def _print_warnings(warnings: Sequence[str]) -> None:
    """The loader's (or the evaluation's) warnings, one ``warning:`` line each on stderr."""
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)


def _cmd_info(args: argparse.Namespace) -> int:
    from core.data import load_recording

    rec = load_recording(args.recording)
    try:
        print(rec.summary())
        _print_warnings(rec.warnings)
    finally:
        rec.close()
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from app.progress import ProgressBar
    from core.data.synth import SCENARIOS, write_scenario
    from core.data.synth.calibration import CALIBRATION_SCENARIOS

    if args.scenario in CALIBRATION_SCENARIOS:  # board videos, not a recording
        from app.cli_calibrate import cmd_synth_calibration

        return cmd_synth_calibration(args)
    if args.scenario not in SCENARIOS:
        raise HeartTrackerError(f"unknown scenario {args.scenario!r}; choose one of "
                                f"{', '.join(sorted([*SCENARIOS, *CALIBRATION_SCENARIOS]))}")
    bar = ProgressBar(f"synth {args.scenario}")
    try:
        out = write_scenario(Path(args.out), args.scenario, args.seed, overwrite=args.overwrite,
                             progress=bar, frame_count=args.frames,
                             pressure=not args.no_pressure)
    except ConfigError as e:
        option = {"seed": "--seed", "frame_count": "--frames"}.get(e.name or "", e.name)
        raise ConfigError(option, e.problem) from None
    finally:
        bar.close()
    print(f"wrote {out}")
    return 0


TRACK_FILES = ("estimates.npz", "metrics.json", "initialization.json")
"""The files ``track`` writes into ``--out`` (``metrics.json`` only with ground truth); with
``--overwrite`` they are replaced, and one an earlier run left that this run does not write
is removed. Other files in the folder are never touched."""


def _cmd_track(args: argparse.Namespace) -> int:
    from core.data import load_recording
    from core.data.output import StagedOutput
    from core.experiments.tracking_run import run_recording
    from core.tracking.config import TrackingConfig
    from core.tracking.occlusion import FrameRange

    config = config_from_args(TrackingConfig, args)
    occl = [FrameRange.parse(o) for o in args.occlude]
    if is_tracks_file(Path(args.recording)):
        return _cmd_track_points(args, config, occl)
    for option, value in (("--fps", args.fps), ("--occlude-points", args.occlude_points)):
        if value:
            raise HeartTrackerError(f"{option} is for a tracks file (.csv or .npz); a "
                                    "recording folder has its frame rate in recording.json "
                                    "and its landmarks are found by the tracker")
    out = Path(args.out)
    staged = StagedOutput(out, option="--out folder", owned=TRACK_FILES,
                          overwrite=args.overwrite)
    staged.check()
    rec = load_recording(args.recording)
    try:
        _print_warnings(rec.warnings)
        for r in occl:
            if r.stop > rec.frame_count:
                raise HeartTrackerError(f"--occlude {r}: the recording has {rec.frame_count} "
                                        f"frames (0..{rec.frame_count - 1})")

        def run(bar: Any) -> tuple[Any, Any, dict[str, Any] | None]:
            r = run_recording(rec, config, occlusions=occl, progress=bar)
            return r.estimates, r.report, r.metrics

        foreign, metrics = _track_into(staged, run)
    finally:
        rec.close()
    print(f"wrote {out / 'estimates.npz'}")
    print(f"wrote {out / 'initialization.json'}")
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        print(f"note: {out} also holds {len(foreign)} entr{'y' if len(foreign) == 1 else 'ies'} "
              f"that the tracker did not write ({shown}); they were left as they are",
              file=sys.stderr)
    if metrics is not None:
        print(f"wrote {out / 'metrics.json'}")
        _print_metrics(metrics)
    return 0


def _track_into(staged: Any, run: Callable[[Any], tuple[Any, Any, dict[str, Any] | None]]
                ) -> tuple[list[str], dict[str, Any] | None]:
    """Run a tracking run (``run(progress_bar)`` -> estimates, initialization report,
    metrics or None) with a progress bar, and write its files into the staged ``--out``
    folder; returns the folder's entries the tracker did not write, and the metrics."""
    from app.progress import ProgressBar
    from core.data.estimates import write_estimates
    from core.data.output import write_json

    with staged:
        bar = ProgressBar("track")
        print("initializing ...", file=sys.stderr)
        try:
            est, report, metrics = run(bar)
        finally:
            bar.close()
        write_estimates(staged.path("estimates.npz"), est)
        write_json(staged.path("initialization.json"), report.summary())
        if metrics is not None:
            write_json(staged.path("metrics.json"), metrics)
        return list(staged.commit()), metrics


def is_tracks_file(path: Path) -> bool:
    """A 3D point tracks file (``track`` tracks it instead of a recording folder)."""
    return path.suffix.lower() in (".csv", ".npz") and not path.is_dir()


def _cmd_track_points(args: argparse.Namespace, config: Any, occl: list[Any]) -> int:
    """``track TRACKS.csv|.npz``: the point tracks, estimates.npz and metrics.json."""
    from core.data.output import StagedOutput
    from core.data.tracks import load_tracks
    from core.tracking.occlusion import PointOcclusion
    from core.tracking.tracks_session import run_tracks

    points = [PointOcclusion.parse(o) for o in args.occlude_points]
    out = Path(args.out)
    staged = StagedOutput(out, option="--out folder", owned=TRACK_FILES,
                          overwrite=args.overwrite)
    staged.check()
    tracks = load_tracks(args.recording, fps=args.fps)
    for p in points:
        tracks.require_points(p.point_ids, what=f"--occlude-points {p}")
    for r in [*occl, *(p.frames for p in points)]:
        if r.stop > tracks.frame_count:
            raise HeartTrackerError(f"{args.recording}: occlusion {r} ends after the last "
                                    f"frame ({tracks.frame_count - 1})")
    _, metrics = _track_into(staged, lambda bar: run_tracks(
        tracks, config, occlusions=occl, point_occlusions=points, progress=bar))
    assert metrics is not None  # against the input's own measurements
    for name in ("estimates.npz", "initialization.json", "metrics.json"):
        print(f"wrote {out / name}")
    b = metrics["bridging_error_mm"]
    o = metrics["one_step_prediction_error_mm"]["physics_based"]
    if b["n"]:
        print(f"bridging over {metrics['withheld_measurements']} withheld measurements: "
              f"{b['mean']:.3f} mm mean (holding the last: "
              f"{metrics['bridging_hold_last_mm']['mean']:.3f} mm)")
    if o["n"]:
        print(f"one-step prediction {o['mean']:.3f} mm mean (holding the last: "
              f"{metrics['one_step_prediction_error_mm']['hold_last']['mean']:.3f} mm)")
    return 0


def _print_metrics(m: dict[str, Any]) -> None:
    print(f"landmarks {m['landmarks']} of {m['true_markers']} markers, "
          f"{m['false_landmarks']} false; estimate error "
          f"{m['estimate_error_mm']['mean']:.3f} mm mean; one-step prediction "
          f"{m['one_step_prediction_error_mm']['mean']:.3f} mm; consistency "
          f"{m['consistency_3sigma']:.3f}")
    if m["occluded_frames"]:
        print(f"occlusion bridging over {m['occluded_frames']} frames: "
              f"{m['occlusion_bridging_error_mm']['mean']:.3f} mm mean")
    _print_warnings(m.get("warnings", ()))
    t = m["time_per_frame_ms"]["total"]
    print(f"time per frame {t['median']:.2f} ms median, {t['p99']:.2f} ms p99; "
          f"initialization {m['initialization_s']:.2f} s")


def _cmd_paper_sim(args: argparse.Namespace) -> int:
    from app.paper_sim_figure import write_figure
    from core.data.output import dumps_json, staged_png
    from core.errors import OutputError, TrackingError
    from core.experiments.paper_sim import PaperSimConfig, run_paper_simulation

    staged = staged_png(args.plot, overwrite=args.overwrite) if args.plot else None
    result = run_paper_simulation(PaperSimConfig(), seed=args.seed)
    if args.json:
        print(dumps_json(result.to_json()))
    else:
        print(result.table())
    if staged is not None:
        with staged:
            try:
                write_figure(result, staged.path())
            except TrackingError:
                raise OutputError(args.plot, "the figure could not be written; nothing was "
                                             "kept") from None
            staged.commit()
        if not args.json:
            print(f"wrote {args.plot}")
    return 0


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line, like every other error."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USER_ERROR, f"heart-tracker: error: {message} (see "
                                   f"'{self.prog} --help')\n")


# ---------------------------------------------------------------- options from a config


def _option_name(field_name: str) -> str:
    return "--" + field_name.replace("_", "-")


def _dest(field_name: str) -> str:
    return f"config__{field_name}"


def _scalar_parser(tp: Any, optional: bool, what: str) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        if optional and text.strip().lower() in ("none", "auto"):
            return None
        try:
            return tp(text)
        except ValueError:
            none = " or 'none'" if optional else ""
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}{none}") from None
    return parse


def _tuple_parser(elem: Any, size: int | None, optional: bool) -> Callable[[str], Any]:
    """``"A:B"`` (``size`` values, any number for None) as a tuple of ``elem``."""
    example = ":".join(["0", "60", "90"][: size or 2])

    def parse(text: str) -> Any:
        if optional and text.strip().lower() in ("none", "auto"):
            return None
        parts = text.split(":")
        try:
            if size is not None and len(parts) != size:
                raise ValueError(text)
            return tuple(elem(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: write it as {_tuple_metavar(size)}, "
                                             f"e.g. {example}") from None
    return parse


def _tuple_metavar(size: int | None) -> str:
    return ":".join("ABCDEFGH"[: size or 2]) + ("" if size else ":...")


def _plain(doc: str) -> str:
    """A docstring without its reStructuredText markup (``x``, :func:`x`), for ``--help``."""
    return re.sub(r":\w+:`~?([^`]+)`", r"\1", doc).replace("``", "")


def add_config_options(parser: argparse.ArgumentParser, cls: type, *,
                       title: str | None = None) -> None:
    """Add one ``--field-name`` option per field of configuration dataclass ``cls``.

    The help of each option is the field's docstring, then its unit and range (from its
    :class:`core.config_fields.Setting`) and its default; the default itself stays in the
    dataclass (an option not given is not passed, see :func:`config_from_args`). Booleans
    get ``--name/--no-name``, ``Literal`` fields their choices, ``X | None`` fields accept
    ``none``, tuples of numbers are written ``A:B`` (``A:B:C``, ...). A field of another
    type (a nested configuration) gets no option.
    """
    docs = field_docs(cls)
    types = field_types(cls)
    group = parser.add_argument_group(
        title or f"{cls.__name__} options",
        f"every field of {cls.__module__}.{cls.__name__}; not given: its default")
    for f in dataclasses.fields(cls):
        tp, optional = optional_inner(types[f.name])
        st = setting_of(f)
        default = default_of(f)
        kw: dict[str, Any] = {"dest": _dest(f.name), "default": argparse.SUPPRESS}
        origin = typing.get_origin(tp)
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction
            shown = "on" if default else "off"
        elif origin is Literal:
            kw["choices"] = list(typing.get_args(tp))
            shown = str(default)
        elif origin is tuple and typing.get_args(tp)[0] in (int, float):
            targs = typing.get_args(tp)
            size = None if Ellipsis in targs else len(targs)
            kw["type"] = _tuple_parser(targs[0], size, optional)
            kw["metavar"] = _tuple_metavar(size)
            shown = "none" if default is None else ":".join(map(str, default)) or "empty"
        elif tp in (int, float):
            what = "an integer" if tp is int else "a number"
            kw["type"] = _scalar_parser(tp, optional, what)
            kw["metavar"] = "N" if tp is int else "X"
            shown = "none" if default is None else str(default)
        else:
            continue  # nested or unusual types: not an option
        parts = [p for p in (st.describe() or st.unit, f"default {shown}") if p]
        doc = _plain(docs.get(f.name, f.name.replace("_", " ")))
        kw["help"] = f"{doc} [{'; '.join(parts)}]".replace("%", "%%")
        group.add_argument(_option_name(f.name), **kw)


def config_from_args(cls: type[T], args: argparse.Namespace) -> T:
    """The configuration ``cls`` from the options :func:`add_config_options` added: the
    given ones, every other field at its default.

    Raises
    ------
    core.errors.ConfigError
        A value outside its field's range, named by its option (``--horizon must lie in
        0..60 frames, got 70``).
    """
    given = {f.name: getattr(args, _dest(f.name)) for f in dataclasses.fields(cls)
             if hasattr(args, _dest(f.name))}
    try:
        return cls(**given)
    except ConfigError as e:
        if e.name is None:
            raise
        raise ConfigError(_option_name(e.name), e.problem) from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="heart-tracker",
        description="Physics-based tracking of the beating heart's surface from a trinocular "
                    "camera rig. Without a command, serves the app on the bundled sample.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("serve", help="serve the browser app (default command)")
    s.add_argument("recording", nargs="?", help="recording folder, or a 3D point tracks file "
                                                "(.csv, .npz) (default: the bundled sample)")
    s.add_argument("--fps", type=_positive_float, default=None, metavar="F",
                   help="frame rate of a tracks file without a time_s column, frames/s "
                        "(default 25)")
    s.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1, this machine only; any "
                        "other needs the access token, generated and printed at start)")
    s.add_argument("--port", type=_port, default=8080,
                   help="port, 0..65535 (default 8080; 0: any free port)")
    s.add_argument("--root", action="append", default=[], metavar="DIR",
                   help="folder whose recordings the app may open (repeatable)")
    s.add_argument("--allow-origin", action="append", default=[], metavar="URL",
                   help="another origin whose pages may connect, e.g. https://lab.example "
                        "for a proxy in front of the app (repeatable)")
    s.add_argument("--token", default=None,
                   help="access token browsers must bring (default: none on 127.0.0.1, a "
                        "random one otherwise)")
    s.set_defaults(func=_cmd_serve)

    s = sub.add_parser("info", help="validate a recording and print a summary")
    s.add_argument("recording", help="recording folder")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("synth", help="write a synthetic recording")
    s.add_argument("out", help="output folder")
    s.add_argument("--scenario", default="standard",
                   help="standard, breathing, hard, stereo or fast (default standard); "
                        "calibration: board videos of the standard rig, for calibrate")
    s.add_argument("--seed", type=int, default=0,
                   help="random seed, 0 <= seed < 2**64 (default 0)")
    s.add_argument("--frames", type=int, default=None,
                   help="number of frames (default: the scenario's duration; bounded so that "
                        "a run renders at most 64 GiB of images)")
    s.add_argument("--overwrite", action="store_true",
                   help="replace an existing recording in OUT")
    s.add_argument("--no-pressure", action="store_true",
                   help="write no pressure column (a recording without pressure; the ECG stays)")
    s.set_defaults(func=_cmd_synth)

    s = sub.add_parser("track", help="track a recording and write estimates.npz (and "
                                     "metrics.json when it has ground truth)",
                       description="Track a recording from start to end and write "
                                   "estimates.npz, initialization.json and, with ground truth, "
                                   "metrics.json into --out. The output is checked before the "
                                   "run and moved into place only when the run succeeded.")
    s.add_argument("recording", help="recording folder, or a 3D point tracks file (.csv with "
                                     "frame,point,x_mm,y_mm,z_mm[,time_s], or .npz)")
    s.add_argument("--out", required=True, help="output folder (created if needed)")
    s.add_argument("--occlude", action="append", default=[], metavar="A:B",
                   help="withhold all measurements of frames A..B-1 (repeatable)")
    s.add_argument("--occlude-points", action="append", default=[], metavar="IDS@A:B",
                   help="tracks file: withhold only these points on frames A..B-1, e.g. "
                        "3@600:700 or 0,2@100:180 (repeatable)")
    s.add_argument("--fps", type=_positive_float, default=None, metavar="F",
                   help="tracks file: its frame rate, frames/s (needed without a time_s "
                        "column)")
    s.add_argument("--overwrite", action="store_true",
                   help="replace the tracker's files of an earlier run in --out (a file of "
                        "that run that this run does not write, such as metrics.json, is "
                        "removed; other files stay)")
    from core.tracking.config import TrackingConfig

    add_config_options(s, TrackingConfig, title="tracking options")
    s.set_defaults(func=_cmd_track)

    s = sub.add_parser("paper-sim", help="the paper's simulation (Section 7.1): Table 1")
    s.add_argument("--json", action="store_true", help="print the results as one JSON object")
    s.add_argument("--plot", metavar="PNG", help="write a Fig. 7-style plot (a .png file)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing plot")
    s.set_defaults(func=_cmd_paper_sim)
    from app.cli_rig import add_parser as add_rig_parsers  # rig import/export, assemble

    add_rig_parsers(sub)
    from app.cli_calibrate import add_parser as add_calibrate_parser  # calibrate

    add_calibrate_parser(sub)
    from app import cli_live

    cli_live.add_parser(sub)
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
    try:
        args = parser.parse_args(_with_command(sys.argv[1:] if argv is None else argv))
    except SystemExit as e:  # --help, or a usage error already printed as one line
        return e.code if isinstance(e.code, int) else EXIT_USER_ERROR
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        return int(args.func(args))
    except HeartTrackerError as e:
        print(f"heart-tracker: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except OSError as e:  # a file system refusal that no check foresaw: still one line
        where = f"{e.filename}: " if e.filename else ""
        print(f"heart-tracker: error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("heart-tracker: interrupted", file=sys.stderr)
        return 130
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


def _terminate(signum: int, frame: object) -> None:
    """SIGTERM unwinds like Ctrl-C, so that a half-written output is removed."""
    raise KeyboardInterrupt


if __name__ == "__main__":
    sys.exit(main())
