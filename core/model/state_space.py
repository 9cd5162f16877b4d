"""The discrete state space of the heart-wall model (paper eqs. 5-7) and :class:`HeartModel`.

State ``xi = [c', c]`` (mm/s, mm; ``6 n`` entries for ``n`` nodes, each half interleaved per
node as ``[x0, y0, z0, x1, ...]``). Implicit Euler of ``M c'' + C c' + K c = F p`` with
``v = c'``:

``(M + dt C + dt^2 K) v_k = M v_{k-1} - dt K c_{k-1} + dt F p_k``, ``c_k = c_{k-1} + dt v_k``,

i.e. ``xi_k = A xi_{k-1} + B p_k``. This is the paper's eq. (6) with two differences that are
stated here on purpose:

- the load is taken at the *end* of the step (``p_k``, implicit Euler proper). The pressure is
  sampled with the frame, so the newest sample is available when frame ``k`` is predicted,
  and using it removes a one-frame lag of the quasi-static response. (The tracking session
  passes each step's load as it chooses: by default the mean of the pressure at the step's
  two ends, ``(p_{k-1} + p_k) / 2``, which fits identified models better; see
  :func:`core.tracking.system.step_inputs`.);
- the paper's ``B = G^{-1} [Phi; 0]`` lacks the factor ``dt`` of the load (and ``Phi`` there
  stands for the load matrix ``F``).

Boundary conditions carry no mass: in the collocation form the boundary rows are algebraic
in every implicit step (a DAE: a pressure change reaches them at the same step), in the weak
form the boundary terms enter ``K`` and ``F`` only. Stability: with the weak form (default)
``M``, ``C = eta1 M + eta2 K`` and ``K`` are symmetric, ``M`` and ``K`` positive definite,
and implicit Euler is then unconditionally stable (the discrete energy
``v^T M v + c^T K c`` does not grow). In the quasi-static limit (``rho -> 0``) the step
``c_k = (eta2 c_{k-1} + dt c_s p_k) / (dt + eta2)`` is an exact first-order lag of the static
response with time constant ``eta2``. For the (non-symmetric) collocation form a test checks
the spectral radius over a grid of :data:`~core.model.params.PARAM_BOUNDS`.

What the paper leaves open, and the choice made: its ``M``, ``C``, ``K`` are printed as block
rows (PDE, Neumann, Robin) of ``Phi``, which is square only with exactly one condition per
node; here they are the square ``3n x 3n`` matrices of the weak form (or of the projected
collocation rows). ``A`` is ``6n x 6n`` and ``B`` is ``6n x 1`` for the one scalar input
(the paper's ``6N x L`` mixes the landmark count into it).

Measurement: ``y = H xi`` with ``H = [0 Phi(x_ref)]`` gives the *displacement* of the points
``x_ref`` from the unloaded (rest) state, (3 L,), interleaved per point. Positions are
``x_rest + y``; see :mod:`core.model.identification` for the rest positions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lu_factor, lu_solve

from core.errors import ModelError
from core.model.collocation import CollocationConfig, CollocationSystem, ReducedMatrices
from core.model.galerkin import GalerkinConfig, GalerkinSystem
from core.model.geometry import LayoutConfig, PatchGeometry, build_geometry
from core.model.mls import shape_functions
from core.model.params import MaterialParams

__all__ = ["HeartModel", "discretize", "simulate_coefficients", "simulate_states"]


def discretize(
    red: ReducedMatrices, dt_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Implicit-Euler ``A`` (6n, 6n) and ``B`` (6n, 1) from reduced matrices."""
    n3 = red.K.shape[0]
    G = red.M + dt_s * red.C + dt_s**2 * red.K
    lu = lu_factor(G)
    gm = lu_solve(lu, red.M)
    gk = lu_solve(lu, red.K)
    gf = lu_solve(lu, red.F)
    A = np.block([[gm, -dt_s * gk], [dt_s * gm, np.eye(n3) - dt_s**2 * gk]])
    B = np.concatenate([dt_s * gf, dt_s**2 * gf])[:, None]
    return A, B


