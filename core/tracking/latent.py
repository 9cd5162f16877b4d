"""The filter's system driven by a latent load instead of a measured pressure.

Where no pressure is measured, the load is a state (:mod:`core.estimation.quasi_periodic`):
the oscillator bank ``s`` (heartbeat harmonics, optionally respiration) is appended to the
filter's state and the pressure input becomes its read-out ``p = mean + c^T s``.

**The augmentation** (:func:`augment_state_space`). With the tracker's convention
``x_k = A x_{k-1} + B u_k`` and the load of step ``k`` held over the step (``hold="mean"``:
``u_k = (p_{k-1} + p_k) / 2``, :func:`core.tracking.system.step_inputs`; ``"end"``: ``u_k =
p_k``) and ``s_k = A_s s_{k-1} + w_k``::

    [x]     [A   b c^T M] [x]       [b mean]   [b c^T N]
    [s]_k = [0   A_s    ] [s]_k-1 + [0     ] + [I      ] w_k

with ``M = (I + A_s) / 2, N = I / 2`` (mean) or ``M = A_s, N = I`` (end), ``b`` the
pressure's column of B. The constant ``mean`` stays a known input (the pressure column, fed
the load's mean); the other inputs of B (the carrier's affine innovations) are kept; the
load's innovations ``w`` are new inputs. So one Kalman filter estimates the motion and the
load together, and the k-step prediction is the filter's own (its transition holds the
load's forecast).

**The carrier's pressure-driven part.** With a measured pressure the session computes it as a
known offset from the lagged pressure responses (``pressure_rows @ lag_outputs``). Without
one, those responses are driven by the estimated load, so they become states too: their
transition ``Ad`` and input ``Bd`` join the model's (:func:`augment_system`), and a
landmark's rows get ``pressure_rows(x) @ Cd`` on them. What stays a known offset is the
constant ``-reference_pressure`` of ``lag_outputs`` (:meth:`LatentSystem.known_lag_outputs`),
so ``landmarks.offsets(latent.known_lag_outputs())`` is the session's offset, unchanged.

**Respiration** moves the whole patch (not the pressure): its states enter a landmark's rows
through the carrier's affine modes, ``affine_basis(x) @ G_r`` with gains ``G_r`` (12, 2H_r)
fitted on the window (:func:`~core.tracking.latent_fit.fit_mode_gains`); without them
respiration is not read out.

**The rate changes A each step.** Only two small blocks depend on the rates: ``A_s`` and the
coupling ``b c^T M`` (in the reduced coordinates ``W^T b c^T M``, a rank-one block).
:meth:`LatentSystem.reduced_transition` rebuilds the reduced transition from them in
microseconds, and :class:`~core.estimation.varying.VaryingKalmanFilter` propagates the
covariance with it (the time-varying Riccati recursion: the reduced model is small, ~40
states). :class:`LatentLoadTracker` re-sets the mean's transition when a rate moved by more
than ``min_relative_change`` (default 2e-4, a phase error of 0.01 rad per 10 beats), and the
covariance's only when it moved by more than :data:`COVARIANCE_RATE_CHANGE` (3 %) from the
rate the covariance runs at: the gains hardly change with the rate, and each change of the
covariance's transition drops the stored steady-state gains (the rate moves by 2e-4 on two
frames in three: the full recursion ran on nearly every frame). The latent filter's
steady-state tolerance is :data:`LATENT_CONVERGENCE_TOL`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.errors import EstimationError, TrackingError
from core.estimation import ReducedModel
from core.estimation.kalman import FilterConfig
from core.estimation.quasi_periodic import QuasiPeriodicLoad, RateTracker
from core.estimation.varying import VaryingKalmanFilter
from core.model.carrier import PressureResponses, affine_basis
from core.model.state_space import HeartModel
from core.tracking.system import TrackingSystem

__all__ = [
    "COVARIANCE_RATE_CHANGE",
    "LATENT_CONVERGENCE_TOL",
    "LatentLoadTracker",
    "LatentStateSpace",
    "LatentSystem",
    "augment_state_space",
    "augment_system",
]

FloatArray = NDArray[np.float64]

COVARIANCE_RATE_CHANGE = 3e-2
"""A rate change (relative) below which the filter's covariance keeps its transition (and
its stored gains); the mean always follows the rate (see :class:`LatentLoadTracker`)."""
LATENT_CONVERGENCE_TOL = 1e-6
"""The latent filter's steady-state tolerance (relative change of the covariance per frame;
the pressure-driven filter's is 1e-10): its oscillators are undamped, so its covariance
converges slowly, by 1e-8 to 3e-9 a frame, and would never reach 1e-10 between two changes."""


def _coupling(load: QuasiPeriodicLoad, rates_hz: ArrayLike | None, hold: str
              ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``A_s``, the row ``c^T M`` and the row ``c^T N`` of the augmentation."""
    if hold not in ("mean", "end"):
        raise EstimationError(f"hold must be 'mean' or 'end', got {hold!r}")
    As = load.transition(rates_hz)
    c = load.readout()
    if hold == "end":
        return As, c @ As, c
    return As, 0.5 * (c + c @ As), 0.5 * c


