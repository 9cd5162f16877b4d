"""Parameter identification (paper eq. 8): bounded weighted least squares on the output error.

``theta = [E, nu, rho, eta1, eta2, alpha, beta]`` is fitted so that the model, driven by the
measured pressure, reproduces the measured landmark trajectories over the initialization
window.

Choices and why:

- Offsets. The landmark reference positions are means over the window, not the unloaded
  (rest) state the model's displacements are measured from. Each landmark's rest position is
  an unknown constant; it is eliminated in closed form: the residual compares measured and
  simulated displacements both relative to their mean over the frames where the landmark
  was measured (the least-squares optimal offset). The rest positions are returned
  (``rest_positions_mm``): positions are ``rest + H xi``. The information used is therefore
  the *variation* of the motion with the pressure; a constant pressure gives none.
- Parameterization: logarithms of the positive quantities (``E``, ``rho``, ``eta1``, ``eta2``,
  ``beta``; ``eta1`` and ``eta2`` with a floor of 1e-3, so that 0 can be approached), ``nu``
  linear in steps of 0.05. Bounds are :data:`~core.model.params.PARAM_BOUNDS`.
- Identifiability. ``alpha`` and ``beta`` enter only as ``k = beta/alpha``: ``alpha`` is always
  fixed at its prior. For the rest, the Jacobian of the scaled residual is computed; a
  parameter whose unit step changes the predicted motion by less than ``rel_tol`` of the
  measured motion is fixed (insensitive); then, while the smallest singular value is below
  ``noise / max_std`` (a combination determined worse than ``max_std`` scaled units), the
  parameter with the largest weight in that singular direction is fixed. Fixed parameters
  stay at their prior. At camera rate the inertial modes are far above the frame rate, so
  ``rho`` and ``eta1`` are expected to be fixed as insensitive.
  With an uncertain pressure gain only ``E`` over that gain would be identifiable; the
  pressure is taken as exact here.
- Speed. One scalar pressure drives the model, so its response lies in a low-dimensional
  subspace: static solutions and their inertial corrections over a grid of ``nu`` and ``k/E``
  (``E`` only scales them). The identification simulates the Galerkin projection of the model
  onto that subspace (:mod:`core.model.reduction`; a few dozen coordinates instead of
  ``3 n``), so each evaluation costs well under a millisecond. The subspace is exact at the
  parameters it is built for and within ~1e-3 elsewhere, so it is rebuilt at the first
  estimate and the fit refined once; the final cost is recomputed with the full model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lu_factor, lu_solve
from scipy.optimize import least_squares

from core.errors import IdentificationError
from core.model.params import PARAM_BOUNDS, MaterialParams
from core.model.reduction import _project_blocks, response_basis
from core.model.state_space import HeartModel

__all__ = ["IdentificationConfig", "IdentificationResult", "identify_parameters"]

_CANDIDATES: tuple[str, ...] = ("E_kpa", "nu", "rho_kg_mm3", "eta1", "eta2", "beta")
_LOG_FLOOR = {"eta1": 1e-3, "eta2": 1e-3}
_NU_STEP = 0.05


@dataclass(frozen=True)
class IdentificationConfig:
    """Settings of :func:`identify_parameters`.

    Attributes
    ----------
    min_frames : int
        Fewest frames accepted.
    min_pressure_range_kpa : float
        Smallest peak-to-peak pressure variation, kPa, that still excites the model.
    rel_tol : float
        A parameter whose unit step (one log unit; 0.05 for ``nu``) changes the predicted
        motion by less than this fraction of the measured motion is fixed (insensitive).
    max_std : float
        Largest accepted standard deviation along a singular direction of the scaled
        Jacobian, in the scaled units; beyond it the parameter dominating that direction is
        fixed.
    fixed : tuple of str
        Parameters to keep at the prior in any case.
    max_nfev : int
        Evaluation budget of the optimizer.
    """

    min_frames: int = 20
    min_pressure_range_kpa: float = 0.05
    rel_tol: float = 1e-2
    max_std: float = 0.5
    fixed: tuple[str, ...] = ()
    max_nfev: int = 200


@dataclass(frozen=True)
class IdentificationResult:
    """Outcome of :func:`identify_parameters`.

    Attributes
    ----------
    params : MaterialParams
        Identified parameters (fixed ones at their prior).
    identified : tuple of str
        Parameters estimated from the data.
    fixed : dict of str to str
        Parameters held at the prior, with the reason.
    singular_values : (F,) float64
        Singular values of the scaled Jacobian at the solution (free parameters), in the
        units of the weighted residual per scaled parameter unit.
    cost : float
        ``J(theta) = 1/2 sum r^2`` of the weighted residual with the full model.
    rms_residual_mm : float
        RMS of the unweighted residual per coordinate, mm.
    iterations : int
        Function evaluations of the optimizer.
    time_s : float
        Wall-clock time, s.
    rest_positions_mm : (L, 3) float64, mm, world
        Landmark positions at zero displacement (positions = rest + H xi).
    model : HeartModel
        The model with the identified parameters.
    """

    params: MaterialParams
    identified: tuple[str, ...]
    fixed: dict[str, str]
    singular_values: NDArray[np.float64]
    cost: float
    rms_residual_mm: float
    iterations: int
    time_s: float
    rest_positions_mm: NDArray[np.float64]
    model: HeartModel = field(repr=False)


# --------------------------------------------------------------------------- reduced model
class _Projected:
    """Galerkin projection of a model's collocation system onto a response subspace."""

    def __init__(self, model: HeartModel, phi_ref: NDArray[np.float64]) -> None:
        V = response_basis(model)
        self.V = V
        self.blocks = _project_blocks(model.system.blocks, V)
        self.system = model.system
        self.H = phi_ref @ V
        self.dt = model.dt_s

    def matrices(self, p: MaterialParams) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        red = self.system.reduced_from_blocks(self.blocks, p)
        return red.M, red.C, red.K, red.F

    def outputs(self, p: MaterialParams, pressure: NDArray[np.float64]) -> NDArray[np.float64]:
        """Simulated displacements (T, 3L) mm from the static state at ``pressure[0]``."""
        M, C, K, F = self.matrices(p)
        dt = self.dt
        lu = lu_factor(M + dt * C + dt * dt * K)
        a = np.linalg.solve(K, F * pressure[0])
        v = np.zeros_like(a)
        out = np.empty((pressure.shape[0], a.shape[0]))
        out[0] = a
        for k in range(1, pressure.shape[0]):
            v = lu_solve(lu, M @ v - dt * (K @ a) + dt * F * pressure[k])
            a = a + dt * v
            out[k] = a
        return out @ self.H.T


