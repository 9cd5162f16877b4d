"""A Kalman filter whose transition may change between steps, and whose state may be turned.

The latent load's oscillators turn at a rate that is tracked while the filter runs
(:mod:`core.estimation.quasi_periodic`), so the transition ``A_k`` changes from step to step.
This filter is :class:`~core.estimation.kalman.KalmanFilter` (same steps, landmarks,
reduction, snapshots) with two additions:

- :meth:`VaryingKalmanFilter.set_transition`: the next predictions use a new ``A`` (in the
  filter's own coordinates, where the change is cheap to form). The covariance is propagated
  with the new ``A`` (the time-varying Riccati recursion); the stored steady-state gains
  belong to the old ``A`` and are dropped. The caller decides how often: a rate that moved by
  less than a tolerance can keep the old ``A``, and with it the stored gains.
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

    def set_transition(self, A_internal: ArrayLike) -> None:
        """Use the transition ``A_internal`` (k, k), in the filter's own coordinates (the
        reduced ones where it runs on a reduction), from the next :meth:`predict` on."""
        A_new = as_float_array(A_internal, "A_internal", (self.n, self.n))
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
