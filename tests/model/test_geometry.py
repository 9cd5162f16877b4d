"""Patch geometry: surface fit, hull, boundary labels, layouts, membership."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import ModelError
from core.model.geometry import LayoutConfig, build_geometry, fit_surface
from core.model.validation import LameCase, cap_landmarks


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_sphere_fit_recovers_radius_and_outward_normal() -> None:
    rng = np.random.default_rng(0)
    R = _rotation(rng)
    centre = np.array([10.0, -5.0, 300.0])
    pts = cap_landmarks(LameCase(outer_radius_mm=60.0), 30) @ R.T + centre
    hint = R @ np.array([0.0, 0.0, 1.0]) + 0.3 * rng.normal(size=3)
    fit = fit_surface(pts, hint)
    assert fit.radius_mm == pytest.approx(60.0, rel=1e-9)
    assert fit.curvature_per_mm > 0  # convex towards the hint
    # The outward normal at every landmark points away from the sphere centre.
    tangent, depth = fit.project(pts)
    np.testing.assert_allclose(depth, 0.0, atol=1e-9)
    normals = fit.normals(tangent)
    radial = (pts - centre) / np.linalg.norm(pts - centre, axis=1, keepdims=True)
    np.testing.assert_allclose(normals, radial, atol=1e-9)
    # Flipping the hint flips the orientation: the same sphere seen from inside.
    assert fit_surface(pts, -hint).curvature_per_mm < 0


def test_flat_patch_gives_a_plane() -> None:
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-15, 15, (25, 2)), np.zeros(25)])
    fit = fit_surface(pts, np.array([0.0, 0.1, 1.0]))
    assert fit.curvature_per_mm == 0.0
    np.testing.assert_allclose(fit.axes_world[2], [0.0, 0.0, 1.0], atol=1e-12)


def test_collinear_landmarks_raise() -> None:
    pts = np.outer(np.linspace(0, 1, 8), [1.0, 2.0, 3.0])
    with pytest.raises(ModelError, match="collinear"):
        fit_surface(pts, np.array([0.0, 0.0, 1.0]))


def test_paper_layout_is_landmarks_plus_twins() -> None:
    case = LameCase()
    lm = cap_landmarks(case, 30)
    g = build_geometry(lm, normal_hint=np.array([0.0, 0.0, 1.0]), wall_thickness_mm=10.0,
                       layout="paper")
    assert g.n_nodes == 60
    np.testing.assert_allclose(g.nodes_mm[:30], lm, atol=1e-9)
    # Twins one wall thickness below, on the concentric sphere of radius a.
    np.testing.assert_allclose(np.linalg.norm(g.nodes_mm[30:], axis=1), 40.0, atol=1e-9)
    assert g.is_outer[:30].all() and g.is_inner[30:].all()
    # The rim ring (first 10 landmarks) is the hull border, the spiral is inside.
    np.testing.assert_array_equal(g.border_landmarks, np.arange(10))
    assert g.is_side.sum() == 20
    side = g.side_normals[g.is_side]
    np.testing.assert_allclose(np.sum(side * g.node_normals[g.is_side], axis=1), 0.0,
                               atol=1e-12)
    radial_xy = g.nodes_mm[g.is_side][:, :2]
    assert np.all(np.sum(side[:, :2] * radial_xy, axis=1) > 0)  # outward


def test_refined_layout_is_independent_of_landmark_count() -> None:
    case = LameCase()
    cfg = LayoutConfig(n_layers=4, target_columns=20)
    g = build_geometry(cap_landmarks(case, 30), normal_hint=np.array([0.0, 0.0, 1.0]),
                       layout="refined", config=cfg)
    depths = np.unique(np.round(g.node_depth_mm, 9))
    np.testing.assert_allclose(depths, np.linspace(0, 10, 4))
    assert g.n_nodes % 4 == 0 and g.n_nodes > 4 * 20
    assert g.is_side.any() and (g.is_side & g.is_outer).any()
    assert g.pde_points_mm.shape[0] > 2 * g.n_nodes


def test_contains_and_mesh() -> None:
    case = LameCase()
    lm = cap_landmarks(case, 30)
    g = build_geometry(lm, normal_hint=np.array([0.0, 0.0, 1.0]), layout="paper")
    assert g.contains(lm).all()
    assert g.contains(lm * 0.9).all()  # r = 45, inside the wall
    far = np.array([[0.0, 0.0, 56.0], [40.0, 0.0, 30.0]])  # above the wall; beyond the hull
    assert not g.contains(far).any()
    normals = g.mesh.face_normals
    centres = g.mesh.triangles_center
    assert np.all(np.sum(normals * centres, axis=1) > 0)  # outward, away from the centre
    assert g.mesh.area == pytest.approx(np.pi * (50 * np.sin(np.radians(25))) ** 2, rel=0.15)


def test_thick_wall_on_small_sphere_raises() -> None:
    lm = cap_landmarks(LameCase(outer_radius_mm=12.0, inner_radius_mm=2.0), 20)
    with pytest.raises(ModelError, match="wall thickness"):
        build_geometry(lm, normal_hint=np.array([0.0, 0.0, 1.0]), wall_thickness_mm=10.0)