# --------------------------------------------------------------------------- helpers
def _to_z(name: str, value: float) -> float:
    if name == "nu":
        return value / _NU_STEP
    return float(np.log(max(value, _LOG_FLOOR.get(name, 0.0))))


def _from_z(name: str, z: float) -> float:
    if name == "nu":
        return float(z * _NU_STEP)
    return float(np.exp(z))


def _z_bounds(name: str) -> tuple[float, float]:
    lo, hi = PARAM_BOUNDS[name]
    if name == "nu":
        return lo / _NU_STEP, hi / _NU_STEP
    return float(np.log(max(lo, _LOG_FLOOR.get(name, 0.0)))), float(np.log(hi))


def _check_inputs(
    model: HeartModel,
    measured: NDArray[np.float64],
    pressure: NDArray[np.float64],
    reference: NDArray[np.float64],
    cfg: IdentificationConfig,
) -> NDArray[np.bool_]:
    if measured.ndim != 3 or measured.shape[2] != 3:
        raise IdentificationError(
            f"measured positions must have shape (T, L, 3), got {measured.shape}"
        )
    T, L, _ = measured.shape
    if reference.shape != (L, 3):
        raise IdentificationError(
            f"{L} measured landmarks but {reference.shape[0]} reference positions"
        )
    if pressure.shape != (T,):
        raise IdentificationError(f"pressure must have shape ({T},), got {pressure.shape}")
    if T < cfg.min_frames:
        raise IdentificationError(
            f"only {T} frames: identification needs at least {cfg.min_frames} "
            "(about two heartbeats)"
        )
    if not np.all(np.isfinite(pressure)):
        raise IdentificationError("the pressure series contains NaN or inf")
    if np.ptp(pressure) < cfg.min_pressure_range_kpa:
        raise IdentificationError(
            f"the pressure varies by only {np.ptp(pressure):.3g} kPa over the window: "
            "a constant pressure does not excite the model, nothing can be identified"
        )
    valid = np.all(np.isfinite(measured), axis=2)
    if not valid.any():
        raise IdentificationError("no finite measurement in the window (all NaN)")
    few = np.flatnonzero(valid.sum(axis=0) < 2)
    if few.size:
        raise IdentificationError(
            f"landmark(s) {few.tolist()} measured in fewer than 2 frames: drop them"
        )
    centred = measured - _masked_mean(measured, valid)[None]
    if np.sqrt(np.nanmean(np.where(valid[..., None], centred, np.nan) ** 2)) < 1e-6:
        raise IdentificationError("the landmarks do not move over the window")
    return valid


