"""A Kalman filter whose transition may change between steps, and whose state may be turned.

The latent load's oscillators turn at a rate that is tracked while the filter runs
(:mod:`core.estimation.quasi_periodic`), so the transition ``A_k`` changes from step to step.
This filter is :class:`~core.estimation.kalman.KalmanFilter` (same steps, landmarks,
reduction, snapshots) with two additions:

- :meth:`VaryingKalmanFilter.set_transition`: the next predictions use a new ``A`` (in the
  filter's own coordinates, where the change is cheap to form). The covariance is propagated
  with the new ``A`` (the time-varying Riccati recursion); the stored steady-state gains
  belong to the old ``A`` and are dropped. Or only the mean takes the new ``A``
  (``covariance=False``): the covariance goes on with its own, and the stored gains with it.
  The caller decides: a rate that moved a little moves the mean (the phase must follow it),
  not the covariance (its gains would not change noticeably, and re-converging costs the
  full recursion on every frame).
- :meth:`VaryingKalmanFilter.transform`: the state is mapped ``x <- T x``, ``P <- T P T^T``
  (an ECG that says where in the beat the heart is turns the oscillators' phases). The
  prior/posterior phase stays as it was.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from core.errors import EstimationError
from core.estimation._checks import as_float_array
from core.estimation.kalman import KalmanFilter

__all__ = ["VaryingKalmanFilter"]


class VaryingKalmanFilter(KalmanFilter):
    """:class:`~core.estimation.kalman.KalmanFilter` with a transition that may change.

    Construct it exactly as a ``KalmanFilter``; ``A`` there is the first transition.
    """

    @property
    def x_prior_internal(self) -> np.ndarray:
        """(k,) float64: the last prediction's mean in the filter's own coordinates."""
        return self._x_prior

    @property
    def mean_transition(self) -> np.ndarray:
        """(k, k) float64: the transition the mean is predicted with (``A`` is the
        covariance's; the two differ after a :meth:`set_transition` of the mean alone)."""
        return self._A_mean

    def set_transition(self, A_internal: ArrayLike, *, covariance: bool = True) -> None:
        """Use the transition ``A_internal`` (k, k), in the filter's own coordinates (the
        reduced ones where it runs on a reduction), from the next :meth:`predict` on.

        ``covariance=False`` moves only the mean's transition: the covariance goes on with
        the one it had (and the stored gains with it), for a change too small to matter to
        the covariance (a rate that moved a little)."""
        A_new = as_float_array(A_internal, "A_internal", (self.n, self.n))
        self._A_mean = A_new
        if not covariance:
            return
        self._A = A_new
        self.A = A_new
        self._gains.clear()
        self._gains.resume(None)

    def transform(self, T_internal: ArrayLike) -> None:
        """Map the current state: ``x <- T x``, ``P <- T P T^T`` (T (k, k), own coordinates)."""
        T = as_float_array(T_internal, "T_internal", (self.n, self.n))
        if not np.all(np.isfinite(T)):
            raise EstimationError("the state transform must be finite")
        self._x = T @ self._x
        P = T @ self._P @ T.T
        self._P = 0.5 * (P + P.T)
        if self._phase == "prior":
            self._x_prior, self._P_prior = self._x, self._P
        self._gains.resume(None)
