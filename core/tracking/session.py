"""The tracking session: the one API the app and the command line drive.

State machine ``idle -> initializing -> tracking`` (the paper's Fig. 2).
:meth:`start_initialization` runs the automatic initialization
(:mod:`core.tracking.initialization`), then :meth:`step` processes one frame after the other
with the physics-based loop (:mod:`core.tracking.frame_step`). Landmarks can be added (from
a pixel in a camera view or a 3D point), dropped and replaced at any time; markers that were
lost during initialization or attached later are found by the measurement-based tracker
running alongside and join automatically. Occlusions are simulated through
:attr:`occlusions`; noise covariances and the prediction horizon can be changed live.

The session is thread-safe: every public method takes one lock, so the app may call it from
viser's callbacks while a worker thread steps it.
"""

from __future__ import annotations

import copy
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from core.data.estimates import TrackerEstimates
from core.data.recording import Recording
from core.data.signals import NO_PRESSURE
from core.errors import ModelError, TrackingError
from core.estimation import FilterConfig, KalmanFilter
from core.model.state_space import HeartModel
from core.tracking.carrier_noise import CarrierNoise
from core.tracking.config import HORIZON_MAX_FRAMES, TrackingConfig
from core.tracking.discovery import MarkerDiscovery
from core.tracking.frame_step import MeasureConfig, StepOutcome, kalman_update, measure_frame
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
from core.tracking.landmarks import Landmark, LandmarkRegistry, LandmarkSource
from core.tracking.occlusion import OcclusionSchedule
from core.tracking.residuals import ResidualStates
from core.tracking.system import TrackingSystem, step_inputs
from core.vision.camera import Camera
from core.vision.correspondence import CorrespondenceConfig, find_correspondences
from core.vision.detection import MarkerDetector
from core.vision.rig import Rig

SessionState = Literal["idle", "initializing", "tracking"]

SNAPSHOT_EVERY = 30
"""Frames between two snapshots of the tracking state (:meth:`TrackingSession.rewind`
re-tracks at most this many frames)."""
SNAPSHOTS_KEPT = 100
"""Snapshots kept (the initialization's is kept apart): 3000 frames back at 30 fps, about
0.2 MB each on the sample; going back further re-tracks from the initialization."""


