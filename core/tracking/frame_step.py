"""One frame of physics-based tracking (DESIGN.md, "One frame, once tracking runs").

1. predict every landmark from the model (Kalman time update with the measured pressure);
2. project the predictions into each camera that is not blocked; look for markers only in
   windows around them (the window covers ``window_sigmas`` projected standard deviations
   plus the radius of the nearest predicted marker, with a margin; where the predictions
   have been wider than their errors, the standard deviations are scaled down to what the
   errors showed, :func:`core.tracking.loop.calibrated_spread`);
3. trinocular correspondence with the prediction gate (:mod:`core.vision.gated`),
   least-squares reconstruction, the two-view fallback for a camera that does not see a
   marker;
4. a per-landmark Mahalanobis gate of the reconstructed point against the prediction; the
   Kalman update with whatever was accepted. Nothing accepted: the prediction is the
   estimate, with its growing covariance.

Everything here is vectorized over landmarks and cameras; nothing is computed twice.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from core.estimation import KalmanFilter, mahalanobis_gate
from core.vision.correspondence import CorrespondenceConfig
from core.vision.detection import MarkerDetector
from core.vision.gated import LandmarkMeasurements, measure_landmarks
from core.vision.geometry_kernels import projected_covs, window_extents
from core.vision.rig import Rig


@dataclass(frozen=True, eq=False)
class CameraView:
    """What one camera contributed to a frame (for the app's overlays).

    Attributes
    ----------
    blocked : bool: the camera's image was withheld (simulated occlusion)
    detections_px : (N, 2) float64, px: marker centres found in the windows
    predicted_px : (L, 2) float64, px: the landmarks' predictions projected (NaN if behind)
    predicted_cov_px : (L, 2, 2) float64, px^2: their projected covariances
    window_radius_px : float: half side of the search windows
    """

    blocked: bool
    detections_px: np.ndarray
    predicted_px: np.ndarray
    predicted_cov_px: np.ndarray
    window_radius_px: float


@dataclass(frozen=True, eq=False)
class StepOutcome:
    """The measurement side of one frame.

    Attributes
    ----------
    measurement : (L, 3) float64, mm: accepted measurement per landmark, NaN where none
    measurement_cov : (L, 3, 3) float64, mm^2 (NaN where none)
    n_views : (L,) int64: views of the accepted measurement (0 none, 2 or 3)
    gate_distance_sq : (L,) float64: squared Mahalanobis distance (NaN where no candidate)
    views : list of CameraView, one per camera
    reconstruction : LandmarkMeasurements: each landmark's reconstruction before the gate
    timings_ms : dict of stage -> ms
    """

    measurement: np.ndarray
    measurement_cov: np.ndarray
    n_views: np.ndarray
    gate_distance_sq: np.ndarray
    views: list[CameraView]
    reconstruction: LandmarkMeasurements | None
    timings_ms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class MeasureConfig:
    """The per-frame measurement settings (taken from :class:`TrackingConfig`)."""

    window_sigmas: float = 4.0
    marker_margin: float = 1.3  # window half side: the nearest predicted marker radius times this
    max_window_px: float = 80.0
    gate_probability: float = 0.999
    two_view_cov_factor: float = 1.0


def measure_frame(
    images: Sequence[np.ndarray] | None,
    rig: Rig,
    detector: MarkerDetector,
    corr_config: CorrespondenceConfig,
    predicted_mm: np.ndarray,
    predicted_cov_mm2: np.ndarray,
    measurement_cov_mm2: np.ndarray,
    blocked: Sequence[bool],
    cfg: MeasureConfig,
    spread_scale: float = 1.0,
) -> StepOutcome:
    """Look for the landmarks around their predictions and gate what was found.

    Parameters
    ----------
    images : C (H, W, 3) uint8 BGR images, or None for a total occlusion
    predicted_mm : (L, 3) float64, mm, world: predicted landmark positions
    predicted_cov_mm2 : (L, 3, 3) float64, mm^2: their covariances
    measurement_cov_mm2 : (3, 3) float64, mm^2: the filter's measurement covariance R (the
        gate's, and a three-view measurement's)
    blocked : (C,) bool: cameras whose images are withheld
    spread_scale : float, at most 1: the prediction's variance scaled by this for the
        search windows only (the tracker's calibration: see
        :func:`core.tracking.loop.calibrated_spread`); the gate keeps the full covariance
    """
    t0 = time.perf_counter()
    L = predicted_mm.shape[0]
    meas = np.full((L, 3), np.nan)
    meas_cov = np.full((L, 3, 3), np.nan)
    n_views = np.zeros(L, np.int64)
    gate_d2 = np.full(L, np.nan)
    views: list[CameraView] = []
    timings: dict[str, float] = {}

    centres: list[np.ndarray] = []
    mu_all, J_all = rig.stack.project_jacobian(predicted_mm)  # (C, L, 2), (C, L, 2, 3)
    S_all = projected_covs(J_all, np.ascontiguousarray(predicted_cov_mm2, np.float64))
    depth = rig.stack.depth(predicted_mm)  # (C, L)
    shown, sig_max, z_min = window_extents(mu_all, S_all, depth)
    spread_sigma = np.sqrt(spread_scale)  # the windows' share of the predicted sigma
    radius = 0.0
    for c in range(rig.size):
        # the largest predicted marker (at its predicted depth) with a margin for the blur
        # of its outline and the size criterion's allowance, plus the prediction's spread
        r_marker = (float(detector.marker_radius_px(c, z_min[c])) if np.isfinite(z_min[c])
                    else detector.expected_radius_px(c))
        r = r_marker * cfg.marker_margin + cfg.window_sigmas * sig_max[c] * spread_sigma
        radius = max(radius, min(r, cfg.max_window_px))
        cut = bool(blocked[c]) or images is None
        views.append(CameraView(cut, np.zeros((0, 2)), shown[c], S_all[c], 0.0))
        centres.append(shown[c] if not cut else np.zeros((0, 2)))
    t1 = time.perf_counter()
    timings["project"] = 1e3 * (t1 - t0)
    if images is None or L == 0 or all(blocked):
        timings["detect"] = timings["correspond"] = timings["gate"] = 0.0
        return StepOutcome(meas, meas_cov, n_views, gate_d2,
                           [_with_radius(v, radius) for v in views], None, timings)

    dets = detector.detect_windows(images, centres, radius)
    t2 = time.perf_counter()
    timings["detect"] = 1e3 * (t2 - t1)
    corr = measure_landmarks(rig, dets, predicted_mm, predicted_cov_mm2,
                             sigma_px=corr_config.sigma_px,
                             gate_probability=corr_config.gate_probability,
                             max_rms_px=corr_config.max_rms_px, two_view=corr_config.two_view,
                             projections=(mu_all, J_all), projected_cov=S_all, depth=depth)
    t3 = time.perf_counter()
    timings["correspond"] = 1e3 * (t3 - t2)

    hit = corr.n_views > 0
    if hit.any():
        lm = np.flatnonzero(hit)
        y = corr.points_world[hit]
        nv = corr.n_views[hit]
        R = np.broadcast_to(measurement_cov_mm2, (lm.size, 3, 3)).copy()
        two = nv == 2
        if two.any():  # the fallback's own (larger) covariance, on top of the filter's
            R[two] = corr.cov[hit][two] * cfg.two_view_cov_factor + R[two]
        g = mahalanobis_gate(y, predicted_mm[lm], predicted_cov_mm2[lm], R,
                             probability=cfg.gate_probability)
        gate_d2[lm] = g.distance_sq
        acc = g.accepted
        meas[lm[acc]] = y[acc]
        meas_cov[lm[acc]] = R[acc]
        n_views[lm[acc]] = nv[acc]
    t4 = time.perf_counter()
    timings["gate"] = 1e3 * (t4 - t3)
    views = [
        CameraView(v.blocked, d.centers_px, v.predicted_px, v.predicted_cov_px, radius)
        for v, d in zip(views, dets, strict=True)
    ]
    return StepOutcome(meas, meas_cov, n_views, gate_d2, views, corr, timings)


def _with_radius(v: CameraView, radius: float) -> CameraView:
    return CameraView(v.blocked, v.detections_px, v.predicted_px, v.predicted_cov_px, radius)


def kalman_update(kf: KalmanFilter, ids: np.ndarray, rest_mm: np.ndarray,
                  outcome: StepOutcome) -> None:
    """Fuse the accepted measurements (as displacements from the rest positions).

    Three-view measurements use the filter's own measurement covariance R, so that the
    steady-state gains per visibility pattern apply; a frame with a two-view point passes
    per-measurement covariances (the filter's R plus the fallback's own, as gated).
    """
    ok = np.isfinite(outcome.measurement[:, 0])
    if not ok.any():
        kf.update(np.zeros((0, 3)), np.zeros(0, np.int64))
        return
    y = outcome.measurement[ok] - rest_mm[ok]
    if np.all(outcome.n_views[ok] == 3):
        kf.update(y, ids[ok])
    else:
        kf.update(y, ids[ok], measurement_cov=outcome.measurement_cov[ok])
