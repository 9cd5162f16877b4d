"""``heart-tracker live``: track from cameras (or a replayed recording) as the frames arrive.

``live --rig rig.json --cameras 0,1,2 | --replay REC [--igtl-port 18944] [--igtl-host H]
[--record DIR] [--out DIR] [--no-app] [--host H --port P] [--horizon K] [--duration S]
[--drop-camera C@A:B ...] [--pressure udp:PORT|serial:DEV|none] [--ecg ...] [--speed X]``

Every source and output is checked before anything runs: a camera that does not open, a URL
that fails, frames of the wrong size for the rig, a port in use or out of range, an output
folder in the way: one line ``heart-tracker: error: ...`` and exit 2, nothing written. While
running, what goes wrong (a camera stopped, garbage on the pressure stream) is a notice on
stderr and a status, and tracking carries on. The run ends with the replay (or after
``--duration`` seconds, or at Ctrl-C/SIGTERM); then ``--out DIR/estimates.npz`` (as ``track``
writes it) and ``--record DIR`` (a recording folder of what the run saw) are written.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import math
import socket
import sys
import threading
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from core.errors import HeartTrackerError

LIVE_FILES = ("estimates.npz", "initialization.json", "live.json")
"""The files ``live`` writes into ``--out``."""
EXIT_RUN_FAILED = 1
"""Exit status of a run that stopped on an error after tracking began (its outputs are
written)."""
DEFAULT_RT_PRIORITY = 10
"""The live threads' ``SCHED_FIFO`` priority unless ``--rt-priority`` says otherwise: above
every normal program, below the kernel's own real-time threads (50 and more)."""
BACKGROUND_RT_PRIORITY = 1
"""The ``SCHED_FIFO`` priority of the live process's other threads (the app's, the
recorder's, a pressure or ECG stream's reader) with ``--rt-priority`` above 0
(:func:`core.live.realtime.process_realtime`)."""


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from app.cli import _port, _positive_float, add_config_options
    from core.tracking.config import TrackingConfig

    s = sub.add_parser(
        "live", help="track from cameras (or a replayed recording) as the frames arrive",
        description="Track live: from three cameras (--rig and --cameras) or a recording "
                    "replayed at its frame rate (--replay). Streams each frame's estimate to "
                    "OpenIGTLink clients (--igtl-port), serves the app on the live stream "
                    "(unless --no-app), records what it saw (--record) and writes "
                    "estimates.npz at the end (--out).")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--cameras", nargs="+", metavar="CAM",
                     help="the cameras, in the rig's order: device indices (0,1,2), or one URL "
                          "or GStreamer pipeline (with '!', ending in appsink) each")
    src.add_argument("--replay", metavar="REC",
                     help="a recording folder, its frames released at its frame rate as if "
                          "from cameras")
    s.add_argument("--rig", metavar="RIG.json", help="the calibrated rig (with --cameras)")
    s.add_argument("--fps", type=_positive_float, default=30.0,
                   help="the cameras' frame rate, frames/s (with --cameras; default 30)")
    s.add_argument("--speed", type=_positive_float, default=1.0,
                   help="replay speed (with --replay; default 1: real time)")
    s.add_argument("--loop", type=int, default=1, metavar="N",
                   help="replay the recording N times back to back (with --replay; a long "
                        "run from a short recording; default 1)")
    s.add_argument("--pressure", default=None, metavar="SOURCE",
                   help="the pressure: udp:PORT, udp:HOST:PORT or serial:DEVICE[@BAUD] "
                        "streaming 'time_s,value' lines (kPa), or none (the latent load). "
                        "Default: a replay's own pressure; none with cameras")
    s.add_argument("--ecg", default=None, metavar="SOURCE",
                   help="an ECG lead: udp:PORT, udp:HOST:PORT or serial:DEVICE[@BAUD] "
                        "streaming 'time_s,value' lines (mV), or none. On the latent load its "
                        "R-peaks give the beat phase. Default: a replay's own ECG; none with "
                        "cameras")
    s.add_argument("--drop-camera", action="append", default=[], metavar="C@A:B",
                   help="fault injection: camera C (an index, or 'all') delivers nothing "
                        "from A to B seconds (a replay's recording time, else seconds since "
                        "the start), e.g. 1@10:13 (repeatable)")
    s.add_argument("--duration", type=_positive_float, default=None, metavar="S",
                   help="end after S seconds of frames (default: the replay's end; cameras: "
                        "until Ctrl-C)")
    s.add_argument("--max-queue", type=int, default=3, metavar="N",
                   help="frames waiting to be tracked beyond which tracking skips to the "
                        "newest (default 3; 0: never skip)")
    s.add_argument("--catch-up-s", type=float, default=5.0, metavar="S",
                   help="track the initialization's backlog frame by frame for at most S "
                        "seconds, then skip what still waits to the newest frame (default 5)")
    s.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY, metavar="N",
                   help="run the cameras' threads and the tracking at real-time priority N "
                        "(Linux SCHED_FIFO, 2-99; the run's other threads, the app's, at 1) "
                        "where the system grants it: frames are then tracked when they "
                        "arrive, not when a browser or another program lets them (default "
                        f"{DEFAULT_RT_PRIORITY}; 0: normal priority)")
    s.add_argument("--igtl-port", type=_port, default=None, metavar="PORT",
                   help="serve OpenIGTLink on this port (18944 is the usual one)")
    s.add_argument("--igtl-host", default="127.0.0.1", metavar="H",
                   help="address of the OpenIGTLink server (default 127.0.0.1)")
    s.add_argument("--record", metavar="DIR",
                   help="write what the run saw as a recording folder (lossless HuffYUV "
                        "videos, black frames where a camera delivered none)")
    s.add_argument("--out", metavar="DIR", help="write estimates.npz (as track does), "
                                                "initialization.json and live.json here")
    s.add_argument("--no-app", action="store_true", help="do not serve the browser app")
    s.add_argument("--host", default="127.0.0.1", help="the app's address (default 127.0.0.1)")
    s.add_argument("--port", type=_port, default=8080, help="the app's port (default 8080)")
    add_config_options(s, TrackingConfig, title="tracking options")
    s.set_defaults(func=_cmd_live)


