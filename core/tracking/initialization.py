"""Automatic initialization (the paper's Section 5): landmarks, model, parameters, noise.

1. Measurement-based tracking (whole-image detection, nearest-neighbour 2D tracks confirmed
   by the correspondence analysis) from the first frame to the end of the initialization
   window; the window spans ``init_beats`` whole heartbeats found in the pressure signal.
2. The tracks reconstructed on at least ``min_track_coverage`` of the window become the
   landmarks; their reference position is the mean over the window.
3. The model geometry from the references (convex hull = intervention area, hull border =
   Robin boundary, inner wall = Neumann boundary loaded by the pressure).
4. The parameters theta by bounded weighted least squares of the output error (eq. 8).
5. The noise covariances from the data:
   - measurement noise: the pixel noise is estimated from the reprojection residuals of
     the window's three-view reconstructions (each has 2 x 3 - 3 = 3 degrees of freedom),
     and propagated to 3D by the triangulation's Jacobians; the filter uses the mean
     propagated covariance;
   - process noise: the variance of the pressure (input) noise and the state noise for model
     mismatch, by maximizing the innovation likelihood of the filter over the window.
6. The initial state: the static solution at the first pressure sample of the window.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.data.recording import Recording
from core.errors import TrackingError
from core.model.params import MaterialParams
from core.model.state_space import HeartModel
from core.tracking.config import TrackingConfig
from core.tracking.heartbeats import initialization_window
from core.vision.correspondence import CorrespondenceConfig
from core.vision.detection import MarkerDetector
from core.vision.measurement_tracking import MeasurementTracker, MeasurementTrackerConfig
from core.vision.rig import Rig

ProgressCallback = Callable[[float, str], None]


@dataclass(frozen=True, eq=False)
class InitializationReport:
    """Everything the initialization found, for the user and for the session.

    Attributes
    ----------
    window : (start, stop) frames of the initialization window
    track_ids : (L,) int64: the measurement tracks that became landmarks
    references_mm : (L, 3) float64, mm: landmark reference positions (mean over the window)
    rest_mm : (L, 3) float64, mm: rest positions (reference minus mean model displacement)
    measurements_mm : (W, L, 3) float64, mm: the tracks over the window (NaN where missed)
    measurement_views : (W, L) int64: views of each measurement (0 where missed)
    rejected_tracks : int: tracks seen in the window but too rarely to become landmarks
    params : MaterialParams: identified (or prior) parameters
    identification : dict: the identification's report (identified and fixed parameters,
        singular values, residual), JSON-ready
    pixel_sigma_px : float: pixel noise estimated from the reprojection residuals
    measurement_cov_mm2 : (3, 3) float64: the filter's measurement covariance
    process_noise_kpa2 : float: pressure (input) noise variance
    state_noise_mm2 : float: state noise for model mismatch
    affine_noise_mm2 : float: innovation variance of the carrier's affine modes per frame
    timings_s : dict of stage -> seconds
    """

    window: tuple[int, int]
    track_ids: np.ndarray
    references_mm: np.ndarray
    rest_mm: np.ndarray
    measurements_mm: np.ndarray
    measurement_views: np.ndarray
    rejected_tracks: int
    params: MaterialParams
    identification: dict[str, Any]
    pixel_sigma_px: float
    measurement_cov_mm2: np.ndarray
    process_noise_kpa2: float
    state_noise_mm2: float
    affine_noise_mm2: float
    timings_s: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary of every identified value."""
        p = self.params
        return {
            "window_frames": list(self.window),
            "landmarks": int(self.track_ids.size),
            "rejected_tracks": int(self.rejected_tracks),
            "params": {
                "E_kpa": p.E_kpa, "nu": p.nu, "rho_kg_mm3": p.rho_kg_mm3, "eta1": p.eta1,
                "eta2": p.eta2, "alpha": p.alpha, "beta": p.beta,
                "foundation_stiffness_kpa_per_mm": p.foundation_stiffness_kpa_per_mm,
            },
            "identification": self.identification,
            "pixel_sigma_px": self.pixel_sigma_px,
            "measurement_cov_mm2": np.diag(self.measurement_cov_mm2).tolist(),
            "process_noise_kpa2": self.process_noise_kpa2,
            "state_noise_mm2": self.state_noise_mm2,
            "affine_noise_mm2": self.affine_noise_mm2,
            "timings_s": self.timings_s,
        }


