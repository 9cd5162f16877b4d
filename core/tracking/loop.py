"""The per-frame loop of physics-based tracking, over one :class:`LoopState`.

One frame (DESIGN.md, "One frame, once tracking runs"):

1. predict every landmark: the model's state (Kalman time update with the pressure), the
   known offsets (rest positions, the carrier's pressure-driven motion) and the coloured
   model error (:mod:`core.tracking.residuals`);
2.-4. look for the markers around the predictions and gate what was found with the
   filter's measurement covariance R (:mod:`core.tracking.frame_step`), withhold what the
   simulated occlusions withhold, refine late landmarks' rest positions
   (:mod:`core.tracking.joining`);
5. fuse what was accepted (Kalman measurement update); predict ahead over the horizon with
   the pressure forecast (:class:`core.tracking.heartbeats.PressureForecast`); let the
   carrier's noise learn from the filtered modes (:mod:`core.tracking.carrier_noise`).

Without a measured pressure the filter runs on the latent load
(:mod:`core.tracking.latent_session`, ``LoopContext.latent``): the inputs and the known
offsets are constant, the load's oscillators are states, their rates are tracked after each
update (``LoopState.load_tracker``) and an ECG turns their phase; the horizon is the filter's
own forecast.

Everything the loop changes lives in :class:`LoopState`, so that going back to an earlier
frame is restoring one copy of it; what it only reads is a :class:`LoopContext`.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from core.data.recording import Recording
from core.estimation import KalmanFilter
from core.estimation.varying import VaryingKalmanFilter
from core.tracking.carrier_noise import CarrierNoise
from core.tracking.config import TrackingConfig
from core.tracking.discovery import MarkerDiscovery
from core.tracking.frame_step import MeasureConfig, StepOutcome, kalman_update, measure_frame
from core.tracking.heartbeats import PressureForecast
from core.tracking.history import FrameRecord, RunHistory
from core.tracking.initialization import InitializationReport
from core.tracking.joining import refine_rest
from core.tracking.landmarks import Landmark, LandmarkRegistry
from core.tracking.latent import LatentLoadTracker, LatentSystem
from core.tracking.latent_session import ECG_WEIGHT, LatentRun
from core.tracking.occlusion import OcclusionSchedule
from core.tracking.residuals import ResidualStates
from core.tracking.spatial import SpatialResidual
from core.tracking.system import TrackingSystem
from core.vision.correspondence import CorrespondenceConfig
from core.vision.detection import MarkerDetector
from core.vision.rig import Rig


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
    states: Sequence[str]
    n_views: np.ndarray
    outcome: StepOutcome | None
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def frame(self) -> int:
        return self.record.frame


@dataclass(eq=False)
class LoopState:
    """Everything the per-frame loop changes; a snapshot of the tracking is one copy of it.

    Attributes
    ----------
    landmarks : LandmarkRegistry: the landmarks, their rest positions and status
    kf : KalmanFilter or None: the filter (state, covariance, and the noise: Q and R)
    residuals : ResidualStates or None: the landmarks' coloured model error
    carrier_noise : CarrierNoise or None: the carrier's noise learnt while tracking
    lags : (K,) float64: the carrier's lagged pressure state
    lags_frame : int: the frame ``lags`` belongs to
    state_means : deque of (frame, (n,) state, (K,) kPa lag responses): recent filtered
        states, for the rest position of a marker that joins
    discovery : MarkerDiscovery or None: markers followed before they join
    beat_period : (frame found, period in frames) or None: the pressure forecast's
    load_tracker : LatentLoadTracker or None: the latent load's rates (without a pressure)
    frame : int: the last processed frame (-1 before the initialization)
    last_result : FrameResult or None
    """

    landmarks: LandmarkRegistry = field(default_factory=LandmarkRegistry)
    kf: KalmanFilter | None = None
    residuals: ResidualStates | None = None
    carrier_noise: CarrierNoise | None = None
    lags: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lags_frame: int = -1
    state_means: deque[tuple[int, np.ndarray, np.ndarray]] = field(
        default_factory=lambda: deque(maxlen=120))
    discovery: MarkerDiscovery | None = None
    beat_period: tuple[int, int] | None = None
    load_tracker: LatentLoadTracker | None = None
    frame: int = -1
    last_result: FrameResult | None = None
    spread_ratio: float = math.nan


@dataclass(frozen=True, eq=False)
class LoopContext:
    """What the loop reads and never changes (the session's; shared, never copied).

    Attributes
    ----------
    recording, rig, detector, corr_config, measure_config : the images and how to measure
        (None for 3D point tracks, ``point_positions``)
    system : TrackingSystem: the model the filter runs
    input_kpa : (T,) float64, kPa: the model's input of each frame's step (zeros on the
        latent load)
    time_s : (T,) float64, s: frame times
    forecast : PressureForecast or None: the input over the horizon (None on the latent
        load, whose forecast is the filter's)
    occlusions : OcclusionSchedule: the simulated occlusions (they change live)
    history : RunHistory: where each frame's record goes
    lost_after : int: frames without a measurement after which a landmark is "lost"
    latent : LatentRun or None: the latent load, where no pressure drives the model
    point_positions : (T, L, 3) float64 or None, mm: for 3D point tracks as input, each
        landmark's measured position per frame (NaN: not measured), instead of images
    """

    recording: Recording | None
    rig: Rig | None
    detector: MarkerDetector | None
    corr_config: CorrespondenceConfig | None
    measure_config: MeasureConfig
    system: TrackingSystem
    input_kpa: np.ndarray
    time_s: np.ndarray
    forecast: PressureForecast | None
    occlusions: OcclusionSchedule
    history: RunHistory
    lost_after: int
    latent: LatentRun | None = None
    point_positions: np.ndarray | None = None

    @property
    def filter_system(self) -> TrackingSystem | LatentSystem:
        """The system the filter runs on (its rows, its input covariance)."""
        return self.system if self.latent is None else self.latent.system


def lag_outputs(st: LoopState, ctx: LoopContext) -> np.ndarray:
    """(K,) kPa: the carrier's lag responses that enter the landmarks' known offsets now."""
    if ctx.latent is not None:
        return ctx.latent.known_lags
    return ctx.system.lag_outputs(st.lags)


def start_state(st: LoopState, ctx: LoopContext, report: InitializationReport,
                config: TrackingConfig, first_frame: int, *,
                affine_noise_mm2: float) -> None:
    """The state at the start of the initialization window: the filter with the identified
    noise (from then on the noise's only home) and the landmarks of the initialization.

    Parameters
    ----------
    st : LoopState
        Filled in place (its landmark registry must be empty).
    report : InitializationReport
        References, rest positions and the identified noise.
    first_frame : int
        The first frame of the window (the filter's prior is for it).
    affine_noise_mm2 : float
        The identified innovation variance of the carrier's affine modes, mm^2.
    """
    system = ctx.system
    st.carrier_noise = None
    kf: KalmanFilter
    if ctx.latent is None:
        x0 = system.initial_state(float(ctx.input_kpa[first_frame]))
        st.lags = system.initial_lags(float(ctx.input_kpa[first_frame]))
        st.lags_frame = first_frame
        P0 = np.eye(system.n_states) * config.initial_cov_mm2
        kf = st.kf = KalmanFilter(
            system.A, system.B, system.process_cov(report.process_noise_kpa2,
                                                   affine_noise_mm2),
            report.measurement_cov_mm2, x0, P0, state_noise_mask=system.displacement_mask(),
            state_noise_mm2=report.state_noise_mm2, reduction=system.reduction,
        )
    else:
        lat = ctx.latent
        kf = st.kf = lat.system.make_filter(
            lat.initial_state(), lat.initial_cov(config.initial_cov_mm2),
            report.measurement_cov_mm2, pressure_noise_kpa2=report.process_noise_kpa2,
            affine_noise_mm2=affine_noise_mm2, state_noise_mm2=report.state_noise_mm2)
        st.load_tracker = lat.tracker()
        st.lags_frame = first_frame
    for j, (ref, rest) in enumerate(zip(report.references_mm, report.rest_mm, strict=True)):
        lid = st.landmarks.new_id()
        assert lid == j
        rows = (system.rows(ref[None]) if ctx.latent is None
                else ctx.latent.landmark_rows(j, ref))
        st.landmarks.add(Landmark(lid, ref.copy(), rest.copy(), rows,
                                  system.pressure_rows(ref)[0], "initialization",
                                  first_frame))
        ctx.history.set_reference(lid, ref)
        kf.add_landmark(lid, rows)
    st.frame = first_frame - 1


def start_learning(st: LoopState, ctx: LoopContext, report: InitializationReport,
                   config: TrackingConfig, dt_s: float, *, affine_noise_mm2: float) -> None:
    """After the window's replay, what tracking learns as it goes (where ``config`` asks):

    - the landmarks' coloured model error (:mod:`core.tracking.residuals`): a fit after
      ``residual_refit_s`` of tracking, then every ``residual_refit_s`` on the last
      ``residual_window_refits`` periods;
    - the size of the carrier's unexplained motion (:mod:`core.tracking.carrier_noise`):
      ``carrier_noise_checks_per_s`` times a second, over the last
      ``carrier_noise_window_s`` of measured frames.

    Each writes a line into ``report.identification``.
    """
    if config.residual_states:
        every = max(30, int(round(config.residual_refit_s / dt_s)))
        res = ResidualStates(every, config.residual_window_refits * every)
        res.sync(st.landmarks.ids)
        st.residuals = res
        report.identification["residual_offsets"] = (
            f"identified online: after the first {every} tracked frames, then every {every}")
    carrier = ctx.system.carrier
    if config.adapt_carrier_noise and carrier is not None:
        per_s = 1.0 / dt_s
        st.carrier_noise = CarrierNoise(
            affine_noise_mm2, carrier.affine_decay, carrier.n_states,
            every=max(5, int(round(per_s / config.carrier_noise_checks_per_s))),
            window=max(30, int(round(config.carrier_noise_window_s * per_s))))
        report.identification["carrier_noise"] = (
            "learnt online from the filtered affine modes, where larger than identified")


def track_frame(st: LoopState, ctx: LoopContext, k: int, *, phase: int, horizon: int,
                given: np.ndarray | None = None,
                on_recorded: Callable[[int, FrameRecord], None] | None = None) -> FrameResult:
    """Track frame ``k``: the steps of the module docstring, on ``st`` (changed in place).

    Parameters
    ----------
    st : LoopState
        The loop's state after frame ``k - 1``; after frame ``k`` on return.
    ctx : LoopContext
        What the loop reads and never changes.
    k : int
        The frame.
    phase : int
        0: the initialization window, 1: tracking (kept in the record).
    horizon : int
        Also predict this many frames ahead (0: off).
    given : (L, 3) float64, mm, optional
        The initialization window's own measurements, replayed instead of looking at the
        images (NaN where none).
    on_recorded : callable (frame, record), optional
        Called once the frame's record is in the history (the session joins new markers
        there); its time counts as the loop's.
    """
    kf, system, lms = st.kf, ctx.system, st.landmarks
    assert kf is not None and system is not None
    t0 = time.perf_counter()
    ids = lms.ids
    lat = ctx.latent
    # 1. predict: the model's state and the known offsets (rest, carrier, residuals)
    if lat is None:
        if k > st.lags_frame:
            st.lags = system.step_lags(st.lags, float(ctx.input_kpa[k]))
            st.lags_frame = k
        rest = lms.offsets(system.lag_outputs(st.lags))
        disp = kf.predict(system.inputs(float(ctx.input_kpa[k])))
    else:  # constant inputs and offsets: the load is in the state
        rest = lms.offsets(lat.known_lags)
        disp = kf.predict(lat.inputs)
    if not ids.size:
        disp = np.zeros((0, 3))
    # the true position's uncertainty: the state's, plus what no state explains, plus the
    # uncertainty of a late landmark's rest position
    model_err = system.model_error_mm2
    lms.rest_time_update()
    pred_cov = (kf.landmark_covs() + model_err + lms.rest_covs() if ids.size
                else np.zeros((0, 3, 3)))
    res = st.residuals if given is None else None
    if res is not None:  # the coloured part of the model error, predicted
        res.sync(ids)
        res.predict()
        rest = rest + res.mean
        pred_cov = pred_cov + res.cov
        offset_prior = res.mean
    pred = disp + rest
    t1 = time.perf_counter()
    total = ctx.occlusions.is_total(k)
    timings = {"predict": 1e3 * (t1 - t0)}
    # 2.-4. measure around the predictions and gate with the filter's R
    if given is not None:  # the initialization window replays its own tracks
        outcome = _given_outcome(kf, np.where(total, np.nan, given), ids.size)
    else:
        outcome = _measure(st, ctx, k, ids, pred, pred_cov, total, timings)
        refined = refine_rest(lms, ids, outcome, pred, pred_cov, rest)
        if res is not None:
            ok = np.isfinite(outcome.measurement[:, 0])
            innov = np.where(ok[:, None], outcome.measurement - pred, 0.0)
            S = pred_cov + np.where(ok[:, None, None], outcome.measurement_cov, 0.0)
            refined = refined + res.update(ok, innov, S)
        rest = refined
    t2 = time.perf_counter()
    # 5. fuse what was accepted
    if ids.size:
        kalman_update(kf, ids, rest, outcome)
        if lat is not None:
            _follow_load(st, lat, k)
        est = kf.landmark_means() + rest
        est_cov = kf.landmark_covs() + model_err + lms.rest_covs()
        if lat is not None and lat.spatial is not None:
            est, est_cov = _neighbours_share(lat.spatial, ids, outcome.measurement, pred,
                                             pred_cov, est, est_cov)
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
    lms.mark_measured(ids[measured], k)
    ahead, ahead_cov = _predict_ahead(st, ctx, k, ids, model_err, horizon)
    x = kf.x.copy()
    st.state_means.append((k, x, lag_outputs(st, ctx)))
    cn = st.carrier_noise if given is None else None
    if cn is not None and measured.any():  # the modes as measurements left them
        # the carrier's affine modes end the base system's state (the latent load's states,
        # where there are some, follow them)
        n = system.n_states
        q = cn.observe(k, x[n - cn.noise_mm2.size:n])
        if q is not None:
            kf.set_noise(ctx.filter_system.process_cov(float(kf.process_cov[0, 0]), q))
    t4 = time.perf_counter()
    timings["horizon"] = 1e3 * (t4 - t3)
    rec = FrameRecord(k, float(ctx.time_s[k]), phase, total, ids, est, est_cov, pred,
                      pred_cov, outcome.measurement, ahead, ahead_cov)
    ctx.history.append(rec)
    st.frame = k
    if on_recorded is not None:
        on_recorded(k, rec)
    # the loop's own time, from decoded images (decoding is the recording's, not the
    # tracker's: a live rig delivers decoded frames)
    timings["total"] = 1e3 * (time.perf_counter() - t0) - timings.get("decode", 0.0)
    states = lms.states(ids, k, ctx.lost_after)
    result = FrameResult(rec, states, outcome.n_views, outcome, timings)
    st.last_result = result
    return result


def _measure(st: LoopState, ctx: LoopContext, k: int, ids: np.ndarray, pred: np.ndarray,
             pred_cov: np.ndarray, total: bool, timings: dict[str, float]) -> StepOutcome:
    """Steps 2.-4. of a frame: look around the predictions, gate with the filter's R,
    withhold what the occlusions withhold."""
    kf = st.kf
    assert kf is not None
    if ctx.point_positions is not None:  # 3D point tracks: measured already, per landmark
        meas = np.where(total, np.nan, ctx.point_positions[k, ids])
        return _withhold_landmarks(ctx, k, ids, _given_outcome(kf, meas, ids.size))
    assert ctx.rig is not None and ctx.recording is not None
    assert ctx.detector is not None and ctx.corr_config is not None
    blocked = [ctx.occlusions.camera_blocked(c, k) for c in range(ctx.rig.size)]
    td = time.perf_counter()
    images = None if total or all(blocked) else ctx.recording.images(k)
    timings["decode"] = 1e3 * (time.perf_counter() - td)
    outcome = measure_frame(images, ctx.rig, ctx.detector, ctx.corr_config, pred,
                            pred_cov, kf.R, blocked, ctx.measure_config,
                            calibrated_spread(st.spread_ratio))
    st.spread_ratio = spread_ratio(st.spread_ratio, outcome.gate_distance_sq,
                                   np.isfinite(outcome.measurement[:, 0]))
    timings.update(outcome.timings_ms)
    return _withhold_landmarks(ctx, k, ids, outcome)


def _withhold_landmarks(ctx: LoopContext, k: int, ids: np.ndarray, outcome: StepOutcome
                        ) -> StepOutcome:
    """The per-landmark simulated occlusions of frame ``k``, applied to ``outcome``."""
    if ctx.occlusions.landmarks:
        for j, lid in enumerate(ids):
            if ctx.occlusions.landmark_blocked(int(lid), k):
                outcome.measurement[j] = np.nan
                outcome.n_views[j] = 0
    return outcome

def _given_outcome(kf: KalmanFilter, meas: np.ndarray, n: int) -> StepOutcome:
    """The outcome of measurements given as 3D points (NaN: none), with the filter's R."""
    n_views = np.where(np.isfinite(meas[:, 0]), 3, 0).astype(np.int64)
    return StepOutcome(meas, np.broadcast_to(kf.R, (n, 3, 3)).copy(), n_views,
                       np.full(n, np.nan), [], None, {})


def _neighbours_share(spatial: SpatialResidual, ids: np.ndarray, measurement: np.ndarray,
                      pred: np.ndarray, pred_cov: np.ndarray, est: np.ndarray,
                      est_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An unseen landmark's estimate: its prediction plus its share of the measured ones'
    innovations (:mod:`core.tracking.spatial`); its covariance, the prediction's less what
    they tell, where that stays positive definite (else the filter's)."""
    ok = np.isfinite(measurement[:, 0])
    if ok.all() or not ok.any():
        return est, est_cov
    delta, drop = spatial.condition(ids, ok, np.where(ok[:, None], measurement - pred, 0.0))
    est, est_cov = est.copy(), est_cov.copy()
    for j in np.flatnonzero(~ok):
        if not np.any(delta[j]):  # an id the fit does not know
            continue
        est[j] = pred[j] + delta[j]
        shrunk = pred_cov[j] - drop[j]
        if np.all(np.linalg.eigvalsh(0.5 * (shrunk + shrunk.T)) > 0):
            est_cov[j] = shrunk
    return est, est_cov


def _follow_load(st: LoopState, lat: LatentRun, k: int) -> None:
    """After the measurement update: the latent load's rates, and the ECG's phase."""
    tr, kf = st.load_tracker, st.kf
    assert tr is not None and isinstance(kf, VaryingKalmanFilter)
    phase = lat.ecg_phase_rad[k] if lat.ecg_phase_rad is not None else np.nan
    if np.isfinite(phase):
        assert lat.ecg_rate_hz is not None
        tr.lock_rate(float(lat.ecg_rate_hz[k]))
    tr.after_update(kf)
    if np.isfinite(phase):
        tr.align_phase(kf, float(phase) + lat.ecg_offset_rad, weight=ECG_WEIGHT)


SPREAD_MEMORY = 0.05
"""Weight of a frame in the running mean of the predictions' squared distances."""
SPREAD_FLOOR = 0.1
"""The search windows never shrink below this share of the prediction's variance."""


def spread_ratio(ratio: float, gate_d2: np.ndarray, accepted: np.ndarray) -> float:
    """The running mean of ``d^2 / 3`` (the accepted landmarks' squared Mahalanobis
    distances to their predictions, 3 degrees of freedom: 1 where the predicted covariance
    is right), updated with one frame (unchanged where fewer than three were accepted)."""
    d2 = gate_d2[accepted & np.isfinite(gate_d2)]
    if d2.size < 3:
        return ratio
    r = float(np.mean(d2)) / 3.0
    return r if not math.isfinite(ratio) else (1.0 - SPREAD_MEMORY) * ratio + SPREAD_MEMORY * r


def calibrated_spread(ratio: float) -> float:
    """The share of the predicted variance the search windows take: the running ratio of
    :func:`spread_ratio` where the prediction is wider than its errors (at least
    ``SPREAD_FLOOR``), never more than 1 (a too narrow prediction keeps its own windows)."""
    if not math.isfinite(ratio):
        return 1.0
    return min(1.0, max(SPREAD_FLOOR, ratio))


def _predict_ahead(st: LoopState, ctx: LoopContext, k: int, ids: np.ndarray,
                   model_err: np.ndarray, horizon: int
                   ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The landmarks over the next ``horizon`` frames, with the pressure forecast:
    (H, L, 3) mm and (H, L, 3, 3) mm^2, or None without a horizon."""
    system = ctx.system
    kf, res = st.kf, st.residuals
    assert kf is not None
    if not (horizon > 0 and ids.size):
        return None, None
    if ctx.latent is not None:  # the filter's own forecast of the load
        lat = ctx.latent
        m, c = kf.predict_ahead(horizon, np.tile(lat.inputs, (horizon, 1)), project=True)
        ahead = m + st.landmarks.offsets(lat.known_lags)[None]
        ahead_cov = c + model_err
        return _ahead_residuals(res, ahead, ahead_cov, horizon)
    assert ctx.forecast is not None
    st.beat_period = ctx.forecast.beat_period(k, st.beat_period)
    u = ctx.forecast.future(k, horizon, st.beat_period[1])
    m, c = kf.predict_ahead(horizon, system.inputs(u), project=True)
    offs, lags = [], st.lags
    for pk in u:
        lags = system.step_lags(lags, float(pk))
        offs.append(st.landmarks.offsets(system.lag_outputs(lags)))
    ahead, ahead_cov = m + np.array(offs), c + model_err
    return _ahead_residuals(res, ahead, ahead_cov, horizon)


def _ahead_residuals(res: ResidualStates | None, ahead: np.ndarray, ahead_cov: np.ndarray,
                     horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The coloured model error over the horizon: the offsets decay towards zero."""
    if res is not None and res.model is not None:  # the offsets decay towards zero
        steps = np.arange(1, horizon + 1)
        ahead = ahead + res.model.decay ** steps[:, None, None] * res.mean[None]
        ahead_cov = ahead_cov + np.array([res.model.ahead_cov(res.cov, int(h))
                                          for h in steps])
    return ahead, ahead_cov