def check_port_free(host: str, port: int, option: str) -> None:
    """Fail at once for a port that cannot be listened on (in use, not this machine's).

    Raises
    ------
    HeartTrackerError
        With the option's name and what to do.
    """
    if not 0 <= port <= 65535:
        raise HeartTrackerError(f"{option} {port}: a port lies in 0..65535")
    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host.strip("[]") or None, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise HeartTrackerError(f"{option}: host {host!r} is not an address of this machine "
                                f"({e})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(addr)
        except OSError as e:
            why = ("is in use by another program; choose another port"
                   if e.errno == errno.EADDRINUSE else f"cannot be listened on ({e.strerror})")
            raise HeartTrackerError(f"{option} {port} on {host} {why}") from None


def _cmd_live(args: argparse.Namespace) -> int:
    from app.cli import config_from_args
    from core.data.live_recording import DEFAULT_CAPACITY_S, LiveRecording
    from core.data.live_signals import ReplaySignal, StreamSignal, open_signal
    from core.data.live_sources import CameraDrop, OpenCVCameras, ReplaySource
    from core.data.output import StagedOutput
    from core.live.realtime import MAX_PRIORITY, process_realtime
    from core.live.runner import LiveRunner, RunnerConfig
    from core.tracking.config import TrackingConfig

    tracking = config_from_args(TrackingConfig, args)
    if args.max_queue < 0:
        raise HeartTrackerError(f"--max-queue {args.max_queue}: 0 (never skip) or more")
    if not (math.isfinite(args.catch_up_s) and args.catch_up_s >= 0):
        raise HeartTrackerError(f"--catch-up-s {args.catch_up_s}: a number of seconds, 0 "
                                "or more")
    if not (0 <= args.rt_priority <= MAX_PRIORITY
            and (args.rt_priority == 0 or args.rt_priority > BACKGROUND_RT_PRIORITY)):
        raise HeartTrackerError(f"--rt-priority {args.rt_priority}: "
                                f"{BACKGROUND_RT_PRIORITY + 1} to {MAX_PRIORITY} "
                                "(SCHED_FIFO's priorities above the app's), or 0 for normal "
                                "priority")
    runner_cfg = RunnerConfig(max_queue=args.max_queue or None, catch_up_s=args.catch_up_s,
                              rt_priority=args.rt_priority)
    staged_out = (StagedOutput(Path(args.out), option="--out folder", owned=LIVE_FILES)
                  if args.out else None)
    staged_rec = (StagedOutput(Path(args.record), option="--record folder")
                  if args.record else None)
    for st in (staged_out, staged_rec):
        if st is not None:
            st.check()
            if st.target.is_dir() and any(st.target.iterdir()) and st is staged_rec:
                raise HeartTrackerError(f"--record {st.target}: the folder is not empty; a "
                                        "recording needs a new or empty folder")
    if not args.no_app:
        from app.viewer.access import check_listen_address

        check_listen_address(args.host, args.port)
        check_port_free(args.host, args.port, "--port")
    if args.igtl_port is not None:
        check_port_free(args.igtl_host, args.igtl_port, "--igtl-port")
    with ExitStack() as stack:
        if args.replay:
            from core.data import load_recording

            if args.rig:
                raise HeartTrackerError("--rig is for --cameras; a replay has its rig in "
                                        "recording.json")
            rec = load_recording(args.replay)
            stack.callback(rec.close)
            if not 1 <= args.loop <= 10_000:
                raise HeartTrackerError(f"--loop {args.loop}: 1 to 10000 times")
            if args.loop > 1:
                from core.data.looped import LoopedRecording

                rec = LoopedRecording(rec, args.loop)  # type: ignore[assignment]
            drops = [CameraDrop.parse(d, rec.camera_count) for d in args.drop_camera]
            stop = rec.frame_count
            if args.duration is not None:
                stop = max(2, min(stop, int(round(args.duration * rec.fps))))
            source: Any = ReplaySource(rec, speed=args.speed, drops=drops, stop=stop)
            cameras, fps, markers, capacity = rec.cameras, rec.fps, rec.markers, stop
            pressure = (ReplaySignal(rec) if args.pressure is None
                        else open_signal(args.pressure))
            ecg = (ReplaySignal(rec, "ECG") if args.ecg is None
                   else open_signal(args.ecg, "ECG", 1.0 / rec.fps))
            what = (f"replay of {rec.path} ({stop} frames at {rec.fps:g} fps x {args.speed:g}"
                    + (f", looped {args.loop} times)" if args.loop > 1 else ")"))
        else:
            cameras, fps, markers = _rig_cameras(args)
            drops = [CameraDrop.parse(d, len(cameras)) for d in args.drop_camera]
            capacity = int(round((args.duration or DEFAULT_CAPACITY_S) * fps))
            from core.data.live_sources import parse_camera_specs

            specs = parse_camera_specs(args.cameras)
            source = OpenCVCameras(specs, [(c.width, c.height) for c in cameras], fps,
                                   drops=drops)
            stack.callback(source.stop)
            pressure = open_signal(args.pressure)
            ecg = open_signal(args.ecg, "ECG", 1.0 / fps)
            what = f"{len(specs)} cameras at {fps:g} fps"
        stack.callback(pressure.stop)
        stack.callback(ecg.stop)
        for stream in (pressure, ecg):
            if isinstance(stream, StreamSignal):
                stream.start()
                stream.check_start()
        has_ecg = ecg.has_signal
        recording = LiveRecording(cameras, fps, max(2, capacity), markers=markers,
                                  ecg=has_ecg)
        sinks: list[Any] = []
        if args.igtl_port is not None:
            sinks.append(_igtl_server(args.igtl_host, args.igtl_port))
        app = None
        if not args.no_app:
            from app.live_view import LiveApp

            app = LiveApp(args.host, args.port, cameras)
            sinks.append(app)
        recorder = None
        if staged_rec is not None:
            from core.data.recording import RecordingWriter

            stack.enter_context(staged_rec)
            rig = [dataclasses.replace(c, frames=f"camera{i}.avi")
                   for i, c in enumerate(cameras)]
            recorder = RecordingWriter(staged_rec.path(), fps=fps, cameras=rig,
                                       markers=markers, fourcc="HFYU")

        def notice(text: str) -> None:
            _say(f"live: {text}")

        runner = LiveRunner(recording, source, pressure, sinks, tracking=tracking,
                            config=runner_cfg, recorder=recorder, on_notice=notice,
                            ecg=ecg if has_ecg else None)
        if app is not None:
            app.attach(runner)
        _say(f"live: {what}; pressure: {pressure.describe()}"
             + (f"; ECG: {ecg.describe()}" if has_ecg else ""))
        for s in sinks:
            where = getattr(s, "url", None) or (f"OpenIGTLink on {args.igtl_host}:"
                                                f"{getattr(s, 'port', args.igtl_port)}")
            _say(f"live: serving {where}")
        _compile_first(len(cameras))
        interrupted = False
        # the process's other threads (the app's, the recorder) just above normal programs,
        # the live path's (started by the runner) above them
        stack.enter_context(process_realtime(BACKGROUND_RT_PRIORITY if args.rt_priority
                                             else 0))
        runner.start()
        _say(f"live: the cameras and the tracker run at {runner.realtime.describe()}")
        try:
            while not runner.wait(0.5):
                pass
        except KeyboardInterrupt:
            interrupted = True
            _say("live: interrupted; finishing the outputs")
        finally:
            if threading.current_thread() is threading.main_thread():
                runner.stop()
            runner.finish()
        est = runner.estimates()
        if est is None:
            if runner.error is not None:
                raise runner.error
            raise HeartTrackerError("the run ended before the initialization finished; "
                                    "nothing was written")
        if runner.error is not None:  # the outputs of what was tracked are still written
            print(f"heart-tracker: error: {runner.error}", file=sys.stderr)
        summary = {"interrupted": interrupted, "init_frames": list(runner.init_window or ()),
                   **runner.stats.summary(), "realtime": runner.realtime.as_json(),
                   "notices": list(runner.notices)[-20:]}
        if staged_rec is not None:
            staged_rec.commit()
            print(f"wrote {staged_rec.target} ({runner.frames_written} frames)")
        if staged_out is not None:
            _write_out(staged_out, est, runner, summary)
        print(json.dumps({k: v for k, v in summary.items() if k != "notices"}))
    return 0 if runner.error is None else EXIT_RUN_FAILED


def _say(line: str) -> None:
    """One line on stderr in one write: the runner's threads tell their notices while the
    main thread tells its own, and ``print`` writes a line's text and its end apart."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


COMPILE_NOTICE_S = 1.0
"""After this long compiling the kernels, the run says why it has not started yet."""


def _compile_first(n_cameras: int) -> None:
    """Compile the tracker's kernels before the cameras start. The first run on a machine
    compiles them for about half a minute; inside the initialization that held the first
    frames back so long that a 48 s replay was never caught up (every frame 42 s late)."""
    from core.tracking import warm_up

    told = threading.Timer(COMPILE_NOTICE_S, lambda: print(
        "live: compiling the tracker's kernels (the first run on a machine: about half a "
        "minute); the cameras start after", file=sys.stderr, flush=True))
    told.daemon = True
    told.start()
    try:
        warm_up(n_cameras)
    finally:
        told.cancel()


def _write_out(staged: Any, est: Any, runner: Any, summary: dict[str, Any]) -> None:
    from core.data.estimates import write_estimates
    from core.data.output import write_json

    with staged:
        write_estimates(staged.path("estimates.npz"), est)
        assert runner.session is not None and runner.session.report is not None
        write_json(staged.path("initialization.json"), runner.session.report.summary())
        write_json(staged.path("live.json"), summary)
        staged.commit()
    for name in LIVE_FILES:
        print(f"wrote {staged.target / name}")


def _rig_cameras(args: argparse.Namespace) -> tuple[Any, float, Any]:
    from core.data.recording import MarkerSpec

    if not args.rig:
        raise HeartTrackerError("--cameras needs the calibrated rig: --rig rig.json")
    try:
        from core.data.rig import load_rig
    except ImportError:
        raise HeartTrackerError("--rig: reading rig.json is not part of this build yet; use "
                                "--replay") from None
    rig = load_rig(args.rig)
    return tuple(rig.cameras), float(args.fps), MarkerSpec()


def _igtl_server(host: str, port: int) -> Any:
    import importlib.util

    if importlib.util.find_spec("core.live.igtl") is None:
        raise HeartTrackerError("--igtl-port: the OpenIGTLink server (core.live.igtl) is not "
                                "part of this build yet")
    try:
        from core.live.igtl import IgtlServer  # type: ignore[import-not-found]
    except ImportError as e:  # a dependency of the server (pyigtl) is missing
        raise HeartTrackerError(f"--igtl-port: the OpenIGTLink server cannot be loaded "
                                f"({e}); install the project's dependencies") from None
    try:
        return IgtlServer(host, port)
    except OSError as e:
        raise HeartTrackerError(f"--igtl-port {port} on {host}: cannot listen there "
                                f"({e.strerror})") from None
