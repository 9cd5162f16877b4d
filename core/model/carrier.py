"""Carrier motion: the rigid motion of the patch with the heart it belongs to (beyond the paper).

The paper models the intervention area as an elastic body loaded by the pressure on its inner
wall and held by an elastic foundation on its sides. A real patch is a small part of a whole
heart that also moves as a body with every beat: the ventricle rocks, twists and shifts
(and with respiration, the whole heart drifts). An isotropic elastic cap under a uniform
pressure cannot produce such motion, so during an occlusion the pure patch model would
predict it wrong. The carrier adds it as a kinematic layer: every material point ``x`` moves
with a rigid motion of the patch about its centre ``x_c``,

    u_carrier(x, t) = T(t) + omega(t) x (x - x_c),     [T; omega] = G s(t) + [d(t); 0],

where ``s(t)`` holds ``K`` first-order lagged responses of the measured pressure (time
constants ``tau_i``: ``s_i' = (p - s_i) / tau_i``), ``G`` (6, K) maps them to translation (mm)
and rotation (rad, small angles), and ``d(t)`` is a slow translation offset without dynamics
of its own (a random walk in the filter: respiratory drift and anything slow the pressure
does not explain). The lagged responses use the exact discretization of the first-order lag
with the pressure held over a step, in the tracker's convention ``s_k = a s_{k-1} + (1 - a)
p_k``, ``a = exp(-dt / tau)``.

The carrier is identified from the residual of the physical model over the initialization
window: for every pair of time constants from a grid the gains ``G`` and a constant per
landmark follow by linear least squares; the pair with the smallest residual wins. Its state
(``K + 3`` entries: the lagged pressures, then the offset) is appended to the model's.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.errors import ModelError

#: Candidate time constants of the lagged pressure responses, s.
DEFAULT_LAGS_S: tuple[float, ...] = (0.005, 0.02, 0.04, 0.07, 0.1, 0.15, 0.22, 0.32)


def rigid_basis(points_mm: NDArray[np.float64], centre_mm: NDArray[np.float64]
                ) -> NDArray[np.float64]:
    """Displacement of points under unit rigid motions: (L, 3, 6).

    Columns 0-2: translations along x, y, z (1 mm); 3-5: small rotations about x, y, z
    through ``centre_mm`` (1 rad, linearized: ``omega x (x - x_c)``).
    """
    r = np.asarray(points_mm, np.float64).reshape(-1, 3) - centre_mm
    L = r.shape[0]
    out = np.zeros((L, 3, 6))
    out[:, :, :3] = np.eye(3)
    # omega x r = -[r]x omega
    out[:, 0, 4], out[:, 0, 5] = r[:, 2], -r[:, 1]
    out[:, 1, 3], out[:, 1, 5] = -r[:, 2], r[:, 0]
    out[:, 2, 3], out[:, 2, 4] = r[:, 1], -r[:, 0]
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
    gains : (6, K) float64: translation (mm/kPa) and rotation (rad/kPa) per lagged pressure
    dt_s : float, s: the frame period
    rms_before_mm, rms_after_mm : float: residual RMS (per coordinate) without and with it
    """

    centre_mm: NDArray[np.float64]
    lags_s: NDArray[np.float64]
    gains: NDArray[np.float64]
    dt_s: float
    rms_before_mm: float = float("nan")
    rms_after_mm: float = float("nan")

    @property
    def n_lags(self) -> int:
        return int(self.lags_s.size)

    @property
    def n_states(self) -> int:
        """Lagged pressures, then the three offsets."""
        return self.n_lags + 3

    @property
    def decay(self) -> NDArray[np.float64]:
        return np.exp(-self.dt_s / self.lags_s)

    def transition(self) -> NDArray[np.float64]:
        """(K+3, K+3): diag(a) for the lags, identity for the offsets."""
        return np.diag(np.concatenate([self.decay, np.ones(3)]))

    def input_matrix(self) -> NDArray[np.float64]:
        """(K+3, 1): how the pressure of a step enters."""
        return np.concatenate([1.0 - self.decay, np.zeros(3)])[:, None]

    def offset_noise_matrix(self) -> NDArray[np.float64]:
        """(K+3, 3): how a random-walk step of the offsets (mm) enters."""
        out = np.zeros((self.n_states, 3))
        out[self.n_lags:] = np.eye(3)
        return out

    def rows(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(3L, K+3): displacement of points per carrier state, rows interleaved per point."""
        basis = rigid_basis(points_mm, self.centre_mm)  # (L, 3, 6)
        lag_rows = basis @ self.gains  # (L, 3, K)
        L = basis.shape[0]
        off = np.broadcast_to(np.eye(3), (L, 3, 3))
        return np.concatenate([lag_rows, off], axis=2).reshape(3 * L, self.n_states)

    def initial_state(self, pressure_kpa: float) -> NDArray[np.float64]:
        """Equilibrium with a constant pressure, zero offset."""
        return np.concatenate([np.full(self.n_lags, float(pressure_kpa)), np.zeros(3)])

    def displacement(self, points_mm: NDArray[np.float64],
                     pressure_kpa: NDArray[np.float64]) -> NDArray[np.float64]:
        """(T, L, 3) mm: carrier displacement of points driven by a pressure series (T,)."""
        s = lagged_pressure(pressure_kpa, self.lags_s, self.dt_s)
        basis = rigid_basis(points_mm, self.centre_mm)
        return np.einsum("lcm,mk,tk->tlc", basis, self.gains, s)


def fit_carrier(residual_mm: NDArray[np.float64], pressure_kpa: NDArray[np.float64],
                points_mm: NDArray[np.float64], dt_s: float, *, n_lags: int = 2,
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
        How many lagged pressures (1 or 2).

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
    if n_lags not in (1, 2):
        raise ModelError(f"n_lags must be 1 or 2, got {n_lags}")
    if T < 6 * n_lags + 4 or L < 3:
        raise ModelError(f"carrier: {T} frames of {L} landmarks are too few to identify "
                         f"{6 * n_lags} gains")
    centre = np.nanmean(points_mm, axis=0)
    basis = rigid_basis(points_mm, centre)  # (L, 3, 6)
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
        A = D.reshape(-1, 6 * n_lags)
        g, *_ = np.linalg.lstsq(A, y.reshape(-1), rcond=None)
        err = float(np.mean((A @ g - y.reshape(-1)) ** 2))
        if best is None or err < best[0]:
            best = (err, lags, g.reshape(6, n_lags))
    assert best is not None
    return CarrierMotion(centre, best[1], best[2], float(dt_s), rms_before,
                         float(np.sqrt(best[0])))
