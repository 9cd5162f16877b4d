"""Parameter identification from simulated landmark trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import IdentificationError
from core.model.identification import IdentificationConfig, identify_parameters
from core.model.params import MaterialParams
from core.model.state_space import HeartModel

from .conftest import TRUE_PARAMS


def _measurements(model: HeartModel, points, pressure, noise_mm: float, seed: int):
    states = model.simulate(pressure)
    u = (states[:, model.n_states // 2 :] @ model.shape_matrix(points).T)
    u = u.reshape(len(pressure), -1, 3)
    rng = np.random.default_rng(seed)
    rest = points - np.array([0.2, -0.1, 0.4])  # the means are not the rest positions
    return rest, rest + u + rng.normal(0.0, noise_mm, u.shape)


@pytest.fixture(scope="module")
def prior_model(paper_model: HeartModel) -> HeartModel:
    return paper_model.with_params(MaterialParams())


def test_recovers_known_parameters(paper_model, prior_model, cap_points, heartbeat_pressure):
    rest, measured = _measurements(paper_model, cap_points, heartbeat_pressure, 0.05, seed=1)
    result = identify_parameters(prior_model, measured, heartbeat_pressure,
                                 reference_positions_mm=cap_points, sigma_mm=0.05)
    p = result.params
    assert p.E_kpa == pytest.approx(TRUE_PARAMS.E_kpa, rel=0.03)
    # E and nu share the weakest direction (std about 0.006 in nu at this noise).
    assert p.nu == pytest.approx(TRUE_PARAMS.nu, abs=0.02)
    assert p.eta2 == pytest.approx(TRUE_PARAMS.eta2, rel=0.05)
    assert p.foundation_stiffness_kpa_per_mm == pytest.approx(
        TRUE_PARAMS.foundation_stiffness_kpa_per_mm, rel=0.05)
    assert set(result.identified) == {"E_kpa", "nu", "eta2", "beta"}
    # Density and mass damping do not show at camera rate; alpha is never identifiable.
    assert {"rho_kg_mm3", "eta1", "alpha"} <= set(result.fixed)
    assert p.rho_kg_mm3 == MaterialParams().rho_kg_mm3 and p.alpha == 1.0
    assert result.rms_residual_mm == pytest.approx(0.05, rel=0.1)
    np.testing.assert_allclose(result.rest_positions_mm, rest, atol=0.03)
    assert result.singular_values.shape == (4,)
    assert result.model.params == p


def test_missing_measurements_are_tolerated(paper_model, prior_model, cap_points,
                                            heartbeat_pressure):
    _, measured = _measurements(paper_model, cap_points, heartbeat_pressure, 0.05, seed=2)
    rng = np.random.default_rng(3)
    measured[rng.random(measured.shape[:2]) < 0.2] = np.nan  # 20 % occlusions
    result = identify_parameters(prior_model, measured, heartbeat_pressure,
                                 reference_positions_mm=cap_points, sigma_mm=0.05)
    assert result.params.E_kpa == pytest.approx(TRUE_PARAMS.E_kpa, rel=0.05)


def test_caller_can_fix_parameters(paper_model, prior_model, cap_points, heartbeat_pressure):
    _, measured = _measurements(paper_model, cap_points, heartbeat_pressure, 0.05, seed=4)
    result = identify_parameters(prior_model, measured, heartbeat_pressure,
                                 reference_positions_mm=cap_points,
                                 config=IdentificationConfig(fixed=("nu",)))
    assert "nu" not in result.identified and result.params.nu == MaterialParams().nu


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda m, p: (m[:10], p[:10]), "only 10 frames"),
        (lambda m, p: (m, np.full_like(p, 1.2)), "constant pressure"),
        (lambda m, p: (np.full_like(m, np.nan), p), "all NaN"),
        (lambda m, p: (m[:, :-1], p), "reference positions"),
        (lambda m, p: (m, p[:-1]), "pressure must have shape"),
    ],
)
def test_degenerate_data_raise(prior_model, cap_points, heartbeat_pressure, mutate, match):
    measured = np.broadcast_to(cap_points, (60, *cap_points.shape)).copy()
    measured[:, :, 2] += 0.3 * np.sin(np.arange(60))[:, None]
    m, p = mutate(measured, heartbeat_pressure)
    with pytest.raises(IdentificationError, match=match):
        identify_parameters(prior_model, m, p, reference_positions_mm=cap_points)
