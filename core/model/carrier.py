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

The second part, ``z(t)`` (12 states, the same affine modes), is the affine motion that the
pressure does not explain: respiratory drift, beat-to-beat
changes, the part of the deformation the elastic model misses. It has no cause the tracker
can measure, so it is a first-order autoregressive process ``z_k = phi z_{k-1} + w_k`` (12
states): measured, the filter follows it; occluded, its prediction decays to zero with
``phi``, so the physical model (and the pressure-driven carrier) carry the prediction.

The carrier is identified from the residual of the physical model over the initialization
window: for every set of ``K`` time constants from a grid the gains ``G`` and a constant per
landmark follow by linear least squares; the set with the smallest residual wins. The
remaining residual, projected on the affine modes frame by frame, gives ``phi`` (its lag-one
autocorrelation) and the variance of ``w`` (its one-step innovations); what is left outside
the affine modes is the model's representation error (a covariance the filter adds to the
measurement noise). The carrier's state (the twelve affine modes) is appended to the
model's.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from core.errors import ModelError

#: Candidate time constants of the lagged pressure responses, s.
DEFAULT_LAGS_S: tuple[float, ...] = (0.005, 0.015, 0.03, 0.05, 0.08, 0.12, 0.2)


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


def lagged_pressure(pressure_kpa: NDArray[np.float64], lags_s: NDArray[np.float64],
                    dt_s: float) -> NDArray[np.float64]:
    """First-order lagged responses (T, K) of a pressure series (T,), starting at rest."""
    p = np.asarray(pressure_kpa, np.float64).reshape(-1)
    a = np.exp(-dt_s / np.asarray(lags_s, np.float64))
    s = np.empty((p.size, a.size))
    s[0] = p[0]
    for k in range(1, p.size):
        s[k] = a * s[k - 1] + (1.0 - a) * p[k]
    return s