def simulate_states(
    A: NDArray[np.float64],
    B: NDArray[np.float64],
    static_state: Callable[[float], NDArray[np.float64]],
    pressure_kpa: NDArray[np.float64],
    x0: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """States (T, n) of ``x_k = A x_{k-1} + B p_k`` for a pressure series (T,) kPa.

    ``states[0] = x0`` (default: ``static_state(pressure_kpa[0])``).
    """
    p = np.asarray(pressure_kpa, dtype=float).reshape(-1)
    if p.shape[0] < 1 or not np.all(np.isfinite(p)):
        raise ModelError("pressure_kpa must be a non-empty finite series")
    n = A.shape[0]
    x = static_state(p[0]) if x0 is None else np.asarray(x0, dtype=float).copy()
    if x.shape != (n,):
        raise ModelError(f"x0 must have shape ({n},), got {x.shape}")
    out = np.empty((p.shape[0], n))
    out[0] = x
    b = B[:, 0]
    for k in range(1, p.shape[0]):
        x = A @ x + b * p[k]
        out[k] = x
    return out


def simulate_coefficients(
    red: ReducedMatrices,
    dt_s: float,
    pressure_kpa: NDArray[np.float64],
    c0: NDArray[np.float64],
    v0: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Coefficient trajectory ``c_k`` (T, 3n) by implicit Euler with one factorization.

    ``c_0 = c0``; the load of step ``k`` is ``pressure_kpa[k]``.
    """
    p = np.asarray(pressure_kpa, dtype=float)
    G = red.M + dt_s * red.C + dt_s**2 * red.K
    lu = lu_factor(G)
    c = np.asarray(c0, dtype=float).copy()
    v = np.zeros_like(c) if v0 is None else np.asarray(v0, dtype=float).copy()
    out = np.empty((p.shape[0], c.shape[0]))
    out[0] = c
    for k in range(1, p.shape[0]):
        v = lu_solve(lu, red.M @ v - dt_s * (red.K @ c) + dt_s * red.F * p[k])
        c = c + dt_s * v
        out[k] = c
    return out


@dataclass(frozen=True, eq=False)
class HeartModel:
    """The physical heart-surface model as a discrete linear state space.

    Build it with :meth:`build`. Attributes ``A`` (6n, 6n), ``B`` (6n, 1), ``dt_s``,
    ``params``, ``geometry`` (nodes, boundary labels, the hull as ``geometry.mesh``) and
    ``system`` (the collocation rows, reused by :meth:`with_params`).
    """

    geometry: PatchGeometry
    system: GalerkinSystem | CollocationSystem
    params: MaterialParams
    dt_s: float
    matrices: ReducedMatrices
    A: NDArray[np.float64]
    B: NDArray[np.float64]

    @classmethod
    def build(
        cls,
        reference_positions: NDArray[np.float64],
        *,
        normal_hint: NDArray[np.float64],
        wall_thickness_mm: float = 10.0,
        layout: Literal["paper", "refined"] = "refined",
        params: MaterialParams | None = None,
        dt_s: float = 1.0 / 30.0,
        layout_config: LayoutConfig | None = None,
        method: Literal["galerkin", "collocation"] = "galerkin",
        collocation_config: CollocationConfig | None = None,
        galerkin_config: GalerkinConfig | None = None,
    ) -> HeartModel:
        """Build the model from landmark reference positions.

        Parameters
        ----------
        reference_positions : (L, 3) float64, mm, world
            Landmark reference positions (mean over the initialization window).
        normal_hint : (3,) float64
            Roughly the outward normal of the heart surface (towards the cameras).
        wall_thickness_mm : float
            Heart-wall thickness, mm.
        layout : {"paper", "refined"}
            ``"paper"``: 2 L nodes (12 L states); ``"refined"``: see :class:`LayoutConfig`.
        params : MaterialParams or None
            Default :class:`MaterialParams()`.
        dt_s : float
            Time step, s (the frame period).
        layout_config : LayoutConfig or None
            Node placement and MLS supports.
        method : {"galerkin", "collocation"}
            Weak form on the MLS space (default; see :mod:`core.model.galerkin` for why) or
            the paper's collocation (:mod:`core.model.collocation`).
        collocation_config, galerkin_config
            Settings of the chosen discretization.

        Raises
        ------
        ModelError
            Degenerate landmarks or supports, non-positive ``dt_s``.
        """
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise ModelError(f"dt_s must be positive, got {dt_s}")
        geometry = build_geometry(
            reference_positions,
            normal_hint=normal_hint,
            wall_thickness_mm=wall_thickness_mm,
            layout=layout,
            config=layout_config,
        )
        system: GalerkinSystem | CollocationSystem
        if method == "collocation":
            system = CollocationSystem(geometry, side_condition="robin", config=collocation_config)
        elif method == "galerkin":
            system = GalerkinSystem(geometry, side_condition="robin", config=galerkin_config)
        else:
            raise ModelError(f"method must be 'galerkin' or 'collocation', got {method!r}")
        return cls._assemble(geometry, system, params or MaterialParams(), float(dt_s))

    @classmethod
    def _assemble(
        cls,
        geometry: PatchGeometry,
        system: GalerkinSystem | CollocationSystem,
        params: MaterialParams,
        dt_s: float,
    ) -> HeartModel:
        red = system.reduced(params)
        A, B = discretize(red, dt_s)
        return cls(geometry, system, params, dt_s, red, A, B)

    def with_params(self, params: MaterialParams) -> HeartModel:
        """The same geometry and shape functions with other parameters (cheap)."""
        return self._assemble(self.geometry, self.system, params, self.dt_s)

    # ------------------------------------------------------------------ sizes
    @property
    def n_nodes(self) -> int:
        """Number of model nodes ``n``."""
        return self.geometry.n_nodes

    @property
    def n_states(self) -> int:
        """``6 n``: velocities and displacements of the MLS coefficients."""
        return 6 * self.geometry.n_nodes

    # ------------------------------------------------------------------ outputs
    def shape_matrix(
        self, points_world: NDArray[np.float64], *, tolerance_mm: float = 2.0
    ) -> NDArray[np.float64]:
        """``Phi(x)`` for points inside the patch: (3 L, 3 n), rows interleaved per point.

        Raises
        ------
        ModelError
            A point lies outside the patch by more than ``tolerance_mm``.
        """
        pts = np.atleast_2d(np.asarray(points_world, dtype=float))
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ModelError(f"points must be finite with shape (L, 3), got {pts.shape}")
        inside = self.geometry.contains(pts, tolerance_mm=tolerance_mm)
        if not np.all(inside):
            bad = np.flatnonzero(~inside)
            raise ModelError(
                f"point(s) {bad.tolist()} lie outside the modelled patch (more than "
                f"{tolerance_mm} mm outside the intervention area or the wall): rebuild the "
                "model from reference positions that include them"
            )
        sf = shape_functions(
            pts, self.geometry.nodes_mm, self.geometry.support_metrics,
            order=self.geometry.basis_order,
        )
        n = self.geometry.n_nodes
        return np.einsum("pi,ac->paic", sf.values, np.eye(3)).reshape(3 * len(pts), 3 * n)

    def output_matrix(
        self, points_world: NDArray[np.float64], *, tolerance_mm: float = 2.0
    ) -> NDArray[np.float64]:
        """``H = [0 Phi(x)]``: (3 L, 6 n); ``H xi`` is the displacement (mm) of the points.

        Parameters
        ----------
        points_world : (L, 3) float64, mm, world
            Reference positions of the observed points (inside the patch).
        tolerance_mm : float
            How far outside the patch a point may lie.
        """
        phi = self.shape_matrix(points_world, tolerance_mm=tolerance_mm)
        return np.hstack([np.zeros_like(phi), phi])

    def static_coefficients(self, pressure_kpa: float) -> NDArray[np.float64]:
        """Static MLS coefficients ``c`` (3n,) mm under a pressure (kPa)."""
        rhs = self.matrices.F * float(pressure_kpa)
        return np.asarray(np.linalg.solve(self.matrices.K, rhs), dtype=np.float64)

    def static_state(self, pressure_kpa: float) -> NDArray[np.float64]:
        """Equilibrium state ``[0, c_static]`` (6n,) under a constant pressure (kPa)."""
        c = self.static_coefficients(pressure_kpa)
        return np.concatenate([np.zeros_like(c), c])

    def static_solution(self, pressure_kpa: float) -> NDArray[np.float64]:
        """Alias of :meth:`static_state` (the initial state of a tracking run)."""
        return self.static_state(pressure_kpa)

    def displacement(
        self, points_world: NDArray[np.float64], state: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Displacement ``Phi(x) c`` (L, 3) mm of points (L, 3) mm for a state (6n,)."""
        xi = np.asarray(state, dtype=float).reshape(-1)
        if xi.shape[0] != self.n_states:
            raise ModelError(f"state must have {self.n_states} entries, got {xi.shape[0]}")
        phi = self.shape_matrix(points_world)
        return (phi @ xi[self.n_states // 2 :]).reshape(-1, 3)

    def simulate(
        self, pressure_kpa: NDArray[np.float64], x0: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """States (T, 6n) driven by a pressure series (T,) kPa.

        ``states[0] = x0`` (default: the static state at ``pressure_kpa[0]``) and
        ``states[k] = A states[k-1] + B pressure_kpa[k]``.
        """
        return simulate_states(self.A, self.B, self.static_state, pressure_kpa, x0)

    def spectral_radius(self) -> float:
        """Largest modulus of the eigenvalues of ``A`` (< 1: stable)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.A))))
