"""Mahalanobis gating of 3D measurements against predicted landmark positions.

A reconstructed point ``y`` is accepted for landmark ``j`` when its squared Mahalanobis
distance to the landmark's predicted position, under the innovation covariance
``S_j = H_j P H_j^T + R`` (prediction covariance plus measurement covariance), is below the
chi-square quantile with 3 degrees of freedom at the gate probability: a true measurement of
the landmark falls inside the gate with that probability.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import chi2

from core.errors import EstimationError
from core.estimation._checks import FloatArray, as_float_array
from core.estimation._compiled import mahalanobis_sq


@dataclass(frozen=True)
class GateResult:
    """The outcome of gating one measurement per landmark.

    Attributes
    ----------
    accepted : (L,) bool
        Inside the gate.
    distance_sq : (L,) float64
        Squared Mahalanobis distances (chi-square with 3 dof for true measurements).
    threshold : float
        The chi-square quantile used.
    """

    accepted: np.ndarray
    distance_sq: FloatArray
    threshold: float


def chi2_threshold(probability: float, dof: int = 3) -> float:
    """Chi-square quantile: a true measurement lies inside with ``probability``.

    Parameters
    ----------
    probability : float
        Gate probability in (0, 1), e.g. 0.99.
    dof : int
        Degrees of freedom (3 for a 3D point).
    """
    if not 0.0 < probability < 1.0:
        raise EstimationError(f"probability must lie in (0, 1), got {probability}")
    if dof < 1:
        raise EstimationError(f"dof must be >= 1, got {dof}")
    return _chi2_ppf(float(probability), int(dof))


@functools.lru_cache(maxsize=64)
def _chi2_ppf(probability: float, dof: int) -> float:
    # scipy's ppf costs ~0.2 ms a call; the tracking loop asks for the same few every frame
    return float(chi2.ppf(probability, dof))


def _innovation_covs(predicted_covs: ArrayLike, measurement_cov: ArrayLike, L: int) -> FloatArray:
    P = as_float_array(predicted_covs, "predicted_covs", (L, 3, 3))
    R = np.asarray(measurement_cov, dtype=np.float64)
    if R.ndim == 0:
        R = float(R) * np.eye(3)
    elif R.shape == (3, 3):
        R = as_float_array(R, "measurement_cov", (3, 3))
    else:
        R = as_float_array(R, "measurement_cov", (L, 3, 3))
    S = P + R
    return 0.5 * (S + np.swapaxes(S, -1, -2))


def _cholesky(S: FloatArray) -> FloatArray:
    try:
        return np.asarray(np.linalg.cholesky(S), dtype=np.float64)
    except np.linalg.LinAlgError as exc:
        raise EstimationError(
            "a landmark's innovation covariance (prediction + measurement) is not positive "
            "definite; check the measurement covariance"
        ) from exc


def mahalanobis_gate(
    measured: ArrayLike,
    predicted: ArrayLike,
    predicted_covs: ArrayLike,
    measurement_cov: ArrayLike,
    *,
    probability: float = 0.99,
) -> GateResult:
    """Gate one measurement per landmark (vectorized over landmarks).

    Parameters
    ----------
    measured : (L, 3) float64, mm, world frame
        Measurement assigned to each landmark.
    predicted : (L, 3) float64, mm, world frame
        Predicted landmark positions.
    predicted_covs : (L, 3, 3) float64, mm^2
        Covariances of the predicted positions.
    measurement_cov : float or (3, 3) or (L, 3, 3) float64, mm^2
        Measurement covariance (a float is an isotropic variance).
    probability : float
        Gate probability.

    Returns
    -------
    GateResult
    """
    y = np.asarray(measured, dtype=np.float64)
    if y.ndim != 2 or y.shape[1] != 3:
        raise EstimationError(f"measured must have shape (L, 3), got {y.shape}")
    L = y.shape[0]
    y = as_float_array(y, "measured", (L, 3))
    mu = as_float_array(predicted, "predicted", (L, 3))
    threshold = chi2_threshold(probability, 3)
    S = _innovation_covs(predicted_covs, measurement_cov, L)
    d2, spd = mahalanobis_sq(np.ascontiguousarray(S), np.ascontiguousarray(y - mu))
    if not spd:  # (LAPACK decides at the margin; it raises the error that says what is wrong)
        chol = _cholesky(S)
        z = np.linalg.solve(chol, (y - mu)[..., None])[..., 0]
        d2 = np.einsum("li,li->l", z, z)
    return GateResult(d2 <= threshold, d2, threshold)


def mahalanobis_distance_matrix(
    points: ArrayLike,
    predicted: ArrayLike,
    predicted_covs: ArrayLike,
    measurement_cov: ArrayLike,
) -> FloatArray:
    """Squared Mahalanobis distances of every point to every landmark.

    Parameters
    ----------
    points : (M, 3) float64, mm, world frame
        Candidate measurements (not yet assigned).
    predicted : (L, 3) float64, mm, world frame
        Predicted landmark positions.
    predicted_covs : (L, 3, 3) float64, mm^2
        Covariances of the predicted positions.
    measurement_cov : float or (3, 3) or (L, 3, 3) float64, mm^2
        Measurement covariance.

    Returns
    -------
    (M, L) float64
        ``d2[i, j]`` of point i to landmark j; compare with :func:`chi2_threshold`.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise EstimationError(f"points must have shape (M, 3), got {pts.shape}")
    pts = as_float_array(pts, "points", (pts.shape[0], 3))
    mu = np.asarray(predicted, dtype=np.float64)
    if mu.ndim != 2 or mu.shape[1] != 3:
        raise EstimationError(f"predicted must have shape (L, 3), got {mu.shape}")
    L = mu.shape[0]
    mu = as_float_array(mu, "predicted", (L, 3))
    chol = _cholesky(_innovation_covs(predicted_covs, measurement_cov, L))
    diff = pts[None, :, :] - mu[:, None, :]  # (L, M, 3)
    z = np.linalg.solve(chol, np.swapaxes(diff, 1, 2))  # (L, 3, M)
    return np.einsum("lim,lim->ml", z, z)