def _masked_mean(x: NDArray[np.float64], valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Mean over frames of (T, L, 3) where ``valid`` (T, L); (L, 3)."""
    w = valid[..., None].astype(float)
    return np.sum(np.where(valid[..., None], x, 0.0), axis=0) / np.sum(w, axis=0)


# --------------------------------------------------------------------------- main
def identify_parameters(
    model: HeartModel,
    measured_positions_mm: NDArray[np.float64],
    pressure_kpa: NDArray[np.float64],
    *,
    reference_positions_mm: NDArray[np.float64] | None = None,
    sigma_mm: float | NDArray[np.float64] = 1.0,
    config: IdentificationConfig | None = None,
) -> IdentificationResult:
    """Identify ``theta`` from measured landmark trajectories and the pressure.

    Parameters
    ----------
    model : HeartModel
        The model (geometry and prior parameters ``model.params``).
    measured_positions_mm : (T, L, 3) float64, mm, world
        Measured landmark positions; NaN marks a missing measurement.
    pressure_kpa : (T,) float64, kPa
        Measured pressure at the same frames.
    reference_positions_mm : (L, 3) float64, mm, world, or None
        Where the landmarks sit in the model (default: the positions the model was built
        from).
    sigma_mm : float or (L,) float64, mm
        Measurement standard deviation, the weight ``Q^{-1/2}`` of eq. (8).
    config : IdentificationConfig or None

    Returns
    -------
    IdentificationResult

    Raises
    ------
    IdentificationError
        Too few frames, constant pressure, no finite data, unmoving landmarks, bad shapes.
    """
    t0 = time.perf_counter()
    cfg = config or IdentificationConfig()
    measured = np.asarray(measured_positions_mm, dtype=float)
    pressure = np.asarray(pressure_kpa, dtype=float).reshape(-1)
    ref = (model.geometry.reference_positions_mm if reference_positions_mm is None
           else np.asarray(reference_positions_mm, dtype=float))
    valid = _check_inputs(model, measured, pressure, ref, cfg)
    T, L, _ = measured.shape
    sig = np.broadcast_to(np.asarray(sigma_mm, dtype=float).reshape(-1), (L,))
    if np.any(sig <= 0) or not np.all(np.isfinite(sig)):
        raise IdentificationError("sigma_mm must be positive and finite")
    unknown = [n for n in cfg.fixed if n not in _CANDIDATES + ("alpha",)]
    if unknown:
        raise IdentificationError(f"unknown parameter name(s) in config.fixed: {unknown}")

    phi = model.shape_matrix(ref)
    roms = [_Projected(model, phi)]
    mask = np.repeat(valid[:, :, None], 3, axis=2)
    y = np.where(mask, measured, 0.0)
    y_c = np.where(mask, measured - _masked_mean(measured, valid)[None], 0.0)
    weight = np.broadcast_to((1.0 / sig)[None, :, None], (T, L, 3))
    prior = model.params

    def residual_for(p: MaterialParams) -> NDArray[np.float64]:
        u = roms[-1].outputs(p, pressure).reshape(T, L, 3)
        u_c = u - _masked_mean(u, valid)[None]
        return ((y_c - np.where(mask, u_c, 0.0)) * weight)[mask]

    def params_of(free: list[str], z: NDArray[np.float64]) -> MaterialParams:
        return prior.replace(**{n: _from_z(n, zi) for n, zi in zip(free, z, strict=True)})

    def jacobian(free: list[str], z: NDArray[np.float64]) -> NDArray[np.float64]:
        base = residual_for(params_of(free, z))
        cols = []
        for i, name in enumerate(free):
            lo, hi = _z_bounds(name)
            step = 1e-3 if z[i] + 1e-3 <= hi else -1e-3
            zp = z.copy()
            zp[i] = min(max(z[i] + step, lo), hi)
            cols.append((residual_for(params_of(free, zp)) - base) / (zp[i] - z[i]))
        return np.column_stack(cols) if cols else np.zeros((base.size, 0))

    fixed: dict[str, str] = {"alpha": "only beta/alpha enters the Robin condition"}
    for n in cfg.fixed:
        fixed[n] = "fixed by the caller"
    free = [n for n in _CANDIDATES if n not in fixed]
    signal = float(np.linalg.norm((y_c * weight)[mask]))

    def prune(z_of: dict[str, float], noise: float) -> None:
        z = np.array([z_of[n] for n in free])
        J = jacobian(free, z)
        # 1. Insensitive parameters: a unit step changes the motion by < rel_tol of it.
        sens = np.linalg.norm(J, axis=0) / max(signal, 1e-300)
        for name, s_i in list(zip(free, sens, strict=True)):
            if s_i < cfg.rel_tol:
                fixed[name] = (
                    f"the data are insensitive to it (a unit step in its scaled value changes "
                    f"the motion by {s_i:.1e} of its size); kept at the prior"
                )
        keep = [i for i, n in enumerate(free) if n not in fixed]
        J = J[:, keep]
        free[:] = [free[i] for i in keep]
        # 2. Poorly determined combinations: standard deviation above max_std.
        while free and noise > 0:
            _, sv, vt = np.linalg.svd(J, full_matrices=False)
            threshold = noise / cfg.max_std
            if sv[-1] >= threshold:
                return
            worst = int(np.argmax(np.abs(vt[-1])))
            fixed[free[worst]] = (
                f"not determined by these data (singular value {sv[-1]:.2e} below "
                f"{threshold:.2e}, a standard deviation above {cfg.max_std}); kept at the prior"
            )
            J = np.delete(J, worst, axis=1)
            del free[worst]

    z_all = {n: _to_z(n, getattr(prior, n)) for n in _CANDIDATES}
    for n in _CANDIDATES:
        lo, hi = _z_bounds(n)
        z_all[n] = min(max(z_all[n], lo), hi)
    prune(z_all, 0.0)
    nfev = 0
    params = prior
    for round_ in range(3):
        if not free:
            break
        if round_ > 0:
            # Re-centre the projection on the current estimate: it is exact there.
            roms.append(_Projected(model.with_params(params), phi))
        z0 = np.array([z_all[n] for n in free])
        bounds = np.array([_z_bounds(n) for n in free]).T
        sol = least_squares(
            lambda z, fr=tuple(free): residual_for(params_of(list(fr), z)),
            z0, bounds=(bounds[0], bounds[1]), method="trf", x_scale=1.0,
            diff_step=1e-4, max_nfev=cfg.max_nfev,
        )
        nfev += int(sol.nfev)
        for n, zi in zip(free, sol.x, strict=True):
            z_all[n] = float(zi)
        params = params_of(free, sol.x)
        noise = float(np.sqrt(np.mean(sol.fun**2)))
        before = len(free)
        prune(z_all, noise)
        if len(free) == before and round_ > 0:
            break
        params = params_of(free, np.array([z_all[n] for n in free]))
        for n in fixed:
            if n in _CANDIDATES:
                z_all[n] = _to_z(n, getattr(prior, n))

    final = model.with_params(params)
    states = final.simulate(pressure)
    u_full = (states[:, final.n_states // 2 :] @ phi.T).reshape(T, L, 3)
    u_c = u_full - _masked_mean(u_full, valid)[None]
    r_mm = (y_c - np.where(mask, u_c, 0.0))[mask]
    r_w = ((y_c - np.where(mask, u_c, 0.0)) * weight)[mask]
    J = jacobian(free, np.array([z_all[n] for n in free])) if free else np.zeros((1, 0))
    sv = np.linalg.svd(J, compute_uv=False) if free else np.zeros(0)
    rest = _masked_mean(y - np.where(mask, u_full, 0.0), valid)
    return IdentificationResult(
        params=params,
        identified=tuple(free),
        fixed=fixed,
        singular_values=np.asarray(sv, dtype=np.float64),
        cost=float(0.5 * r_w @ r_w),
        rms_residual_mm=float(np.sqrt(np.mean(r_mm**2))),
        iterations=nfev,
        time_s=time.perf_counter() - t0,
        rest_positions_mm=rest,
        model=final,
    )