@dataclass(frozen=True, eq=False)
class FrameResult:
    """One processed frame, for the app and the command line.

    Attributes
    ----------
    record : FrameRecord: the numbers that go into ``estimates.npz``
    states : list of str: "tracked" / "predicted" / "lost" per landmark, in id order
    n_views : (L,) int64: views of the accepted measurement (0: none)
    outcome : StepOutcome or None: detections and projected predictions per camera
    timings_ms : dict of stage -> ms (and "total")
    """

    record: FrameRecord
    states: list[str]
    n_views: np.ndarray
    outcome: StepOutcome | None
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def frame(self) -> int:
        return self.record.frame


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
        self.config = config or TrackingConfig()
        self.rig = Rig([Camera.from_calibration(c) for c in recording.cameras])
        self.detector = MarkerDetector(self.rig, recording.markers)
        self.corr_config = CorrespondenceConfig(two_view=self.config.two_view_fallback,
                                                gate_probability=self.config.gate_probability)
        self.pressure_kpa = recording.signals.pressure_filled()
        if not np.all(np.isfinite(self.pressure_kpa)):
            raise TrackingError(f"{recording.path}: {NO_PRESSURE}; the physical model is "
                                "driven by the measured pressure")
        # the model's input of each frame's step (see core.tracking.system.step_inputs)
        self.input_kpa = step_inputs(self.pressure_kpa, self.config.pressure_hold)
        self.time_s = recording.signals.time_s
        self.dt_s = 1.0 / recording.fps
        self.occlusions = OcclusionSchedule()
        self.history = RunHistory(max_frames=history_frames)
        self.landmarks = LandmarkRegistry()
        self.state: SessionState = "idle"
        self.frame = -1
        self.report: InitializationReport | None = None
        self.model: HeartModel | None = None
        self.kf: KalmanFilter | None = None
        self.system: TrackingSystem | None = None
        self.measurement_cov_mm2 = np.eye(3) * (self.config.measurement_noise_mm2 or 0.01)
        self.process_noise_kpa2 = self.config.process_noise_kpa2 or 1.0
        self.state_noise_mm2 = self.config.state_noise_mm2 or 0.0
        self._affine_identified_mm2 = 0.0
        self.horizon = self.config.horizon
        self.messages: deque[str] = deque(maxlen=50)
        self._lock = threading.RLock()
        self._discovery: MarkerDiscovery | None = None
        self.residuals: ResidualStates | None = None
        self.carrier_noise: CarrierNoise | None = None
        self._measure_cfg = MeasureConfig(window_sigmas=self.config.window_sigmas,
                                          gate_probability=self.config.gate_probability)
        self._state_means: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=120)
        self._lags = np.zeros(0)
        self._lags_frame = -1
        self._beat_period: tuple[int, int] | None = None  # (frame found, period in frames)
        self._last_result: FrameResult | None = None
        # the state after some processed frames, to go back to (see rewind)
        self._snapshots: deque[tuple[int, dict[str, Any]]] = deque(maxlen=SNAPSHOTS_KEPT)
        self._first_tracked = -1
        self._initial_snapshot: dict[str, Any] = {}
        self._lost_after = max(3, int(round(0.5 / self.dt_s)))

    # ------------------------------------------------------------------ properties

    @property
    def frame_count(self) -> int:
        return self.recording.frame_count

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
        return self._last_result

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
        ident = identify_all(model, self.input_kpa[a:b], Y, col, cfg, self.rig)
        timings.update(ident.timings_s)
        self.model = ident.model
        self.measurement_cov_mm2 = ident.measurement_cov_mm2
        self.process_noise_kpa2 = ident.process_noise_kpa2
        self.state_noise_mm2 = ident.state_noise_mm2
        self._affine_identified_mm2 = ident.affine_noise_mm2
        self.system = ident.system
        self.carrier_noise = None
        report = InitializationReport(
            window=(a, b), track_ids=track_ids, references_mm=refs, rest_mm=ident.rest_mm,
            measurements_mm=Y, measurement_views=views, rejected_tracks=rejected,
            params=ident.model.params, identification=ident.report,
            pixel_sigma_px=ident.pixel_sigma_px, measurement_cov_mm2=ident.measurement_cov_mm2,
            process_noise_kpa2=ident.process_noise_kpa2, state_noise_mm2=ident.state_noise_mm2,
            affine_noise_mm2=ident.affine_noise_mm2, timings_s=timings,
        )
        with self._lock:
            self._start_filter(report, a)
            # replay the window through the filter: the phase-0 records, and a settled state
            for i, k in enumerate(range(a, b)):
                self._track_frame(k, phase=0, given=Y[i])
            if cfg.residual_states:
                self._start_residuals(report)
            if cfg.adapt_carrier_noise and self.system.carrier is not None:
                self._start_carrier_noise(report)
            self._discovery = MarkerDiscovery(self, col.tracker, b)
            self.report = report
            self.state = "tracking"
            self._first_tracked = b
            self._snapshots.clear()
            self._initial_snapshot = self._snapshot()
            timings["total"] = elapsed(t0)
        if progress is not None:
            progress(1.0, "tracking")
        return report

    def _start_residuals(self, report: InitializationReport) -> None:
        """Tracking starts learning the landmarks' coloured model error
        (:mod:`core.tracking.residuals`): a fit after one second, then every second on the
        last four."""
        every = max(30, int(round(1.0 / self.dt_s)))
        self.residuals = ResidualStates(every, 4 * every)
        self.residuals.sync(self.landmarks.ids)
        report.identification["residual_offsets"] = (
            f"identified online: after the first {every} tracked frames, then every {every}")

    @property
    def affine_noise_mm2(self) -> float | np.ndarray:
        """The innovation variance of the carrier's affine modes now, mm^2: per mode where
        tracking learnt it (:attr:`carrier_noise`), else the identified one."""
        if self.carrier_noise is not None:
            return self.carrier_noise.noise_mm2.copy()
        return self._affine_identified_mm2

    def _start_carrier_noise(self, report: InitializationReport) -> None:
        """Tracking measures the size of the carrier's unexplained motion
        (:mod:`core.tracking.carrier_noise`): every sixth of a second, over the last four
        seconds of measured frames."""
        assert self.system is not None and self.system.carrier is not None
        per_s = 1.0 / self.dt_s
        self.carrier_noise = CarrierNoise(
            self._affine_identified_mm2, self.system.carrier.affine_decay,
            self.system.carrier.n_states, every=max(5, int(round(per_s / 6))),
            window=max(30, int(round(4 * per_s))))
        report.identification["carrier_noise"] = (
            "learnt online from the filtered affine modes, where larger than identified")

    def _start_filter(self, report: InitializationReport, first_frame: int) -> None:
        assert self.system is not None
        system = self.system
        x0 = system.initial_state(float(self.input_kpa[first_frame]))
        self._lags = system.initial_lags(float(self.input_kpa[first_frame]))
        self._lags_frame = first_frame
        P0 = np.eye(system.n_states) * self.config.initial_cov_mm2
        self.kf = KalmanFilter(
            system.A, system.B, system.process_cov(self.process_noise_kpa2,
                                                   self.affine_noise_mm2),
            self.measurement_cov_mm2, x0, P0, state_noise_mask=system.displacement_mask(),
            config=FilterConfig(state_noise_mm2=self.state_noise_mm2),
            reduction=system.reduction,
        )
        for j, (ref, rest) in enumerate(zip(report.references_mm, report.rest_mm, strict=True)):
            lid = self.landmarks.new_id()
            assert lid == j
            rows = system.rows(ref[None])
            self.landmarks.add(Landmark(lid, ref.copy(), rest.copy(), rows,
                                        system.pressure_rows(ref)[0], "initialization",
                                        first_frame))
            self.history.set_reference(lid, ref)
            self.kf.add_landmark(lid, rows)
        self.frame = first_frame - 1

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
        res = self._last_result
        first = self.frame
        while self.frame < stop:
            res = self.step()
            if progress is not None:
                progress(self.frame - first, stop - first)
        return res

    def _track_frame(self, k: int, *, phase: int, given: np.ndarray | None = None) -> FrameResult:
        assert self.kf is not None
        kf = self.kf
        t0 = time.perf_counter()
        ids = self.landmarks.ids
        assert self.system is not None
        if k > self._lags_frame:
            self._lags = self.system.step_lags(self._lags, float(self.input_kpa[k]))
            self._lags_frame = k
        rest = self.landmarks.offsets(self.system.lag_outputs(self._lags))
        disp = kf.predict(self.system.inputs(float(self.input_kpa[k])))
        if not ids.size:
            disp = np.zeros((0, 3))
        # the true position's uncertainty: the state's, plus what no state explains, plus the
        # uncertainty of a late landmark's rest position
        model_err = self.system.model_error_mm2
        self.landmarks.rest_time_update()
        pred_cov = (kf.landmark_covs() + model_err + self.landmarks.rest_covs() if ids.size
                    else np.zeros((0, 3, 3)))
        res = self.residuals if given is None else None
        if res is not None:  # the coloured part of the model error, predicted
            res.sync(ids)
            res.predict()
            rest = rest + res.mean
            pred_cov = pred_cov + res.cov
            offset_prior = res.mean
        pred = disp + rest
        t1 = time.perf_counter()
        total = self.occlusions.is_total(k)
        outcome: StepOutcome | None = None
        timings = {"predict": 1e3 * (t1 - t0)}
        if given is not None:  # the initialization window replays its own tracks
            meas = np.where(total, np.nan, given)
            n_views = np.where(np.isfinite(meas[:, 0]), 3, 0).astype(np.int64)
            outcome = StepOutcome(meas, np.broadcast_to(self.measurement_cov_mm2,
                                                        (ids.size, 3, 3)).copy(),
                                  n_views, np.full(ids.size, np.nan), [], None, {})
        else:
            blocked = [self.occlusions.camera_blocked(c, k) for c in range(self.rig.size)]
            td = time.perf_counter()
            images = None if total or all(blocked) else self.recording.images(k)
            decode_ms = 1e3 * (time.perf_counter() - td)
            timings["decode"] = decode_ms
            outcome = measure_frame(images, self.rig, self.detector, self.corr_config, pred,
                                    pred_cov, self.measurement_cov_mm2, blocked,
                                    self._measure_cfg)
            timings.update(outcome.timings_ms)
            if self.occlusions.landmarks:  # per-landmark simulated occlusions
                for j, lid in enumerate(ids):
                    if self.occlusions.landmark_blocked(int(lid), k):
                        outcome.measurement[j] = np.nan
                        outcome.n_views[j] = 0
            refined = self._refine_rest(ids, outcome, pred, pred_cov, rest)
            if res is not None:
                ok = np.isfinite(outcome.measurement[:, 0])
                innov = np.where(ok[:, None], outcome.measurement - pred, 0.0)
                S = pred_cov + np.where(ok[:, None, None], outcome.measurement_cov, 0.0)
                refined = refined + res.update(ok, innov, S)
            rest = refined
        t2 = time.perf_counter()
        if ids.size:
            kalman_update(kf, ids, rest, outcome, self.measurement_cov_mm2)
            est = kf.landmark_means() + rest
            est_cov = kf.landmark_covs() + model_err + self.landmarks.rest_covs()
            if res is not None:
                est_cov = est_cov + res.cov
                # after the update: a refit takes effect from the next prediction on
                res.observe(k, outcome.measurement - (pred - offset_prior),
                            outcome.measurement - pred, est - pred)
        else:
            est, est_cov = np.zeros((0, 3)), np.zeros((0, 3, 3))
        t3 = time.perf_counter()
        timings["update"] = 1e3 * (t3 - t2)
        measured = np.isfinite(outcome.measurement[:, 0])
        self.landmarks.mark_measured(ids[measured], k)
        ahead = ahead_cov = None
        if self.horizon > 0 and ids.size:
            u = self._future_pressure(k, self.horizon)
            m, c = kf.predict_ahead(self.horizon, self.system.inputs(u), project=True)
            offs, lags = [], self._lags
            for pk in u:
                lags = self.system.step_lags(lags, float(pk))
                offs.append(self.landmarks.offsets(self.system.lag_outputs(lags)))
            ahead, ahead_cov = m + np.array(offs), c + model_err
            if res is not None and res.model is not None:  # the offsets decay towards zero
                steps = np.arange(1, self.horizon + 1)
                ahead = ahead + res.model.decay ** steps[:, None, None] * res.mean[None]
                ahead_cov = ahead_cov + np.array([res.model.ahead_cov(res.cov, h)
                                                  for h in steps])
        x = kf.x.copy()
        self._state_means.append((k, x, self.system.lag_outputs(self._lags)))
        cn = self.carrier_noise if given is None else None
        if cn is not None and measured.any():  # the modes as measurements left them
            q = cn.observe(k, x[-cn.noise_mm2.size:])
            if q is not None:
                kf.set_noise(self.system.process_cov(self.process_noise_kpa2, q))
        t4 = time.perf_counter()
        timings["horizon"] = 1e3 * (t4 - t3)
        rec = FrameRecord(k, float(self.time_s[k]), phase, total, ids, est, est_cov, pred,
                          pred_cov, outcome.measurement, ahead, ahead_cov)
        self.history.append(rec)
        self.frame = k
        if self._discovery is not None and given is None:
            self._discovery.after_frame(k, outcome)
        # the loop's own time, from decoded images (decoding is the recording's, not the
        # tracker's: a live rig delivers decoded frames)
        timings["total"] = 1e3 * (time.perf_counter() - t0) - timings.get("decode", 0.0)
        states = self.landmarks.states(ids, k, self._lost_after)
        res = FrameResult(rec, states, outcome.n_views, outcome, timings)
        self._last_result = res
        if phase == 1 and (k - self._first_tracked + 1) % SNAPSHOT_EVERY == 0:
            self._snapshots.append((k, self._snapshot()))
        return res

    # ------------------------------------------------------------------ going back

    _STATE = ("kf", "landmarks", "residuals", "carrier_noise", "_lags", "_lags_frame",
              "_state_means", "_discovery", "_beat_period", "frame", "_last_result")

    def _shared(self) -> dict[int, Any]:
        """Objects a snapshot shares instead of copying: the recording, the rig, the model,
        the session itself, and what never changes once made (a landmark's rows of H, the
        reduced model, recorded states, results). On the sample a snapshot then takes about
        0.2 MB instead of 1.8 MB."""
        keep: list[Any] = [self, self.recording, self.rig, self.detector, self.model,
                           self.system, self.history, self._last_result]
        if self.kf is not None:
            keep += [getattr(self.kf, "_reduction", None), getattr(self.kf, "last_update", None)]
        for lm in self.landmarks.all():
            keep += [lm.rows, lm.pressure_rows, lm.reference_mm]
        keep += list(self._state_means)
        return {id(o): o for o in keep if o is not None}

    def _snapshot(self) -> dict[str, Any]:
        """A copy of everything that tracking changes (see :meth:`_shared`)."""
        return copy.deepcopy({name: getattr(self, name) for name in self._STATE},
                             self._shared())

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
            next_id = self.landmarks.next_id
            memo = {id(o): o for o in (self, self.recording, self.rig, self.detector,
                                       self.model, self.system, self.history)}
            # the snapshot stays usable: restore a copy (sharing what it shares)
            for name, value in copy.deepcopy(snap, memo).items():
                setattr(self, name, value)
            self.landmarks.reserve_ids(next_id)  # ids are never reused
            self.history.truncate(self.frame)
            self.set_noise()  # the settings of now, on the restored filter
            while self.frame < frame - 1:
                self._track_frame(self.frame + 1, phase=1)

    def _refine_rest(self, ids: np.ndarray, outcome: StepOutcome, pred: np.ndarray,
                     pred_cov: np.ndarray, rest: np.ndarray) -> np.ndarray:
        """Refine the rest position of landmarks that joined late (their own small filter).

        The rest position is a constant with covariance ``P_r``; a measurement updates it by
        ``K = P_r S^-1`` of the innovation, ``S`` the innovation covariance, before the main
        filter sees what is left. Landmarks of the initialization have ``P_r = 0``.
        """
        out = rest
        # (one vectorized test: most landmarks have no rest uncertainty, and numpy's cost
        # per call made a per-landmark test the most expensive line of the frame)
        rest_var = np.einsum("lii->l", self.landmarks.rest_covs()) if ids.size else np.zeros(0)
        active = np.flatnonzero(np.isfinite(outcome.measurement[:, 0]) & (rest_var > 1e-12))
        for j in active:
            lm = self.landmarks[int(ids[j])]
            Pr = lm.rest_cov_mm2
            S = pred_cov[j] + outcome.measurement_cov[j]
            K = np.linalg.solve(S.T, Pr.T).T
            delta = K @ (outcome.measurement[j] - pred[j])
            lm.rest_mm = lm.rest_mm + delta
            Pr = (np.eye(3) - K) @ Pr
            keep = np.trace(Pr) > 1e-8 or lm.extra_error_mm2.any()
            lm.rest_cov_mm2 = 0.5 * (Pr + Pr.T) if keep else np.zeros((3, 3))
            if out is rest:
                out = rest.copy()
            out[j] = out[j] + delta
        return out

    def _future_pressure(self, k: int, horizon: int) -> np.ndarray:
        """The model's input (pressure) for frames k+1..k+horizon as the tracker knows it at
        frame k.

        The future is not measured yet: the pressure of one heartbeat earlier is used (the
        cardiac cycle repeats), with the beat period taken from the recent pressure signal.
        """
        period = self._beat_period_frames(k)
        idx = np.arange(k + 1, k + horizon + 1) - period
        idx = np.clip(idx, 0, k)
        return self.input_kpa[idx]

    def _beat_period_frames(self, k: int) -> int:
        """The recent beat period, frames; found again once per half second, not per frame."""
        from core.tracking.heartbeats import beat_onsets

        cached = self._beat_period
        if cached is not None and k - cached[0] < max(1, int(round(0.5 / self.dt_s))):
            return cached[1]
        lo = max(0, k - int(round(6.0 / self.dt_s)))
        on = beat_onsets(self.time_s[lo:k + 1], self.pressure_kpa[lo:k + 1])
        if on.size >= 2:
            period = max(1, int(round(np.median(np.diff(on)))))
        else:
            period = max(1, int(round(0.8 / self.dt_s)))
        self._beat_period = (k, period)
        return period

    # ------------------------------------------------------------------ landmarks live

    def add_landmark_from_pixel(self, camera: int, pixel_xy: np.ndarray | tuple[float, float],
                                *, source: LandmarkSource = "user") -> int:
        """Add the marker near a pixel of one camera view (current frame) as a landmark.

        The marker near the pixel is found, matched in the other views, reconstructed, checked
        to lie inside the patch, and given a reference from the recent frames.

        Raises
        ------
        TrackingError
            No marker near the pixel, a marker seen by one camera only, one that is a
            landmark already, or one outside the modelled patch. Nothing changes then.
        """
        with self._lock:
            self._require_tracking()
            if not 0 <= camera < self.rig.size:
                raise TrackingError(f"camera {camera} does not exist (0..{self.rig.size - 1})")
            xy = np.asarray(pixel_xy, np.float64).reshape(2)
            cam = self.rig.cameras[camera]
            if not (0 <= xy[0] < cam.width and 0 <= xy[1] < cam.height):
                raise TrackingError(f"pixel ({xy[0]:.0f}, {xy[1]:.0f}) lies outside camera "
                                    f"{cam.name}'s {cam.width}x{cam.height} image")
            k = self.frame
            images = self.recording.images(k)
            dets = self.detector.detect(images)
            d = dets[camera].centers_px
            r = self.detector.expected_radius_px(camera)
            if len(d) == 0 or np.min(np.linalg.norm(d - xy, axis=1)) > 1.5 * r:
                raise TrackingError(f"no marker near pixel ({xy[0]:.0f}, {xy[1]:.0f}) in camera "
                                    f"{cam.name} at frame {k}: click on a green marker")
            i = int(np.argmin(np.linalg.norm(d - xy, axis=1)))
            corr = find_correspondences(self.rig, dets, self.corr_config)
            hit = np.flatnonzero(corr.pixel_index[:, camera] == i)
            if hit.size == 0:
                raise TrackingError(f"the marker at ({d[i, 0]:.0f}, {d[i, 1]:.0f}) in camera "
                                    f"{cam.name} is not seen by a second camera at frame {k}; "
                                    "try another frame")
            return self._add_point(corr.points_world[int(hit[0])], k, source)

    def add_landmark_from_point(self, point_mm: np.ndarray, *,
                                source: LandmarkSource = "user") -> int:
        """Add the marker nearest a 3D point (mm, world; e.g. a click on the patch)."""
        with self._lock:
            self._require_tracking()
            X = np.asarray(point_mm, np.float64).reshape(3)
            k = self.frame
            dets = self.detector.detect(self.recording.images(k))
            corr = find_correspondences(self.rig, dets, self.corr_config)
            if len(corr) == 0:
                raise TrackingError(f"no marker is reconstructed at frame {k}")
            dist = np.linalg.norm(corr.points_world - X, axis=1)
            j = int(np.argmin(dist))
            if dist[j] > self.recording.markers.diameter_mm:
                raise TrackingError(f"no marker within {self.recording.markers.diameter_mm:g} mm"
                                    f" of the point ({X[0]:.1f}, {X[1]:.1f}, {X[2]:.1f}) mm at "
                                    f"frame {k}")
            return self._add_point(corr.points_world[j], k, source)

    def _add_point(self, X: np.ndarray, k: int, source: LandmarkSource) -> int:
        assert self.model is not None and self.kf is not None
        # a marker that is a landmark already?
        rec = self.history.last()
        if rec is not None and rec.landmark_id.size:
            current = np.isin(rec.landmark_id, self.landmarks.ids)
            dd = np.where(current, np.linalg.norm(rec.estimate - X, axis=1), np.inf)
            near = int(np.argmin(dd))
            if dd[near] < 0.5 * self.recording.markers.diameter_mm:
                raise TrackingError(f"this marker is landmark {int(rec.landmark_id[near])} "
                                    "already")
        series = self._recent_measurements(X, k)
        return self.join_landmark(series, source=source)

    def _recent_measurements(self, X: np.ndarray, k: int) -> list[tuple[int, np.ndarray]]:
        """Measurements of the marker at X (frame k) on recent frames, for its reference."""
        out = [(k, X)]
        frames = [f for f, _, _ in self._state_means if f < k][-self.config.join_after_frames:]
        last = X
        for f in reversed(frames):
            dets = self.detector.detect_windows(
                self.recording.images(f), [cam.project(last[None]) for cam in self.rig.cameras],
                self.detector.expected_radius_px(0) * 2.5)
            corr = find_correspondences(self.rig, dets, self.corr_config)
            if len(corr) == 0:
                continue
            dist = np.linalg.norm(corr.points_world - last, axis=1)
            j = int(np.argmin(dist))
            if dist[j] < 0.3 * self.recording.markers.diameter_mm:
                last = corr.points_world[j]
                out.append((f, last))
        return sorted(out, key=lambda t: t[0])

    def join_landmark(self, series: list[tuple[int, np.ndarray]], *,
                      source: LandmarkSource) -> int:
        """Make a landmark of a marker measured on some frames (frame, position mm).

        Its reference is the mean measured position; its rest position subtracts the mean
        model displacement over the same frames. Only H changes (eq. 4).
        """
        assert self.system is not None and self.kf is not None
        frames = np.array([f for f, _ in series])
        Y = np.array([y for _, y in series])
        ref = Y.mean(axis=0)
        geom = self.system.model.geometry
        margin = self.config.join_margin_mm
        if not geom.contains(ref[None], tolerance_mm=margin)[0]:
            raise TrackingError(
                f"the marker at ({ref[0]:.1f}, {ref[1]:.1f}, {ref[2]:.1f}) mm lies outside the "
                f"modelled patch (more than {margin:g} mm beyond the intervention area of the "
                "initialization); only markers on the patch can become landmarks")
        # a marker just beyond the patch's edge: the model is evaluated at the nearest point
        # inside (the shape functions must not extrapolate), its own error is estimated below
        at = ref
        inside_mm = 1.0  # "inside": within 1 mm of the hull and of the wall's surfaces
        if not geom.contains(ref[None], tolerance_mm=inside_mm)[0]:
            centre = geom.reference_positions_mm.mean(axis=0)
            lo, hi = 0.0, 1.0
            for _ in range(20):
                mid = 0.5 * (lo + hi)
                if geom.contains((ref + mid * (centre - ref))[None],
                                 tolerance_mm=inside_mm)[0]:
                    hi = mid
                else:
                    lo = mid
            at = ref + hi * (centre - ref)
        try:
            rows = self.system.rows(at[None])
        except ModelError:
            raise TrackingError(
                f"the marker at ({ref[0]:.1f}, {ref[1]:.1f}, {ref[2]:.1f}) mm cannot be "
                "modelled (it lies outside the patch's wall)") from None
        prow = self.system.pressure_rows(ref)[0]
        states = {f: (x, lg) for f, x, lg in self._state_means}
        pairs = [(y, rows @ states[int(f)][0] + prow @ states[int(f)][1])
                 for f, y in zip(frames, Y, strict=True) if int(f) in states]
        disp = [d for _, d in pairs]
        mean_disp = (np.mean(disp, axis=0) if disp
                     else rows @ self.kf.x + prow @ self.system.lag_outputs(self._lags))
        rest = ref - mean_disp
        # how well those frames fix the rest position: the scatter of the per-frame values
        # (reference error and model error included), never below a tenth of a millimetre
        per_frame = np.array([y - d for y, d in pairs]) if pairs else Y - mean_disp
        spread = np.cov(per_frame.T) if per_frame.shape[0] > 3 else np.eye(3) * 0.1**2
        n = max(per_frame.shape[0], 1)
        rest_cov = spread / n + np.eye(3) * 0.05**2
        # the landmark's own error beyond the model's common one; as a random walk of the rest
        # position, a tenth of it per frame (it changes over a few frames, like the motion)
        extra = 0.1 * np.clip(spread - self.system.model_error_mm2, 0.0, None) * np.eye(3)
        lid = self.landmarks.new_id()
        self.landmarks.add(Landmark(lid, ref, rest, rows, prow, source, self.frame + 1,
                                    last_measured=int(frames.max()), rest_cov_mm2=rest_cov,
                                    extra_error_mm2=extra))
        self.kf.add_landmark(lid, rows)
        self.history.set_reference(lid, ref)
        self.messages.append(f"landmark {lid} joined ({source}) at frame {self.frame}")
        self._remember()
        return lid

    def drop_landmark(self, landmark_id: int) -> None:
        """Remove a landmark from the model; its id is never used again."""
        with self._lock:
            self._require_tracking()
            if landmark_id not in self.landmarks:
                raise TrackingError(f"there is no landmark {landmark_id}")
            assert self.kf is not None
            self.kf.drop_landmark(landmark_id)
            self.landmarks.drop(landmark_id)
            self.messages.append(f"landmark {landmark_id} dropped at frame {self.frame}")
            self._remember()

    def replace_landmark(self, landmark_id: int, camera: int,
                         pixel_xy: np.ndarray | tuple[float, float]) -> int:
        """Replace a landmark by the marker at a pixel; nothing changes if that fails."""
        with self._lock:
            if landmark_id not in self.landmarks:
                raise TrackingError(f"there is no landmark {landmark_id}")
            new = self.add_landmark_from_pixel(camera, pixel_xy)
            self.drop_landmark(landmark_id)
            return new

    # ------------------------------------------------------------------ settings

    def set_noise(self, *, process_kpa2: float | None = None,
                  measurement_mm2: float | None = None,
                  state_mm2: float | None = None) -> None:
        """Change the noise covariances live (variances; measurement per coordinate)."""
        with self._lock:
            for name, v in (("process", process_kpa2), ("measurement", measurement_mm2),
                            ("state", state_mm2)):
                if v is not None and not (np.isfinite(v) and v >= 0):
                    raise TrackingError(f"{name} noise must be a non-negative variance, got {v}")
            if measurement_mm2 is not None and measurement_mm2 <= 0:
                raise TrackingError("measurement noise must be positive")
            if process_kpa2 is not None:
                self.process_noise_kpa2 = float(process_kpa2)
            if measurement_mm2 is not None:
                self.measurement_cov_mm2 = np.eye(3) * float(measurement_mm2)
            if state_mm2 is not None:
                self.state_noise_mm2 = float(state_mm2)
            if self.kf is not None and self.system is not None:
                self.kf.set_noise(
                    self.system.process_cov(self.process_noise_kpa2, self.affine_noise_mm2),
                    self.measurement_cov_mm2, self.state_noise_mm2)

    def set_horizon(self, frames: int) -> None:
        with self._lock:
            if not 0 <= frames <= HORIZON_MAX_FRAMES:
                raise TrackingError(f"the prediction horizon must lie in 0..{HORIZON_MAX_FRAMES}"
                                    f" frames, got {frames}")
            self.horizon = int(frames)

    # ------------------------------------------------------------------ outputs

    def estimates(self) -> TrackerEstimates:
        """The run so far in the output contract's layout (all frames of the recording)."""
        with self._lock:
            return self.history.to_estimates(frame_count=self.frame_count, times_s=self.time_s)

    def _require_tracking(self) -> None:
        if self.state != "tracking":
            raise TrackingError(f"start the initialization first: the session is {self.state}")
