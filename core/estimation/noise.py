"""Identification of the noise covariances from data.

- Measurement noise: the sample covariance of given residual vectors (e.g. triangulated
  positions of markers that are known to be still, minus their mean; or measurements minus a
  smoothed estimate). Unbiased (divides by M - 1 when the mean is removed).
- Process noise: one scalar variance s (kPa^2) of the input noise, ``Cw = s * Cw_shape``,
  found by running the filter over the data for each candidate s:

  * ``"likelihood"``: maximize the innovation log-likelihood
    ``sum_k log N(r_k; 0, S_k)`` over ``log10 s`` (a grid over the bounds, then a bounded
    scalar search between the neighbours of the best grid point);
  * ``"nis"``: make the mean normalized innovation squared per measured coordinate equal to 1
    (its expected value for a consistent filter): a root in ``log10 s`` by Brent's method.

  The first ``burn_in`` frames (the filter's transient from its initial covariance) are
  left out of both objectives. The measurement covariance must be known (first step).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import brentq, minimize_scalar

from core.errors import EstimationError, IdentificationError
from core.estimation._checks import FloatArray
from core.estimation.kalman import KalmanFilter
from core.estimation.runs import run_filter


@dataclass(frozen=True)
class MeasurementNoiseEstimate:
    """Measurement-noise covariance from residuals.

    Attributes
    ----------
    cov : (d, d) float64, mm^2
        Sample covariance.
    variance : float, mm^2
        Isotropic variance: the mean of the diagonal.
    mean : (d,) float64, mm
        Mean residual (zero when not removed): a bias to look at.
    n_samples : int
        Residual vectors used.
    """

    cov: FloatArray
    variance: float
    mean: FloatArray
    n_samples: int


def measurement_noise_from_residuals(
    residuals: ArrayLike, *, remove_mean: bool = True
) -> MeasurementNoiseEstimate:
    """Estimate the measurement-noise covariance from residual vectors.

    Parameters
    ----------
    residuals : (M, d) or (..., d) float64, mm
        Residual vectors (all leading axes are pooled); rows with NaN are ignored.
    remove_mean : bool
        Subtract the mean residual first (divide by M - 1), else divide by M.
    """
    r = np.asarray(residuals, dtype=np.float64)
    if r.ndim < 2:
        raise EstimationError(f"residuals must have shape (M, d), got {r.shape}")
    r = r.reshape(-1, r.shape[-1])
    r = r[np.all(np.isfinite(r), axis=1)]
    M, d = r.shape
    if M < d + 1:
        raise IdentificationError(
            f"{M} residual vectors are too few to estimate a {d}x{d} covariance"
        )
    mean = r.mean(axis=0) if remove_mean else np.zeros(d)
    centered = r - mean
    cov = centered.T @ centered / (M - 1 if remove_mean else M)
    return MeasurementNoiseEstimate(cov, float(np.trace(cov)) / d, mean, M)


@dataclass(frozen=True)
class ProcessNoiseEstimate:
    """Process-noise variance identified from the innovations.

    Attributes
    ----------
    variance : float
        The estimate s (kPa^2 for a pressure input).
    method : str
        ``"likelihood"`` or ``"nis"``.
    log10_grid : (G,) float64
        The grid of ``log10 s`` searched first.
    objective : (G,) float64
        Total log-likelihood (likelihood) or mean NIS per coordinate (nis) on the grid.
    nis_ratio : float
        Mean NIS per measured coordinate at the estimate (1 for a consistent filter).
    """

    variance: float
    method: str
    log10_grid: FloatArray
    objective: FloatArray
    nis_ratio: float


def identify_process_noise(
    filter_factory: Callable[[float], KalmanFilter],
    inputs: ArrayLike,
    measurements: ArrayLike,
    visible: ArrayLike | None = None,
    *,
    method: Literal["likelihood", "nis"] = "likelihood",
    log10_bounds: tuple[float, float] = (-6.0, 4.0),
    grid_points: int = 21,
    burn_in: int = 20,
) -> ProcessNoiseEstimate:
    """Identify the process-noise variance by running the filter over the data.

    Parameters
    ----------
    filter_factory : callable float -> KalmanFilter
        Returns a fresh filter (prior phase, landmarks in the column order of
        ``measurements``) whose process-noise variance is the argument. Any other scalar
        noise parameter can be identified the same way (e.g. the state noise
        ``KalmanFilter(..., state_noise_mm2=q)`` for model mismatch): the factory decides.
    inputs : (N, p) or (N,) float64
        Known inputs (see :func:`core.estimation.runs.run_filter`).
    measurements : (N, L, 3) float64, mm
        Landmark measurements (NaN = not measured).
    visible : (N, L) bool, optional
        Measured landmarks per frame; default: the finite entries.
    method : {"likelihood", "nis"}
        Objective.
    log10_bounds : (float, float)
        Search range of ``log10 s``.
    grid_points : int
        Points of the first grid (>= 3).
    burn_in : int
        Frames left out of the objective.

    Returns
    -------
    ProcessNoiseEstimate
    """
    lo, hi = float(log10_bounds[0]), float(log10_bounds[1])
    if not lo < hi or grid_points < 3:
        raise EstimationError("log10_bounds must be increasing and grid_points >= 3")
    y = np.asarray(measurements, dtype=np.float64)
    if y.ndim != 3 or y.shape[0] <= burn_in + 1:
        raise IdentificationError(
            f"measurements of shape {y.shape}: need (N, L, 3) with N > burn_in + 1 = {burn_in + 1}"
        )

    def evaluate(log10_s: float) -> tuple[float, float]:
        run = run_filter(filter_factory(10.0**log10_s), inputs, y, visible)
        dof = run.dof[burn_in:].sum()
        if dof == 0:
            raise IdentificationError("no measurements after the burn-in frames")
        return float(run.log_likelihood[burn_in:].sum()), float(run.nis[burn_in:].sum() / dof)

    grid = np.linspace(lo, hi, grid_points)
    values = np.array([evaluate(g) for g in grid])
    if method == "likelihood":
        objective = values[:, 0]
        i = int(np.argmax(objective))
        if i in (0, grid_points - 1):
            raise IdentificationError(
                f"the innovation likelihood is largest at the edge of the search range "
                f"(log10 s = {grid[i]:g}); widen log10_bounds"
            )
        res = minimize_scalar(
            lambda g: -evaluate(g)[0],
            bounds=(grid[i - 1], grid[i + 1]),
            method="bounded",
            options={"xatol": 1e-3},
        )
        best = float(res.x) if -res.fun >= objective[i] else float(grid[i])
    elif method == "nis":
        objective = values[:, 1]
        excess = objective - 1.0
        crossings = np.nonzero(np.sign(excess[:-1]) != np.sign(excess[1:]))[0]
        if crossings.size == 0:
            raise IdentificationError(
                f"the mean NIS per coordinate stays {'above' if excess[0] > 0 else 'below'} 1 "
                "over the search range; widen log10_bounds or check the measurement covariance"
            )
        j = int(crossings[0])
        best = float(brentq(lambda g: evaluate(g)[1] - 1.0, grid[j], grid[j + 1], xtol=1e-4))
    else:
        raise EstimationError(f'method must be "likelihood" or "nis", got {method!r}')
    return ProcessNoiseEstimate(10.0**best, method, grid, objective, evaluate(best)[1])