def augment_state_space(A: ArrayLike, B: ArrayLike, load: QuasiPeriodicLoad, *,
                        pressure_column: int = 0, rates_hz: ArrayLike | None = None,
                        hold: str = "mean") -> tuple[FloatArray, FloatArray]:
    """The state space with the pressure input replaced by the latent load's read-out.

    Parameters
    ----------
    A : (n, n) float64
    B : (n, p) float64
        Column ``pressure_column`` is the pressure's (per kPa).
    load : QuasiPeriodicLoad
    rates_hz : (C,) float64, optional
        The rates of the load's transition (default nominal).
    hold : {"mean", "end"}
        How the load is held over a step (see the module docstring).

    Returns
    -------
    A_aug : (n + ns, n + ns)
    B_aug : (n + ns, p + ns)
        Inputs: the original ones (the pressure column now takes the load's constant mean),
        then the load's innovations ``w`` (covariance ``load.noise_cov()``).
    """
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    B = B[:, None] if B.ndim == 1 else B
    n, p = B.shape
    if A.shape != (n, n):
        raise EstimationError(f"A must be ({n}, {n}) for B of shape {B.shape}, got {A.shape}")
    if not 0 <= pressure_column < p:
        raise EstimationError(f"pressure_column {pressure_column} is not a column of B")
    ns = load.n_states
    As, cM, cN = _coupling(load, rates_hz, hold)
    b = B[:, pressure_column]
    A_aug = np.zeros((n + ns, n + ns))
    A_aug[:n, :n] = A
    A_aug[:n, n:] = np.outer(b, cM)
    A_aug[n:, n:] = As
    B_aug = np.zeros((n + ns, p + ns))
    B_aug[:n, :p] = B
    B_aug[:n, p:] = np.outer(b, cN)
    B_aug[n:, p:] = np.eye(ns)
    return A_aug, B_aug


@dataclass(frozen=True, eq=False)
class LatentStateSpace:
    """A plain state space ``(A, B)`` augmented by a latent load (:func:`augment_state_space`),
    for systems other than the session's (a per-point predictor, tests).

    Attributes
    ----------
    A, B : the augmented matrices at the load's nominal rates
    load : QuasiPeriodicLoad
    hold : str
    n_base : int
        States before the load's.
    """

    A: FloatArray
    B: FloatArray
    load: QuasiPeriodicLoad
    hold: str
    n_base: int

    @classmethod
    def build(cls, A: ArrayLike, B: ArrayLike, load: QuasiPeriodicLoad, *,
              hold: str = "mean") -> LatentStateSpace:
        A_aug, B_aug = augment_state_space(A, B, load, hold=hold)
        return cls(A_aug, B_aug, load, hold, int(np.asarray(A).shape[0]))

    @property
    def n_states(self) -> int:
        return int(self.A.shape[0])

    @property
    def load_slice(self) -> slice:
        return slice(self.n_base, self.n_states)

    load_slice_internal = load_slice

    def transition(self, rates_hz: ArrayLike | None = None) -> FloatArray:
        A = self.A.copy()
        As, cM, _ = _coupling(self.load, rates_hz, self.hold)
        A[:self.n_base, self.n_base:] = np.outer(self.B[:self.n_base, 0], cM)
        A[self.n_base:, self.n_base:] = As
        return A

    reduced_transition = transition

    def inputs(self) -> FloatArray:
        """(p,) the constant input: the load's mean on the pressure column (column 0)."""
        u = np.zeros(self.B.shape[1])
        u[0] = self.load.mean_kpa
        return u

    def process_cov(self, base_cov: ArrayLike) -> FloatArray:
        """(p, p): the base inputs' covariance (p0, p0), then the load's innovations."""
        c0 = np.atleast_2d(np.asarray(base_cov, np.float64))
        p0 = c0.shape[0]
        out = np.zeros((self.B.shape[1],) * 2)
        out[:p0, :p0] = c0
        out[p0:, p0:] = self.load.noise_cov()
        return out


