"""Carrier motion: the rigid motion of the patch with the heart it belongs to (beyond the paper).

The paper models the intervention area as an elastic body loaded by the pressure on its inner
wall and held by an elastic foundation on its sides. A real patch is a small part of a whole
heart that also moves as a body with every beat: the ventricle rocks, twists and shifts
(and with respiration, the whole heart drifts). An isotropic elastic cap under a uniform
pressure cannot produce such motion, so during an occlusion the pure patch model would
predict it wrong. The carrier adds it as a kinematic layer: every material point ``x`` moves
with a rigid motion of the patch about its centre ``x_c``,

    u_carrier(x, t) = T(t) + M(t) (x - x_c) / ell,        [T; vec M] = G s(t) + z(t),

an affine displacement field about the patch centre ``x_c`` (a translation and a
displacement gradient, which holds the rotations, the stretches and the shears; ``ell`` makes
all twelve modes millimetres at the patch's radius). ``s(t)`` holds ``K`` first-order lagged
responses of the measured pressure (time constants ``tau_i``: ``s_i' = (p - s_i) / tau_i``),
and ``G`` (12, K) maps them to the affine modes: a linear combination of lags of different
time constants (with signs of its own) also makes the overshoot of an underdamped response.
The lagged responses use the exact discretization of the first-order lag with the pressure
held over a step, in the tracker's convention ``s_k = a s_{k-1} + (1 - a) p_k``,
``a = exp(-dt / tau)``. The lagged pressures are known from the measured pressure alone, so
the tracker computes this part directly (a known, moving offset of each landmark) instead of
estimating it: a filter that could adjust them would trade them against the measurement
noise, and the large gains of nearly collinear lags would amplify that.

The pressure-driven part may also use the eighteen quadratic modes (``degree=2``, the
default with enough landmarks), which bend and bulge the patch. The second part, ``z(t)``
(12 states, the affine modes), is the affine motion that the pressure does not explain:
respiratory drift, beat-to-beat changes, the part of the deformation the elastic model
misses. It has no cause the tracker can measure, so it is a first-order autoregressive
process ``z_k = phi z_{k-1} + w_k`` (12 states): measured, the filter follows it; occluded,
its prediction decays to zero with ``phi``, so the physical model (and the pressure-driven
carrier) carry the prediction.

The carrier is identified from the residual of the physical model over the initialization
window: ``K`` responses are chosen by forward selection from a grid of first-order lags and
second-order (possibly underdamped) responses; for each choice the gains ``G`` and a
constant per landmark follow by linear least squares. The remaining residual, projected on
the affine modes frame by frame, gives ``phi`` (its lag-one autocorrelation) and the
variance of ``w`` (its one-step innovations); what is left outside the affine modes is the
model's representation error (a covariance the filter adds to the measurement noise). The
carrier's state (the twelve affine modes) is appended to the model's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from core.errors import ModelError

#: Candidate responses of the pressure: ("lag", tau_s) first-order lags and
#: ("oscillator", frequency_hz, damping_ratio) second-order responses, all of unit gain.
DEFAULT_RESPONSES: tuple[tuple[float | str, ...], ...] = (
    *(("lag", tau) for tau in (0.005, 0.015, 0.03, 0.05, 0.08, 0.12, 0.2)),
    *(("oscillator", f, z) for f in (2.0, 3.0, 5.0, 7.0, 10.0) for z in (0.3, 0.5, 0.8)),
)


def response_system(spec: tuple[float | str, ...], dt_s: float
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Discrete unit-gain response ``z_k = Ad z_{k-1} + Bd p_k``, ``r_k = Cd z_k``.

    First-order lag: the exact step of ``tau r' = p - r``. Second-order response
    ``r'' + 2 zeta w r' + w^2 r = w^2 p``: its zero-order-hold discretization, with the
    pressure of the step's end (the tracker's convention for every input).
    """
    from scipy.signal import cont2discrete

    if spec[0] == "lag":
        a = float(np.exp(-dt_s / float(spec[1])))
        return np.array([[a]]), np.array([1.0 - a]), np.array([1.0])
    if spec[0] == "oscillator":
        w = 2.0 * np.pi * float(spec[1])
        zeta = float(spec[2])
        Ac = np.array([[0.0, 1.0], [-w * w, -2.0 * zeta * w]])
        Bc = np.array([[0.0], [w * w]])
        Ad, Bd, *_ = cont2discrete((Ac, Bc, np.array([[1.0, 0.0]]), np.zeros((1, 1))), dt_s,
                                   method="zoh")
        return np.asarray(Ad), np.asarray(Bd)[:, 0], np.array([1.0, 0.0])
    raise ModelError(f"unknown pressure response {spec!r}")


