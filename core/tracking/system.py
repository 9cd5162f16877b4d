"""The state space the tracker's filter runs on: the physical model, optionally its carrier.

State ``[xi; z]``: the heart model's state ``xi`` (6n, velocities and displacements of the MLS
coefficients) and the carrier's state ``z`` (its twelve autoregressive affine modes, see
:mod:`core.model.carrier`; the carrier's pressure-driven part is a known offset the session
computes from the pressure). Inputs ``u = [p, 0, ..., 0]``: the measured pressure, and twelve
noise-only inputs that drive the affine modes (their variance is the affine innovation).
A landmark at reference position ``x`` has the rows ``[0 Phi(x) | C(x)]`` (eq. 4 extended
by the carrier's rows ``C``): still only H changes when it joins.

The filter runs on a reduction: the heart model is projected on the few states its pressure
response needs (:func:`core.estimation.reduce_system`, POD, lossless to a tolerance), the
carrier's states are kept as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.errors import EstimationError
from core.estimation import ReducedModel, reduce_system
from core.model.carrier import CarrierMotion
from core.model.state_space import HeartModel


@dataclass(frozen=True, eq=False)
class TrackingSystem:
    """Matrices of the filter's system (full coordinates) and its reduction.

    ``model_error_mm2`` (3, 3) is the covariance of the residual that no state explains
    (from the identification); the filter adds it to the measurement noise and the session
    to the covariances it reports for the true positions.
    """

    model: HeartModel
    carrier: CarrierMotion | None
    A: NDArray[np.float64]
    B: NDArray[np.float64]
    reduction: ReducedModel | None
    model_error_mm2: NDArray[np.float64]

    @property
    def n_states(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.B.shape[1])

    def rows(self, points_mm: NDArray[np.float64], *, tolerance_mm: float = 2.0
             ) -> NDArray[np.float64]:
        """(3L, n) rows of H for landmarks at reference positions ``points_mm`` (L, 3).

        Raises ModelError for a point farther than ``tolerance_mm`` outside the patch.
        """
        H = self.model.output_matrix(np.atleast_2d(points_mm), tolerance_mm=tolerance_mm)
        if self.carrier is None:
            return H
        return np.hstack([H, self.carrier.rows(np.atleast_2d(points_mm))])

    def initial_state(self, pressure_kpa: float) -> NDArray[np.float64]:
        x = self.model.static_state(float(pressure_kpa))
        if self.carrier is None:
            return x
        return np.concatenate([x, np.zeros(self.carrier.n_states)])

    def displacement_mask(self) -> NDArray[np.bool_]:
        """States that get the model-mismatch state noise: the heart's displacements."""
        n = self.model.n_states
        mask = np.zeros(self.n_states, bool)
        mask[n // 2:n] = True
        return mask

    def inputs(self, pressure_kpa: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """Input vector(s) for pressure(s): (p,) or (T, p)."""
        p = np.asarray(pressure_kpa, np.float64)
        if self.n_inputs == 1:
            return p[..., None]
        out = np.zeros(p.shape + (self.n_inputs,))
        out[..., 0] = p
        return out

    def process_cov(self, pressure_noise_kpa2: float,
                    affine_noise_mm2: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """(p, p) covariance of the inputs: pressure noise, then the affine innovations (one
        variance for all modes, or one per mode)."""
        c = np.zeros((self.n_inputs, self.n_inputs))
        c[0, 0] = pressure_noise_kpa2
        if self.n_inputs > 1:
            c[1:, 1:] = np.diag(np.broadcast_to(np.asarray(affine_noise_mm2, np.float64),
                                                (self.n_inputs - 1,)))
        return c

    def pressure_rows(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(L, 3, K): the carrier's known pressure-driven displacement per lagged pressure."""
        pts = np.atleast_2d(points_mm)
        if self.carrier is None:
            return np.zeros((pts.shape[0], 3, 0))
        return self.carrier.pressure_rows(pts)

    def initial_lags(self, pressure_kpa: float) -> NDArray[np.float64]:
        if self.carrier is None:
            return np.zeros(0)
        return self.carrier.initial_lags(pressure_kpa)

    def step_lags(self, lags_state: NDArray[np.float64], pressure_kpa: float
                  ) -> NDArray[np.float64]:
        if self.carrier is None:
            return lags_state
        return self.carrier.step_lags(lags_state, pressure_kpa)

    def lag_outputs(self, lags_state: NDArray[np.float64]) -> NDArray[np.float64]:
        """(K,) kPa: the carrier's pressure responses (empty without a carrier)."""
        if self.carrier is None:
            return np.zeros(0)
        return self.carrier.lag_outputs(lags_state)


def step_inputs(pressure_kpa: NDArray[np.float64], hold: str = "mean"
                ) -> NDArray[np.float64]:
    """The pressure each frame's step is driven by, (T,) kPa, from the measured series (T,).

    The model (implicit Euler, the paper's eq. 6) and the carrier's pressure responses are
    discretized with the load held over a step, ``x_k = A x_{k-1} + B u_k``. The paper takes
    ``u_k = p_k``, the pressure at the step's end (``hold="end"``). The pressure changes over
    the step, though; ``hold="mean"`` takes the mean of the step's two ends,
    ``u_k = (p_{k-1} + p_k) / 2`` (``u_0 = p_0``), the load's mean over the step where the
    pressure changes linearly between samples.

    With its parameters identified from the data, as the tracker's are, the implicit-Euler
    model then fits a wall that follows the pressure continuously about twice as well: for a
    second-order wall (the synthetic laboratory's kind) the fitted RMS error halves at 30 and
    at 90 frames/s, and the identified natural frequency comes out close to the wall's
    instead of 7-30 % low (``tests/tracking/test_step_inputs.py``). On the synthetic
    laboratory the one-step prediction error fell by a quarter (0.060 to 0.046 mm on the
    sample, 0.033 to 0.024 mm at 90 frames/s) and the occlusion-bridging error by a quarter
    to two fifths (0.061 to 0.046 mm, 0.065 to 0.037 mm).
    """
    if hold not in ("mean", "end"):
        raise ValueError(f"hold must be 'mean' or 'end', got {hold!r}")
    p = np.asarray(pressure_kpa, np.float64).reshape(-1)
    if hold == "end" or p.size < 2:
        return p.copy()
    u = p.copy()
    u[1:] = 0.5 * (p[:-1] + p[1:])
    return u


def build_system(model: HeartModel, carrier: CarrierMotion | None, *,
                 reduced_order: int | None,
                 model_error_mm2: NDArray[np.float64] | None = None) -> TrackingSystem:
    """Stack the model and the carrier, and reduce the model part."""
    n = model.n_states
    red = None
    if reduced_order is not None:
        try:
            red = reduce_system(model.A, model.B, tolerance=1e-6, max_states=reduced_order)
        except EstimationError:
            red = reduce_system(model.A, model.B, tolerance=1e-3, max_states=reduced_order)
    me = np.zeros((3, 3)) if model_error_mm2 is None else np.asarray(model_error_mm2, float)
    if carrier is None:
        return TrackingSystem(model, None, model.A, model.B, red, me)
    m = carrier.n_states
    A = np.zeros((n + m, n + m))
    A[:n, :n] = model.A
    A[n:, n:] = carrier.transition()
    B = np.zeros((n + m, 1 + m))
    B[:n, 0] = model.B[:, 0]
    B[n:, 1:] = carrier.noise_matrix()
    if red is None:
        return TrackingSystem(model, carrier, A, B, None, me)
    k = red.A.shape[0]
    V = np.zeros((n + m, k + m))
    V[:n, :k] = red.V
    V[n:, k:] = np.eye(m)
    W = np.zeros((n + m, k + m))
    W[:n, :k] = red.W
    W[n:, k:] = np.eye(m)
    Ar = W.T @ A @ V
    Br = W.T @ B
    aug = ReducedModel(V=V, W=W, A=Ar, B=Br, singular_values=red.singular_values,
                       relative_error=red.relative_error, method=red.method + "+carrier")
    return TrackingSystem(model, carrier, A, B, aug, me)
