"""The live runner: frames from live sources in, one :class:`LiveFrame` per tracked frame out.

The flow (threads: one per camera, the grouper, the pressure stream, the recorder, and the
runner's own):

1. the cameras' frames are grouped by time (:class:`core.data.live_groups.FrameGrouper`)
   and appended to a growing recording (:class:`core.data.live_recording.LiveRecording`),
   each with its pressure sample (:mod:`core.data.live_signals`); the tracking session
   reads that recording as it reads a recording folder, so its code is the offline code;
2. initialization on the first beats as they arrive: with a pressure, as soon as the
   pressure shows ``init_beats`` whole beats that end ``init_margin_s`` before the newest
   frame (the window ``[a, b)`` is then fixed, ``TrackingConfig.init_frames``); on the latent
   load, once the probe of :func:`core.tracking.latent_session.probe_frames` has arrived.
   Frames keep arriving meanwhile and are buffered;
3. tracking: the backlog of the initialization is caught up frame by frame (for at most
   ``catch_up_s``; what still waits then is skipped), then each new frame is tracked as it
   arrives. When tracking falls behind by more than ``max_queue``
   frames it skips to the newest: the frames in between are stepped as predictions only
   (their measurements withheld, as a total occlusion), published to no sink, and counted in
   ``frames_skipped``; latency never grows without bound. ``max_queue=None`` never skips
   (every frame tracked: a replay's run then equals the offline one);
4. faults: a camera that delivers nothing for a frame reads as a black image (no marker in
   it): tracking goes on with the other cameras and the status detail says which stopped;
   with every camera stopped the status is ``predicting only`` and the estimate is the
   model's prediction, its covariance growing frame by frame (never a stale position); a
   camera back resumes;
5. every tracked frame goes to the sinks as a :class:`LiveFrame` (``valid`` per landmark:
   measured this frame), a status change before the frame it applies to, the patch about
   once a second.

A recorded run (``recorder``) writes every arrived frame (black where a camera delivered
none) and its pressure sample: tracked offline with the same configuration and the window
of :attr:`LiveRunner.init_window` (written into ``recording.json`` under ``"live"``), it
gives the same estimates for every frame the run tracked without skipping.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.data.estimates import TrackerEstimates
from core.data.live_groups import FrameGroup, FrameGrouper
from core.data.live_recording import LiveRecording
from core.data.live_signals import SignalSource
from core.data.live_sources import CameraThreads
from core.data.recording import RecordingWriter
from core.errors import HeartTrackerError, TrackingError
from core.live.messages import FrameSink, LiveFrame, LiveStatus
from core.live.realtime import Realtime, normal_priority, realtime_threads
from core.tracking import FrameRange, FrameResult, TrackingConfig, TrackingSession
from core.tracking.heartbeats import initialization_window
from core.tracking.latent_session import probe_frames

ECG_REFRESH_FRAMES = 8
"""With an ECG, its R-peaks are found again every this many tracked frames (a quarter of a
second at 30 fps): the beat phase of the frames still to track."""
ECG_WINDOW_S = 20.0
"""The R-peaks are found over this much of the newest ECG (1.4 ms on this machine at
30 fps; over the whole run the cost would grow with it)."""


@dataclass(frozen=True)
class RunnerConfig:
    """How the live runner runs.

    Attributes
    ----------
    max_queue : int or None
        Frames waiting to be tracked beyond which tracking skips to the newest (None: never
        skip).
    keep_frames : int
        Frames kept in memory behind the tracked one (joining a marker, the views).
    init_margin_s : float, s
        The initialization window must end this long before the newest frame (its last beat
        onset is then settled).
    patch_every_s : float, s
        How often the patch goes to the sinks.
    catch_up_s : float or None, s
        The initialization's backlog is tracked frame by frame for at most this long; what
        still waits then is skipped to the newest frame (``max_queue`` applies from then on).
        Where tracking is barely faster than the frames arrive (a busy machine, the app
        served), catching up would otherwise take minutes, every frame that long late (None:
        no limit; ignored where ``max_queue`` is None).
    rt_priority : int
        The ``SCHED_FIFO`` priority of the cameras' threads, the grouper's, the signal
        streams' it starts and the runner's own, except while it initializes
        (:mod:`core.live.realtime`; 0: normal priority).
        Where the system does not grant it they run at normal priority, and
        :attr:`LiveRunner.realtime` says why.
    """

    max_queue: int | None = 3
    keep_frames: int = 90
    init_margin_s: float = 0.5
    patch_every_s: float = 1.0
    catch_up_s: float | None = 5.0
    rt_priority: int = 0


@dataclass
class LiveStats:
    """The live figures (what the app and the end of the run show).

    The latencies (capture to publication, ms) are those of the recent frames tracked once
    the initialization's backlog was caught up (``frames_caught_up`` counts those before).
    """

    frames_arrived: int = 0
    frames_tracked: int = 0
    frames_skipped: int = 0
    frames_caught_up: int = 0
    queue_depth: int = 0
    latencies_ms: deque[float] = dataclasses.field(default_factory=lambda: deque(maxlen=2000))
    track_ms: deque[float] = dataclasses.field(default_factory=lambda: deque(maxlen=2000))
    cameras_live: tuple[bool, ...] = ()
    pressure_garbage: int = 0
    ecg_garbage: int = 0
    late_frames: int = 0

    def summary(self) -> dict[str, Any]:
        lat = np.array(self.latencies_ms) if self.latencies_ms else np.zeros(0)
        trk = np.array(self.track_ms) if self.track_ms else np.zeros(0)

        def q(a: np.ndarray, p: float) -> float | None:
            return round(float(np.percentile(a, p)), 2) if a.size else None

        return {"frames_arrived": self.frames_arrived, "frames_tracked": self.frames_tracked,
                "frames_skipped": self.frames_skipped,
                "frames_caught_up": self.frames_caught_up, "queue_depth": self.queue_depth,
                "latency_ms_median": q(lat, 50), "latency_ms_p99": q(lat, 99),
                "track_ms_median": q(trk, 50),
                "cameras_live": list(self.cameras_live),
                "pressure_garbage_lines": self.pressure_garbage,
                "ecg_garbage_lines": self.ecg_garbage,
                "late_frames": self.late_frames}


def frame_to_track(k: int, newest: int, max_queue: int | None, *, backlog: int = 0) -> int:
    """The frame to track next: ``k`` (the one after the last tracked), or ``newest`` when
    more than ``max_queue`` frames wait (``k..newest``), so that latency stays bounded.

    ``backlog`` frames more are allowed while the initialization's backlog is caught up
    (tracking skips then only when it falls further behind than it was at the start).
    None for ``max_queue`` never skips.
    """
    if max_queue is None or newest <= k:
        return k
    return newest if newest - k + 1 > max_queue + backlog else k


class LiveRunner:
    """Tracks a live run and hands every tracked frame to its sinks (module docstring).

    Parameters
    ----------
    recording : LiveRecording
        Where the frames go (its cameras are the rig, its capacity the longest run).
    source : CameraThreads
        The cameras (or a replay); started by :meth:`start`.
    pressure : SignalSource
        The pressure stream (or none: the latent load).
    sinks : sequence of FrameSink
    tracking : TrackingConfig
        The tracker's configuration (``horizon`` is the predictions' for the sinks).
    config : RunnerConfig
    recorder : RecordingWriter, optional
        Writes every arrived frame; closed by :meth:`finish`.
    on_notice : callable (str) -> None, optional
        A sentence for a person (a camera stopped, garbage on the pressure stream, ...).
    ecg : SignalSource, optional
        The ECG stream (``quantity="ECG"``; the recording must have been made with
        ``ecg=True``): each frame's sample goes into the recording's ``ecg_mv``, and on the
        latent load its R-peaks give the beat phase as they arrive
        (:meth:`TrackingSession.refresh_ecg`).
    """

    def __init__(self, recording: LiveRecording, source: CameraThreads,
                 pressure: SignalSource, sinks: Sequence[FrameSink] = (), *,
                 tracking: TrackingConfig | None = None, config: RunnerConfig | None = None,
                 recorder: RecordingWriter | None = None,
                 on_notice: Callable[[str], None] | None = None,
                 ecg: SignalSource | None = None) -> None:
        if ecg is not None and recording.signals.ecg_mv is None:
            raise ValueError("an ECG source needs a LiveRecording made with ecg=True")
        self.recording = recording
        self.source = source
        self.pressure = pressure
        self.ecg = ecg
        self.sinks = list(sinks)
        self.tracking = tracking or TrackingConfig()
        self.config = config or RunnerConfig()
        self.recorder = recorder
        self.on_notice = on_notice
        self.session: TrackingSession | None = None
        self.init_window: tuple[int, int] | None = None
        self.stats = LiveStats(cameras_live=(True,) * recording.camera_count)
        self.status: LiveStatus = "initializing"
        self.detail = ""
        self.error: HeartTrackerError | None = None
        self.notices: deque[str] = deque(maxlen=100)
        self.grouper = FrameGrouper(recording.camera_count, source.fps, self._on_group,
                                    wait_s=source.group_wait_s)
        self._source_ended = threading.Event()
        self._sources_stopped = threading.Event()
        self._stop = threading.Event()
        self.done = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer_thread: threading.Thread | None = None
        self._written = 0
        self._last_patch = -math.inf
        self._garbage_told = {"pressure": 0, "ECG": 0}
        self._sink_failed: set[int] = set()
        self._full_told = False
        self._ecg_refreshed = -ECG_REFRESH_FRAMES
        self.realtime = Realtime(self.config.rt_priority, False, "not started")

    # ------------------------------------------------------------------ control

    def start(self) -> None:
        """Start the sources, the grouper, the recorder and the runner's thread (all but
        the recorder's at :attr:`RunnerConfig.rt_priority`)."""
        with realtime_threads(self.config.rt_priority) as realtime:
            self.realtime = realtime
            self.grouper.start()
            for stream in (self.pressure, self.ecg):
                if stream is not None and not stream.started:
                    stream.start()
            self.source.start(self.grouper.deliver, self._on_source_end)
            self._thread = threading.Thread(target=self._run, name="live-runner",
                                            daemon=True)
            self._thread.start()
        if self.recorder is not None:  # writing to disk can wait
            self._writer_thread = threading.Thread(target=self._write_loop,
                                                   name="live-recorder", daemon=True)
            self._writer_thread.start()

    def stop(self) -> None:
        """Ask the run to end (Ctrl-C, --duration): tracking stops after the current frame."""
        self._stop.set()
        self.recording.wake()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for the run to end; whether it has."""
        return self.done.wait(timeout_s)

    def finish(self) -> None:
        """Stop everything, finish the recording (if any) and close the sinks."""
        self.stop()
        if self._thread is not None:
            self._thread.join()
        self.source.stop()
        self.grouper.stop()
        self.pressure.stop()
        if self.ecg is not None:
            self.ecg.stop()
        self._sources_stopped.set()
        self.recording.wake()
        if self._writer_thread is not None:
            self._writer_thread.join()
            self._writer_thread = None
        if self.recorder is not None:
            self.recorder.close(self.recording.signals_until(self._written))
            self.recorder = None
        for s in self.sinks:
            try:
                s.close()
            except Exception as e:  # a sink's failure never hides the run's outputs
                self._notice(f"a sink failed to close: {e}")

    @property
    def frames_written(self) -> int:
        """Frames the recorder has written so far."""
        return self._written

    def estimates(self) -> TrackerEstimates | None:
        """The run's estimates, one row per arrived frame (NaN where none was made), in
        ``estimates.npz``'s layout; None before the initialization ended."""
        s = self.session
        if s is None or s.state != "tracking":
            return None
        n = self.recording.arrived
        return s.history.to_estimates(frame_count=n, times_s=self.recording.signals.time_s[:n])

    # ------------------------------------------------------------------ arrival

    def _on_group(self, group: FrameGroup) -> None:
        """The grouper's thread: a frame arrived."""
        rec = self.recording
        if rec.full:
            if not self._full_told:
                self._full_told = True
                self._notice(f"the run reached its length of {rec.frame_count} frames")
            return
        p = self.pressure.value_for(group.frame, group.capture_time_s)
        e = (math.nan if self.ecg is None
             else self.ecg.value_for(group.frame, group.capture_time_s))
        rec.append(group, p, e)
        self.stats.frames_arrived = rec.arrived
        self.stats.late_frames = self.grouper.late
        if rec.full:
            self._on_source_end()

    def _on_source_end(self) -> None:
        if not self._source_ended.is_set():
            self._source_ended.set()
            self.grouper.end()
            threading.Thread(target=self._wake_after_grouper, daemon=True).start()

    def _wake_after_grouper(self) -> None:
        self.grouper.done.wait(5.0)
        self.recording.wake()

    def _ended(self) -> bool:
        """No frame will arrive any more."""
        return self._source_ended.is_set() and self.grouper.done.is_set()

    # ------------------------------------------------------------------ the runner's thread

    def _run(self) -> None:
        try:
            cfg = self.tracking
            self._set_status("initializing", f"waiting for {cfg.init_beats} heartbeats "
                             "to initialize on")
            with normal_priority():  # seconds of work that no frame waits on
                initialized = self._initialize()
            if initialized:
                self._track()
        except HeartTrackerError as e:
            self.error = e
            self._notice(str(e))
        except Exception as e:  # a failure of the tracker itself: said, never a traceback
            first = (str(e).strip().splitlines() or [""])[0]
            self.error = HeartTrackerError(f"the live run stopped on an internal error "
                                           f"({type(e).__name__}: {first}); the frames "
                                           "tracked so far are kept")
            self._notice(str(self.error))
        finally:
            self._set_status("stopped", self.detail if self.error is None else str(self.error))
            self.done.set()

    def _initialize(self) -> bool:
        """Wait for the first beats, then initialize; False when the run ended first."""
        rec, cfg = self.recording, self.tracking
        use_latent = cfg.load == "latent" or (cfg.load == "auto"
                                              and not self.pressure.has_signal)
        if cfg.load == "pressure" and not self.pressure.has_signal:
            raise TrackingError("the load 'pressure' was asked for, but the live run has no "
                                "pressure source; name one (--pressure) or track with the "
                                "latent load")
        margin = max(1, int(round(self.config.init_margin_s * rec.fps)))
        need = (probe_frames(cfg.init_beats, 1.0 / rec.fps, rec.frame_count) if use_latent
                else margin)
        last_try = -1
        silent_told = False
        while True:
            n = rec.arrived
            if self._stop.is_set():
                return False
            if n >= need and n > last_try:
                last_try = n
                window = self._init_window(n, margin, use_latent)
                if window is not None:
                    break
            if self._ended() and rec.arrived == n:
                raise TrackingError(
                    f"the run ended after {n} frames, before the {cfg.init_beats} heartbeats "
                    "the initialization needs had arrived; run longer")
            self._tell_garbage()
            if (not use_latent and not silent_told and self.pressure.kind != "replay"
                    and n > 5 * rec.fps and not np.isfinite(rec.signals.pressure_kpa[:n]).any()):
                silent_told = True
                self._notice(f"no pressure sample has arrived from {self.pressure.describe()} "
                             f"in {n} frames; the initialization waits for the pressure's "
                             "beats (check the stream, or track with --pressure none)")
            rec.wait_for(max(n + max(1, int(rec.fps // 4)), need), 0.25)
        config = cfg if use_latent else dataclasses.replace(cfg, init_frames=window)
        session = TrackingSession(rec, config, history_frames=None)
        n = rec.arrived
        where = (f"the first {n} frames (the latent load: the beats are found in the motion)"
                 if use_latent else f"frames {window[0]}..{window[1] - 1} ({n} frames arrived)")
        self._set_status("initializing", f"initializing on {where}")
        report = session.start_initialization()
        self.init_window = report.window
        self.session = session
        if self.recorder is not None:
            self.recorder.extra_metadata["live"] = {
                "init_frames": list(report.window),
                "note": "track it offline with --init-frames A:B for the live run's window"}
        return True

    def _init_window(self, n: int, margin: int, use_latent: bool) -> tuple[int, int] | None:
        rec, cfg = self.recording, self.tracking
        if use_latent:
            return (0, n)
        if cfg.init_frames is not None:
            a, b = cfg.init_frames
            return (a, b) if n >= b + margin else None
        p = rec.signals.pressure_kpa[:n]
        ok = np.isfinite(p)
        if ok.sum() < 2:
            return None
        t = rec.signals.time_s[:n]
        filled = p if ok.all() else np.interp(t, t[ok], p[ok])
        try:
            a, b = initialization_window(t, filled, beats=cfg.init_beats)
        except TrackingError:
            return None
        return (a, b) if b + margin <= n else None

    def _track(self) -> None:
        session, rec, cfg = self.session, self.recording, self.config
        assert session is not None
        backlog = rec.arrived - 1 - session.frame
        catching_up = True
        deadline = (math.inf if cfg.catch_up_s is None
                    else time.monotonic() + cfg.catch_up_s)
        while not self._stop.is_set():
            k = session.frame + 1
            if k >= rec.frame_count:
                break
            if rec.arrived <= k:
                if self._ended() and rec.arrived <= k:
                    break
                rec.wait_for(k + 1, 0.1)
                continue
            newest = rec.arrived - 1
            lag = newest - k + 1
            if catching_up and time.monotonic() > deadline:
                backlog = 0  # the backlog took too long: skip what still waits
            self.stats.queue_depth = lag - 1
            target = frame_to_track(k, newest, cfg.max_queue,
                                    backlog=backlog if catching_up else 0)
            if target > k:
                self._skip(k, target)
                k = target
            if self.ecg is not None and k >= self._ecg_refreshed + ECG_REFRESH_FRAMES:
                # the frames that can come before the next refresh (not a long run's rest)
                n = rec.arrived
                session.refresh_ecg(rec.signals_until(n, max(0, n - int(ECG_WINDOW_S
                                                                        * rec.fps))),
                                    until=n + 4 * ECG_REFRESH_FRAMES)
                self._ecg_refreshed = k
            t0 = time.perf_counter()
            session.set_pressure(k, float(rec.signals.pressure_kpa[k]))
            result = session.step()
            self.stats.track_ms.append(1e3 * (time.perf_counter() - t0))
            self._publish(result, catching_up)
            if catching_up and lag <= (cfg.max_queue or 1):
                catching_up = False
            keep_from = session.frame - cfg.keep_frames
            if self.recorder is not None:
                keep_from = min(keep_from, self._written)
            rec.release_before(keep_from)
            self._tell_garbage()

    def _skip(self, k: int, newest: int) -> None:
        """Frames ``k..newest-1`` as predictions only, unpublished (tracking fell behind)."""
        session = self.session
        assert session is not None
        session.occlusions.add_total(FrameRange(k, newest))
        for j in range(k, newest):
            session.set_pressure(j, float(self.recording.signals.pressure_kpa[j]))
            session.step()
        self.stats.frames_skipped += newest - k

    # ------------------------------------------------------------------ publishing

    def _publish(self, result: FrameResult, catching_up: bool = False) -> None:
        rec = result.record
        k = rec.frame
        live = tuple(bool(x) for x in self.recording.cameras_live[k])
        valid = np.isfinite(rec.measurement[:, 0]) if rec.measurement.size else np.zeros(0, bool)
        status, detail = self._status_of(live, valid)
        if (status, detail) != (self.status, self.detail):
            self._set_status(status, detail)
        self.stats.cameras_live = live
        h = self.session.horizon if self.session is not None else 0
        ahead = (np.ascontiguousarray(rec.ahead[h - 1]) if h > 0 and rec.ahead is not None
                 and rec.ahead.shape[0] >= h else None)
        cov = rec.estimate_cov
        sigma3 = (3.0 * np.sqrt(np.clip(np.linalg.eigvalsh(cov)[:, -1], 0.0, None))
                  if cov.size else np.zeros(0))
        frame = LiveFrame(frame=k, capture_time_s=float(self.recording.capture_time_s[k]),
                          landmark_ids=np.asarray(rec.landmark_id, np.int64),
                          positions_mm=np.asarray(rec.estimate, np.float64),
                          sigma3_mm=sigma3, valid=valid, ahead_mm=ahead,
                          horizon_frames=h if ahead is not None else 0, status=status,
                          cameras_live=live)
        for i, s in enumerate(self.sinks):
            self._call(i, s.publish, frame)
        if catching_up:  # the initialization's backlog: its latency is the initialization's
            self.stats.frames_caught_up += 1
        else:
            self.stats.latencies_ms.append(1e3 * (time.time() - frame.capture_time_s))
        self.stats.frames_tracked += 1
        now = time.monotonic()
        if now - self._last_patch >= self.config.patch_every_s:
            self._last_patch = now
            self._publish_patch(rec.landmark_id, rec.estimate)

    def _status_of(self, live: tuple[bool, ...], valid: np.ndarray) -> tuple[LiveStatus, str]:
        names = [c.name for c in self.recording.cameras]
        if not any(live):
            return ("predicting only", "every camera stopped delivering: the estimate is the "
                    "model's prediction, its uncertainty grows")
        stopped = [i for i, x in enumerate(live) if not x]
        detail = ""
        if stopped:
            on = [str(i) for i, x in enumerate(live) if x]
            detail = (", ".join(f"camera {i} ({names[i]})" for i in stopped)
                      + f" stopped delivering; tracking with camera{'s' if len(on) > 1 else ''}"
                      f" {', '.join(on)}")
        if valid.any():
            return "tracking", detail
        return "occluded", (detail or "no landmark measured: the model bridges")

    def _publish_patch(self, ids: np.ndarray, estimate_mm: np.ndarray) -> None:
        s = self.session
        if s is None or s.system is None or not ids.size:
            return
        mesh = s.system.model.geometry.mesh
        verts = np.asarray(mesh.vertices, np.float64)
        refs = np.array([s.history.references[int(j)] for j in ids]).reshape(-1, 3)
        disp = estimate_mm - refs
        ok = np.all(np.isfinite(disp), axis=1)
        if not ok.any():
            return
        d2 = np.sum((verts[:, None, :] - refs[None, ok]) ** 2, axis=2)
        w = 1.0 / np.maximum(d2, 1e-12)
        moved = verts + (w @ disp[ok]) / w.sum(axis=1, keepdims=True)
        faces = np.asarray(mesh.faces, np.int64)
        for i, sink in enumerate(self.sinks):
            self._call(i, sink.publish_patch, moved, faces)

    def _set_status(self, status: LiveStatus, detail: str) -> None:
        self.status, self.detail = status, detail
        for i, s in enumerate(self.sinks):
            self._call(i, s.publish_status, status, detail)
        if status != "stopped":
            self._notice(f"{status}" + (f": {detail}" if detail else ""))

    def _call(self, i: int, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception as e:  # a sink's failure never stops tracking
            if i not in self._sink_failed:
                self._sink_failed.add(i)
                self._notice(f"sink {type(self.sinks[i]).__name__} failed ({e}); tracking "
                             "goes on")

    def _notice(self, text: str) -> None:
        self.notices.append(text)
        if self.on_notice is not None:
            self.on_notice(text)

    def _tell_garbage(self) -> None:
        while self.source.notices:  # the cameras' own troubles, said as they come
            self._notice(self.source.notices.popleft())
        self.stats.pressure_garbage = self.pressure.garbage_lines
        if self.ecg is not None:
            self.stats.ecg_garbage = self.ecg.garbage_lines
        for stream in (self.pressure, self.ecg):
            if stream is None:
                continue
            g, told = stream.garbage_lines, self._garbage_told[stream.quantity]
            if g > told and (told == 0 or g >= 2 * told):  # said again as it doubles
                self._garbage_told[stream.quantity] = g
                self._notice(f"the {stream.quantity} stream sent {g} line(s) that are not "
                             f"'time_s,value' (last: {stream.last_garbage!r}); they are "
                             "skipped and tracking carries on")

    # ------------------------------------------------------------------ the recorder

    def _write_loop(self) -> None:
        rec, w = self.recording, self.recorder
        assert w is not None
        k = 0
        while True:
            if k < rec.arrived:
                w.write_frame(rec.images(k))
                k += 1
                self._written = k
            elif self._ended() or self._sources_stopped.is_set():
                break
            else:
                rec.wait_for(k + 1, 0.2)
