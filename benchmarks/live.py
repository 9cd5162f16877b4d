"""Streaming to a robot: latency and delivery of the OpenIGTLink stream, seen by client
processes that read the socket themselves (benchmarks/igtl_client.py).

Two sources of frames:

- ``--estimates FILE`` (the streaming path alone): this process releases the tracked frames
  of an ``estimates.npz`` (``heart-tracker track REC --horizon 3 --out DIR``) at the
  recording's frame rate as :class:`LiveFrame` s, stamped with their release time as the
  capture time, into an :class:`IgtlServer`; the patch once a second; ``stopped`` at the
  end. The latency is capture (release) -> receipt by the client process: the server's
  encoding, its sends and the client's reading, with the machine as loaded as it is.
- ``--runner REC`` (the whole path): ``heart-tracker live --replay REC --igtl-port P --out
  DIR`` runs the tracker live; the latency is the frame's capture time (the header's
  timestamp) -> receipt, so it includes the tracking of the frame; the positions are
  compared with the ``estimates.npz`` that same run writes. The run's threads take
  ``live``'s default real-time priority where the system grants it (``runner.realtime``
  in the figures says what they got); ``--live-args "... --rt-priority 0"`` measures at
  normal priority.

Each is measured with 1 and 10 clients, without and with the app served and one headless
Chromium (Playwright, /usr/bin/chromium) connected and playing the recording beside it
(``--estimates``: ``heart-tracker serve REC``; ``--runner``: the live run's own app).
Figures per configuration: the fraction of the tracked frames each client received (the
worst client), the latency median / p99 / max pooled over the clients' messages, and the
largest difference between the streamed positions and the estimates (the exact
``positions_mm`` metadata, and the POINT fields, float32 by the protocol)::

    python benchmarks/live.py --estimates DIR/estimates.npz [--recording REC] [--out F.json]
    python benchmarks/live.py --runner sample_data/standard [--drop C@A:B] [--out F.json]

Prints one JSON document.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.data.estimates import TrackerEstimates, read_estimates  # noqa: E402
from core.live.igtl import IgtlServer  # noqa: E402
from core.live.messages import LiveFrame  # noqa: E402

CLIENT = Path(__file__).resolve().parent / "igtl_client.py"
CHROMIUM = "/usr/bin/chromium"
Client = tuple["subprocess.Popen[bytes]", Path]
"""A client process and the file it writes."""
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_clients(port: int, n: int, folder: Path, seconds: float) -> list[Client]:
    procs = []
    for i in range(n):
        out = folder / f"client{i}.npz"
        p = subprocess.Popen([sys.executable, str(CLIENT), "--port", str(port), "--out",
                              str(out), "--seconds", str(seconds)], env=_env())
        procs.append((p, out))
    return procs


def collect(procs: list[Client], timeout_s: float) -> list[dict[str, np.ndarray]]:
    results = []
    for p, out in procs:
        p.wait(timeout=timeout_s)
        with np.load(out) as z:
            results.append({k: z[k] for k in z.files})
    return results


@contextlib.contextmanager
def app_with_browser(recording: Path | None, url: str | None) -> Iterator[None]:
    """Serve the app on ``recording`` (or use the one at ``url``) with one headless Chromium
    connected, playing."""
    from playwright.sync_api import sync_playwright

    proc = None
    if url is None:
        assert recording is not None
        port = _free_port()
        proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", str(recording),
                                 "--port", str(port)], env=_env(), cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        url = f"http://127.0.0.1:{port}/"
    try:
        _wait_http(url, 120.0)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            play = page.get_by_role("button", name="Play")
            with contextlib.suppress(Exception):
                play.wait_for(timeout=30_000)
                play.click()
            yield
            browser.close()
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=30)


def _wait_http(url: str, timeout_s: float) -> None:
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.2)


# -- the streaming path alone: frames released from an estimates.npz -----------------------

def _patch_faces(reference: np.ndarray) -> np.ndarray:
    """Triangles over the landmarks' references (Delaunay in their best-fit plane): a
    stand-in patch of the size the runner sends."""
    from scipy.spatial import Delaunay

    centred = reference - reference.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return Delaunay(centred @ vt[:2].T).simplices.astype(np.int64)


def live_frames(est: TrackerEstimates) -> list[tuple[int, dict]]:
    """The tracked frames of a run, as the fields of LiveFrames (without the capture time)."""
    out = []
    for k in np.flatnonzero(est.phase == 1):
        cov = est.estimate_cov[k]
        finite = np.isfinite(cov).all(axis=(1, 2))
        sig = np.full(len(cov), np.nan)
        if finite.any():
            sig[finite] = 3.0 * np.sqrt(np.linalg.eigvalsh(cov[finite])[:, -1].clip(min=0))
        valid = np.isfinite(est.measurement[k]).all(axis=1)
        ahead = None if est.ahead_prediction is None else est.ahead_prediction[k, -1]
        out.append((int(k), dict(
            landmark_ids=est.landmark_id, positions_mm=est.estimate[k], sigma3_mm=sig,
            valid=valid, ahead_mm=ahead, horizon_frames=est.horizon,
            status="tracking" if valid.any() else "occluded", cameras_live=(True, True, True))))
    return out


def feed(server: IgtlServer, est: TrackerEstimates, fps: float, publish_s: list[float]
         ) -> dict[int, float]:
    """Release the tracked frames at ``fps``; the capture (release) time of each frame
    (``publish_s`` gets how long each ``publish()`` held the caller)."""
    frames = live_frames(est)
    faces = _patch_faces(np.nan_to_num(est.reference))
    server.publish_status("tracking")
    capture: dict[int, float] = {}
    status = "tracking"
    t0 = time.time() + 0.1
    for i, (k, fields) in enumerate(frames):
        t_k = t0 + i / fps
        delay = t_k - time.time()
        if delay > 0:
            time.sleep(delay)
        now = time.time()
        if fields["status"] != status:
            status = fields["status"]
            server.publish_status(status, "" if status == "tracking" else "no landmark measured")
        server.publish(LiveFrame(frame=k, capture_time_s=now, **fields))
        publish_s.append(time.time() - now)
        capture[k] = now
        if i % round(fps) == 0:
            pos = est.estimate[k]
            if np.isfinite(pos).all():
                server.publish_patch(pos, faces)
    server.publish_status("stopped")
    return capture


def measure_feeder(est: TrackerEstimates, n_clients: int, fps: float, app: bool,
                   recording: Path | None) -> dict:
    frames_s = (est.phase == 1).sum() / fps
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        if app:
            stack.enter_context(app_with_browser(recording, None))
            time.sleep(3.0)  # the page loaded and playing
        server = stack.enter_context(IgtlServer(port=0))
        procs = start_clients(server.port, n_clients, Path(tmp), frames_s + 60)
        t_end = time.monotonic() + 60
        while server.client_count < n_clients and time.monotonic() < t_end:
            time.sleep(0.02)
        load = os.getloadavg()[0]
        publish_s: list[float] = []
        capture = feed(server, est, fps, publish_s)
        results = collect(procs, 60)
        stats = server.stats()
    figures = evaluate(results, capture, est, set(capture), fps)
    pub_ms = np.array(publish_s) * 1e3
    figures.update(clients=n_clients, app=app, dropped_messages=stats.dropped_messages,
                   publish_ms={"median": round(float(np.median(pub_ms)), 3),
                               "p99": round(float(np.percentile(pub_ms, 99)), 3),
                               "max": round(float(pub_ms.max()), 3)},
                   load_average_1min=round(load, 2))
    return figures


def _quantiles(lat_s: list[np.ndarray]) -> dict | None:
    lat_ms = np.concatenate(lat_s) * 1e3 if lat_s else np.zeros(0)
    lat_ms = lat_ms[np.isfinite(lat_ms)]
    if not lat_ms.size:
        return None
    return {"median": round(float(np.median(lat_ms)), 3),
            "p99": round(float(np.percentile(lat_ms, 99)), 3),
            "max": round(float(lat_ms.max()), 3), "messages": int(lat_ms.size)}


def evaluate(results: list[dict[str, np.ndarray]], capture: dict[int, float] | None,
             est: TrackerEstimates, tracked: set[int], fps: float) -> dict:
    """Delivery, latency and position figures over every client's record.

    ``capture``: the capture time of each frame (None: the header's timestamp, which the
    runner sets to it). ``tracked``: the frames published. Besides the latency over every
    message, the latency once the runner caught up: from the first frame a client received
    less than one frame period after its capture on (before, the frames of the
    initialization's backlog are caught up, seconds old by design).
    """
    delivered, lat, live_lat, err64, err32, crc = [], [], [], 0.0, 0.0, 0
    for r in results:
        frames = r["frame"]
        delivered.append(len(set(frames.tolist()) & tracked) / max(len(tracked), 1))
        sent = (r["timestamp_s"] if capture is None
                else np.array([capture.get(int(k), np.nan) for k in frames]))
        lag = r["received_s"] - sent
        lat.append(lag)
        first = np.flatnonzero(lag < 1.0 / fps)
        live_lat.append(lag[first[0]:] if first.size else np.zeros(0))
        crc += int(r["crc_failures"])
        ids = est.landmark_id
        for i, k in enumerate(frames):
            truth = est.estimate[int(k)]
            truth = truth[np.isfinite(truth).all(axis=1)]
            got64 = r["positions_mm"][i][: len(truth)]
            got32 = r["positions_f32"][i][: len(truth)]
            if len(truth) and len(ids):
                err64 = max(err64, float(np.abs(got64 - truth).max()))
                err32 = max(err32, float(np.abs(got32 - truth).max()))
    return {
        "frames_tracked": len(tracked),
        "delivered_fraction_worst_client": round(min(delivered), 4) if delivered else 0.0,
        "latency_ms": _quantiles(lat),
        "latency_ms_caught_up": _quantiles(live_lat),
        "positions_max_abs_diff_mm": {"metadata_positions_mm": err64, "point_fields": err32},
        "crc_failures": crc,
    }


# -- the whole path: heart-tracker live --------------------------------------------------

def measure_runner(recording: Path, n_clients: int, app: bool, extra: list[str], fps: float,
                   drop: tuple[int | None, tuple[float, float]] | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        igtl_port = _free_port()
        app_port = _free_port()
        cmd = [sys.executable, "-m", "app.cli", "live", "--replay", str(recording),
               "--igtl-port", str(igtl_port), "--out", str(out), *extra]
        if drop is not None:
            cam = "all" if drop[0] is None else str(drop[0])
            cmd += ["--drop-camera", f"{cam}@{drop[1][0]:g}:{drop[1][1]:g}"]
        cmd += ["--port", str(app_port)] if app else ["--no-app"]
        procs = start_clients(igtl_port, n_clients, Path(tmp), 1800)
        load = os.getloadavg()[0]
        runner = subprocess.Popen(cmd, env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)
        with contextlib.ExitStack() as stack:
            if app:
                stack.enter_context(app_with_browser(None, f"http://127.0.0.1:{app_port}/"))
            _, err = runner.communicate(timeout=1800)
        if runner.returncode != 0:
            raise SystemExit(f"heart-tracker live failed ({runner.returncode}): "
                             f"{err.strip()[-500:]}")
        results = collect(procs, 120)
        est = read_estimates(out / "estimates.npz")
        summary = json.loads((out / "live.json").read_text())
    # the frames the runner published: tracked ones; the skipped ones (stepped as total
    # occlusions, never published) are phase 1 too, marked occluded
    tracked = set(np.flatnonzero((est.phase == 1) & ~est.occluded).tolist())
    figures = evaluate(results, None, est, tracked, fps)
    if drop is not None:
        figures["drop"] = drop_figures(results, est, recording, drop[0], drop[1], fps)
    figures.update(clients=n_clients, app=app, load_average_1min=round(load, 2),
                   runner={k: summary.get(k) for k in (
                       "frames_arrived", "frames_tracked", "frames_skipped",
                       "latency_ms_median", "latency_ms_p99", "track_ms_median",
                       "realtime")})
    return figures


def drop_figures(results: list[dict[str, np.ndarray]], est: TrackerEstimates,
                 recording: Path, camera: int | None, span_s: tuple[float, float], fps: float
                 ) -> dict:
    """What the stream said while ``camera`` (None: every camera) was dropped over
    ``span_s`` (s of the replay), and the estimate's error there against the recording's
    ground truth (a looped replay's frame k is the recording's k mod its frame count),
    beside the error on the tracked frames outside the drop.

    Figures: the drop's frames, how many the runner tracked and how many the worst client
    received (a frame lost from the stream is one tracked but not received), the share of
    those messages whose ``cameras_live`` metadata shows the camera off, the statuses they
    carried, the share of their points in the group ``estimate`` (measured), and the mean
    estimate error (mm) in and outside the drop.
    """
    from core.data import load_recording

    a, b = int(np.ceil(span_s[0] * fps)), int(np.ceil(span_s[1] * fps))
    in_drop = set(range(a, min(b, est.phase.size)))
    tracked = {k for k in in_drop if est.phase[k] == 1 and not est.occluded[k]}
    received = [tracked & set(r["frame"].tolist()) for r in results]
    off, statuses, measured, total = 0, set(), 0, 0
    for r in results[:1]:
        for i, k in enumerate(r["frame"].tolist()):
            if k not in in_drop:
                continue
            flags = str(r["cameras_live"][i]).split(",")
            cams = range(len(flags)) if camera is None else [camera]
            off += all(flags[c] == "0" for c in cams)
            statuses.add(str(r["status"][i]))
            g = r["groups"][i]
            measured += int(np.sum(g == "estimate"))
            total += int(np.sum(g != ""))
    n_msgs = sum(1 for k in results[0]["frame"].tolist() if k in in_drop) if results else 0
    rec = load_recording(recording, check_frames=False)
    gt = rec.ground_truth
    rec.close()
    err_in = err_out = None
    if gt is not None:
        T = gt.positions.shape[0]
        ref = np.nanmean(est.estimate[est.phase == 1], axis=0)  # (L, 3)
        d = np.linalg.norm(ref[:, None] - gt.positions.mean(axis=0)[None], axis=2)
        marker = d.argmin(axis=1)
        ok = d.min(axis=1) < 2.0
        frames = np.flatnonzero(est.phase == 1)
        err = np.linalg.norm(est.estimate[frames][:, ok]
                             - gt.positions[frames % T][:, marker[ok]], axis=2).mean(axis=1)
        inside = np.isin(frames, sorted(in_drop))
        err_in = float(np.nanmean(err[inside])) if inside.any() else None
        err_out = float(np.nanmean(err[~inside])) if (~inside).any() else None
    return {
        "camera": "all" if camera is None else camera, "span_s": list(span_s),
        "frames": len(in_drop), "tracked": len(tracked),
        "received_worst_client": min((len(x) for x in received), default=0),
        "messages_saying_camera_off": round(off / n_msgs, 4) if n_msgs else None,
        "statuses": sorted(statuses),
        "points_measured_share": round(measured / total, 4) if total else None,
        "estimate_error_mm_during_drop": err_in,
        "estimate_error_mm_elsewhere": err_out,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--estimates", type=Path, help="estimates.npz to release at --fps")
    src.add_argument("--runner", type=Path, metavar="REC",
                     help="recording to run heart-tracker live --replay on")
    ap.add_argument("--recording", type=Path, default=ROOT / "sample_data" / "standard",
                    help="recording the app serves beside the feeder (default: the sample)")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--clients", default="1,10", help="client counts (comma-separated)")
    ap.add_argument("--app", default="off,on", help="without/with the app (off,on)")
    ap.add_argument("--live-args", default="--horizon 3",
                    help="further options for heart-tracker live (default: --horizon 3)")
    ap.add_argument("--drop", default=None, metavar="C@A:B",
                    help="--runner: camera C (or all) dropped from second A to B of the "
                         "replay; the stream and the error during the drop are reported")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    drop = None
    if args.drop is not None:
        cam, _, span = args.drop.partition("@")
        a, _, b = span.partition(":")
        drop = (None if cam == "all" else int(cam), (float(a), float(b)))
    counts = [int(c) for c in args.clients.split(",")]
    apps = [a.strip() == "on" for a in args.app.split(",")]
    runs = []
    for app in apps:
        for n in counts:
            if args.estimates is not None:
                est = read_estimates(args.estimates)
                runs.append(measure_feeder(est, n, args.fps, app, args.recording))
            else:
                runs.append(measure_runner(args.runner, n, app, args.live_args.split(),
                                           args.fps, drop))
            print(json.dumps(runs[-1]), file=sys.stderr)
    doc = {"benchmark": "live", "source": "estimates" if args.estimates else "runner",
           "fps": args.fps, "cpus": os.cpu_count(), "runs": runs}
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
