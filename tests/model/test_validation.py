"""The exact solutions, and the model against them."""

from __future__ import annotations

import numpy as np
import pytest

from core.model.geometry import LayoutConfig
from core.model.validation import (
    LameCase,
    SlabCase,
    lame_cap_error,
    lame_displacement,
    lame_stress,
    slab_displacement,
    slab_error,
    slab_stress,
)


def _stress_from_displacement(field, case, pts: np.ndarray) -> np.ndarray:
    e = 1e-4
    grad = np.zeros((len(pts), 3, 3))
    for a in range(3):
        d = np.zeros(3)
        d[a] = e
        grad[:, :, a] = (field(case, pts + d) - field(case, pts - d)) / (2 * e)
    eps = 0.5 * (grad + np.transpose(grad, (0, 2, 1)))
    lam, mu = case.params.lame_lambda_kpa, case.params.shear_modulus_kpa
    return lam * np.trace(eps, axis1=1, axis2=2)[:, None, None] * np.eye(3) + 2 * mu * eps


@pytest.mark.parametrize(
    ("case", "disp", "stress"),
    [(LameCase(), lame_displacement, lame_stress), (SlabCase(), slab_displacement, slab_stress)],
)
def test_exact_fields_are_consistent(case, disp, stress) -> None:
    rng = np.random.default_rng(0)
    if isinstance(case, LameCase):
        pts = rng.normal(size=(20, 3))
        pts *= rng.uniform(41, 49, (20, 1)) / np.linalg.norm(pts, axis=1, keepdims=True)
    else:
        pts = rng.uniform([-15, -15, -9], [15, 15, -1], (20, 3))
    np.testing.assert_allclose(_stress_from_displacement(disp, case, pts), stress(case, pts),
                               atol=1e-6)
    # Equilibrium: the divergence of the stress vanishes.
    e = 1e-3
    div = sum((stress(case, pts + e * np.eye(3)[a]) - stress(case, pts - e * np.eye(3)[a]))[:, :, a]
              for a in range(3)) / (2 * e)
    np.testing.assert_allclose(div, 0.0, atol=1e-6)


def test_exact_boundary_conditions() -> None:
    lame = LameCase()
    top = np.array([[0.0, 0.0, lame.outer_radius_mm]])
    bottom = np.array([[0.0, 0.0, lame.inner_radius_mm]])
    assert lame_stress(lame, top)[0, 2, 2] == pytest.approx(0.0, abs=1e-12)
    assert lame_stress(lame, bottom)[0, 2, 2] == pytest.approx(-lame.pressure_kpa)
    slab = SlabCase()
    pts = np.array([[3.0, 1.0, 0.0], [3.0, 1.0, -slab.thickness_mm]])
    sig = slab_stress(slab, pts)
    np.testing.assert_allclose(sig[0, :, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(sig[1, :, 2], [0.0, 0.0, -slab.pressure_kpa], atol=1e-12)


def test_paper_layout_meets_ten_percent() -> None:
    result = lame_cap_error(layout="paper")
    assert result["n_states"] == 360
    assert result["relative_error"] <= 0.10


def test_refined_layout_meets_two_percent_and_beats_the_paper_layout() -> None:
    refined = lame_cap_error(layout="refined")
    paper = lame_cap_error(layout="paper")
    assert refined["relative_error"] <= 0.02
    assert refined["relative_error"] < 0.5 * paper["relative_error"]


def test_robin_sides_with_a_known_answer() -> None:
    cfg = LayoutConfig(n_layers=3, target_columns=20)
    assert lame_cap_error(layout="refined", side="robin", layout_config=cfg)[
        "relative_error"] <= 0.05
    assert slab_error(side="robin", layout_config=cfg)["relative_error"] <= 0.05
