"""Galerkin (weak-form) discretization of the same boundary-value problem, on the MLS space.

The paper collocates the strong form (Dirac test functions). With quadratic or cubic MLS
functions that is consistent but poorly accurate for the response that matters here: a wall
held at its border and lifted by a pressure bends, and bending balances large stress
gradients against a small load, which second derivatives of MLS functions resolve badly. On a
clamped slab (10 mm, 42 mm wide) the least-squares collocation gives a deflection an order of
magnitude too small even though it reproduces quadratic fields exactly
(``benchmarks/model.py`` prints the comparison). The weak form needs first derivatives only,
gives symmetric positive definite matrices, a symmetric mass matrix and the energy balance
that makes the pressure's work positive by construction:

- ``K = int B^T D B dV + k int_sides Phi^T Phi dA`` (``B = L Phi``), affine in
  ``(lambda, mu, k)``;
- ``M = rho int Phi^T Phi dV``; ``C = eta1 M + eta2 K`` (Kelvin-Voigt body on a Kelvin-Voigt
  foundation, see :mod:`core.model.collocation` on why the boundary terms are damped too);
- ``F = int_inner Phi^T n dA`` per kPa: the pressure ``p`` pushes the inner wall along the
  outward surface normal ``n`` (towards the cameras); the outer surface is traction-free
  (natural); Robin sides ``N sigma + k u = t_r`` enter as ``k int Phi^T Phi`` and
  ``int Phi^T t_r``; a prescribed side displacement (validation only) by a penalty
  ``gamma E_ref / ell``.

Quadrature: the tangent-plane Delaunay triangles of the node columns (3-point rule) times
Gauss-Legendre points through each layer interval, mapped onto the wall with the exact
volume element of the sphere's parallel surfaces, ``dV = (1 - kappa z)^2 / n_z ds dz``; the
sides by Gauss points along the hull edges times the same through-wall points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import Delaunay

from core.errors import ModelError
from core.model.collocation import _Q_LAMBDA, _Q_MU, ReducedMatrices, static_solve
from core.model.geometry import PatchGeometry, _hull_edges
from core.model.mls import shape_functions
from core.model.params import MaterialParams

__all__ = ["GalerkinConfig", "GalerkinSystem"]

_TRI_POINTS = np.array([[1 / 6, 1 / 6], [2 / 3, 1 / 6], [1 / 6, 2 / 3]])
_TRI_WEIGHTS = np.array([1 / 3, 1 / 3, 1 / 3])


@dataclass(frozen=True)
class GalerkinConfig:
    """Quadrature and penalty settings.

    Attributes
    ----------
    gauss_per_layer : int
        Gauss-Legendre points through each node-layer interval (at least 4 in total).
    edge_points : int
        Gauss points per side segment along the hull border.
    penalty : float
        ``gamma`` of the displacement penalty (validation only), times ``E_ref / ell``.
    reference_modulus_kpa : float
        ``E_ref`` of the penalty, kPa.
    """

    gauss_per_layer: int = 2
    edge_points: int = 3
    penalty: float = 1e4
    reference_modulus_kpa: float = 30.0


def _gauss(a: float, b: float, n: int) -> tuple[NDArray, NDArray]:
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (b - a) * x + 0.5 * (b + a), 0.5 * (b - a) * w


class GalerkinSystem:
    """Weak-form matrices of the model, affine in ``(lambda, mu, k)``.

    Same interface as :class:`~core.model.collocation.CollocationSystem`: :meth:`reduced`,
    :meth:`static_coefficients`, :meth:`coefficients`, ``blocks``.
    """

    kind = "galerkin"

    def __init__(
        self,
        geometry: PatchGeometry,
        *,
        side_condition: Literal["robin", "displacement"] = "robin",
        config: GalerkinConfig | None = None,
    ) -> None:
        if side_condition not in ("robin", "displacement"):
            raise ModelError(f"side_condition must be 'robin' or 'displacement', got "
                             f"{side_condition!r}")
        self.geometry = geometry
        self.side_condition = side_condition
        self.config = cfg = config or GalerkinConfig()
        g = geometry
        surf = g.surface
        t = g.wall_thickness_mm
        kappa = surf.curvature_per_mm
        n = g.n_nodes
        order = g.basis_order

        depths = np.unique(np.round(g.node_depth_mm, 12))
        nz = max(4, cfg.gauss_per_layer * (len(depths) - 1))
        per = max(cfg.gauss_per_layer, int(np.ceil(nz / (len(depths) - 1))))
        zq, wz = [], []
        for a, b in zip(depths[:-1], depths[1:], strict=True):
            x, w = _gauss(float(a), float(b), per)
            zq.append(x)
            wz.append(w)
        zq_all, wz_all = np.concatenate(zq), np.concatenate(wz)

        # Volume quadrature.
        columns = np.unique(np.round(g.node_tangent_mm, 9), axis=0)
        tri = Delaunay(columns).simplices
        a, b, c = columns[tri[:, 0]], columns[tri[:, 1]], columns[tri[:, 2]]
        area = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                            - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
        keep = area > 1e-12 * area.max()
        a, b, c, area = a[keep], b[keep], c[keep], area[keep]
        s_q = (a[:, None] + _TRI_POINTS[None, :, :1] * (b - a)[:, None]
               + _TRI_POINTS[None, :, 1:] * (c - a)[:, None]).reshape(-1, 2)
        w_s = (area[:, None] * _TRI_WEIGHTS[None]).reshape(-1)
        n_local = surf.normals_local(s_q)
        jac_s = 1.0 / n_local[:, 2]
        surf_pts, normals = surf.surface_points(s_q), surf.normals(s_q)
        vol_pts = (surf_pts[:, None, :] - zq_all[None, :, None] * normals[:, None, :])
        vol_w = (w_s * jac_s)[:, None] * wz_all[None, :] * (1 - kappa * zq_all[None, :]) ** 2
        vol_pts, vol_w = vol_pts.reshape(-1, 3), vol_w.reshape(-1)

        # Inner wall quadrature (depth t).
        in_pts = surf_pts - t * normals
        in_w = w_s * jac_s * (1 - kappa * t) ** 2

        # Side quadrature: Gauss points along the hull edges times through-wall points.
        hull = g.hull_tangent_mm
        start, edge_n2 = _hull_edges(hull)
        stop = np.roll(hull, -1, axis=0)
        spacing = float(np.median(np.linalg.norm(np.diff(columns[tri[:, :2]], axis=1), axis=2)))
        s_side, n2_side, w_len = [], [], []
        ue, we = np.polynomial.legendre.leggauss(cfg.edge_points)
        for p0, p1, n2 in zip(start, stop, edge_n2, strict=True):
            k = max(1, int(np.ceil(np.linalg.norm(p1 - p0) / spacing)))
            for j in range(k):
                q0, q1 = p0 + (p1 - p0) * j / k, p0 + (p1 - p0) * (j + 1) / k
                pts2 = 0.5 * (q0 + q1) + 0.5 * ue[:, None] * (q1 - q0)
                length = np.linalg.norm(surf.surface_points(q1[None])
                                        - surf.surface_points(q0[None]))
                s_side.append(pts2)
                n2_side.append(np.tile(n2, (len(ue), 1)))
                w_len.append(0.5 * we * length)
        s_side_a, w_len_a = np.vstack(s_side), np.concatenate(w_len)
        n2_a = np.vstack(n2_side)
        sn = surf.normals(s_side_a)
        side_dir = n2_a @ surf.axes_world[:2]
        side_dir -= np.sum(side_dir * sn, axis=1, keepdims=True) * sn
        side_dir /= np.linalg.norm(side_dir, axis=1, keepdims=True)
        sp = surf.surface_points(s_side_a)
        side_pts = (sp[:, None, :] - zq_all[None, :, None] * sn[:, None, :]).reshape(-1, 3)
        side_w = (w_len_a[:, None] * wz_all[None, :] * (1 - kappa * zq_all[None, :])).reshape(-1)
        self.side_points_mm = side_pts
        self.side_normals = np.repeat(side_dir, len(zq_all), axis=0)
        self.side_weights = side_w
        self.volume_mm3 = float(vol_w.sum())
        self.inner_area_mm2 = float(in_w.sum())
        self.side_area_mm2 = float(side_w.sum())

        nodes, metrics = g.nodes_mm, g.support_metrics
        sf_v = shape_functions(vol_pts, nodes, metrics, order=order)
        sf_in = shape_functions(in_pts, nodes, metrics, order=order)
        sf_side = shape_functions(side_pts, nodes, metrics, order=order)
        grads = sf_v.gradients  # (q, 3, n)
        wg = grads * vol_w[:, None, None]
        gde = np.einsum("qdi,qej->deij", wg, grads, optimize=True)
        self.K_lambda = np.einsum("deac,deij->iajc", _Q_LAMBDA, gde).reshape(3 * n, 3 * n)
        self.K_mu = np.einsum("deac,deij->iajc", _Q_MU, gde).reshape(3 * n, 3 * n)
        eye = np.eye(3)
        mass = (sf_v.values * vol_w[:, None]).T @ sf_v.values
        self.M_unit = np.einsum("ij,ac->iajc", mass, eye).reshape(3 * n, 3 * n)
        gram_side = (sf_side.values * side_w[:, None]).T @ sf_side.values
        self.K_k = np.einsum("ij,ac->iajc", gram_side, eye).reshape(3 * n, 3 * n)
        self.F = np.einsum("q,qi,qa->ia", in_w, sf_in.values,
                           surf.normals(s_q)).reshape(-1)
        self._side_values = sf_side.values
        self._penalty = cfg.penalty * cfg.reference_modulus_kpa / t
        self.n_unknowns = 3 * n
        self.h_mm = spacing

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def coefficients(params: MaterialParams) -> NDArray[np.float64]:
        """``(lambda, mu, k)``, kPa, kPa, kPa/mm."""
        return np.array([params.lame_lambda_kpa, params.shear_modulus_kpa,
                         params.foundation_stiffness_kpa_per_mm])

    @property
    def blocks(self) -> dict[str, NDArray[np.float64]]:
        """Parameter-free matrices: ``l``, ``m``, ``k``, ``M`` (3n, 3n) and ``F`` (3n,)."""
        return {"l": self.K_lambda, "m": self.K_mu, "k": self.K_k, "M": self.M_unit,
                "F": self.F}

    def reduced_from_blocks(
        self, blocks: dict[str, NDArray[np.float64]], params: MaterialParams
    ) -> ReducedMatrices:
        """Assemble ``M, C, K, F`` from (possibly projected) :attr:`blocks`."""
        lam, mu, k = self.coefficients(params)
        if self.side_condition == "displacement":
            k = self._penalty
        K = lam * blocks["l"] + mu * blocks["m"] + k * blocks["k"]
        M = params.rho_kg_mm3 * blocks["M"]
        C = params.eta1 * M + params.eta2 * K
        return ReducedMatrices(M=M, C=C, K=K, F=blocks["F"].copy(),
                               g=np.zeros_like(blocks["F"]))

    def reduced(
        self, params: MaterialParams, side_data: NDArray[np.float64] | None = None
    ) -> ReducedMatrices:
        """Matrices for the given parameters.

        Parameters
        ----------
        params : MaterialParams
        side_data : (S, 3) float64 or None
            At :attr:`side_points_mm`: the prescribed displacement (mm) or the Robin data
            ``t_r / alpha`` (kPa). None: zero.
        """
        red = self.reduced_from_blocks(self.blocks, params)
        if side_data is None:
            return red
        data = np.asarray(side_data, dtype=float).reshape(-1, 3)
        if data.shape[0] != self.side_points_mm.shape[0]:
            raise ModelError("side_data must have one row per side quadrature point")
        scale = self._penalty if self.side_condition == "displacement" else 1.0
        g = scale * np.einsum("q,qi,qa->ia", self.side_weights, self._side_values,
                              data).reshape(-1)
        return ReducedMatrices(M=red.M, C=red.C, K=red.K, F=red.F, g=g)

    def static_coefficients(
        self,
        params: MaterialParams,
        pressure_kpa: float,
        side_data: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """Static solution ``c`` (3n,) for a pressure (kPa)."""
        return static_solve(
            self.reduced(params, side_data), pressure_kpa,
            "the stiffness is singular: the patch is not held (zero foundation stiffness) "
            "or the MLS space is degenerate")
