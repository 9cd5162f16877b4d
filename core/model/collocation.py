"""Weighted least-squares collocation of the elastodynamic PDE and its boundary conditions.

This is the paper's discretization (Sec. 3.2), made numerically sound. It is kept as
``HeartModel.build(..., method="collocation")``; the default is the weak form of
:mod:`core.model.galerkin`, because on this problem collocation turned out physically wrong
where it matters most: for a patch held at its border and lifted by the pressure, the
least-squares solution is an order of magnitude too stiff in bending and, on the paper
layout with a stiff foundation, even moves the wall against the pressure (negative work).
The Lame cap with prescribed sides does not reveal this (its answer is mostly set by the
side data); ``benchmarks/model.py`` prints both.

The paper's eqs. (1)-(3), for the displacement ``u = Phi c`` (``c`` interleaved per node,
``c[3 i + a]`` = coefficient of node ``i`` along world axis ``a``, mm):

- PDE (every PDE point): ``rho u_tt + (Rayleigh damping) - L^T D L u = b`` with ``b = 0``:
  the pressure acts as a traction on the inner wall; a body load proportional to it as well
  (the paper mentions one) would count the same load twice;
- inner wall (Neumann): ``N sigma = -p n_out``, ``n_out`` the body's outward normal there
  (into the ventricle), so the pressure ``p`` pushes the wall outward, towards the cameras;
- outer surface: traction-free, ``N sigma = 0``;
- sides (Robin, elastic foundation): ``alpha N sigma + beta u = 0``, normalized to
  ``N sigma + k u = 0`` with ``k = beta/alpha`` (only the ratio is identifiable); or, for
  validation, a prescribed displacement ``u = u_bar`` or inhomogeneous Robin data.

``D`` is the standard isotropic 6x6 material matrix in Voigt order xx, yy, zz, yz, xz, xy with
engineering shear strains: ``d11 = E(1-nu)/((1+nu)(1-2nu))``, ``d12 = E nu/((1+nu)(1-2nu))``
and ``(d11 - d12)/2`` on the shear diagonal. (The paper's printed D has misplaced entries and
a stray "2"; its ``d11``, ``d12`` are the standard ones.)

Formulation and why. One condition per node (the paper's square collocation) is unreliable:
its accuracy jumps with the node layout and support size, and the paper's own layout (each
landmark and its inner-wall twin) has no interior node at all, so the PDE would nowhere be
imposed. Instead every boundary node carries the PDE *and* its boundary conditions (two at
edge nodes), and extra PDE points fill the wall (about 3-5 rows per unknown). The rows are
made commensurate with a fixed reference modulus ``E_ref``: PDE rows times ``h^2/E_ref``,
traction and Robin rows times ``w_b h/E_ref``, displacement rows times ``w_b``, with ``h`` the
median node spacing and ``w_b`` a boundary weight. ``E_ref`` and ``h`` are fixed when the
system is built, so the weights do not move while parameters are identified: the static
solution then scales exactly as ``1/E``. The rectangular system
``M_r c'' + C_r c' + K_r c = F_r p`` is reduced to square matrices by the projection onto the
normal equations of its stiffness, ``W = K_r^T``: ``M = W M_r``, ``C = W C_r``, ``K = W K_r``
(symmetric positive definite) and ``F = W F_r``; the static solution is the weighted
least-squares solution of ``K_r c = F_r p``. The reduced matrices are therefore not the paper's
"block rows", which cannot be square when there are more conditions than nodes.

Inertia. The projected mass ``W M_r`` is not symmetric; implicit Euler with it is unstable at
parts of the parameter bounds. The collocation model is therefore quasi-static (no mass;
``rho`` and ``eta1`` have no effect), which costs nothing at camera rate where the inertial
modes lie far above the frame rate. The default weak form (:mod:`core.model.galerkin`) keeps
a symmetric mass and is stable for every parameter.

Damping. The paper puts Rayleigh damping ``eta1 M + eta2 K`` on the PDE rows only. In the
quasi-static regime that applies at camera rate (inertial modes are above 100 Hz), the
continuum solution of that model is the static one at every instant, ``u(t) = u_s(p(t))``
whatever ``eta2``: the damping is invisible and any lag a discretization shows is a
discretization error. A Kelvin-Voigt body (viscous stress ``eta2 sigma(u_t)``, also in the
boundary tractions, and a foundation with the same retardation time) lags the pressure with
time constant ``eta2``, which is what makes ``eta2`` physical and identifiable. The default
``damping="kelvin_voigt"`` therefore damps every row except prescribed-displacement rows;
``damping="pde_rows"`` is the paper's literal choice.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.spatial import cKDTree

from core.errors import ModelError
from core.model.geometry import PatchGeometry
from core.model.mls import ShapeFunctions, shape_functions
from core.model.params import MaterialParams

__all__ = [
    "CollocationConfig",
    "CollocationSystem",
    "ReducedMatrices",
    "material_matrix",
    "strain_operator",
]

SideCondition = Literal["robin", "displacement"]
Damping = Literal["kelvin_voigt", "pde_rows"]


@dataclass(frozen=True)
class CollocationConfig:
    """Row weighting and damping of the least-squares collocation.

    Attributes
    ----------
    boundary_weight : float
        ``w_b``: weight of boundary rows.
    pde_weight : float
        ``w_p``: weight of PDE rows.
    reference_modulus_kpa : float
        ``E_ref``, kPa: fixed row scale, never changed by parameter identification.
    damping : {"kelvin_voigt", "pde_rows"}
        Which rows carry the Rayleigh damping (see the module docstring).
    """

    boundary_weight: float = 1.0
    pde_weight: float = 0.1
    reference_modulus_kpa: float = 30.0
    damping: Damping = "kelvin_voigt"


def material_matrix(E_kpa: float, nu: float) -> NDArray[np.float64]:
    """Isotropic material matrix ``D``, (6, 6) kPa, Voigt order xx, yy, zz, yz, xz, xy.

    Parameters
    ----------
    E_kpa : float
        Young's modulus, kPa.
    nu : float
        Poisson's ratio, in [0, 0.5).
    """
    if not (E_kpa > 0 and 0 <= nu < 0.5):
        raise ModelError(f"need E > 0 and 0 <= nu < 0.5, got E={E_kpa}, nu={nu}")
    lam = E_kpa * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E_kpa / (2 * (1 + nu))
    return lam * _D_LAMBDA + mu * _D_MU


def strain_operator() -> NDArray[np.float64]:
    """``L`` as constant matrices: ``L = sum_d L[d] d/dx_d``, shape (3, 6, 3)."""
    ld = np.zeros((3, 6, 3))
    for a in range(3):
        ld[a, a, a] = 1.0
    ld[2, 3, 1] = ld[1, 3, 2] = 1.0  # yz
    ld[2, 4, 0] = ld[0, 4, 2] = 1.0  # xz
    ld[1, 5, 0] = ld[0, 5, 1] = 1.0  # xy
    return ld


_D_LAMBDA = np.zeros((6, 6))
_D_LAMBDA[:3, :3] = 1.0
_D_MU = np.diag([2.0, 2.0, 2.0, 1.0, 1.0, 1.0])


def _q_tensor(dmat: NDArray[np.float64]) -> NDArray[np.float64]:
    """``Q[d, e] = L[d]^T D L[e]``, shape (3, 3, 3, 3) indexed (d, e, a, c)."""
    ld = strain_operator()
    return np.einsum("dia,ij,ejc->deac", ld, dmat, ld)


_Q_LAMBDA = _q_tensor(_D_LAMBDA)
_Q_MU = _q_tensor(_D_MU)


def _navier_rows(sf: ShapeFunctions, q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows of ``-L^T D L Phi``: (3 m, 3 n)."""
    h = sf.hessians_full()
    blk = -np.einsum("deac,pdei->paic", q, h)
    m, _, n, _ = blk.shape
    return blk.reshape(3 * m, 3 * n)


