"""Identification at the end of the initialization: parameters, rest positions, noise.

- Parameters theta and each landmark's rest position:
  :func:`core.model.identification.identify_parameters` (bounded weighted least squares of
  the output error, eq. 8, on the window's tracks).
- Pixel noise: from the reprojection residuals of the window's three-view reconstructions
  (each point has 2 x 3 - 3 = 3 degrees of freedom), so ``sigma_px^2 = sum |r|^2 / (3 N)``.
- Measurement covariance: the triangulation covariances of the window's points, rescaled to
  that pixel noise, averaged (one 3x3 for the filter, which keeps the steady-state gains).
- Pressure (input) noise: the variance of the measured pressure around its smoothed course
  (the sensor's own noise).
- State noise for model mismatch: by maximizing the innovation likelihood of the filter run
  over the window (:func:`core.estimation.identify_process_noise`).
- The carrier motion (:mod:`core.model.carrier`, beyond the paper) from the residual of the
  physical model, alternating once with the parameter identification, with its affine
  modes' dynamics and the model's representation error (added to the measurement noise).
- The filter's system and its reduction (:mod:`core.tracking.system`).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.ndimage import gaussian_filter1d

from core.errors import IdentificationError
from core.estimation import KalmanFilter, identify_process_noise
from core.model.carrier import CarrierMotion, fit_carrier
from core.model.identification import identify_parameters
from core.model.state_space import HeartModel
from core.tracking.config import TrackingConfig
from core.tracking.system import TrackingSystem, build_system
from core.vision.rig import Rig

if TYPE_CHECKING:
    from core.tracking.initialization import TrackCollection


@dataclass(frozen=True, eq=False)
class IdentifiedSystem:
    """The identified model and noise, ready for the filter."""

    model: HeartModel
    system: TrackingSystem
    rest_mm: np.ndarray
    report: dict[str, Any]
    pixel_sigma_px: float
    measurement_cov_mm2: np.ndarray
    process_noise_kpa2: float
    state_noise_mm2: float
    affine_noise_mm2: float
    timings_s: dict[str, float] = field(default_factory=dict)


def pressure_noise_variance(pressure_kpa: np.ndarray) -> float:
    """Variance (kPa^2) of the measured pressure around its smoothed course.

    The residual of a 3-sample Gaussian smoothing contains the white sensor noise almost
    whole and little of the cardiac waveform; the factor corrects the part of the noise the
    smoothing keeps.
    """
    p = np.asarray(pressure_kpa, np.float64)
    if p.size < 8:
        return 0.0
    sigma = 1.0
    smooth = gaussian_filter1d(p, sigma)
    resid = p - smooth
    # the smoother's weight on the sample itself, w0 = 1 / (sqrt(2 pi) sigma) (approx.)
    w = np.exp(-0.5 * (np.arange(-4, 5) / sigma) ** 2)
    w /= w.sum()
    keep = (1 - w[4]) ** 2 + np.sum(np.delete(w, 4) ** 2)
    return float(np.mean(resid**2) / keep)


def _positions(system_model: HeartModel, carrier: CarrierMotion | None,
               pressure_kpa: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """(W, L, 3) mm: model displacement (plus carrier) of the references over the window."""
    xs = system_model.simulate(pressure_kpa)
    H = system_model.output_matrix(refs)
    disp = (xs @ H.T).reshape(pressure_kpa.size, -1, 3)
    if carrier is not None:
        disp = disp + carrier.displacement(refs, pressure_kpa)
    return disp


positions_over_window = _positions


def identify_all(model: HeartModel, pressure_kpa: np.ndarray, Y: np.ndarray,
                 col: TrackCollection, config: TrackingConfig, rig: Rig) -> IdentifiedSystem:
    """Identify everything the filter needs from the initialization window.

    Parameters
    ----------
    model : HeartModel built on the landmark references
    pressure_kpa : (W,) float64, kPa: the window's measured pressure
    Y : (W, L, 3) float64, mm: the landmarks' measurements over the window (NaN = missed)
    col : the measurement-based tracking of the initialization (residuals, covariances)
    """
    timings: dict[str, float] = {}
    refs = np.nanmean(Y, axis=0)
    t0 = time.perf_counter()
    report: dict[str, Any] = {}
    carrier: CarrierMotion | None = None
    target = Y
    rounds = 2 if config.carrier_motion else 1
    for _ in range(rounds):
        if config.identify_parameters:
            res = identify_parameters(model, target, pressure_kpa, reference_positions_mm=refs)
            model = res.model
            report = {
                "identified": list(res.identified),
                "fixed": dict(res.fixed),
                "singular_values": res.singular_values.tolist(),
                "physics_residual_rms_mm": res.rms_residual_mm,
                "iterations": res.iterations,
                "time_s": res.time_s,
            }
        else:
            report = {"identified": [], "fixed": "all (identify_parameters=False)"}
        if config.carrier_motion:
            phys = _positions(model, None, pressure_kpa, refs)
            # the second round keeps the responses the first one chose, refitting the gains
            carrier = fit_carrier(Y - phys, pressure_kpa, refs, model.dt_s,
                                  **({} if carrier is None else
                                     {"candidates": carrier.responses.specs}))
            target = Y - carrier.displacement(refs, pressure_kpa)
    disp = _positions(model, carrier, pressure_kpa, refs)
    rest = np.nanmean(Y - disp, axis=0)
    resid = Y - disp - rest[None]
    report["residual_rms_mm"] = float(np.sqrt(np.nanmean(resid**2)))
    if carrier is not None:
        model_error = carrier.model_error_mm2
    else:
        r = resid[np.isfinite(resid).all(axis=2)]
        model_error = np.cov(r.T) if r.shape[0] > 3 else np.eye(3) * 1e-4
    if carrier is not None:
        report["carrier"] = {
            "pressure_responses": [list(sp) for sp in carrier.responses.specs],
            "translation_mm_per_kpa": carrier.gains[:3].tolist(),
            "gradient_mm_per_kpa": carrier.gains[3:].tolist(),
            "residual_rms_without_mm": carrier.rms_before_mm,
            "residual_rms_with_mm": carrier.rms_after_mm,
            "affine_decay_per_frame": carrier.affine_decay,
            "affine_noise_mm2": carrier.affine_noise_mm2,
            "model_error_mm2": np.diag(carrier.model_error_mm2).tolist(),
        }
    timings["identification"] = round(time.perf_counter() - t0, 4)

    # measurement noise from the reprojection residuals
    t1 = time.perf_counter()
    if col.reproj_dof > 0:
        sigma_px = float(np.sqrt(col.reproj_sq_sum / col.reproj_dof))
    else:
        sigma_px = config.pixel_sigma_px
    sigma_px = max(sigma_px, 0.02)
    if config.measurement_noise_mm2 is not None:
        R = np.eye(3) * config.measurement_noise_mm2
    elif col.cov_count > 0:
        R = col.cov_sum / col.cov_count * (sigma_px / col.cov_sigma_px) ** 2
        R = 0.5 * (R + R.T)
    else:
        R = np.eye(3) * 0.01
    Cw = (config.process_noise_kpa2 if config.process_noise_kpa2 is not None
          else max(pressure_noise_variance(pressure_kpa), 1e-6))
    system = build_system(model, carrier, reduced_order=config.reduced_order,
                          model_error_mm2=0.5 * (model_error + model_error.T))
    q_aff = carrier.affine_noise_mm2 if carrier is not None else 0.0
    R = R + system.model_error_mm2
    rows = system.rows(refs)
    x0 = system.initial_state(float(pressure_kpa[0]))
    n = system.n_states
    inputs = system.inputs(pressure_kpa)
    known = (carrier.displacement(refs, pressure_kpa) if carrier is not None
             else np.zeros_like(Y))
    disp_meas = Y - rest[None] - known

    q_aff_start = q_aff
    base = KalmanFilter(system.A, system.B, system.process_cov(Cw, q_aff_start), R, x0,
                        np.eye(n) * config.initial_cov_mm2,
                        landmark_rows={j: rows[3 * j:3 * j + 3] for j in range(refs.shape[0])},
                        state_noise_mask=system.displacement_mask(),
                        state_noise_mm2=1e-8,
                        reduction=system.reduction)

    def make_filter(q_state: float, q_affine: float) -> KalmanFilter:
        # a copy of one filter (building one checks its full initial covariance, which is
        # what costs), with the noise of this trial
        kf = copy.deepcopy(base)
        kf.set_noise(system.process_cov(Cw, q_affine), None, q_state)
        return kf

    def search(factory: Callable[[float], KalmanFilter], lo: float, hi: float) -> float:
        try:
            est = identify_process_noise(factory, inputs, disp_meas, log10_bounds=(lo, hi),
                                         grid_points=9, burn_in=min(10, Y.shape[0] // 4))
            return float(est.variance)
        except IdentificationError:
            report.setdefault("warnings", []).append(
                f"a noise variance reached its search bound 1e{hi:g}: the model explains the "
                "window's motion poorly")
            return 10.0**hi

    q = (float(config.state_noise_mm2) if config.state_noise_mm2 is not None
         else search(lambda v: make_filter(v, q_aff), -9.0, 0.0))
    timings["noise"] = round(time.perf_counter() - t1, 4)
    return IdentifiedSystem(model, system, rest, report, sigma_px, R, float(Cw), q, q_aff,
                            timings)
