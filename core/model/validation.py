"""Validation of the discretized model (weak form or collocation) against exact elasticity.

Lame's thick-walled sphere (inner radius ``a``, outer ``b``, internal pressure ``p``,
traction-free outside) has the exact radial displacement ``u_r = A r + B / r^2`` with

``A = p a^3 / ((b^3 - a^3)(3 lambda + 2 mu))``, ``B = p a^3 b^3 / (4 mu (b^3 - a^3))``.

A cap of it (landmarks on the outer sphere within a half-angle) is exactly the model's body:
its outer surface is traction-free, its inner wall carries the pressure, and on its sides the
exact field is prescribed, either

- ``"displacement"``: ``u = u_exact``, or
- ``"robin"``: the model's Robin operator ``N sigma + k u = t_r`` with the data
  ``t_r = N sigma_exact + k u_exact``, which the exact field satisfies exactly. (No nonzero
  Lame field satisfies a *homogeneous* Robin condition on a cone: there ``N sigma`` is
  tangential and ``u`` radial. The inhomogeneous data test the very rows the heart model
  uses on its sides.)

The Lame cap is mostly driven by its side data: even a model that gets the pressure's own
effect wrong (the collocation, whose pressure response is far too stiff in bending) stays
within a few per cent there. :class:`SlabCase` therefore adds an exact solution whose answer
*is* the pressure's bending response: a flat wall loaded from below, held by its sides.

The error measure is the relative RMS error of the displacement on the outer surface, over
points that cover the intervention area.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from core.model.collocation import CollocationConfig, CollocationSystem
from core.model.galerkin import GalerkinSystem
from core.model.geometry import LayoutConfig, PatchGeometry, build_geometry
from core.model.mls import shape_functions
from core.model.params import MaterialParams

__all__ = [
    "LameCase",
    "SlabCase",
    "slab_displacement",
    "slab_error",
    "slab_landmarks",
    "slab_stress",
    "cap_landmarks",
    "lame_cap_error",
    "lame_displacement",
    "lame_stress",
]


@dataclass(frozen=True)
class LameCase:
    """A pressurized thick-walled sphere and the cap cut from it.

    Attributes
    ----------
    inner_radius_mm, outer_radius_mm : float
        ``a`` and ``b``, mm; the wall thickness is ``b - a``.
    half_angle_deg : float
        Half opening angle of the cap, degrees.
    pressure_kpa : float
        Internal pressure, kPa.
    params : MaterialParams
        Material (``E``, ``nu``) and foundation stiffness of the Robin variant.
    """

    inner_radius_mm: float = 40.0
    outer_radius_mm: float = 50.0
    half_angle_deg: float = 25.0
    pressure_kpa: float = 2.0
    params: MaterialParams = MaterialParams(E_kpa=30.0, nu=0.45, beta=0.5)


def _lame_ab(case: LameCase) -> tuple[float, float]:
    a, b, p = case.inner_radius_mm, case.outer_radius_mm, case.pressure_kpa
    lam, mu = case.params.lame_lambda_kpa, case.params.shear_modulus_kpa
    cube = b**3 - a**3
    return p * a**3 / (cube * (3 * lam + 2 * mu)), p * a**3 * b**3 / (4 * mu * cube)


def lame_displacement(case: LameCase, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """Exact displacement (N, 3) mm at points (N, 3) mm; sphere centred at the origin."""
    x = np.atleast_2d(np.asarray(points_mm, dtype=float))
    A, B = _lame_ab(case)
    r = np.linalg.norm(x, axis=1, keepdims=True)
    return (A + B / r**3) * x


def lame_stress(case: LameCase, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """Exact Cauchy stress (N, 3, 3) kPa at points (N, 3) mm."""
    x = np.atleast_2d(np.asarray(points_mm, dtype=float))
    A, B = _lame_ab(case)
    lam, mu = case.params.lame_lambda_kpa, case.params.shear_modulus_kpa
    r = np.linalg.norm(x, axis=1)
    srr = (3 * lam + 2 * mu) * A - 4 * mu * B / r**3
    stt = (3 * lam + 2 * mu) * A + 2 * mu * B / r**3
    er = x / r[:, None]
    return stt[:, None, None] * np.eye(3) + (srr - stt)[:, None, None] * (
        er[:, :, None] * er[:, None, :]
    )


def _fibonacci_cap(n: int, radius: float, half_angle: float) -> NDArray[np.float64]:
    """``n`` nearly uniform points on a spherical cap around +z (area-uniform spiral)."""
    k = np.arange(n) + 0.5
    cos_t = 1.0 - (1.0 - np.cos(half_angle)) * k / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    sin_t = np.sqrt(1.0 - cos_t**2)
    return radius * np.column_stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])


def cap_landmarks(
    case: LameCase, n_landmarks: int = 30, *, n_border: int | None = None
) -> NDArray[np.float64]:
    """Landmarks on the outer sphere of a cap: a border ring and an interior spiral.

    Parameters
    ----------
    case : LameCase
    n_landmarks : int
        Total number of landmarks.
    n_border : int or None
        Landmarks on the rim (default about a third).

    Returns
    -------
    (n_landmarks, 3) float64, mm
    """
    nb = n_border if n_border is not None else max(6, n_landmarks // 3)
    theta0 = np.radians(case.half_angle_deg)
    b = case.outer_radius_mm
    phi = 2 * np.pi * np.arange(nb) / nb
    ring = b * np.column_stack(
        [np.sin(theta0) * np.cos(phi), np.sin(theta0) * np.sin(phi),
         np.full(nb, np.cos(theta0))]
    )
    inner = _fibonacci_cap(n_landmarks - nb, b, 0.85 * theta0)
    return np.vstack([ring, inner])


def lame_cap_error(
    case: LameCase = LameCase(),
    *,
    layout: Literal["paper", "refined"] = "paper",
    layout_config: LayoutConfig | None = None,
    collocation_config: CollocationConfig | None = None,
    side: Literal["displacement", "robin"] = "displacement",
    n_landmarks: int = 30,
    n_eval: int = 400,
    method: Literal["galerkin", "collocation"] = "galerkin",
) -> dict[str, float]:
    """Relative error of the model's static outer-surface displacement on a Lame cap.

    ``method`` picks the discretization; ``layout``/``layout_config`` the nodes.

    Returns
    -------
    dict
        ``relative_error`` (RMS over outer-surface points inside the hull, relative to the
        RMS of the exact displacement), ``max_relative_error``, ``n_nodes``, ``n_states``
        (``6 n``), ``n_rows`` (collocation rows).
    """
    landmarks = cap_landmarks(case, n_landmarks)
    geometry = build_geometry(
        landmarks,
        normal_hint=np.array([0.0, 0.0, 1.0]),
        wall_thickness_mm=case.outer_radius_mm - case.inner_radius_mm,
        layout=layout,
        config=layout_config,
    )
    system = _system(geometry, side, method, collocation_config)
    side_data = _side_data(case, system, side)
    coef = system.static_coefficients(case.params, case.pressure_kpa, side_data)
    pts = _fibonacci_cap(n_eval, case.outer_radius_mm, np.radians(case.half_angle_deg))
    pts = pts[geometry.contains(pts, tolerance_mm=0.0)]
    u_model = displacement_at(geometry, coef, pts)
    u_exact = lame_displacement(case, pts)
    err = np.linalg.norm(u_model - u_exact, axis=1)
    scale = np.sqrt(np.mean(np.sum(u_exact**2, axis=1)))
    return {
        "relative_error": float(np.sqrt(np.mean(err**2)) / scale),
        "max_relative_error": float(err.max() / scale),
        "n_nodes": geometry.n_nodes,
        "n_states": 6 * geometry.n_nodes,
    }


def _system(
    geometry: PatchGeometry, side: str, method: str, config: CollocationConfig | None
) -> CollocationSystem | GalerkinSystem:
    if method == "collocation":
        return CollocationSystem(geometry, side_condition=side, config=config)  # type: ignore[arg-type]
    return GalerkinSystem(geometry, side_condition=side)  # type: ignore[arg-type]


def displacement_at(
    geometry: PatchGeometry, coefficients: NDArray[np.float64], points_mm: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``u = Phi(x) c`` at points (N, 3) mm for coefficients (3n,) -> (N, 3) mm."""
    sf = shape_functions(
        points_mm, geometry.nodes_mm, geometry.support_metrics, order=geometry.basis_order
    )
    return sf.values @ np.asarray(coefficients).reshape(-1, 3)


