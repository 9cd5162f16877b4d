"""Material matrix, collocation rows and weak-form matrices."""

from __future__ import annotations

import numpy as np
import pytest

from core.model.collocation import CollocationSystem, material_matrix
from core.model.galerkin import GalerkinSystem
from core.model.geometry import LayoutConfig, build_geometry
from core.model.params import MaterialParams
from core.model.validation import LameCase, SlabCase, cap_landmarks, displacement_at, slab_landmarks


def test_material_matrix_is_the_inverse_compliance() -> None:
    E, nu = 27.0, 0.37
    S = np.zeros((6, 6))
    S[:3, :3] = -nu / E
    S[np.arange(3), np.arange(3)] = 1 / E
    S[np.arange(3, 6), np.arange(3, 6)] = 2 * (1 + nu) / E  # engineering shear strains
    np.testing.assert_allclose(material_matrix(E, nu), np.linalg.inv(S), rtol=1e-12)


@pytest.fixture(scope="module")
def cap_geometry():
    return build_geometry(cap_landmarks(LameCase(), 30), normal_hint=np.array([0.0, 0.0, 1.0]),
                          layout="paper")


def test_collocation_rows_are_exact_for_a_linear_field(cap_geometry) -> None:
    g = cap_geometry
    system = CollocationSystem(g)
    params = MaterialParams(E_kpa=20.0, nu=0.3, beta=2.0)
    grad = np.array([[0.01, 0.002, -0.003], [0.004, -0.02, 0.001], [0.0, 0.005, 0.015]])
    c = (g.nodes_mm @ grad.T + np.array([0.1, -0.2, 0.3])).reshape(-1)
    r = system.stiffness_rows(params) @ c
    n_pde = 3 * g.pde_points_mm.shape[0]
    np.testing.assert_allclose(r[:n_pde], 0.0, atol=1e-10)
    eps = 0.5 * (grad + grad.T)
    sigma = params.lame_lambda_kpa * np.trace(eps) * np.eye(3) + 2 * params.shear_modulus_kpa * eps
    n_out = 3 * int(g.is_outer.sum())
    scale = system.config.boundary_weight * system.length_mm / system.config.reference_modulus_kpa
    expected = (g.node_normals[g.is_outer] @ sigma.T).reshape(-1) * scale
    np.testing.assert_allclose(r[n_pde : n_pde + n_out], expected, atol=1e-10)


@pytest.mark.parametrize("system_type", [GalerkinSystem, CollocationSystem])
def test_static_solution_scaling_and_robin_ratio(cap_geometry, system_type) -> None:
    system = system_type(cap_geometry)
    p = MaterialParams(E_kpa=20.0, nu=0.42, beta=0.6)
    c1 = system.static_coefficients(p, 1.0)
    # Doubling E and the foundation stiffness halves the displacement exactly.
    c2 = system.static_coefficients(p.replace(E_kpa=40.0, beta=1.2), 1.0)
    tol = 1e-7 * np.abs(c1).max()  # the collocation's normal equations square cond(K)
    np.testing.assert_allclose(c2, 0.5 * c1, atol=tol)
    # Only beta/alpha matters.
    c3 = system.static_coefficients(p.replace(alpha=3.0, beta=1.8), 1.0)
    np.testing.assert_allclose(c3, c1, atol=tol)


def test_pressure_does_positive_work(cap_geometry) -> None:
    """The pressure pushes the inner wall outward: its work (u . n on the wall) is > 0.

    The weak form guarantees it (the work is twice the strain energy); the least-squares
    collocation does not, and fails this on the paper layout with a stiff foundation, which
    is why it is not the default.
    """
    g = cap_geometry
    system = GalerkinSystem(g)
    for beta in (0.1, 1.0, 10.0):
        c = system.static_coefficients(MaterialParams(E_kpa=20.0, nu=0.4, beta=beta), 1.0)
        u = displacement_at(g, c, g.nodes_mm[g.is_inner])
        assert np.mean(np.sum(u * g.node_normals[g.is_inner], axis=1)) > 0


def test_weak_form_quadrature_measures_the_body() -> None:
    case = SlabCase()
    g = build_geometry(slab_landmarks(case, 24), normal_hint=np.array([0.0, 0.0, 1.0]),
                       layout="refined", config=LayoutConfig(n_layers=3, target_columns=15))
    system = GalerkinSystem(g)
    hull = g.hull_tangent_mm
    x, y = hull[:, 0], hull[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    perimeter = np.sum(np.linalg.norm(np.roll(hull, -1, axis=0) - hull, axis=1))
    assert system.volume_mm3 == pytest.approx(area * 10.0, rel=1e-9)
    assert system.inner_area_mm2 == pytest.approx(area, rel=1e-9)
    assert system.side_area_mm2 == pytest.approx(perimeter * 10.0, rel=1e-9)
    red = system.reduced(MaterialParams())
    np.testing.assert_allclose(red.K, red.K.T, atol=1e-9 * np.abs(red.K).max())
    assert np.linalg.eigvalsh(red.K).min() > 0
    assert np.linalg.eigvalsh(red.M).min() > 0
    # Total load = pressure times the inner-wall area, along the normal.
    assert red.F.reshape(-1, 3).sum(axis=0) @ np.array([0.0, 0.0, 1.0]) == pytest.approx(
        area, rel=1e-9
    )
