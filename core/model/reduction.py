"""Projection of the model onto the few dimensions its pressure response lives in.

One scalar pressure drives the model, so every trajectory lies (to rounding) in the span of a
few vectors: the static response ``K^-1 F`` and its inertial and damping corrections
``K^-1 M K^-1 F``, ``K^-1 C K^-1 F``, ... Because ``E`` only scales these, sampling them over
a grid of ``nu`` and ``k/E`` gives one basis ``V`` (``3n x r``, orthonormal, ``r`` a few
dozen) that serves every parameter inside the bounds. The Galerkin projection
``V^T M V``, ``V^T C V``, ``V^T K V``, ``V^T F`` of the parameter-free blocks then gives a
model with ``2 r`` states instead of ``6 n``, with the same ``A``, ``B``, ``H`` interface:
``H = [0  Phi(x) V]`` still takes any point of the patch. Identification uses it for speed;
a tracker can use it to keep the Kalman filter small. Truncating by eigenvalues of ``A``
instead fails: the spectrum is degenerate and ``A`` non-normal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve

from core.model.collocation import ReducedMatrices
from core.model.params import PARAM_BOUNDS, MaterialParams
from core.model.state_space import HeartModel, discretize, simulate_states

__all__ = ["ReducedHeartModel", "reduce_model", "response_basis"]


def response_basis(model: HeartModel, *, tolerance: float = 1e-9) -> NDArray[np.float64]:
    """Orthonormal basis (3n, r) of the model's pressure responses over the bounds.

    Parameters
    ----------
    model : HeartModel
        Its discretization and prior parameters (``E``, the centre of the ``k`` grid).
    tolerance : float
        Relative singular value below which snapshot directions are dropped.
    """
    system = model.system
    prior = model.params
    lo, hi = PARAM_BOUNDS["beta"]
    snaps = []
    for nu in (0.0, 0.3, 0.45, 0.49, prior.nu):
        for factor in (1e-2, 1e-1, 1.0, 10.0, 1e2):
            beta = min(max(prior.beta * factor, lo), hi)
            p = prior.replace(nu=nu, beta=beta, rho_kg_mm3=1e-6, eta1=0.0, eta2=1.0)
            red = system.reduced(p)
            fac = cho_factor(red.K)
            cs = cho_solve(fac, red.F)
            d1 = cho_solve(fac, red.M @ cs)
            snaps += [cs, d1, cho_solve(fac, red.M @ d1), cho_solve(fac, red.C @ cs)]
    S = np.column_stack(snaps)
    S /= np.maximum(np.linalg.norm(S, axis=0, keepdims=True), 1e-300)
    u, sv, _ = np.linalg.svd(S, full_matrices=False)
    return np.ascontiguousarray(u[:, sv > tolerance * sv[0]])


def _project_blocks(
    blocks: dict[str, NDArray[np.float64]], V: NDArray[np.float64]
) -> dict[str, NDArray[np.float64]]:
    return {k: (V.T @ (b @ V) if b.ndim == 2 else V.T @ b) for k, b in blocks.items()}


@dataclass(frozen=True, eq=False)
class ReducedHeartModel:
    """A :class:`HeartModel` projected onto ``r`` response directions (``2 r`` states).

    State ``[a', a]`` with MLS coefficients ``c = V a`` (mm). ``full`` supplies the
    discretization (its own ``params`` may differ from ``params``). Same interface as
    :class:`HeartModel` for ``A``, ``B``, ``n_states``, ``output_matrix``,
    ``static_state``, ``simulate``, ``displacement``, ``with_params``.
    """

    full: HeartModel
    basis: NDArray[np.float64]
    blocks: dict[str, NDArray[np.float64]]
    params: MaterialParams
    matrices: ReducedMatrices
    A: NDArray[np.float64]
    B: NDArray[np.float64]

    @property
    def dt_s(self) -> float:
        """Time step, s."""
        return self.full.dt_s

    @property
    def geometry(self):  # noqa: ANN201  (PatchGeometry)
        """The patch geometry of the full model."""
        return self.full.geometry

    @property
    def n_states(self) -> int:
        """``2 r``."""
        return 2 * self.basis.shape[1]

    def with_params(self, params: MaterialParams) -> ReducedHeartModel:
        """The same basis with other parameters (cheap: ``r x r`` matrices)."""
        red = self.full.system.reduced_from_blocks(self.blocks, params)
        A, B = discretize(red, self.full.dt_s)
        return ReducedHeartModel(self.full, self.basis, self.blocks, params, red, A, B)

    def output_matrix(
        self, points_world: NDArray[np.float64], *, tolerance_mm: float = 2.0
    ) -> NDArray[np.float64]:
        """``[0  Phi(x) V]``: (3 L, 2 r); rows interleaved per point (displacement, mm)."""
        phi = self.full.shape_matrix(points_world, tolerance_mm=tolerance_mm) @ self.basis
        return np.hstack([np.zeros_like(phi), phi])

    def static_state(self, pressure_kpa: float) -> NDArray[np.float64]:
        """Equilibrium state (2r,) under a constant pressure (kPa)."""
        a = np.linalg.solve(self.matrices.K, self.matrices.F * float(pressure_kpa))
        return np.concatenate([np.zeros_like(a), a])

    def simulate(
        self, pressure_kpa: NDArray[np.float64], x0: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """States (T, 2r); ``states[0] = x0`` (default static at ``pressure_kpa[0]``)."""
        return simulate_states(self.A, self.B, self.static_state, pressure_kpa, x0)

    def lift(self, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """Full state (6n,) of a reduced state (2r,)."""
        r = self.basis.shape[1]
        xi = np.asarray(state, dtype=float).reshape(-1)
        return np.concatenate([self.basis @ xi[:r], self.basis @ xi[r:]])

    def displacement(
        self, points_world: NDArray[np.float64], state: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Displacement (L, 3) mm of points (L, 3) mm for a reduced state (2r,)."""
        return (self.output_matrix(points_world) @ np.asarray(state)).reshape(-1, 3)


def reduce_model(model: HeartModel, *, tolerance: float = 1e-9) -> ReducedHeartModel:
    """Project a model onto its pressure-response subspace (see the module docstring)."""
    V = response_basis(model, tolerance=tolerance)
    blocks = _project_blocks(model.system.blocks, V)
    red = model.system.reduced_from_blocks(blocks, model.params)
    A, B = discretize(red, model.dt_s)
    return ReducedHeartModel(model, V, blocks, model.params, red, A, B)