def _side_data(
    case: LameCase, system: CollocationSystem | GalerkinSystem, side: str
) -> NDArray[np.float64]:
    pts = system.side_points_mm
    u = lame_displacement(case, pts)
    if side == "displacement":
        return u.reshape(-1)
    sigma = lame_stress(case, pts)
    traction = np.einsum("pab,pb->pa", sigma, system.side_normals)
    k = case.params.foundation_stiffness_kpa_per_mm
    return (traction + k * u).reshape(-1)


@dataclass(frozen=True)
class SlabCase:
    """A flat wall loaded by pressure from below, in plane strain along world x.

    The exact field is the classical polynomial (Airy stress function) solution of a beam of
    depth ``t`` under a uniform load on one face: with ``y = z + t/2`` (``z`` from 0 at the
    traction-free outer surface to ``-t`` at the inner wall), ``c = t/2``, ``I = 2 c^3/3``,

    ``s_x = q/(2I) [(L^2 - x^2) y + 2 y^3/3 - 2 c^2 y/5]``,
    ``s_y = -q/(2I) (y^3/3 - c^2 y + 2 c^3/3)``, ``t_xy = -q/(2I) (c^2 - y^2) x``,

    so that ``s_y = -q`` and ``t_xy = 0`` on the inner wall and the outer surface is free.
    The displacement follows by integrating the plane-strain strains (closed form below).
    Unlike the Lame cap, the response here is bending, carried by transverse shear to the
    sides: the mechanism by which the pressure lifts a patch held at its border.

    Attributes
    ----------
    thickness_mm : float
    half_length_mm : float
        ``L`` of the stress function (sets the end moments), mm.
    radius_mm : float
        Radius of the circular patch (landmarks), mm.
    pressure_kpa : float
    params : MaterialParams
    """

    thickness_mm: float = 10.0
    half_length_mm: float = 21.0
    radius_mm: float = 21.0
    pressure_kpa: float = 1.0
    params: MaterialParams = MaterialParams(E_kpa=30.0, nu=0.3, beta=0.5)


