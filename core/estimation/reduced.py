"""Model reduction of (A, B[, H]) by projection, for a faster Kalman filter.

A system driven by one scalar input (the pressure) with a small spectral radius moves in very
few directions: every state reachable from the input lies in the span of the controllability
Gramian ``Wc = sum_i A^i B B^T A^iT = Z Z^T`` with the impulse-response snapshots
``Z = [B, A B, A^2 B, ...]``, whose singular values fall by orders of magnitude per direction.
The projections are computed from Z (and its observability counterpart) directly, which keeps
directions down to 1e-15 of the largest (a Lyapunov-solved Gramian would stop at 1e-8).
Since the process noise enters through the input too (``Q = B Cw B^T``), the stochastic part
of the state lives in the same subspace. Two projections are offered:

- ``"pod"`` (default): an orthogonal projection on the dominant left singular vectors of Z.
  It does not depend on H, so it is valid for landmarks added later (any output ``H x`` is
  reproduced with an error of at most ``||H|| * ||x - V x_r||``).
- ``"balanced"``: square-root balanced truncation for the given outputs H (Hankel singular
  values from the snapshots of both Gramians), an oblique projection ``x_r = W^T x``,
  ``x ~ V x_r``, the best for those outputs; landmarks added later are not covered by its
  error statement.

Truncating by the eigenvalues of A is *not* offered: A is strongly non-normal with a
degenerate spectrum, and its slow eigenvectors say nothing about what the input excites.

The size k is chosen as the smallest for which the measured relative error of the impulse
response (Markov parameters ``A^i B`` for the POD, ``H A^i B`` for balanced) over
``horizon`` steps (at least until ``rho(A)^h < 1e-16``) is below ``tolerance``: the stated
tolerance is measured, not a bound. What the reduction does not keep: an initial state (or a
state noise ``q I``) outside the subspace. The former decays like ``rho(A)^k``; the latter is
projected (``W^T Q W``), which is why the reduced model is for an accurate model, and the
full one for model mismatch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from core.errors import EstimationError
from core.estimation._checks import FloatArray, as_float_array


@dataclass(frozen=True)
class ReducedModel:
    """A projection of (A, B) on k states.

    Attributes
    ----------
    V : (n, k) float64
        Lift: ``x ~ V x_r``.
    W : (n, k) float64
        Restriction: ``x_r = W^T x`` (``W^T V = I``; ``W = V`` for the POD).
    A : (k, k) float64
        Reduced transition ``W^T A V``.
    B : (k, p) float64
        Reduced input matrix ``W^T B``.
    singular_values : (r,) float64
        Singular values of the impulse-response snapshots (POD: square roots of the
        controllability Gramian's eigenvalues) or Hankel singular values (balanced).
    relative_error : float
        Measured relative impulse-response error of the kept size.
    method : {"pod", "balanced"}
        How the projection was made.
    """

    V: FloatArray
    W: FloatArray
    A: FloatArray
    B: FloatArray
    singular_values: FloatArray
    relative_error: float
    method: str

    @property
    def k(self) -> int:
        """Number of reduced states."""
        return self.V.shape[1]

    def reduce_rows(self, rows: ArrayLike) -> FloatArray:
        """(..., n) measurement rows -> (..., k) rows ``H V``."""
        return np.asarray(rows, dtype=np.float64) @ self.V

    def reduce_state(self, x: ArrayLike, P: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Full mean (n,) and covariance (n, n) -> reduced ``W^T x`` and ``W^T P W``."""
        x_r = self.W.T @ np.asarray(x, dtype=np.float64)
        P_r = self.W.T @ np.asarray(P, dtype=np.float64) @ self.W
        return x_r, 0.5 * (P_r + P_r.T)

    def lift_state(self, x_r: ArrayLike, P_r: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Reduced mean (k,) and covariance (k, k) -> full ``V x_r`` and ``V P_r V^T``."""
        x = self.V @ np.asarray(x_r, dtype=np.float64)
        return x, self.V @ np.asarray(P_r, dtype=np.float64) @ self.V.T


def _snapshots(A: FloatArray, B: FloatArray, horizon: int) -> FloatArray:
    """(n, horizon * p) square-root factor ``Z = [B, A B, ..., A^(h-1) B]`` of the Gramian.

    ``Z Z^T`` is the Gramian up to ``A^h`` terms (negligible for the horizon chosen). Working
    with Z (amplitudes) instead of the Gramian (energies) keeps directions down to 1e-15 of
    the largest rather than 1e-8.
    """
    cols = []
    X = B
    for _ in range(horizon):
        cols.append(X)
        X = A @ X
    return np.concatenate(cols, axis=1)


def _markov(A: FloatArray, B: FloatArray, C: FloatArray | None, horizon: int) -> FloatArray:
    out = []
    X = B
    for _ in range(horizon):
        out.append(X if C is None else C @ X)
        X = A @ X
    return np.stack(out)


def reduce_system(
    A: ArrayLike,
    B: ArrayLike,
    *,
    method: Literal["pod", "balanced"] = "pod",
    H: ArrayLike | None = None,
    tolerance: float = 1e-8,
    max_states: int | None = None,
    horizon: int = 100,
) -> ReducedModel:
    """Reduce (A, B) to the fewest states that reproduce its impulse response to ``tolerance``.

    Parameters
    ----------
    A : (n, n) float64
        Transition matrix (spectral radius < 1).
    B : (n, p) or (n,) float64
        Input matrix.
    method : {"pod", "balanced"}
        Orthogonal projection on the controllability Gramian, or balanced truncation for H.
    H : (m, n) float64, optional
        Outputs for ``"balanced"`` (required there), also the outputs the error is measured
        on for ``"balanced"``.
    tolerance : float
        Required relative impulse-response error (2-norm over ``horizon`` steps).
    max_states : int, optional
        Upper bound on k; an :class:`EstimationError` if the tolerance needs more.
    horizon : int
        Steps of the impulse response used to measure the error.

    Returns
    -------
    ReducedModel
    """
    A_arr = np.asarray(A, dtype=np.float64)
    if A_arr.ndim != 2 or A_arr.shape[0] != A_arr.shape[1]:
        raise EstimationError(f"A must be square, got shape {A_arr.shape}")
    n = A_arr.shape[0]
    A_arr = as_float_array(A_arr, "A", (n, n))
    B_arr = np.asarray(B, dtype=np.float64)
    B_arr = as_float_array(B_arr[:, None] if B_arr.ndim == 1 else B_arr, "B", (n, None))
    rho = float(np.max(np.abs(np.linalg.eigvals(A_arr))))
    if rho >= 1.0:
        raise EstimationError(f"A must be stable to reduce it (spectral radius {rho:.4g} >= 1)")
    if not tolerance > 0:
        raise EstimationError(f"tolerance must be > 0, got {tolerance}")
    # enough steps for A^h to vanish (relative 1e-16)
    needed = int(np.ceil(np.log(1e-16) / np.log(max(rho, 1e-16)))) if rho > 0 else 1
    horizon = max(horizon, min(needed, 5000))
    Zc = _snapshots(A_arr, B_arr, horizon)
    if method == "pod":
        C_out = None
        basis, values, _ = np.linalg.svd(Zc, full_matrices=False)
    elif method == "balanced":
        if H is None:
            raise EstimationError('method="balanced" needs the outputs H')
        C_out = as_float_array(H, "H", (None, n))
        Zo = _snapshots(A_arr.T, C_out.T, horizon)
        U, hsv, Yt = np.linalg.svd(Zo.T @ Zc, full_matrices=False)
        values = hsv
    else:
        raise EstimationError(f'method must be "pod" or "balanced", got {method!r}')
    reference = _markov(A_arr, B_arr, C_out, horizon)
    ref_norm = float(np.linalg.norm(reference))
    if ref_norm == 0.0:
        raise EstimationError("the input does not reach the outputs (zero impulse response)")
    k_max = min(n, max_states if max_states is not None else n)
    positive = int(np.sum(values > values[0] * 1e-15))
    best: ReducedModel | None = None
    for k in range(1, min(k_max, max(positive, 1)) + 1):
        if method == "pod":
            V = basis[:, :k]
            W = V
        else:
            s = np.sqrt(hsv[:k])
            V = Zc @ Yt[:k].T / s
            W = Zo @ U[:, :k] / s
        A_r = W.T @ A_arr @ V
        B_r = W.T @ B_arr
        approx = np.einsum("hkp,kn->hnp", _markov(A_r, B_r, None, horizon), V.T)
        if C_out is not None:
            approx = np.einsum("mn,hnp->hmp", C_out, approx)
        err = float(np.linalg.norm(approx - reference)) / ref_norm
        best = ReducedModel(V, W, A_r, B_r, values, err, method)
        if err <= tolerance:
            return best
    raise EstimationError(
        f"no reduction with at most {k_max} states meets the tolerance {tolerance:g} "
        f"(best relative error {best.relative_error if best else float('nan'):.3g}); "
        "raise max_states or the tolerance"
    )
