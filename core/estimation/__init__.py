"""core.estimation: the Kalman filter (and smoother), gating, noise identification, baselines.

Knows state spaces, not hearts: everything here works on (A, B, H) of any linear system
measured through 3D landmarks.
"""

from core.estimation.arx import ArxConfig, ArxModel, fit_arx
from core.estimation.baselines import hold_last_ahead, hold_last_prediction
from core.estimation.gating import (
    GateResult,
    chi2_threshold,
    mahalanobis_distance_matrix,
    mahalanobis_gate,
)
from core.estimation.kalman import (
    FilterConfig,
    FilterSnapshot,
    KalmanFilter,
    UpdateResult,
    predict,
    update,
)
from core.estimation.noise import (
    MeasurementNoiseEstimate,
    ProcessNoiseEstimate,
    identify_process_noise,
    measurement_noise_from_residuals,
)
from core.estimation.reduced import ReducedModel, reduce_system
from core.estimation.runs import FilterRun, run_filter
from core.estimation.smoother import SmootherResult, rts_smooth
from core.estimation.systems import (
    LinearSystem,
    quasi_static_system,
    random_stable_system,
    simulate,
)

__all__ = [
    "ArxConfig",
    "ArxModel",
    "FilterConfig",
    "FilterRun",
    "FilterSnapshot",
    "GateResult",
    "KalmanFilter",
    "LinearSystem",
    "MeasurementNoiseEstimate",
    "ProcessNoiseEstimate",
    "ReducedModel",
    "SmootherResult",
    "UpdateResult",
    "chi2_threshold",
    "fit_arx",
    "hold_last_ahead",
    "hold_last_prediction",
    "identify_process_noise",
    "mahalanobis_distance_matrix",
    "mahalanobis_gate",
    "measurement_noise_from_residuals",
    "predict",
    "quasi_static_system",
    "random_stable_system",
    "reduce_system",
    "rts_smooth",
    "run_filter",
    "simulate",
    "update",
]