def slab_displacement(case: SlabCase, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """Exact displacement (N, 3) mm of :class:`SlabCase` at points (N, 3) mm."""
    p = np.atleast_2d(np.asarray(points_mm, dtype=float))
    q, E, nu = case.pressure_kpa, case.params.E_kpa, case.params.nu
    c, L = 0.5 * case.thickness_mm, case.half_length_mm
    x, y = p[:, 0], p[:, 2] + c
    ux = q * x * (
        15 * L**2 * y * (1 - nu**2) + 10 * c**3 * nu * (1 + nu)
        - c**2 * y * (9 * nu**2 + 15 * nu + 6) + 5 * y**3 * (2 + nu - nu**2)
        - 5 * x**2 * y * (1 - nu**2)
    ) / (20 * E * c**3)
    uz = q * (
        -40 * c**3 * y * (1 - nu**2) + 5 * x**4 * (1 - nu**2)
        - x**2 * (30 * L**2 * (1 - nu**2) - 18 * c**2 * nu**2 + 30 * c**2 * nu + 48 * c**2)
        - 5 * y**4 * (1 + nu) ** 2
        + y**2 * (-30 * L**2 * nu * (1 + nu) - 18 * c**2 * nu**2 + 12 * c**2 * nu + 30 * c**2
                  + 30 * nu * (1 + nu) * x**2)
    ) / (80 * E * c**3)
    return np.column_stack([ux, np.zeros_like(ux), uz])


def slab_stress(case: SlabCase, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """Exact Cauchy stress (N, 3, 3) kPa of :class:`SlabCase` (plane strain)."""
    p = np.atleast_2d(np.asarray(points_mm, dtype=float))
    q, nu = case.pressure_kpa, case.params.nu
    c, L = 0.5 * case.thickness_mm, case.half_length_mm
    x, y = p[:, 0], p[:, 2] + c
    inertia = 2 * c**3 / 3
    sx = q / (2 * inertia) * ((L**2 - x**2) * y + 2 * y**3 / 3 - 2 * c**2 * y / 5)
    sy = -q / (2 * inertia) * (y**3 / 3 - c**2 * y + 2 * c**3 / 3)
    txy = -q / (2 * inertia) * (c**2 - y**2) * x
    out = np.zeros((p.shape[0], 3, 3))
    out[:, 0, 0], out[:, 2, 2], out[:, 1, 1] = sx, sy, nu * (sx + sy)
    out[:, 0, 2] = out[:, 2, 0] = txy
    return out


def slab_landmarks(case: SlabCase, n_landmarks: int = 30) -> NDArray[np.float64]:
    """Landmarks on the flat outer surface ``z = 0``: a rim ring and an interior spiral."""
    nb = max(6, n_landmarks // 3)
    phi = 2 * np.pi * np.arange(nb) / nb
    ring = case.radius_mm * np.column_stack([np.cos(phi), np.sin(phi)])
    k = np.arange(n_landmarks - nb) + 0.5
    r = 0.85 * case.radius_mm * np.sqrt(k / (n_landmarks - nb))
    ang = np.pi * (3.0 - np.sqrt(5.0)) * k
    inner = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
    xy = np.vstack([ring, inner])
    return np.column_stack([xy, np.zeros(len(xy))])


def slab_error(
    case: SlabCase = SlabCase(),
    *,
    layout: Literal["paper", "refined"] = "refined",
    layout_config: LayoutConfig | None = None,
    collocation_config: CollocationConfig | None = None,
    side: Literal["displacement", "robin"] = "robin",
    n_landmarks: int = 30,
    method: Literal["galerkin", "collocation"] = "galerkin",
) -> dict[str, float]:
    """Relative error of the outer-surface displacement on :class:`SlabCase`.

    Rigid motions are part of the exact field; the error is measured on the displacement
    relative to the patch centre's outer point, so a test cannot pass by matching a rigid
    translation alone. Returns the same keys as :func:`lame_cap_error`.
    """
    landmarks = slab_landmarks(case, n_landmarks)
    geometry = build_geometry(
        landmarks, normal_hint=np.array([0.0, 0.0, 1.0]),
        wall_thickness_mm=case.thickness_mm, layout=layout, config=layout_config,
    )
    system = _system(geometry, side, method, collocation_config)
    pts = system.side_points_mm
    u = slab_displacement(case, pts)
    if side == "displacement":
        data = u.reshape(-1)
    else:
        traction = np.einsum("pab,pb->pa", slab_stress(case, pts), system.side_normals)
        data = (traction + case.params.foundation_stiffness_kpa_per_mm * u).reshape(-1)
    coef = system.static_coefficients(case.params, case.pressure_kpa, data)
    ev = geometry.nodes_mm[geometry.is_outer]
    centre = np.zeros((1, 3))
    u_model = displacement_at(geometry, coef, ev) - displacement_at(geometry, coef, centre)
    u_exact = slab_displacement(case, ev) - slab_displacement(case, centre)
    err = np.linalg.norm(u_model - u_exact, axis=1)
    scale = np.sqrt(np.mean(np.sum(u_exact**2, axis=1)))
    return {
        "relative_error": float(np.sqrt(np.mean(err**2)) / scale),
        "max_relative_error": float(err.max() / scale),
        "n_nodes": geometry.n_nodes,
        "n_states": 6 * geometry.n_nodes,
    }