@dataclass
class TrackCollection:
    """The measurement-based tracks of the initialization, and the detector's raw output."""

    tracker: MeasurementTracker
    frames: range
    reproj_sq_sum: float = 0.0
    reproj_dof: int = 0
    cov_sum: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    cov_count: int = 0
    cov_sigma_px: float = 1.0


def collect_tracks(recording: Recording, rig: Rig, detector: MarkerDetector,
                   corr_config: CorrespondenceConfig, stop: int,
                   progress: ProgressCallback | None = None) -> TrackCollection:
    """Measurement-based tracking over frames ``0..stop-1`` (whole-image detection)."""
    mcfg = MeasurementTrackerConfig(correspondence=corr_config)
    tracker = MeasurementTracker(rig, mcfg)
    col = TrackCollection(tracker, range(0, stop), cov_sigma_px=corr_config.sigma_px)
    for k in col.frames:
        dets = detector.detect(recording.images(k))
        tracker.update(k, dets)
        corr = tracker.last_correspondences
        if corr is not None and len(corr):
            three = corr.n_views == 3
            # sum of squared residuals over a point's 3 views = 3 rms^2; 6 - 3 = 3 dof
            col.reproj_sq_sum += float(np.sum(3.0 * corr.rms_px[three] ** 2))
            col.reproj_dof += int(three.sum()) * 3
            col.cov_sum += corr.cov[three].sum(axis=0)
            col.cov_count += int(three.sum())
        if progress is not None:
            progress(0.6 * (k + 1) / stop, f"measurement-based tracking, frame {k + 1}/{stop}")
    return col


def select_landmarks(col: TrackCollection, window: tuple[int, int],
                     min_coverage: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Tracks reconstructed on at least ``min_coverage`` of the window.

    Returns track ids (L,), measurements (W, L, 3) with NaN where missed, views (W, L), and
    the number of tracks seen in the window but rejected.
    """
    a, b = window
    W = b - a
    ids, series, views, rejected = [], [], [], 0
    for tr in col.tracker.tracks:
        fr = np.asarray(tr.frames)
        inside = (fr >= a) & (fr < b)
        if not inside.any():
            continue
        if inside.sum() < min_coverage * W:
            rejected += 1
            continue
        y = np.full((W, 3), np.nan)
        v = np.zeros(W, np.int64)
        pts = np.asarray(tr.points)[inside]
        y[fr[inside] - a] = pts
        v[fr[inside] - a] = np.asarray(tr.n_views)[inside]
        ids.append(tr.id)
        series.append(y)
        views.append(v)
    if not ids:
        return np.zeros(0, np.int64), np.zeros((W, 0, 3)), np.zeros((W, 0), np.int64), rejected
    return (np.asarray(ids, np.int64), np.stack(series, axis=1), np.stack(views, axis=1),
            rejected)


def normal_hint_from_rig(rig: Rig, points_mm: np.ndarray) -> np.ndarray:
    """(3,) unit vector from the landmarks towards the cameras (the outward normal hint)."""
    centre = np.nanmean(points_mm.reshape(-1, 3), axis=0)
    d = np.mean([cam.center_world - centre for cam in rig.cameras], axis=0)
    return d / np.linalg.norm(d)


def find_window(recording: Recording, config: TrackingConfig) -> tuple[int, int]:
    """The initialization window in frames, from the config or the heartbeats."""
    T = recording.frame_count
    if config.init_frames is not None:
        a, b = config.init_frames
        if b > T:
            raise TrackingError(f"the initialization window {a}:{b} ends after the recording's "
                                f"last frame ({T - 1})")
        return a, b
    sig = recording.signals
    return initialization_window(sig.time_s, sig.pressure_filled(), beats=config.init_beats)


def build_model(references_mm: np.ndarray, rig: Rig, config: TrackingConfig, dt_s: float,
                params: MaterialParams | None = None) -> HeartModel:
    """The physical model for these landmark references."""
    if references_mm.shape[0] < 4:
        raise TrackingError(
            f"only {references_mm.shape[0]} marker(s) were tracked through the whole "
            "initialization window; the model needs at least 4 spread over the patch. "
            "Check the marker colour range in recording.json and the lighting"
        )
    return HeartModel.build(references_mm, normal_hint=normal_hint_from_rig(rig, references_mm),
                            wall_thickness_mm=config.wall_thickness_mm,
                            layout=config.model_layout, params=params, dt_s=dt_s)


def elapsed(t0: float) -> float:
    return round(time.perf_counter() - t0, 4)