@dataclass(frozen=True, eq=False)
class LatentSystem:
    """A :class:`~core.tracking.system.TrackingSystem` driven by a latent load.

    State ``[xi; z; r; s]``: the model's, the carrier's affine modes, the carrier's pressure
    responses (``r``, empty without a carrier) and the load's oscillators. Inputs
    ``[mean, affine innovations..., load innovations...]``. Made by :func:`augment_system`.

    Attributes
    ----------
    system : TrackingSystem
        The pressure-driven system it extends.
    load : QuasiPeriodicLoad
    hold : str
    A, B : full transition (at the load's nominal rates) and input matrix
    reduction : ReducedModel or None
        The system's reduction, extended by identity blocks for ``r`` and ``s``.
    respiration_gains : (12, 2 H_r) float64 or None
        Affine modes (mm) per respiration state.
    """

    system: TrackingSystem
    load: QuasiPeriodicLoad
    hold: str
    A: FloatArray
    B: FloatArray
    reduction: ReducedModel | None
    respiration_gains: FloatArray | None

    @property
    def n_base(self) -> int:
        return self.system.n_states

    @property
    def model(self) -> HeartModel:
        """The physical model (its geometry: where a landmark may join)."""
        return self.system.model

    @property
    def model_error_mm2(self) -> FloatArray:
        """(3, 3) mm^2: the residual no state explains (the pressure-driven system's)."""
        return self.system.model_error_mm2

    def pressure_rows(self, points_mm: ArrayLike) -> FloatArray:
        """(L, 3, K): the carrier's pressure-driven displacement per lag response (the
        known offsets use them with :meth:`known_lag_outputs`)."""
        return self.system.pressure_rows(np.atleast_2d(np.asarray(points_mm, np.float64)))

    @property
    def n_lags(self) -> int:
        c = self.system.carrier
        return 0 if c is None else int(c.responses.Ad.shape[0])

    @property
    def n_states(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.B.shape[1])

    @property
    def load_slice(self) -> slice:
        """The load's states, in full coordinates."""
        return slice(self.n_states - self.load.n_states, self.n_states)

    @property
    def load_slice_internal(self) -> slice:
        """The load's states in the filter's own coordinates (reduced where reduced)."""
        k = self.n_states if self.reduction is None else self.reduction.k
        return slice(k - self.load.n_states, k)

    def rows(self, points_mm: ArrayLike, *, tolerance_mm: float = 2.0) -> FloatArray:
        """(3L, n) rows of H for landmarks at reference positions (L, 3), mm."""
        pts = np.atleast_2d(np.asarray(points_mm, np.float64))
        L = pts.shape[0]
        H = np.zeros((3 * L, self.n_states))
        H[:, :self.n_base] = self.system.rows(pts, tolerance_mm=tolerance_mm)
        carrier = self.system.carrier
        if carrier is not None:
            prow = carrier.pressure_rows(pts)  # (L, 3, K)
            H[:, self.n_base:self.n_base + self.n_lags] = (prow @ carrier.responses.Cd
                                                            ).reshape(3 * L, -1)
            if self.respiration_gains is not None and self.load.respiration is not None:
                sl = self.load.component_slice(1)
                start = self.load_slice.start
                aff = affine_basis(pts, carrier.centre_mm, carrier.scale_mm).reshape(-1, 12)
                H[:, start + sl.start:start + sl.stop] = aff @ self.respiration_gains
        return H

    def known_lag_outputs(self) -> FloatArray:
        """(K,) kPa: the part of the carrier's ``lag_outputs`` that stays a known offset."""
        carrier = self.system.carrier
        if carrier is None:
            return np.zeros(0)
        return np.full(carrier.n_lags, -carrier.reference_pressure_kpa)

    def inputs(self) -> FloatArray:
        """(p,) the (constant) input vector: the load's mean on the pressure column."""
        u = np.zeros(self.n_inputs)
        u[0] = self.load.mean_kpa
        return u

    def process_cov(self, pressure_noise_kpa2: float,
                    affine_noise_mm2: float | ArrayLike) -> FloatArray:
        """(p, p): the system's input covariance (the pressure's entry: load noise the
        oscillators miss, usually 0), then the load's innovations."""
        base = self.system.process_cov(pressure_noise_kpa2, affine_noise_mm2)
        p0 = base.shape[0]
        out = np.zeros((self.n_inputs, self.n_inputs))
        out[:p0, :p0] = base
        out[p0:, p0:] = self.load.noise_cov()
        return out

    def displacement_mask(self) -> NDArray[np.bool_]:
        mask = np.zeros(self.n_states, bool)
        mask[:self.n_base] = self.system.displacement_mask()
        return mask

    def initial_state(self, load_states: ArrayLike) -> FloatArray:
        """(n,) the static state under the load's present value, with the given oscillators."""
        s = np.asarray(load_states, np.float64)
        p0 = float(self.load.mean_kpa + self.load.readout() @ s)
        x = np.zeros(self.n_states)
        x[:self.n_base] = self.system.initial_state(p0)
        if self.n_lags:
            x[self.n_base:self.n_base + self.n_lags] = self.system.initial_lags(p0)
        x[self.load_slice] = s
        return x

    def transition(self, rates_hz: ArrayLike | None = None) -> FloatArray:
        """(n, n) full transition at the given rates."""
        A = self.A.copy()
        As, cM, _ = _coupling(self.load, rates_hz, self.hold)
        ls = self.load_slice
        b = self._pressure_column_full()
        A[:ls.start, ls] = np.outer(b, cM)
        A[ls, ls] = As
        return A

    def _pressure_column_full(self) -> FloatArray:
        ls = self.load_slice
        return self.B[:ls.start, 0]

    def reduced_transition(self, rates_hz: ArrayLike | None = None) -> FloatArray:
        """The transition at the given rates in the filter's own coordinates: only the
        rate-dependent blocks are rebuilt."""
        if self.reduction is None:
            return self.transition(rates_hz)
        A = self.reduction.A.copy()
        As, cM, _ = _coupling(self.load, rates_hz, self.hold)
        ls = self.load_slice_internal
        b_r = self.reduction.B[:ls.start, 0]
        A[:ls.start, ls] = np.outer(b_r, cM)
        A[ls, ls] = As
        return A

    def make_filter(self, x0: ArrayLike, P0: ArrayLike, measurement_cov_mm2: ArrayLike, *,
                    pressure_noise_kpa2: float = 0.0,
                    affine_noise_mm2: float | ArrayLike = 0.0,
                    state_noise_mm2: float = 0.0) -> VaryingKalmanFilter:
        """A filter on this system (no landmarks yet: add them with :meth:`rows`)."""
        return VaryingKalmanFilter(
            self.A, self.B, self.process_cov(pressure_noise_kpa2, affine_noise_mm2),
            measurement_cov_mm2, x0, P0, state_noise_mask=self.displacement_mask(),
            state_noise_mm2=state_noise_mm2, reduction=self.reduction,
            config=FilterConfig(convergence_tol=LATENT_CONVERGENCE_TOL))