def _traction_rows(
    sf: ShapeFunctions, normals: NDArray[np.float64], q: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Rows of ``N D L Phi`` for unit normals (m, 3): (3 m, 3 n)."""
    blk = np.einsum("pd,deac,pei->paic", normals, q, sf.gradients)
    m, _, n, _ = blk.shape
    return blk.reshape(3 * m, 3 * n)


def _value_rows(values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows of ``Phi`` (kron with I3): (3 m, 3 n)."""
    m, n = values.shape
    return np.einsum("pi,ac->paic", values, np.eye(3)).reshape(3 * m, 3 * n)


@dataclass(frozen=True)
class ReducedMatrices:
    """Square matrices of ``M c'' + C c' + K c = F p + g`` (3n x 3n; F, g (3n,)).

    ``F`` is the load per kPa of pressure; ``g`` collects prescribed boundary data
    (validation only; zero for the heart model).
    """

    M: NDArray[np.float64]
    C: NDArray[np.float64]
    K: NDArray[np.float64]
    F: NDArray[np.float64]
    g: NDArray[np.float64]


def static_solve(red: ReducedMatrices, pressure_kpa: float,
                 singular_message: str) -> NDArray[np.float64]:
    """Static coefficients ``c`` (3n,): ``K c = F p + g`` by Cholesky.

    Raises ModelError with ``singular_message`` when ``K`` is not positive definite.
    """
    try:
        factor = cho_factor(red.K)
    except np.linalg.LinAlgError as exc:
        raise ModelError(singular_message) from exc
    return cho_solve(factor, red.F * pressure_kpa + red.g)


class CollocationSystem:
    """Scaled collocation rows of the model, affine in ``(lambda, mu, k)``.

    ``K_r = lambda K_lambda + mu K_mu + k K_k + K_0``, with ``K_0`` the prescribed-
    displacement rows. Shape functions and the parameter-free row blocks are computed once;
    :meth:`reduced` is then cheap for any parameters.

    Parameters
    ----------
    geometry : PatchGeometry
    side_condition : {"robin", "displacement"}
        Condition on the patch's sides.
    config : CollocationConfig or None
    """

    def __init__(
        self,
        geometry: PatchGeometry,
        *,
        side_condition: SideCondition = "robin",
        config: CollocationConfig | None = None,
    ) -> None:
        if side_condition not in ("robin", "displacement"):
            raise ModelError(f"side_condition must be 'robin' or 'displacement', got "
                             f"{side_condition!r}")
        self.geometry = geometry
        self.side_condition: SideCondition = side_condition
        self.config = config or CollocationConfig()
        cfg = self.config
        g = geometry
        nodes, metrics = g.nodes_mm, g.support_metrics
        dist, _ = cKDTree(nodes).query(nodes, k=2)
        self.h_mm = float(np.median(dist[:, 1]))
        self.length_mm = g.wall_thickness_mm
        e_ref, ell, wb = cfg.reference_modulus_kpa, self.length_mm, cfg.boundary_weight
        # PDE rows: ell^2/E_ref, times sqrt(h/ell) for their density (a volume against a
        # surface sampling), so that the discrete sum mimics a fixed continuous functional.
        s_pde = cfg.pde_weight * ell**2 / e_ref * np.sqrt(self.h_mm / ell)
        s_bc = wb * ell / e_ref

        sf_pde = shape_functions(g.pde_points_mm, nodes, metrics, order=g.basis_order)
        sf_out = shape_functions(nodes[g.is_outer], nodes, metrics, order=g.basis_order)
        sf_in = shape_functions(nodes[g.is_inner], nodes, metrics, order=g.basis_order)
        n_outer, n_wall = g.node_normals[g.is_outer], -g.node_normals[g.is_inner]
        blocks_lam = [
            s_pde * _navier_rows(sf_pde, _Q_LAMBDA),
            s_bc * _traction_rows(sf_out, n_outer, _Q_LAMBDA),
            s_bc * _traction_rows(sf_in, n_wall, _Q_LAMBDA),
        ]
        blocks_mu = [
            s_pde * _navier_rows(sf_pde, _Q_MU),
            s_bc * _traction_rows(sf_out, n_outer, _Q_MU),
            s_bc * _traction_rows(sf_in, n_wall, _Q_MU),
        ]
        m_pde = 3 * g.pde_points_mm.shape[0]
        m_out, m_in = 3 * int(g.is_outer.sum()), 3 * int(g.is_inner.sum())
        n3 = 3 * g.n_nodes
        # Load per kPa on the inner wall: N sigma = -p n_out.
        load = np.zeros(m_pde + m_out + m_in)
        load[m_pde + m_out :] = -s_bc * n_wall.reshape(-1)

        side_pts = nodes[g.is_side]
        self.side_points_mm = side_pts
        self.side_normals = g.side_normals[g.is_side]
        m_side = 3 * side_pts.shape[0]
        self._side_slice = slice(m_pde + m_out + m_in, m_pde + m_out + m_in + m_side)
        zeros_side = np.zeros((m_side, n3))
        if m_side:
            sf_side = shape_functions(side_pts, nodes, metrics, order=g.basis_order)
            phi_side = _value_rows(sf_side.values)
        else:
            phi_side = zeros_side
        if side_condition == "robin":
            s_side = s_bc
            blocks_lam.append(s_side * _traction_rows(sf_side, self.side_normals, _Q_LAMBDA)
                              if m_side else zeros_side)
            blocks_mu.append(s_side * _traction_rows(sf_side, self.side_normals, _Q_MU)
                             if m_side else zeros_side)
            k_rows, zero_rows = s_side * phi_side, zeros_side
        else:
            s_side = wb
            blocks_lam.append(zeros_side)
            blocks_mu.append(zeros_side)
            k_rows, zero_rows = zeros_side, s_side * phi_side
        self._side_scale = s_side
        m_bc = m_out + m_in
        self.K_lambda = np.vstack(blocks_lam)
        self.K_mu = np.vstack(blocks_mu)
        self.K_k = np.vstack([np.zeros((m_pde + m_bc, n3)), k_rows])
        self.K_0 = np.vstack([np.zeros((m_pde + m_bc, n3)), zero_rows])
        self.F_rows = np.concatenate([load, np.zeros(m_side)])
        self.M_rows = np.vstack(
            [s_pde * _value_rows(sf_pde.values), np.zeros((m_bc + m_side, n3))]
        )
        self.pde_row_mask = np.zeros(self.K_lambda.shape[0], dtype=bool)
        self.pde_row_mask[:m_pde] = True
        self.n_rows = int(self.K_lambda.shape[0])
        self.n_unknowns = n3
        self.condition_mls_max = float(
            max(sf_pde.condition.max(), sf_out.condition.max(), sf_in.condition.max())
        )

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def coefficients(params: MaterialParams) -> NDArray[np.float64]:
        """``(lambda, mu, k)`` of the affine decomposition, (3,) in kPa, kPa, kPa/mm."""
        return np.array(
            [params.lame_lambda_kpa, params.shear_modulus_kpa,
             params.foundation_stiffness_kpa_per_mm]
        )

    def stiffness_rows(self, params: MaterialParams) -> NDArray[np.float64]:
        """Scaled rectangular stiffness ``K_r``, (m, 3n)."""
        lam, mu, k = self.coefficients(params)
        return lam * self.K_lambda + mu * self.K_mu + k * self.K_k + self.K_0

    @cached_property
    def _grams(self) -> dict[str, NDArray[np.float64]]:
        """Products of the parameter-free blocks, computed once (used by :meth:`reduced`).

        ``K_k`` and ``K_0`` live on the side rows and ``M_r`` on the PDE rows only, so their
        products are taken over those rows.
        """
        side, pde = self._side_slice, slice(0, int(self.pde_row_mask.sum()))
        full = {"l": self.K_lambda, "m": self.K_mu}
        sparse = {"k": self.K_k[side], "0": self.K_0[side]}
        out: dict[str, NDArray[np.float64]] = {}
        out["ll"] = full["l"].T @ full["l"]
        out["lm"] = full["l"].T @ full["m"]
        out["mm"] = full["m"].T @ full["m"]
        for a, blk in full.items():
            for b, sblk in sparse.items():
                out[a + b] = blk[side].T @ sblk
            out["M" + a] = blk[pde].T @ self.M_rows[pde]
            out["F" + a] = blk.T @ self.F_rows
        for a, sblk in sparse.items():
            out["M" + a] = np.zeros_like(out["Ml"])
            out["F" + a] = sblk.T @ self.F_rows[side]
        out["kk"] = sparse["k"].T @ sparse["k"]
        out["k0"] = sparse["k"].T @ sparse["0"]
        out["00"] = sparse["0"].T @ sparse["0"]
        if self.config.damping == "pde_rows":
            for a, blk in full.items():
                for b, blk2 in full.items():
                    out["P" + a + b] = blk[pde].T @ blk2[pde]
            for a in sparse:
                for b in full:
                    out["P" + a + b] = np.zeros_like(out["ll"])
        return out

    kind = "collocation"

    @property
    def blocks(self) -> dict[str, NDArray[np.float64]]:
        """Parameter-free products of the row blocks (see :meth:`reduced_from_blocks`)."""
        return self._grams

    def reduced_from_blocks(
        self, blocks: dict[str, NDArray[np.float64]], params: MaterialParams
    ) -> ReducedMatrices:
        """Assemble ``M, C, K, F`` from (possibly projected) :attr:`blocks`."""
        gm = blocks
        theta = dict(zip("lmk", self.coefficients(params), strict=True))
        theta["0"] = 1.0
        keys = "lmk0"

        def gram(a: str, b: str) -> NDArray[np.float64]:
            return gm[a + b] if a + b in gm else gm[b + a].T

        K = sum(theta[a] * theta[b] * gram(a, b) for a in keys for b in keys)
        # The projected mass W M_r is not symmetric, and with it implicit Euler is unstable
        # at parts of PARAM_BOUNDS (spectral radius up to ~40 on the paper layout). Inertia
        # is negligible at camera rate (inertial modes above 100 Hz), so the collocation
        # model is quasi-static: no mass, rho and eta1 without effect.
        M = 0.0 * gm["Ml"]
        F = sum(theta[a] * gm["F" + a] for a in keys)
        if self.config.damping == "kelvin_voigt":
            Kd = sum(theta[a] * theta[b] * gram(a, b) for a in keys for b in "lmk")
        else:
            Kd = sum(theta[a] * theta[b] * gm["P" + a + b] for a in keys for b in "lm")
        C = params.eta1 * M + params.eta2 * Kd
        F = np.asarray(F)
        return ReducedMatrices(M=np.asarray(M), C=np.asarray(C), K=np.asarray(K), F=F,
                               g=np.zeros_like(F))

    def reduced(
        self, params: MaterialParams, side_data: NDArray[np.float64] | None = None
    ) -> ReducedMatrices:
        """Square matrices for the given parameters.

        Parameters
        ----------
        params : MaterialParams
        side_data : (3 S,) float64 or None
            Right-hand side of the side rows, interleaved per side node: the prescribed
            displacement (mm) or the Robin data ``t_r / alpha`` (kPa). None: zero.

        Returns
        -------
        ReducedMatrices
        """
        red = self.reduced_from_blocks(self._grams, params)
        if side_data is None:
            return red
        rhs = np.zeros(self.n_rows)
        data = np.asarray(side_data, dtype=float).reshape(-1)
        if data.shape[0] != self._side_slice.stop - self._side_slice.start:
            raise ModelError("side_data must have 3 entries per side node")
        rhs[self._side_slice] = self._side_scale * data
        g = self.stiffness_rows(params).T @ rhs
        return ReducedMatrices(M=red.M, C=red.C, K=red.K, F=red.F, g=g)

    def static_coefficients(
        self,
        params: MaterialParams,
        pressure_kpa: float,
        side_data: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """Weighted least-squares static solution ``c`` (3n,) for a pressure (kPa)."""
        return static_solve(
            self.reduced(params, side_data), pressure_kpa,
            "the collocated stiffness is singular: the patch is not held (no Robin or "
            "displacement side, or zero foundation stiffness)")
