"""Pure Kalman steps: time update and measurement update (Joseph form, Cholesky solves).

See :mod:`core.estimation.kalman` for the equations and the choices made; these functions
are re-exported there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import get_lapack_funcs

from core.errors import EstimationError
from core.estimation._checks import FloatArray, as_covariance, as_float_array

LOG_2PI = float(np.log(2.0 * np.pi))
# raw LAPACK (Cholesky factor, Cholesky solve, triangular solve): the checked scipy wrappers
# cost more than the arithmetic at these sizes
_potrf, _potrs, _trtrs, _getrf, _getrs = get_lapack_funcs(
    ("potrf", "potrs", "trtrs", "getrf", "getrs"), dtype=np.float64
)


# --------------------------------------------------------------------------------------------
# Pure steps
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class UpdateResult:
    """The outcome of one measurement update, kept for diagnostics.

    Attributes
    ----------
    x : (n,) float64
        Posterior state mean.
    P : (n, n) float64
        Posterior state covariance.
    innovation : (m,) float64
        Measurement residual ``y - H x_prior`` (mm).
    S : (m, m) float64
        Innovation covariance ``H P_prior H^T + R`` (mm^2).
    gain : (n, m) float64
        Kalman gain K.
    log_likelihood : float
        ``log N(innovation; 0, S)``.
    nis : float
        Normalized innovation squared ``innovation^T S^-1 innovation`` (chi-square, m dof).
    """

    x: FloatArray
    P: FloatArray
    innovation: FloatArray
    S: FloatArray
    gain: FloatArray
    log_likelihood: float
    nis: float


def predict_core(
    x: FloatArray, P: FloatArray, A: FloatArray, Bu: FloatArray | None, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    # x⁻ = A x + B u
    x_prior = A @ x if Bu is None else A @ x + Bu
    return x_prior, predict_cov_core(P, A, Q)


def predict_cov_core(P: FloatArray, A: FloatArray, Q: FloatArray) -> FloatArray:
    """The covariance's time update alone (a mean predicted with another transition)."""
    # P⁻ = A P Aᵀ + Q
    P_prior = (A @ P) @ A.T
    P_prior += Q
    return 0.5 * (P_prior + P_prior.T)


def update_core(
    x: FloatArray, P: FloatArray, y: FloatArray, H: FloatArray, R: FloatArray
) -> UpdateResult:
    PHt = P @ H.T
    # S = H P Hᵀ + R
    S = H @ PHt + R
    S = 0.5 * (S + S.T)
    L, info = _potrf(S, lower=1, clean=1)
    if info != 0:
        raise EstimationError(
            "innovation covariance S = H P H^T + R is not positive definite; check that the "
            "measurement covariance R is positive definite"
        )
    # K = P Hᵀ S⁻¹  (Cholesky solve S Kᵀ = H P, no inverse)
    Kt, _ = _potrs(L, PHt.T, lower=1)
    K = Kt.T
    # r = y - H x⁻
    r = y - H @ x
    # x⁺ = x⁻ + K r
    x_post = x + K @ r
    # P⁺ = (I - K H) P (I - K H)ᵀ + K R Kᵀ, expanded (exact for any K)
    G = K @ PHt.T
    P_post = P - G - G.T + (K @ S) @ K.T
    P_post = 0.5 * (P_post + P_post.T)
    z, _ = _trtrs(L, r, lower=1)
    nis = float(z @ z)
    log_det = 2.0 * float(np.sum(np.log(np.diagonal(L))))
    log_likelihood = -0.5 * (nis + log_det + r.size * LOG_2PI)
    return UpdateResult(x_post, P_post, r, S, K, log_likelihood, nis)


