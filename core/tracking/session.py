"""The tracking session: the one API the app and the command line drive.

State machine ``idle -> initializing -> tracking`` (the paper's Fig. 2).
:meth:`start_initialization` runs the automatic initialization
(:mod:`core.tracking.initialization`), then :meth:`step` processes one frame after the other
with the physics-based loop (:mod:`core.tracking.frame_step`). Landmarks can be added (from
a pixel in a camera view or a 3D point, :mod:`core.tracking.picking`), dropped and replaced
at any time; markers that were lost during initialization or attached later are found by the
measurement-based tracker running alongside (:mod:`core.tracking.discovery`) and join
automatically (:mod:`core.tracking.joining`). Occlusions are simulated with :meth:`occlude`
(frames tracked already are tracked again); the noise and the prediction horizon can be
changed live, within :data:`core.tracking.live.LIVE_BOUNDS`.

Without a measured pressure (or with ``config.load == "latent"``) the model is driven by a
latent load estimated with the state from the motion (:mod:`core.tracking.latent_session`):
the initialization finds the beats in the motion instead of the pressure.

Everything the per-frame loop changes is one :class:`LoopState`: a snapshot (to go back to,
:meth:`rewind`) is one copy of it. The noise lives in the filter alone (its ``Q`` and
``R``): the session reads it there and changes it there.

The session is thread-safe: every public method takes one lock, so the app may call it from
viser's callbacks while a worker thread steps it.
"""

from __future__ import annotations

import copy
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np

from core.data.estimates import TrackerEstimates
from core.data.recording import Recording
from core.data.signals import NO_PRESSURE, Signals
from core.errors import EstimationError, TrackingError
from core.estimation import KalmanFilter
from core.model.state_space import HeartModel
from core.tracking.carrier_noise import CarrierNoise
from core.tracking.config import TrackingConfig
from core.tracking.discovery import MarkerDiscovery
from core.tracking.frame_step import MeasureConfig
from core.tracking.heartbeats import PressureForecast
from core.tracking.history import FrameRecord, RunHistory
from core.tracking.identify import identify_all
from core.tracking.initialization import (
    InitializationReport,
    ProgressCallback,
    build_model,
    collect_tracks,
    elapsed,
    find_window,
    select_landmarks,
)
from core.tracking.joining import join_numerics
from core.tracking.landmarks import Landmark, LandmarkRegistry, LandmarkSource
from core.tracking.latent_identify import LatentLoadIdentification
from core.tracking.latent_session import (
    LatentRun,
    build_latent_run,
    causal_ecg_phase,
    ecg_peak_times,
    identify_in,
    latent_window,
    probe_frames,
)
from core.tracking.live import check_live
from core.tracking.loop import (
    FrameResult,
    LoopContext,
    LoopState,
    lag_outputs,
    start_learning,
    start_state,
    track_frame,
)
from core.tracking.occlusion import FrameRange, OcclusionSchedule
from core.tracking.picking import marker_at_pixel, marker_near_point, recent_measurements
from core.tracking.residuals import ResidualStates
from core.tracking.system import TrackingSystem, step_inputs
from core.vision.camera import Camera
from core.vision.correspondence import CorrespondenceConfig
from core.vision.detection import MarkerDetector
from core.vision.rig import Rig

__all__ = ["SNAPSHOTS_KEPT", "SNAPSHOT_EVERY", "FrameResult", "LoopState", "SessionState",
           "TrackingSession"]

SessionState = Literal["idle", "initializing", "tracking"]

SNAPSHOT_EVERY = 30
"""Frames between two snapshots of the tracking state (:meth:`TrackingSession.rewind`
re-tracks at most this many frames)."""
SNAPSHOTS_KEPT = 100
"""Snapshots kept (the initialization's is kept apart): 3000 frames back at 30 fps, about
0.2 MB each on the sample; going back further re-tracks from the initialization."""


