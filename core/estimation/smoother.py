"""Rauch-Tung-Striebel smoother over a stored filter run (offline analysis).

Backward recursion, for k = N-2 .. 0 (``x⁻_{k+1}``, ``P⁻_{k+1}``: the filter's prediction of
frame k+1; ``x⁺_k``, ``P⁺_k``: its estimate of frame k):

    C_k  = P⁺_k Aᵀ (P⁻_{k+1})⁻¹                       (Cholesky solve, no inverse)
    xs_k = x⁺_k + C_k (xs_{k+1} - x⁻_{k+1})
    Ps_k = P⁺_k + C_k (Ps_{k+1} - P⁻_{k+1}) C_kᵀ

It needs the state covariances of the run (``run_filter(..., store_covariances=True)``).
A singular predicted covariance (directions that the input never excites; a reduced filter's
lifted covariances) is handled by a least-squares (pseudo-inverse) solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import cho_factor, cho_solve

from core.errors import EstimationError
from core.estimation._checks import FloatArray, as_float_array
from core.estimation.runs import FilterRun


@dataclass(frozen=True)
class SmootherResult:
    """Smoothed means and covariances.

    Attributes
    ----------
    x : (N, n) float64
        Smoothed state means.
    P : (N, n, n) float64
        Smoothed state covariances.
    gains : (N - 1, n, n) float64
        Smoother gains C_k.
    """

    x: FloatArray
    P: FloatArray
    gains: FloatArray


def rts_smooth(run: FilterRun, A: ArrayLike) -> SmootherResult:
    """Smooth a stored filter run.

    Parameters
    ----------
    run : FilterRun
        A run with stored covariances.
    A : (n, n) float64
        The transition matrix the filter used (full coordinates).

    Returns
    -------
    SmootherResult
    """
    if run.P_prior is None or run.P_post is None:
        raise EstimationError("the run has no covariances: use run_filter(store_covariances=True)")
    N, n = run.x_post.shape
    A_arr = as_float_array(A, "A", (n, n))
    xs = np.empty((N, n))
    Ps = np.empty((N, n, n))
    gains = np.empty((max(N - 1, 0), n, n))
    xs[-1] = run.x_post[-1]
    Ps[-1] = run.P_post[-1]
    for k in range(N - 2, -1, -1):
        # C = P⁺ Aᵀ (P⁻)⁻¹  ->  Cᵀ = (P⁻)⁻¹ A P⁺
        C = _solve_psd(run.P_prior[k + 1], A_arr @ run.P_post[k]).T
        # xs_k = x⁺_k + C (xs_{k+1} - x⁻_{k+1})
        xs[k] = run.x_post[k] + C @ (xs[k + 1] - run.x_prior[k + 1])
        # Ps_k = P⁺_k + C (Ps_{k+1} - P⁻_{k+1}) Cᵀ
        Pk = run.P_post[k] + C @ (Ps[k + 1] - run.P_prior[k + 1]) @ C.T
        Ps[k] = 0.5 * (Pk + Pk.T)
        gains[k] = C
    return SmootherResult(xs, Ps, gains)


def _solve_psd(P: FloatArray, rhs: FloatArray) -> FloatArray:
    """``P⁻¹ rhs`` by Cholesky; a numerically singular P (directions the input never
    excites, whose covariance has decayed to zero) falls back to least squares, which gives
    the pseudo-inverse solution: those directions then carry no smoother correction."""
    try:
        factor = cho_factor(P, lower=True)
        diag = np.abs(np.diag(factor[0]))
        if diag.min() ** 2 > 1e-12 * diag.max() ** 2:
            return cho_solve(factor, rhs)
    except np.linalg.LinAlgError:
        pass
    scale = float(np.max(np.abs(P)))
    if not np.isfinite(scale) or scale == 0.0:
        raise EstimationError("a predicted covariance of the run is zero or not finite")
    return np.asarray(np.linalg.lstsq(P, rhs, rcond=1e-12)[0], dtype=np.float64)