def augment_system(system: TrackingSystem, load: QuasiPeriodicLoad, *, hold: str = "mean",
                   respiration_gains: ArrayLike | None = None) -> LatentSystem:
    """The :class:`LatentSystem` of a pressure-driven system and a latent load.

    Parameters
    ----------
    system : TrackingSystem
        Built (and identified) with the pseudo-load in place of the pressure.
    load : QuasiPeriodicLoad
    hold : {"mean", "end"}
        The session's ``pressure_hold``.
    respiration_gains : (12, 2 H_r) float64, optional
        Affine modes (mm) per respiration state
        (:func:`~core.tracking.latent_fit.fit_mode_gains`); needs a carrier.
    """
    n0, p0 = system.B.shape
    carrier = system.carrier
    if carrier is None:
        A_base, B_base = system.A, system.B
        m = 0
    else:
        resp: PressureResponses = carrier.responses
        m = resp.Ad.shape[0]
        A_base = np.zeros((n0 + m, n0 + m))
        A_base[:n0, :n0] = system.A
        A_base[n0:, n0:] = resp.Ad
        B_base = np.zeros((n0 + m, p0))
        B_base[:n0] = system.B
        B_base[n0:, 0] = resp.Bd
    A, B = augment_state_space(A_base, B_base, load, hold=hold)
    G = None
    if respiration_gains is not None:
        if carrier is None or load.respiration is None:
            raise TrackingError("respiration gains need a carrier motion and a respiration "
                                "component in the load")
        G = np.asarray(respiration_gains, np.float64).reshape(12, load.respiration.n_states)
    red = None
    if system.reduction is not None:
        r = system.reduction
        ns = load.n_states
        k = r.k
        V = np.zeros((A.shape[0], k + m + ns))
        W = np.zeros_like(V)
        V[:n0, :k], W[:n0, :k] = r.V, r.W
        V[n0:, k:] = np.eye(m + ns)
        W[n0:, k:] = np.eye(m + ns)
        # W^T A V by blocks (A's model block is large; the rest is small)
        Ar = np.zeros((k + m + ns, k + m + ns))
        Ar[:k, :k] = r.A
        Ar[:k, k:] = r.W.T @ A[:n0, n0:]
        Ar[k:, k:] = A[n0:, n0:]
        Br = np.zeros((k + m + ns, B.shape[1]))
        Br[:k] = r.W.T @ B[:n0]
        Br[k:] = B[n0:]
        red = ReducedModel(V=V, W=W, A=Ar, B=Br, singular_values=r.singular_values,
                           relative_error=r.relative_error, method=r.method + "+latent")
    return LatentSystem(system, load, hold, A, B, red, G)


