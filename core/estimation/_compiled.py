"""Compiled 3x3 kernels of the estimation room (numba): the tracking loop gates a few dozen
landmarks a frame, where numpy's stacked linear algebra costs far more per call than the
arithmetic."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def mahalanobis_sq(S: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, bool]:
    """Squared Mahalanobis lengths ``e^T S^-1 e`` of L 3-vectors e (L, 3) under symmetric
    covariances S (L, 3, 3) (their lower triangles are used), by Cholesky factorization;
    and False where some S is not positive definite."""
    L = e.shape[0]
    d2 = np.empty(L)
    for n in range(L):
        a = S[n, 0, 0]
        if not a > 0:
            return d2, False
        l00 = np.sqrt(a)
        l10, l20 = S[n, 1, 0] / l00, S[n, 2, 0] / l00
        a = S[n, 1, 1] - l10 * l10
        if not a > 0:
            return d2, False
        l11 = np.sqrt(a)
        l21 = (S[n, 2, 1] - l20 * l10) / l11
        a = S[n, 2, 2] - l20 * l20 - l21 * l21
        if not a > 0:
            return d2, False
        l22 = np.sqrt(a)
        z0 = e[n, 0] / l00
        z1 = (e[n, 1] - l10 * z0) / l11
        z2 = (e[n, 2] - l20 * z0 - l21 * z1) / l22
        d2[n] = z0 * z0 + z1 * z1 + z2 * z2
    return d2, True