class TrackingSession:
    """Physics-based tracking of one recording.

    Parameters
    ----------
    recording : Recording
        A loaded recording (see :func:`core.data.load_recording`).
    config : TrackingConfig
        Every tunable; the defaults are the tracker's.
    history_frames : int or None
        Keep only this many most recent frame records (constant memory over long runs);
        None keeps the whole run (needed for ``estimates.npz``).
    """

    def __init__(self, recording: Recording, config: TrackingConfig | None = None, *,
                 history_frames: int | None = None) -> None:
        self.recording = recording
        self.config = cfg = config or TrackingConfig()
        self.rig = Rig([Camera.from_calibration(c) for c in recording.cameras])
        self.detector = MarkerDetector(self.rig, recording.markers)
        self.corr_config = CorrespondenceConfig(two_view=cfg.two_view_fallback,
                                                gate_probability=cfg.gate_probability)
        has_pressure = recording.signals.has_pressure
        if cfg.load == "pressure" and not has_pressure:
            raise TrackingError(f"{recording.path}: {NO_PRESSURE}, but the load 'pressure' "
                                "was asked for; track it with the load 'latent' or 'auto' "
                                "(--load latent)")
        self.load: Literal["pressure", "latent"] = (
            "pressure" if cfg.load == "pressure" or (cfg.load == "auto" and has_pressure)
            else "latent")
        self.time_s = recording.signals.time_s
        self.dt_s = 1.0 / recording.fps
        self.forecast: PressureForecast | None = None
        if self.load == "pressure":
            self.pressure_kpa = recording.signals.pressure_filled()
            # the model's input of each frame's step (see core.tracking.system.step_inputs)
            self.input_kpa = step_inputs(self.pressure_kpa, cfg.pressure_hold)
            self.forecast = PressureForecast(self.time_s, self.pressure_kpa, self.input_kpa,
                                             self.dt_s, refresh_s=cfg.beat_refresh_s,
                                             window_s=cfg.beat_window_s,
                                             fallback_s=cfg.beat_fallback_s)
        else:  # the load is a state: no input series
            self.pressure_kpa = np.full(recording.frame_count, np.nan)
            self.input_kpa = np.zeros(recording.frame_count)
        self.latent: LatentRun | None = None
        self._init_common(history_frames)

    def _empty_loop_state(self) -> LoopState:
        """The loop's state before any frame (its joining memory sized by the config)."""
        cfg = self.config
        return LoopState(state_means=deque(maxlen=max(cfg.joining_states_kept,
                                                      cfg.join_after_frames)))

    def _init_common(self, history_frames: int | None) -> None:
        """What every session starts with, whatever its input (after ``config``, ``dt_s``)."""
        cfg = self.config
        self.occlusions = OcclusionSchedule()
        self.history = RunHistory(max_frames=history_frames)
        self.state: SessionState = "idle"
        self.report: InitializationReport | None = None
        self.model: HeartModel | None = None
        self.system: TrackingSystem | None = None
        self._affine_identified_mm2 = 0.0
        self.horizon = int(cfg.horizon)
        self.messages: deque[str] = deque(maxlen=50)
        self._lock = threading.RLock()
        self._loop = self._empty_loop_state()
        self._measure_cfg = MeasureConfig(window_sigmas=cfg.window_sigmas,
                                          gate_probability=cfg.gate_probability)
        # the loop's state after some processed frames, to go back to (see rewind)
        self._snapshots: deque[tuple[int, LoopState]] = deque(maxlen=SNAPSHOTS_KEPT)
        self._first_tracked = -1
        self._initial_snapshot: LoopState | None = None
        self._lost_after = max(3, int(round(cfg.lost_after_s / self.dt_s)))
        self._context: LoopContext | None = None  # once the model is identified

    # ------------------------------------------------------------------ properties

    @property
    def frame_count(self) -> int:
        return self.recording.frame_count

    @property
    def frame(self) -> int:
        """The last processed frame (-1 before the initialization)."""
        return self._loop.frame

    @property
    def finished(self) -> bool:
        return self.frame >= self.frame_count - 1

    @property
    def first_tracked_frame(self) -> int:
        """The first frame of physics-based tracking (after the initialization window);
        -1 before the initialization."""
        return self._first_tracked

    @property
    def last_result(self) -> FrameResult | None:
        return self._loop.last_result

    @property
    def kf(self) -> KalmanFilter | None:
        """The filter (None before the initialization); the home of the noise."""
        return self._loop.kf

    @property
    def landmarks(self) -> LandmarkRegistry:
        return self._loop.landmarks

    @property
    def residuals(self) -> ResidualStates | None:
        return self._loop.residuals

    @property
    def carrier_noise(self) -> CarrierNoise | None:
        return self._loop.carrier_noise

    def landmark_ids(self) -> np.ndarray:
        with self._lock:
            return self.landmarks.ids

    def landmark_table(self) -> list[dict[str, Any]]:
        """One row per current landmark: id, source, state, reference (mm), joined frame."""
        with self._lock:
            rows = []
            for lm in self.landmarks.all():
                rows.append({"id": lm.id, "source": lm.source,
                             "state": lm.state(self.frame, self._lost_after),
                             "reference_mm": lm.reference_mm.tolist(),
                             "joined_frame": lm.joined_frame})
            return rows

    # ------------------------------------------------------------------ the noise, read

    def _filter(self) -> KalmanFilter:
        kf = self._loop.kf
        if kf is None:
            raise TrackingError(f"the noise is identified by the initialization; start it "
                                f"first (the session is {self.state})")
        return kf

    def _process_cov(self, pressure_kpa2: float, affine_mm2: float | np.ndarray
                     ) -> np.ndarray:
        """The filter's input covariance for these noise levels (its system's)."""
        if self.latent is not None:
            return self.latent.system.process_cov(pressure_kpa2, affine_mm2)
        assert self.system is not None
        return self.system.process_cov(pressure_kpa2, affine_mm2)

    @property
    def process_noise_kpa2(self) -> float:
        """The pressure (input) noise variance now, kPa^2 (the filter's)."""
        return float(self._filter().process_cov[0, 0])

    @property
    def measurement_cov_mm2(self) -> np.ndarray:
        """(3, 3) float64, mm^2: one landmark's measurement covariance now (the filter's R,
        read-only)."""
        return self._filter().R

    @property
    def measurement_scale(self) -> float:
        """The measurement covariance now relative to the identified one (1: as identified;
        :meth:`set_noise` scales it, keeping its shape)."""
        assert self.report is not None
        ident = self.report.measurement_cov_mm2
        return float(np.trace(self._filter().measurement_cov) / np.trace(ident))

    @property
    def state_noise_mm2(self) -> float:
        """The model-mismatch state noise now, mm^2 per step (the filter's)."""
        return self._filter().state_noise_mm2

    @property
    def affine_noise_mm2(self) -> float | np.ndarray:
        """The innovation variance of the carrier's affine modes now, mm^2: per mode where
        tracking learnt it (:attr:`carrier_noise`), else the identified one."""
        if self.carrier_noise is not None:
            return self.carrier_noise.noise_mm2.copy()
        return self._affine_identified_mm2

    # ------------------------------------------------------------------ initialization

    def start_initialization(self, progress: ProgressCallback | None = None
                             ) -> InitializationReport:
        """Run the automatic initialization; the session is then tracking.

        Raises
        ------
        TrackingError
            Not idle, too few markers, too short a recording, ...
        """
        with self._lock:
            if self.state != "idle":
                raise TrackingError(f"initialization needs an idle session; it is {self.state}"
                                    " (reset it first)")
            self.state = "initializing"
        try:
            report = self._initialize(progress)
        except BaseException:
            with self._lock:
                self.state = "idle"
            raise
        return report

    def _initialize(self, progress: ProgressCallback | None) -> InitializationReport:
        cfg = self.config
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        load_ident: LatentLoadIdentification | None = None
        if self.load == "latent" and cfg.init_frames is None:
            # no pressure to count beats in: the beat period from a probe's motion
            probe = probe_frames(cfg.init_beats, self.dt_s, self.frame_count)
            col = collect_tracks(self.recording, self.rig, self.detector, self.corr_config,
                                 probe, progress)
            _, Yp, _, _ = select_landmarks(col, (0, probe), cfg.min_track_coverage)
            self._require_landmarks(Yp)
            (a, b), load_ident = latent_window(Yp, self.dt_s, cfg.init_beats,
                                               self.recording.path)
            if b < probe:
                load_ident = None
                col = collect_tracks(self.recording, self.rig, self.detector,
                                     self.corr_config, b, progress)
        else:
            a, b = find_window(self.recording, cfg)
            col = collect_tracks(self.recording, self.rig, self.detector, self.corr_config, b,
                                 progress)
        timings["measurement_tracking"] = elapsed(t0)
        track_ids, Y, views, rejected = select_landmarks(col, (a, b), cfg.min_track_coverage)
        refs = np.nanmean(Y, axis=0) if track_ids.size else np.zeros((0, 3))
        t1 = time.perf_counter()
        model = build_model(refs, self.rig, cfg, self.dt_s)
        timings["model"] = elapsed(t1)
        if progress is not None:
            progress(0.7, "identifying the model parameters")
        if self.load == "latent":
            if load_ident is None:
                load_ident = identify_in(Y, self.dt_s, self.recording.path)
            # the pseudo-load stands in for the pressure (E absorbs its scale)
            inputs = step_inputs(load_ident.pseudo_load_kpa, cfg.pressure_hold)
        else:
            inputs = self.input_kpa[a:b]
        ident = identify_all(model, inputs, Y, col, cfg, self.rig)
        timings.update(ident.timings_s)
        self.model = ident.model
        self._affine_identified_mm2 = ident.affine_noise_mm2
        self.system = ident.system
        if load_ident is not None:
            self.latent = build_latent_run(load_ident, ident, ident.model, Y, (a, b),
                                           self.recording.signals, cfg.pressure_hold)
            ident.report["latent_load"] = self.latent.summary()
        self._context = LoopContext(self.recording, self.rig, self.detector, self.corr_config,
                                    self._measure_cfg, ident.system, self.input_kpa,
                                    self.time_s, self.forecast, self.occlusions, self.history,
                                    self._lost_after, self.latent)
        report = InitializationReport(
            window=(a, b), track_ids=track_ids, references_mm=refs, rest_mm=ident.rest_mm,
            measurements_mm=Y, measurement_views=views, rejected_tracks=rejected,
            params=ident.model.params, identification=ident.report,
            pixel_sigma_px=ident.pixel_sigma_px, measurement_cov_mm2=ident.measurement_cov_mm2,
            process_noise_kpa2=ident.process_noise_kpa2, state_noise_mm2=ident.state_noise_mm2,
            affine_noise_mm2=ident.affine_noise_mm2, timings_s=timings,
        )

        def discovery(last: np.ndarray) -> MarkerDiscovery:
            return MarkerDiscovery(
                self.recording, self.rig, self.detector, self.corr_config, self.occlusions,
                col.tracker, b, last, every=cfg.discovery_every_frames,
                join_after=cfg.join_after_frames)

        self._begin_tracking(report, t0, discovery)
        if progress is not None:
            progress(1.0, "tracking")
        return report

    def _begin_tracking(self, report: InitializationReport, t0: float,
                        discovery: Callable[[np.ndarray], MarkerDiscovery] | None) -> None:
        """From an identified model (``self._context``) to tracking: the filter at the
        window's start, the window replayed through it (its phase-0 records, a settled
        state), what tracking learns as it goes, the markers' discovery, the first
        snapshot."""
        cfg = self.config
        a, b = report.window
        Y = report.measurements_mm
        with self._lock:
            assert self._context is not None
            start_state(self._loop, self._context, report, cfg, a,
                        affine_noise_mm2=self._affine_identified_mm2)
            # replay the window through the filter: the phase-0 records, and a settled state
            for i, k in enumerate(range(a, b)):
                self._track_frame(k, phase=0, given=Y[i])
            start_learning(self._loop, self._context, report, cfg, self.dt_s,
                           affine_noise_mm2=self._affine_identified_mm2)
            last = self.history.last()
            if discovery is not None:
                self._loop.discovery = discovery(last.estimate if last is not None
                                                 else np.zeros((0, 3)))
            self.report = report
            self.state = "tracking"
            self._first_tracked = b
            self._snapshots.clear()
            self._initial_snapshot = self._snapshot()
            report.timings_s["total"] = elapsed(t0)

    # ------------------------------------------------------------------ the loop

    def step(self) -> FrameResult:
        """Process the next frame with the physics-based loop."""
        with self._lock:
            if self.state != "tracking":
                raise TrackingError("start the initialization first: the session is "
                                    f"{self.state}")
            if self.finished:
                raise TrackingError(f"the recording ends at frame {self.frame_count - 1}")
            return self._track_frame(self.frame + 1, phase=1)

    def run(self, until: int | None = None,
            progress: Callable[[int, int], None] | None = None) -> FrameResult | None:
        """Step until frame ``until`` (default: the end of the recording)."""
        stop = self.frame_count - 1 if until is None else min(until, self.frame_count - 1)
        res = self.last_result
        first = self.frame
        while self.frame < stop:
            res = self.step()
            if progress is not None:
                progress(self.frame - first, stop - first)
        return res

    def _track_frame(self, k: int, *, phase: int, given: np.ndarray | None = None
                     ) -> FrameResult:
        """One frame of the loop (:func:`core.tracking.loop.track_frame`); a snapshot every
        ``SNAPSHOT_EVERY`` tracked frames."""
        assert self._context is not None
        joins = (self._join_discovered if given is None and self._loop.discovery is not None
                 else None)
        result = track_frame(self._loop, self._context, k, phase=phase, horizon=self.horizon,
                             given=given, on_recorded=joins)
        if phase == 1 and (k - self._first_tracked + 1) % SNAPSHOT_EVERY == 0:
            self._snapshots.append((k, self._snapshot()))
        return result

    def _join_discovered(self, k: int, record: FrameRecord) -> None:
        """Markers the discovery followed long enough join (or are remembered as not)."""
        disc = self._loop.discovery
        assert disc is not None
        for c in disc.after_frame(k, record.estimate):
            series = disc.take(c)
            try:
                self.join_landmark(series, source="automatic")
            except TrackingError as e:
                disc.reject(c)
                self.messages.append(str(e))

    # ------------------------------------------------------------------ going back

    def _shared(self) -> dict[int, Any]:
        """Objects a snapshot shares instead of copying: the recording, the rig, the model,
        the occlusions, and what never changes once made (a landmark's rows of H, the
        reduced model, recorded states, results). On the sample a snapshot then takes about
        0.2 MB instead of 1.8 MB."""
        st = self._loop
        keep: list[Any] = [*self._fixed(), st.last_result]
        if st.kf is not None:
            keep += [getattr(st.kf, "_reduction", None), getattr(st.kf, "last_update", None)]
        for lm in st.landmarks.all():
            keep += [lm.rows, lm.pressure_rows, lm.reference_mm]
        keep += list(st.state_means)
        return {id(o): o for o in keep if o is not None}

    def _fixed(self) -> list[Any]:
        """What the loop's state refers to and never owns."""
        return [self, self.recording, self.rig, self.detector, self.corr_config, self.model,
                self.system, self.history, self.occlusions, self._context, self.latent]

    def _snapshot(self) -> LoopState:
        """A copy of the loop's state (see :meth:`_shared`)."""
        return copy.deepcopy(self._loop, self._shared())

    def _remember(self) -> None:
        """Snapshot now (after a landmark changed), so that going back keeps the change."""
        if self.state == "tracking" and self.frame >= self._first_tracked:
            while self._snapshots and self._snapshots[-1][0] >= self.frame:
                self._snapshots.pop()
            self._snapshots.append((self.frame, self._snapshot()))

    def rewind(self, frame: int) -> None:
        """Go back so that the next :meth:`step` processes ``frame`` again.

        For occluding (or otherwise re-tracking) frames the session has processed already:
        the state of the latest snapshot before ``frame`` is restored and the frames in
        between are tracked again. Landmarks added or dropped after ``frame - 1`` are undone;
        the current noise settings and the horizon stay.

        Raises
        ------
        TrackingError
            Not tracking, or ``frame`` is not a processed frame after the initialization.
        """
        with self._lock:
            self._require_tracking()
            frame = int(frame)
            if not self._first_tracked <= frame <= self.frame + 1:
                raise TrackingError(
                    f"frame {frame} cannot be tracked again: tracking started at frame "
                    f"{self._first_tracked} (the frames before belong to the initialization; "
                    f"reset and initialize again to change them) and has processed up to "
                    f"frame {self.frame}")
            if frame == self.frame + 1:
                return
            while self._snapshots and self._snapshots[-1][0] >= frame:
                self._snapshots.pop()
            snap = self._snapshots[-1][1] if self._snapshots else self._initial_snapshot
            assert snap is not None and self.system is not None
            live = self._filter()
            next_id = self.landmarks.next_id
            # the snapshot stays usable: restore a copy (sharing what it shares)
            self._loop = copy.deepcopy(snap, {id(o): o for o in self._fixed()})
            self.landmarks.reserve_ids(next_id)  # ids are never reused
            self.history.truncate(self.frame)
            # the noise set now stays (the carrier's learnt part is the restored one's)
            self._filter().set_noise(
                self._process_cov(float(live.process_cov[0, 0]), self.affine_noise_mm2),
                live.measurement_cov, live.state_noise_mm2)
            while self.frame < frame - 1:
                self._track_frame(self.frame + 1, phase=1)

    def occlude(self, frames: FrameRange, cameras: Sequence[int] = ()) -> int | None:
        """Withhold the measurements of ``frames``: of every camera, or only of ``cameras``.

        Frames the session has tracked already are tracked again, occluded (:meth:`rewind`:
        landmark changes made after the first of them are undone).

        Returns
        -------
        int or None
            The first frame that will be tracked again (the next :meth:`step` tracks it),
            or None when none of the frames was tracked yet.

        Raises
        ------
        TrackingError
            Not tracking, a camera that does not exist, or frames that all belong to the
            initialization window. Nothing changes then.
        """
        with self._lock:
            self._require_tracking()
            cams = [int(c) for c in cameras]
            for c in cams:
                if not 0 <= c < self.rig.size:
                    raise TrackingError(f"camera {c} does not exist (0..{self.rig.size - 1})")
            again = self._go_back_for(frames)
            for c in cams:
                self.occlusions.add_camera(c, frames)
            if not cams:
                self.occlusions.add_total(frames)
            return again

    def occlude_next(self, n: int, cameras: Sequence[int] = ()) -> FrameRange:
        """Withhold the next ``n`` frames, from the one the next :meth:`step` tracks (of
        every camera, or only of ``cameras``): an occlusion that never goes back over tracked
        frames (a live run, whose older frames are gone). Returns the frames withheld.

        Raises
        ------
        TrackingError
            Not tracking, ``n`` below 1, a camera that does not exist, or no frame left.
        """
        with self._lock:  # the next frame is fixed while the occlusion is set
            self._require_tracking()
            if int(n) < 1:
                raise TrackingError(f"occlude at least one frame, not {n}")
            a = self.frame + 1
            if a >= self.frame_count:
                raise TrackingError(f"frame {self.frame} is the last one: no next frames to "
                                    "occlude")
            frames = FrameRange(a, min(a + int(n), self.frame_count))
            self.occlude(frames, cameras)
            return frames

    def _go_back_for(self, frames: FrameRange) -> int | None:
        """Before an occlusion of ``frames``: refuse frames that all belong to the
        initialization window; go back to the first of them tracked already (they are
        tracked again, occluded). That frame, or None when none was tracked yet."""
        first = self._first_tracked
        if frames.stop <= first:
            raise TrackingError(
                f"frames {frames.start}..{frames.stop - 1} belong to the initialization "
                f"window (tracking starts at frame {first}); occlude frames from {first} on")
        start = max(frames.start, first)
        if start > self.frame:
            return None
        self.rewind(start)
        return start

    def clear_occlusions(self) -> None:
        """Use every measurement again from the next frame on (tracked frames stay)."""
        with self._lock:
            self.occlusions.clear()

    # ------------------------------------------------------------------ landmarks live

    def add_landmark_from_pixel(self, camera: int, pixel_xy: np.ndarray | tuple[float, float],
                                *, frame: int | None = None,
                                source: LandmarkSource = "user") -> int:
        """Add the marker near a pixel of one camera view as a landmark.

        The marker near the pixel is found, matched in the other views, reconstructed, checked
        to lie inside the patch, and given a reference from the frames around it.

        Parameters
        ----------
        camera : int
        pixel_xy : (2,) float64, px
        frame : int, optional
            The frame whose image was clicked; default the current one. An earlier frame
            (a live run tracks on while its image is shown and clicked) must be tracked and
            its images kept (a live run keeps its recent frames); the marker is found there
            and followed on to the current frame.

        Raises
        ------
        TrackingError
            No marker near the pixel, a marker seen by one camera only, one that is a
            landmark already, one outside the modelled patch, or a frame not tracked or no
            longer kept. Nothing changes then.
        """
        with self._lock:
            self._require_tracking()
            k = self._clicked_frame(frame)
            try:
                X = marker_at_pixel(self.recording, self.rig, self.detector,
                                    self.corr_config, camera, pixel_xy, k)
                return self._add_point(X, k, source)
            except IndexError as e:  # a live run let go of a frame meanwhile
                raise TrackingError(f"{e}: click a newer image") from e

    def _clicked_frame(self, frame: int | None) -> int:
        """The frame a click was made on: a tracked frame."""
        if frame is None:
            return self.frame
        k = int(frame)
        if not self.first_tracked_frame <= k <= self.frame or self.history.at(k) is None:
            raise TrackingError(f"frame {k} is not a tracked frame (frames "
                                f"{self.first_tracked_frame}..{self.frame} are): click an "
                                "image of a tracked frame")
        return k  # images no longer kept: the picking's IndexError, said by the caller

    def add_landmark_from_point(self, point_mm: np.ndarray, *,
                                source: LandmarkSource = "user") -> int:
        """Add the marker nearest a 3D point (mm, world; e.g. a click on the patch)."""
        with self._lock:
            self._require_tracking()
            X = marker_near_point(self.recording, self.rig, self.detector, self.corr_config,
                                  point_mm, self.frame)
            return self._add_point(X, self.frame, source)

    def _add_point(self, X: np.ndarray, k: int, source: LandmarkSource) -> int:
        # a marker that is a landmark already (on the frame it was found on)?
        rec = self.history.at(k) or self.history.last()
        if rec is not None and rec.landmark_id.size:
            current = np.isin(rec.landmark_id, self.landmarks.ids)
            dd = np.where(current, np.linalg.norm(rec.estimate - X, axis=1), np.inf)
            near = int(np.argmin(dd))
            if dd[near] < 0.5 * self.recording.markers.diameter_mm:
                raise TrackingError(f"this marker is landmark {int(rec.landmark_id[near])} "
                                    "already")
        tracked = [f for f, _, _ in self._loop.state_means]
        earlier = [f for f in tracked if f < k]
        series = recent_measurements(self.recording, self.rig, self.detector,
                                     self.corr_config, X, k,
                                     earlier[-self.config.join_after_frames:],
                                     [f for f in tracked if k < f <= self.frame])
        lid = self.join_landmark(series, source=source)
        if k != self.frame:
            self.messages[-1] += f", clicked on frame {k}"
        return lid

    def join_landmark(self, series: list[tuple[int, np.ndarray]], *,
                      source: LandmarkSource) -> int:
        """Make a landmark of a marker measured on some frames (frame, position mm).

        Its reference is the mean measured position; its rest position subtracts the mean
        model displacement over the same frames (:func:`core.tracking.joining.join_numerics`).
        Only H changes (eq. 4).

        Raises
        ------
        TrackingError
            The marker lies outside the modelled patch. Nothing changes then.
        """
        with self._lock:
            st, ctx = self._loop, self._context
            assert ctx is not None and st.kf is not None
            j = join_numerics(series, ctx.filter_system, st.state_means, st.kf.x,
                              lag_outputs(st, ctx), margin_mm=self.config.join_margin_mm)
            lid = st.landmarks.new_id()
            st.landmarks.add(Landmark(lid, j.reference_mm, j.rest_mm, j.rows, j.pressure_rows,
                                      source, self.frame + 1, last_measured=j.last_measured,
                                      rest_cov_mm2=j.rest_cov_mm2,
                                      extra_error_mm2=j.extra_error_mm2))
            st.kf.add_landmark(lid, j.rows)
            self.history.set_reference(lid, j.reference_mm)
            self.messages.append(f"landmark {lid} joined ({source}) at frame {self.frame}")
            self._remember()
            return lid

    def drop_landmark(self, landmark_id: int) -> None:
        """Remove a landmark from the model; its id is never used again."""
        with self._lock:
            self._require_tracking()
            if landmark_id not in self.landmarks:
                raise TrackingError(f"there is no landmark {landmark_id}")
            kf = self._filter()
            kf.drop_landmark(landmark_id)
            self.landmarks.drop(landmark_id)
            self.messages.append(f"landmark {landmark_id} dropped at frame {self.frame}")
            self._remember()

    def replace_landmark(self, landmark_id: int, camera: int,
                         pixel_xy: np.ndarray | tuple[float, float], *,
                         frame: int | None = None) -> int:
        """Replace a landmark by the marker at a pixel (of ``frame``, as
        :meth:`add_landmark_from_pixel`); nothing changes if that fails."""
        with self._lock:
            if landmark_id not in self.landmarks:
                raise TrackingError(f"there is no landmark {landmark_id}")
            new = self.add_landmark_from_pixel(camera, pixel_xy, frame=frame)
            self.drop_landmark(landmark_id)
            return new

    # ------------------------------------------------------------------ settings

    def set_noise(self, *, process_kpa2: float | None = None,
                  measurement_scale: float | None = None,
                  state_mm2: float | None = None) -> None:
        """Change the noise live, in the filter; None keeps a value.

        Parameters
        ----------
        process_kpa2 : float, optional
            The pressure (input) noise variance, kPa^2.
        measurement_scale : float, optional
            The measurement covariance becomes this multiple of the identified one (its
            anisotropy stays: each axis is scaled alike).
        state_mm2 : float, optional
            The model-mismatch state noise, mm^2 per step.

        Raises
        ------
        TrackingError
            A value outside :data:`core.tracking.live.LIVE_BOUNDS`, one the filter refuses,
            or no initialization yet. Nothing changes then: the previous values stay.
        """
        with self._lock:
            p = None if process_kpa2 is None else check_live("process_noise_kpa2",
                                                             process_kpa2)
            m = None if measurement_scale is None else check_live("measurement_scale",
                                                                  measurement_scale)
            q = None if state_mm2 is None else check_live("state_noise_mm2", state_mm2)
            kf = self._filter()
            assert self.system is not None and self.report is not None
            try:
                kf.set_noise(
                    None if p is None else self._process_cov(p, self.affine_noise_mm2),
                    None if m is None else self.report.measurement_cov_mm2 * m, q)
            except EstimationError as e:
                raise TrackingError(f"{e}; the previous noise stays") from None

    def set_pressure(self, k: int, pressure_kpa: float) -> None:
        """A live run's pressure sample of frame ``k`` arrived (kPa; NaN: none, the previous
        frame's is held): the model's input of frame ``k`` follows
        (:func:`core.tracking.system.step_inputs`), before ``k`` is tracked.

        For a recording whose frames (and samples) arrive while it is tracked
        (:class:`core.data.live_recording.LiveRecording`); the loop and the pressure
        forecast read only frames up to the one they track, so frame ``k``'s sample is all
        frame ``k`` needs. With every sample present, the inputs equal those of the finished
        recording tracked offline. Nothing changes on the latent load.
        """
        with self._lock:
            if self.load != "pressure" or not 0 <= k < self.frame_count:
                return
            p = float(pressure_kpa)
            if not np.isfinite(p):
                p = float(self.pressure_kpa[k - 1]) if k > 0 else 0.0
            self.pressure_kpa[k] = p
            if self.config.pressure_hold == "mean" and k > 0:
                self.input_kpa[k] = 0.5 * (self.pressure_kpa[k - 1] + p)
            else:
                self.input_kpa[k] = p

    def refresh_ecg(self, signals: Signals, until: int | None = None) -> bool:
        """A live run's ECG so far (``signals``: the recent frames arrived, with ``ecg_mv``
        and their ``time_s``): its R-peaks are found again, and the frames not yet tracked
        (up to ``until``, exclusive; default: every frame of the run) take their causal beat
        phase and rate from them (:func:`~core.tracking.latent_session.causal_ecg_phase`:
        R-peaks at least ``ECG_DELAY_S`` older than the frame; frames that have not arrived
        yet run on from the last RR interval until the next refresh). Frames tracked keep
        theirs.

        Returns whether phases were given: False without an ECG in the latent load (none,
        or too few R-peaks in the initialization window to place it) or without R-peaks.
        """
        with self._lock:
            lat = self.latent
            if lat is None or lat.ecg_phase_rad is None or lat.ecg_rate_hz is None:
                return False
            peaks = ecg_peak_times(signals)
            a = self.frame + 1
            b = self.frame_count if until is None else min(int(until), self.frame_count)
            if peaks is None or a >= b:
                return False
            phase, rate = causal_ecg_phase(np.asarray(self.time_s[a:b], np.float64), peaks)
            lat.ecg_phase_rad[a:b] = phase
            lat.ecg_rate_hz[a:b] = rate
            return True

    def set_horizon(self, frames: int) -> None:
        """Predict this many frames ahead from the next frame on (0: off)."""
        with self._lock:
            self.horizon = int(check_live("horizon_frames", frames))

    # ------------------------------------------------------------------ outputs

    def estimates(self) -> TrackerEstimates:
        """The run so far in the output contract's layout (all frames of the recording)."""
        with self._lock:
            return self.history.to_estimates(frame_count=self.frame_count, times_s=self.time_s)

    def _require_landmarks(self, Y: np.ndarray) -> None:
        """The model's error for too few landmarks (before the load is looked for)."""
        if Y.shape[1] < 4:
            build_model(np.zeros((Y.shape[1], 3)), self.rig, self.config, self.dt_s)

    def _require_tracking(self) -> None:
        if self.state != "tracking":
            raise TrackingError(f"start the initialization first: the session is {self.state}")