@dataclass(frozen=True, eq=False)
class PressureResponses:
    """Several unit-gain responses of the pressure, stacked (block-diagonal)."""

    specs: tuple[tuple[float | str, ...], ...]
    Ad: NDArray[np.float64]
    Bd: NDArray[np.float64]
    Cd: NDArray[np.float64]  # (K, m)

    @classmethod
    def build(cls, specs: tuple[tuple[float | str, ...], ...], dt_s: float
              ) -> PressureResponses:
        parts = [response_system(sp, dt_s) for sp in specs]
        m = sum(a.shape[0] for a, _, _ in parts)
        Ad, Bd, Cd = np.zeros((m, m)), np.zeros(m), np.zeros((len(parts), m))
        i = 0
        for k, (a, b, c) in enumerate(parts):
            n = a.shape[0]
            Ad[i:i + n, i:i + n], Bd[i:i + n], Cd[k, i:i + n] = a, b, c
            i += n
        return cls(tuple(specs), Ad, Bd, Cd)

    def equilibrium(self, pressure_kpa: float) -> NDArray[np.float64]:
        """(m,) state at rest under a constant pressure."""
        m = self.Ad.shape[0]
        return np.linalg.solve(np.eye(m) - self.Ad, self.Bd * float(pressure_kpa))

    def step(self, z: NDArray[np.float64], pressure_kpa: float) -> NDArray[np.float64]:
        return self.Ad @ z + self.Bd * float(pressure_kpa)

    def simulate(self, pressure_kpa: NDArray[np.float64]) -> NDArray[np.float64]:
        """(T, K) responses to a pressure series (T,), starting at rest with p[0]."""
        p = np.asarray(pressure_kpa, np.float64).reshape(-1)
        z = self.equilibrium(p[0])
        out = np.empty((p.size, self.Cd.shape[0]))
        out[0] = self.Cd @ z
        for k in range(1, p.size):
            z = self.Ad @ z + self.Bd * p[k]
            out[k] = self.Cd @ z
        return out


def mode_basis(points_mm: NDArray[np.float64], centre_mm: NDArray[np.float64],
               scale_mm: float, degree: int = 1) -> NDArray[np.float64]:
    """Displacement of points under unit polynomial modes: (L, 3, M).

    Degree 1: the twelve affine modes (:func:`affine_basis`); degree 2 adds the eighteen
    quadratic ones (each displacement component times ``r_i r_j / ell^2``), M = 30: a field
    that also bends and bulges the patch.
    """
    aff = affine_basis(points_mm, centre_mm, scale_mm)
    if degree == 1:
        return aff
    if degree != 2:
        raise ModelError(f"degree must be 1 or 2, got {degree}")
    r = (np.asarray(points_mm, np.float64).reshape(-1, 3) - centre_mm) / scale_mm
    q = np.stack([r[:, 0] ** 2, r[:, 1] ** 2, r[:, 2] ** 2, r[:, 0] * r[:, 1],
                  r[:, 0] * r[:, 2], r[:, 1] * r[:, 2]], axis=1)
    quad = np.zeros((r.shape[0], 3, 18))
    for i in range(3):
        quad[:, i, 6 * i:6 * i + 6] = q
    return np.concatenate([aff, quad], axis=2)


def affine_basis(points_mm: NDArray[np.float64], centre_mm: NDArray[np.float64],
                 scale_mm: float) -> NDArray[np.float64]:
    """Displacement of points under unit affine modes: (L, 3, 12).

    Columns 0-2: translations (1 mm); 3-11: the displacement gradient ``M`` (row-major),
    scaled so that a unit mode moves a point at ``scale_mm`` from the centre by 1 mm.
    """
    r = (np.asarray(points_mm, np.float64).reshape(-1, 3) - centre_mm) / scale_mm
    L = r.shape[0]
    out = np.zeros((L, 3, 12))
    out[:, :, :3] = np.eye(3)
    for i in range(3):
        out[:, i, 3 + 3 * i:6 + 3 * i] = r
    return out


