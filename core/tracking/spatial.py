"""What the model leaves unexplained is shared between neighbouring points: a point that is
not measured takes its share of its neighbours' innovations (beyond the paper).

On real motion the part of each point's movement that neither the model nor the load's
oscillators explain is far from independent between points: on the phantom's four points
(frames 0-599, after the oscillators' read-out) the z components correlate with 0.67-0.81
between every pair, and from frame to frame they hardly persist (lag-1 autocorrelation
-0.26 to -0.42). It is what a neighbour's measurement of the same instant tells about an
unseen point, the reason a same-time linear map from three points to the fourth predicts the
fourth with 0.055 mm where the periodic fit gives 0.116 mm.

The model error of the landmarks is therefore taken as one zero-mean Gaussian vector per
frame over all of them, ``d ~ N(0, C)`` with ``C`` (3L, 3L) their joint covariance over the
initialization window (:func:`fit_spatial_residual`), white in time (it does not persist,
so it adds nothing to a prediction ahead and the filter's state is left alone). On a frame
where some landmarks are measured (``o``) and others not (``u``), the measured ones'
innovations ``nu_o`` (measurement minus prediction) carry the unseen ones' share, the
conditional mean of a Gaussian::

    E[d_u | nu_o] = C_uo C_oo^-1 nu_o,    Cov[d_u | nu_o] = C_uu - C_uo C_oo^-1 C_ou

(:meth:`SpatialResidual.condition`), added to the unseen landmarks' estimates; their
covariance shrinks by ``C_uo C_oo^-1 C_ou`` where it stays positive definite, and is left
as it was (conservative) where it would not. ``C_oo`` holds the measurement noise too (the
window's residuals are measurements), so the innovations are weighted by how much of them
is noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["MIN_FRAMES_PER_COORDINATE", "SpatialResidual", "fit_spatial_residual"]

FloatArray = NDArray[np.float64]

MIN_FRAMES_PER_COORDINATE = 2
"""The joint covariance of L landmarks is fitted only on at least ``2 * 3L`` complete
frames. (On the phantom's default window, 45 frames for 12 coordinates, point 3 withheld on
frames 600-699: 0.117 mm with it, 0.167 mm without; shrinking the covariance towards its
diagonal by the share its sampling noise asks for gave 0.131 mm there, and 0.056 against
0.052 mm on the 600-frame window, so it is not shrunk.)"""


@dataclass(frozen=True, eq=False)
class SpatialResidual:
    """The landmarks' joint model-error covariance.

    Attributes
    ----------
    ids : (L,) int64: the landmark ids the covariance's blocks belong to, in its order
    cov_mm2 : (3L, 3L) float64, mm^2: landmark ``i``'s coordinates are rows ``3i..3i+2``
    """

    ids: np.ndarray
    cov_mm2: np.ndarray

    def correlation(self) -> FloatArray:
        """(3L, 3L) float64: the covariance as correlations."""
        s = np.sqrt(np.diag(self.cov_mm2))
        return self.cov_mm2 / np.outer(s, s)

    def condition(self, ids: ArrayLike, measured: ArrayLike, innovation_mm: ArrayLike
                  ) -> tuple[FloatArray, FloatArray]:
        """The unseen landmarks' share of the measured ones' innovations.

        Parameters
        ----------
        ids : (N,) int64: the landmarks of the frame (ids unknown to the fit take nothing
            and give nothing)
        measured : (N,) bool
        innovation_mm : (N, 3) float64, mm: measurement minus prediction (read where
            ``measured``)

        Returns
        -------
        delta_mm : (N, 3) float64, mm: to add to each estimate (zero where measured, and
            everywhere when nothing, or everything, is measured)
        cov_drop_mm2 : (N, 3, 3) float64, mm^2: how much each estimate's covariance shrinks
            (``C_uo C_oo^-1 C_ou``'s diagonal blocks; zero where measured)
        """
        ids = np.asarray(ids, np.int64)
        ok = np.asarray(measured, bool)
        nu = np.asarray(innovation_mm, np.float64)
        n = ids.size
        delta = np.zeros((n, 3))
        drop = np.zeros((n, 3, 3))
        col = {int(j): i for i, j in enumerate(self.ids)}
        pos = np.array([col.get(int(j), -1) for j in ids], np.int64)
        o = np.flatnonzero(ok & (pos >= 0))
        u = np.flatnonzero(~ok & (pos >= 0))
        if o.size == 0 or u.size == 0:
            return delta, drop
        ro = (3 * pos[o][:, None] + np.arange(3)).ravel()
        ru = (3 * pos[u][:, None] + np.arange(3)).ravel()
        C = self.cov_mm2
        # C_uo C_oo^-1 = (C_oo^-1 C_ou)^T (C_oo symmetric positive definite)
        gain = np.linalg.solve(C[np.ix_(ro, ro)], C[np.ix_(ro, ru)]).T
        delta[u] = (gain @ nu[o].ravel()).reshape(-1, 3)
        shrink = gain @ C[np.ix_(ro, ru)]
        for i, j in enumerate(u):
            drop[j] = shrink[3 * i:3 * i + 3, 3 * i:3 * i + 3]
        return delta, drop


def fit_spatial_residual(ids: ArrayLike, residual_mm: ArrayLike) -> SpatialResidual | None:
    """The joint covariance of the landmarks' residuals over a window.

    Parameters
    ----------
    ids : (L,) int64: the landmarks' ids
    residual_mm : (W, L, 3) float64, mm: what the model leaves unexplained of each landmark
        on each frame (NaN where not measured); only frames where every landmark is
        measured count

    Returns
    -------
    SpatialResidual, or None with fewer than one landmark pair or too few complete frames
    (:data:`MIN_FRAMES_PER_COORDINATE`), or a covariance that is not positive definite
    """
    r = np.asarray(residual_mm, np.float64)
    ids = np.asarray(ids, np.int64)
    if r.ndim != 3 or r.shape[2] != 3 or r.shape[1] != ids.size:
        raise ValueError(f"residual_mm must have shape (W, {ids.size}, 3), got {r.shape}")
    W, L, _ = r.shape
    flat = r.reshape(W, 3 * L)
    full = flat[np.all(np.isfinite(flat), axis=1)]
    if L < 2 or full.shape[0] < MIN_FRAMES_PER_COORDINATE * 3 * L:
        return None
    full = full - full.mean(axis=0)
    C = full.T @ full / (full.shape[0] - 1)
    C = 0.5 * (C + C.T)
    try:
        np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return None
    return SpatialResidual(ids.copy(), C)