def update_core_information(
    x: FloatArray,
    P: FloatArray,
    y: FloatArray,
    H: FloatArray,
    R: FloatArray,
    R_block_inv: FloatArray,
    log_det_R: float,
) -> tuple[UpdateResult, FloatArray, FloatArray]:
    """The same update, solved in state space: for many more measurements than states.

    R must be block diagonal with identical 3x3 blocks (inverse ``R_block_inv``). With
    ``W = R⁻¹ H``, ``M = Hᵀ W`` and ``F = I + P M`` (push-through identities, no inverse of P):
    ``K = F⁻¹ P Wᵀ``, ``S⁻¹ = R⁻¹ - W F⁻¹ P Wᵀ`` and ``det S = det R det F``. Everything but
    S itself (kept for diagnostics) costs O(m n^2 + n^3) instead of O(m^2 n + m^3).
    Returns the result, W and ``Z = F⁻¹ P``.
    """
    n, m = x.size, y.size
    # W = R⁻¹ H, block by block
    W = np.einsum("ij,bjn->bin", R_block_inv, H.reshape(m // 3, 3, n)).reshape(m, n)
    M = H.T @ W
    M = 0.5 * (M + M.T)
    # r = y - H x⁻
    r = y - H @ x
    b = W.T @ r
    # F = I + P M ;  Z = F⁻¹ P  (LU; F has eigenvalues >= 1)
    F = P @ M
    F[np.diag_indices(n)] += 1.0
    lu, piv, info = _getrf(F)
    if info != 0:
        raise EstimationError("I + P H^T R^-1 H is singular; check the covariances")
    Z, _ = _getrs(lu, piv, P)
    # K = P Hᵀ S⁻¹ = Z Wᵀ ;  x⁺ = x⁻ + K r = x⁻ + Z b
    K = Z @ W.T
    x_post = x + Z @ b
    # P⁺ in Joseph form, expanded: P - K H P - (K H P)ᵀ + K S Kᵀ, with K H = Z M and
    # K S Kᵀ = Z M F Zᵀ (from S = H P Hᵀ + R and Hᵀ R⁻¹ H = M)
    ZM = Z @ M
    G = ZM @ P
    P_post = P - G - G.T + (ZM @ F) @ Z.T
    P_post = 0.5 * (P_post + P_post.T)
    # S (diagnostics) ; NIS = rᵀ R⁻¹ r - bᵀ Z b ; log det S = log det R + log det F
    S = H @ (P @ H.T) + R
    S = 0.5 * (S + S.T)
    r3 = r.reshape(-1, 3)
    nis = float(np.einsum("bi,ij,bj->", r3, R_block_inv, r3) - b @ (Z @ b))
    log_det = log_det_R + float(np.sum(np.log(np.abs(np.diagonal(lu)))))
    log_likelihood = -0.5 * (nis + log_det + m * LOG_2PI)
    return UpdateResult(x_post, P_post, r, S, K, log_likelihood, nis), W, Z


def predict(
    x: ArrayLike,
    P: ArrayLike,
    A: ArrayLike,
    B: ArrayLike | None = None,
    u: ArrayLike | float | None = None,
    Q: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Time update: ``x⁻ = A x + B u``, ``P⁻ = A P Aᵀ + Q``.

    Parameters
    ----------
    x : (n,) float64
        State mean.
    P : (n, n) float64
        State covariance.
    A : (n, n) float64
        Transition matrix.
    B : (n, p) or (n,) float64, optional
        Input matrix (a 1-D B is one input).
    u : (p,) float64 or float, optional
        Known input (e.g. pressure, kPa).
    Q : (n, n) float64, optional
        Process-noise covariance of the state, e.g. ``B Cw Bᵀ``; zero when omitted.

    Returns
    -------
    x_prior : (n,) float64
    P_prior : (n, n) float64
    """
    x_arr = np.asarray(x, dtype=np.float64)
    if x_arr.ndim != 1:
        raise EstimationError(f"x must be a 1-D state vector, got shape {x_arr.shape}")
    n = x_arr.size
    P_arr = as_float_array(P, "P", (n, n))
    A_arr = as_float_array(A, "A", (n, n))
    Bu: FloatArray | None = None
    if B is not None and u is not None:
        B_arr = as_input_matrix(B, n)
        u_arr = as_input(u, B_arr.shape[1])
        Bu = B_arr @ u_arr
    Q_arr = np.zeros((n, n)) if Q is None else as_float_array(Q, "Q", (n, n))
    return predict_core(x_arr, P_arr, A_arr, Bu, Q_arr)


def update(x: ArrayLike, P: ArrayLike, y: ArrayLike, H: ArrayLike, R: ArrayLike) -> UpdateResult:
    """Measurement update in Joseph form.

    Parameters
    ----------
    x : (n,) float64
        Prior state mean.
    P : (n, n) float64
        Prior state covariance.
    y : (m,) float64
        Measurement (mm).
    H : (m, n) float64
        Measurement matrix.
    R : (m, m) float64
        Measurement-noise covariance (mm^2), positive definite.

    Returns
    -------
    UpdateResult
        Posterior, innovation, S, gain, log-likelihood and NIS.
    """
    x_arr = np.asarray(x, dtype=np.float64)
    if x_arr.ndim != 1:
        raise EstimationError(f"x must be a 1-D state vector, got shape {x_arr.shape}")
    n = x_arr.size
    y_arr = np.asarray(y, dtype=np.float64)
    if y_arr.ndim != 1:
        raise EstimationError(f"y must be a 1-D measurement vector, got shape {y_arr.shape}")
    m = y_arr.size
    y_arr = as_float_array(y_arr, "y", (m,))
    P_arr = as_float_array(P, "P", (n, n))
    H_arr = as_float_array(H, "H", (m, n))
    R_arr = as_covariance(R, "R", m)
    return update_core(x_arr, P_arr, y_arr, H_arr, R_arr)


def as_input_matrix(B: ArrayLike, n: int) -> FloatArray:
    B_arr = np.asarray(B, dtype=np.float64)
    if B_arr.ndim == 1:
        B_arr = B_arr[:, None]
    return as_float_array(B_arr, "B", (n, None))


def as_input(u: ArrayLike | float, p: int) -> FloatArray:
    if p == 1 and isinstance(u, float | int) and np.isfinite(u):
        return np.array([u], dtype=np.float64)
    u_arr = np.asarray(u, dtype=np.float64).reshape(-1)
    if u_arr.size != p:
        raise EstimationError(f"u must have {p} entries (one per input), got {u_arr.size}")
    if not np.all(np.isfinite(u_arr)):
        raise EstimationError("u contains NaN or infinite values")
    return u_arr