@dataclass(frozen=True, eq=False)
class CarrierMotion:
    """An identified carrier motion (see the module docstring).

    Attributes
    ----------
    centre_mm : (3,) float64, mm, world: centre of the rotations
    lags_s : (K,) float64, s: time constants of the lagged pressures
    gains : (12, K) float64: affine modes (mm/kPa) per lagged pressure
    dt_s : float, s: the frame period
    scale_mm : float, mm: the distance ``ell`` of the affine modes
    affine_decay : float: ``phi`` of the affine modes per frame
    affine_noise_mm2 : float: variance of one affine mode's innovation per frame, mm^2
    model_error_mm2 : (3, 3) float64, mm^2: covariance of the residual outside all modes
    rms_before_mm, rms_after_mm : float: residual RMS (per coordinate) without and with the
        pressure-driven part
    """

    centre_mm: NDArray[np.float64]
    lags_s: NDArray[np.float64]
    gains: NDArray[np.float64]
    dt_s: float
    scale_mm: float = 20.0
    affine_decay: float = 0.9
    affine_noise_mm2: float = 1e-4
    model_error_mm2: NDArray[np.float64] = field(default_factory=lambda: np.eye(3) * 1e-4)
    rms_before_mm: float = float("nan")
    rms_after_mm: float = float("nan")

    @property
    def n_lags(self) -> int:
        return int(self.lags_s.size)

    @property
    def n_states(self) -> int:
        """The twelve autoregressive affine modes (the lagged pressures are not states)."""
        return 12

    @property
    def decay(self) -> NDArray[np.float64]:
        """(K,) ``a = exp(-dt / tau)`` of the lagged pressures."""
        return np.exp(-self.dt_s / self.lags_s)

    def transition(self) -> NDArray[np.float64]:
        """(12, 12): ``phi I`` of the affine modes."""
        return np.eye(12) * self.affine_decay

    def noise_matrix(self) -> NDArray[np.float64]:
        """(12, 12): how the affine innovations (mm) enter."""
        return np.eye(12)

    def rows(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(3L, 12): displacement of points per affine state, rows interleaved per point."""
        aff = affine_basis(points_mm, self.centre_mm, self.scale_mm)
        return aff.reshape(-1, 12)

    def pressure_rows(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(L, 3, K): displacement of points per lagged pressure (mm per kPa)."""
        return affine_basis(points_mm, self.centre_mm, self.scale_mm) @ self.gains

    def initial_lags(self, pressure_kpa: float) -> NDArray[np.float64]:
        """(K,) lagged pressures in equilibrium with a constant pressure, kPa."""
        return np.full(self.n_lags, float(pressure_kpa))

    def step_lags(self, lags_kpa: NDArray[np.float64], pressure_kpa: float
                  ) -> NDArray[np.float64]:
        """(K,) lagged pressures one frame on, kPa."""
        a = self.decay
        return a * lags_kpa + (1.0 - a) * float(pressure_kpa)

    def displacement(self, points_mm: NDArray[np.float64],
                     pressure_kpa: NDArray[np.float64]) -> NDArray[np.float64]:
        """(T, L, 3) mm: carrier displacement of points driven by a pressure series (T,)."""
        s = lagged_pressure(pressure_kpa, self.lags_s, self.dt_s)
        basis = affine_basis(points_mm, self.centre_mm, self.scale_mm)
        return np.einsum("lcm,mk,tk->tlc", basis, self.gains, s)


def fit_carrier(residual_mm: NDArray[np.float64], pressure_kpa: NDArray[np.float64],
                points_mm: NDArray[np.float64], dt_s: float, *, n_lags: int = 4,
                lags_s: tuple[float, ...] = DEFAULT_LAGS_S) -> CarrierMotion:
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
    n_lags : int
        How many lagged pressures (1 to 4).

    Returns
    -------
    CarrierMotion
        With the gains of the best pair of lags; a constant per landmark is removed (it
        belongs to the rest positions, not to the motion).

    Raises
    ------
    ModelError
        Too few frames or landmarks for the gains.
    """
    R = np.asarray(residual_mm, np.float64)
    T, L, _ = R.shape
    if not 1 <= n_lags <= 4:
        raise ModelError(f"n_lags must lie in 1..4, got {n_lags}")
    if T * L < 4 * 12 * n_lags or T < 2 * n_lags + 4 or L < 4:
        raise ModelError(f"carrier: {T} frames of {L} landmarks are too few to identify "
                         f"{12 * n_lags} gains")
    centre = np.nanmean(points_mm, axis=0)
    scale = float(np.sqrt(np.nanmean(np.sum((points_mm - centre) ** 2, axis=1))))
    scale = max(scale, 1.0)
    basis = affine_basis(points_mm, centre, scale)  # (L, 3, 12)
    ok = np.isfinite(R).all(axis=2)  # (T, L)
    Rc = np.where(ok[..., None], R, 0.0)
    cnt = np.maximum(ok.sum(axis=0), 1)
    Rc = Rc - (Rc.sum(axis=0) / cnt[:, None])[None] * ok[..., None]
    y = Rc[ok]  # (N, 3)
    rms_before = float(np.sqrt(np.mean(y**2))) if y.size else float("nan")
    best: tuple[float, NDArray[np.float64], NDArray[np.float64]] | None = None
    for combo in itertools.combinations(lags_s, n_lags):
        lags = np.array(combo)
        s = lagged_pressure(pressure_kpa, lags, dt_s)  # (T, K)
        # design: x_{t,l,c} = sum_m,k basis[l,c,m] G[m,k] s_c[t,k], s centred per landmark
        sc = np.where(ok[..., None], s[:, None, :], 0.0)  # (T, L, K)
        sc = sc - (sc.sum(axis=0) / cnt[:, None])[None] * ok[..., None]
        D = np.einsum("lcm,tlk->tlcmk", basis, sc)[ok]  # (N, 3, 6, K)
        A = D.reshape(-1, 12 * n_lags)
        g, *_ = np.linalg.lstsq(A, y.reshape(-1), rcond=None)
        err = float(np.mean((A @ g - y.reshape(-1)) ** 2))
        if best is None or err < best[0]:
            best = (err, lags, g.reshape(12, n_lags))
    assert best is not None
    _, lags, G = best
    # what the pressure does not explain: affine modes frame by frame, then AR(1) statistics
    s = lagged_pressure(pressure_kpa, lags, dt_s)
    fitted = np.einsum("lcm,mk,tk->tlc", basis, G, s)
    fc = np.where(ok[..., None], fitted, 0.0)
    fc = fc - (fc.sum(axis=0) / cnt[:, None])[None] * ok[..., None]
    rest = np.where(ok[..., None], Rc - fc, np.nan)  # (T, L, 3)
    aff = basis
    z = np.full((T, 12), np.nan)
    outside = []
    for t in range(T):
        m = ok[t]
        if m.sum() < 5:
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
    return CarrierMotion(centre, lags, G, float(dt_s), scale, phi, max(q_aff, 1e-8),
                         0.5 * (me + me.T), rms_before, float(np.sqrt(best[0])))