@dataclass(frozen=True, eq=False)
class CarrierMotion:
    """An identified carrier motion (see the module docstring).

    Attributes
    ----------
    centre_mm : (3,) float64, mm, world: centre of the rotations
    responses : PressureResponses: the K pressure responses chosen
    gains : (M, K) float64: modes (mm/kPa) per response
    reference_pressure_kpa : float, kPa: the responses are taken relative to this pressure
        (the window's mean), so the carrier's displacement is the motion about the mean
        state, small and smooth in space (the constant part belongs to the rest positions)
    degree : int: modes of the pressure-driven part: 1 (M = 12 affine modes) or 2 (M = 30,
        with the quadratic ones); the autoregressive part is always affine
    dt_s : float, s: the frame period
    scale_mm : float, mm: the distance ``ell`` of the affine modes
    affine_decay : float: ``phi`` of the affine modes per frame
    affine_noise_mm2 : float: variance of one affine mode's innovation per frame, mm^2
    model_error_mm2 : (3, 3) float64, mm^2: covariance of the residual outside all modes
    rms_before_mm, rms_after_mm : float: residual RMS (per coordinate) without and with the
        pressure-driven part
    """

    centre_mm: NDArray[np.float64]
    responses: PressureResponses
    gains: NDArray[np.float64]
    dt_s: float
    scale_mm: float = 20.0
    affine_decay: float = 0.9
    affine_noise_mm2: float = 1e-4
    model_error_mm2: NDArray[np.float64] = field(default_factory=lambda: np.eye(3) * 1e-4)
    degree: int = 1
    reference_pressure_kpa: float = 0.0
    rms_before_mm: float = float("nan")
    rms_after_mm: float = float("nan")

    @property
    def n_lags(self) -> int:
        """Number of pressure responses K."""
        return int(self.responses.Cd.shape[0])

    @property
    def n_states(self) -> int:
        """The twelve autoregressive affine modes (the pressure responses are not states)."""
        return 12

    def basis(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(L, 3, M) displacement of points per pressure-driven mode."""
        return mode_basis(points_mm, self.centre_mm, self.scale_mm, self.degree)

    def transition(self) -> NDArray[np.float64]:
        """(12, 12): ``phi I`` of the affine modes."""
        return np.eye(self.n_states) * self.affine_decay

    def noise_matrix(self) -> NDArray[np.float64]:
        """(12, 12): how the affine innovations (mm) enter."""
        return np.eye(self.n_states)

    def rows(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(3L, 12): displacement of points per affine state, rows interleaved per point."""
        return affine_basis(points_mm, self.centre_mm, self.scale_mm).reshape(-1, 12)

    def pressure_rows(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(L, 3, K): displacement of points per lagged pressure (mm per kPa)."""
        return self.basis(points_mm) @ self.gains

    def initial_lags(self, pressure_kpa: float) -> NDArray[np.float64]:
        """State of the pressure responses at rest under a constant pressure."""
        return self.responses.equilibrium(pressure_kpa)

    def step_lags(self, lags_state: NDArray[np.float64], pressure_kpa: float
                  ) -> NDArray[np.float64]:
        """The pressure responses' state one frame on."""
        return self.responses.step(lags_state, pressure_kpa)

    def lag_outputs(self, lags_state: NDArray[np.float64]) -> NDArray[np.float64]:
        """(K,) the responses (kPa) of a state, relative to the reference pressure."""
        return self.responses.Cd @ lags_state - self.reference_pressure_kpa

    def displacement(self, points_mm: NDArray[np.float64],
                     pressure_kpa: NDArray[np.float64]) -> NDArray[np.float64]:
        """(T, L, 3) mm: the pressure-driven displacement of points over a pressure series."""
        s = self.responses.simulate(pressure_kpa) - self.reference_pressure_kpa
        return np.einsum("lcm,mk,tk->tlc", self.basis(points_mm), self.gains, s)


def fit_carrier(residual_mm: NDArray[np.float64], pressure_kpa: NDArray[np.float64],
                points_mm: NDArray[np.float64], dt_s: float, *, n_responses: int = 4,
                degree: int = 2,
                candidates: tuple[tuple[float | str, ...], ...] = DEFAULT_RESPONSES
                ) -> CarrierMotion:
    """Identify the carrier from the residual of the physical model.

    Parameters
    ----------
    residual_mm : (T, L, 3) float64, mm
        Measured positions minus the physical model's positions (NaN where missed).
    pressure_kpa : (T,) float64, kPa
        The measured pressure over the same frames.
    points_mm : (L, 3) float64, mm, world
        The landmarks' reference positions.
    dt_s : float
        Frame period, s.
    n_responses : int
        How many pressure responses (1 to 4), chosen by forward selection from
        ``candidates``: each step adds the response that lowers the least-squares residual
        most.

    Returns
    -------
    CarrierMotion
        A constant per landmark is removed (it belongs to the rest positions, not to the
        motion).

    Raises
    ------
    ModelError
        Too few frames or landmarks for the gains.
    """
    R = np.asarray(residual_mm, np.float64)
    T, L, _ = R.shape
    K = n_responses
    if not 1 <= K <= 4:
        raise ModelError(f"n_responses must lie in 1..4, got {K}")
    M = 12 if degree == 1 else 30
    if L < M // 3 + 2 and degree == 2:
        degree, M = 1, 12  # too few landmarks for the quadratic modes
    if T * L < 4 * M * K or T < 2 * K + 4 or L < 6:
        raise ModelError(f"carrier: {T} frames of {L} landmarks are too few to identify "
                         f"{M * K} gains")
    centre = np.nanmean(points_mm, axis=0)
    scale = float(np.sqrt(np.nanmean(np.sum((points_mm - centre) ** 2, axis=1))))
    scale = max(scale, 1.0)
    basis = mode_basis(points_mm, centre, scale, degree)  # (L, 3, M)
    ok = np.isfinite(R).all(axis=2)  # (T, L)
    cnt = np.maximum(ok.sum(axis=0), 1)

    def centred(x: NDArray[np.float64]) -> NDArray[np.float64]:
        xc = np.where(ok[..., None], x, 0.0)
        return xc - (xc.sum(axis=0) / cnt[:, None])[None] * ok[..., None]

    Rc = centred(R)
    y = Rc[ok].reshape(-1)
    rms_before = float(np.sqrt(np.mean(y**2))) if y.size else float("nan")
    signals = {sp: PressureResponses.build((sp,), dt_s).simulate(pressure_kpa)[:, 0]
               for sp in candidates}
    chosen: list[tuple[float | str, ...]] = []
    best: tuple[float, NDArray[np.float64]] | None = None
    for _ in range(K):
        step_best: tuple[float, tuple[float | str, ...], NDArray[np.float64]] | None = None
        for sp, sig in signals.items():
            if sp in chosen:
                continue
            S = np.stack([signals[c] for c in chosen] + [sig], axis=1)  # (T, k)
            sc = centred(np.broadcast_to(S[:, None, None, :], (T, L, 3, S.shape[1]))
                         .reshape(T, L, -1)).reshape(T, L, 3, -1)
            D = np.einsum("lcm,tlck->tlcmk", basis, sc)[ok].reshape(-1, M * S.shape[1])
            g, *_ = np.linalg.lstsq(D, y, rcond=None)
            err = float(np.mean((D @ g - y) ** 2))
            if step_best is None or err < step_best[0]:
                step_best = (err, sp, g)
        assert step_best is not None
        chosen.append(step_best[1])
        best = (step_best[0], step_best[2])
    assert best is not None
    G = best[1].reshape(M, K)
    responses = PressureResponses.build(tuple(chosen), dt_s)
    # what the pressure does not explain: affine modes frame by frame, then AR(1) statistics
    s = responses.simulate(pressure_kpa)
    fitted = centred(np.einsum("lcm,mk,tk->tlc", basis, G, s))
    rest = np.where(ok[..., None], Rc - fitted, np.nan)  # (T, L, 3)
    aff = affine_basis(points_mm, centre, scale)
    z = np.full((T, 12), np.nan)
    outside = []
    for t in range(T):
        m = ok[t]
        if m.sum() < 6:
            continue
        Am = aff[m].reshape(-1, 12)
        zt, *_ = np.linalg.lstsq(Am, rest[t, m].reshape(-1), rcond=None)
        z[t] = zt
        outside.append(rest[t, m] - (Am @ zt).reshape(-1, 3))
    good = np.isfinite(z).all(axis=1)
    pairs = good[1:] & good[:-1]
    if pairs.sum() >= 5:
        z0, z1 = z[:-1][pairs], z[1:][pairs]
        phi = float(np.clip(np.sum(z0 * z1) / max(np.sum(z0 * z0), 1e-30), 0.0, 0.98))
        q_aff = float(np.mean((z1 - phi * z0) ** 2))
    else:
        phi, q_aff = 0.9, 1e-4
    if outside:
        o = np.concatenate(outside)
        me = np.cov(o.T) if o.shape[0] > 3 else np.eye(3) * 1e-4
    else:
        me = np.eye(3) * 1e-4
    return CarrierMotion(centre, responses, G, float(dt_s), scale, phi, max(q_aff, 1e-8),
                         0.5 * (me + me.T), degree,
                         float(np.nanmean(np.asarray(pressure_kpa, np.float64))),
                         rms_before, float(np.sqrt(best[0])))