class LatentLoadTracker:
    """The per-frame part of the latent load outside the filter: the rates, and the ECG.

    After each frame's measurement update, :meth:`after_update` reads the load's prior and
    posterior states from the filter, updates the rates (:class:`RateTracker`) and, when
    one moved by more than ``min_relative_change``, gives the filter the transition at the
    new rates. Where an ECG gives the beat phase, :meth:`lock_rate` fixes the heart rate
    and :meth:`align_phase` turns the heartbeat's phasors to the ECG's phase.

    Parameters
    ----------
    latent : LatentSystem or LatentStateSpace
    rates_hz : (C,) float64, optional
        Starting rates (e.g. the identification's at the window's end).
    gain : float
        The rate tracker's gain.
    """

    def __init__(self, latent: LatentSystem | LatentStateSpace,
                 rates_hz: ArrayLike | None = None, *, gain: float = 0.04,
                 min_relative_change: float = 2e-4,
                 covariance_relative_change: float = COVARIANCE_RATE_CHANGE) -> None:
        self.latent = latent
        self.rates = RateTracker(latent.load, gain=gain)
        if rates_hz is not None:
            self.rates.rates_hz = np.asarray(rates_hz, np.float64).copy()
        self.min_relative_change = float(min_relative_change)
        self.covariance_relative_change = float(covariance_relative_change)
        self._applied = np.full_like(self.rates.rates_hz, np.nan)
        self._applied_cov = np.full_like(self.rates.rates_hz, np.nan)

    @property
    def rates_hz(self) -> FloatArray:
        return self.rates.rates_hz.copy()

    def apply(self, kf: VaryingKalmanFilter, *, force: bool = False) -> bool:
        """Give the filter the transition at the current rates if they moved enough: the
        mean's beyond ``min_relative_change``, the covariance's (and with it the stored
        gains) only beyond ``covariance_relative_change``."""
        r = self.rates.rates_hz
        if not force and np.all(np.abs(r - self._applied) <= self.min_relative_change * r):
            return False
        cov = force or not np.all(np.abs(r - self._applied_cov)
                                  <= self.covariance_relative_change * r)
        kf.set_transition(self.latent.reduced_transition(r), covariance=bool(cov))
        self._applied = r.copy()
        if cov:
            self._applied_cov = r.copy()
        return True

    def after_update(self, kf: VaryingKalmanFilter) -> FloatArray:
        """Update the rates from the frame just filtered; returns them (Hz)."""
        ls = self.latent.load_slice_internal
        self.rates.update(kf.x_prior_internal[ls], kf.x_internal[ls])
        self.apply(kf)
        return self.rates_hz

    def lock_rate(self, rate_hz: float) -> None:
        """The heart rate from outside (an ECG's RR interval): not tracked any more."""
        self.rates.lock(0, rate_hz)

    def align_phase(self, kf: VaryingKalmanFilter, phase_rad: float, *,
                    weight: float = 1.0) -> float:
        """Turn the heartbeat's phasors so that the fundamental's phase moves ``weight`` of
        the way to ``phase_rad`` (harmonic h turns h times as far); returns the turn, rad."""
        ls = self.latent.load_slice_internal
        load = self.latent.load
        z1 = load.phasors(kf.x_internal[ls], 0)[0]
        delta = float(weight * np.angle(np.exp(1j * (phase_rad - np.angle(z1)))))
        T = np.eye(kf.n)
        sl = load.component_slice(0)
        for h in range(1, load.cardiac.n_harmonics + 1):
            i = ls.start + sl.start + 2 * (h - 1)
            c, s = np.cos(h * delta), np.sin(h * delta)
            T[i:i + 2, i:i + 2] = [[c, -s], [s, c]]
        kf.transform(T)
        return delta
