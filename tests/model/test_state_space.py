"""The discrete state space: outputs, equilibrium, Kelvin-Voigt lag, stability."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from core.errors import ModelError
from core.model.params import PARAM_BOUNDS, MaterialParams
from core.model.state_space import HeartModel


def test_output_matrix_and_patch_membership(paper_model: HeartModel, cap_points) -> None:
    H = paper_model.output_matrix(cap_points[:5])
    assert H.shape == (15, paper_model.n_states) == (15, 312)
    np.testing.assert_array_equal(H[:, : paper_model.n_states // 2], 0.0)
    # Phi reproduces a rigid translation: all coefficients (1, 0, 0) move every point by x.
    c = np.tile([1.0, 0.0, 0.0], paper_model.n_nodes)
    state = np.concatenate([np.zeros_like(c), c])
    np.testing.assert_allclose((H @ state).reshape(-1, 3), np.tile([1.0, 0.0, 0.0], (5, 1)),
                               atol=1e-12)
    with pytest.raises(ModelError, match="outside the modelled patch"):
        paper_model.output_matrix(np.array([[0.0, 0.0, 70.0]]))


def test_static_state_is_a_fixed_point(paper_model: HeartModel) -> None:
    x = paper_model.static_state(1.7)
    np.testing.assert_allclose(paper_model.A @ x + paper_model.B[:, 0] * 1.7, x,
                               atol=1e-8 * np.abs(x).max())
    np.testing.assert_allclose(paper_model.static_state(3.4), 2 * x, rtol=1e-10)


def test_simulate_matches_the_recursion(paper_model: HeartModel, heartbeat_pressure) -> None:
    p = heartbeat_pressure[:10]
    x0 = paper_model.static_state(0.3)
    states = paper_model.simulate(p, x0)
    np.testing.assert_array_equal(states[0], x0)
    x = x0
    for k in range(1, 10):
        x = paper_model.A @ x + paper_model.B[:, 0] * p[k]
    np.testing.assert_allclose(states[-1], x, rtol=1e-12, atol=1e-14)


def test_quasi_static_response_is_a_kelvin_voigt_lag(cap_points) -> None:
    """With negligible inertia, c_k = (eta2 c_{k-1} + dt c_s p_k) / (dt + eta2)."""
    params = MaterialParams(E_kpa=12.0, nu=0.4, eta2=0.08, beta=0.3,
                            rho_kg_mm3=PARAM_BOUNDS["rho_kg_mm3"][0])
    model = HeartModel.build(cap_points, normal_hint=np.array([0.0, 0.0, 1.0]),
                             layout="paper", params=params)
    p = np.r_[0.0, np.ones(9)]
    c = model.simulate(p)[:, model.n_states // 2 :]
    cs = model.static_coefficients(1.0)
    dt, eta = model.dt_s, params.eta2
    expected = np.zeros_like(c)
    for k in range(1, 10):
        expected[k] = (eta * expected[k - 1] + dt * cs) / (dt + eta)
    np.testing.assert_allclose(c, expected, atol=2e-3 * np.abs(cs).max())
    # And the lag is real: after one step the response is well below the static one.
    assert np.linalg.norm(c[1]) < 0.5 * np.linalg.norm(cs)


def test_with_params_reuses_the_discretization(paper_model: HeartModel, cap_points) -> None:
    other = MaterialParams(E_kpa=30.0, nu=0.3, eta2=0.01, beta=1.0)
    cheap = paper_model.with_params(other)
    assert cheap.system is paper_model.system
    fresh = HeartModel.build(cap_points, normal_hint=np.array([0.0, 0.0, 1.0]),
                             layout="paper", params=other)
    np.testing.assert_allclose(cheap.A, fresh.A, atol=1e-12)
    np.testing.assert_allclose(cheap.B, fresh.B, atol=1e-14)


@pytest.mark.parametrize("method", ["galerkin", "collocation"])
def test_stable_over_the_parameter_bounds(cap_points, method: str) -> None:
    small = cap_points[::2]  # 13 landmarks: 26 nodes, 156 states
    model = HeartModel.build(small, normal_hint=np.array([0.0, 0.0, 1.0]), layout="paper",
                             method=method)
    names = ("E_kpa", "nu", "rho_kg_mm3", "eta1", "eta2", "beta")
    radii = []
    for corner in itertools.product(*[PARAM_BOUNDS[n] for n in names]):
        params = MaterialParams(**dict(zip(names, corner, strict=True)))
        radii.append(model.with_params(params).spectral_radius())
    assert max(radii) < 1.0


def test_reduced_model_reproduces_the_full_one(paper_model: HeartModel, cap_points,
                                               heartbeat_pressure) -> None:
    from core.model.reduction import reduce_model

    small = reduce_model(paper_model)
    assert small.n_states < 0.5 * paper_model.n_states
    other = MaterialParams(E_kpa=40.0, nu=0.3, eta2=0.2, beta=5.0)
    # Exact (to rounding) at its own parameters, close for others inside the bounds.
    for params, rtol in ((paper_model.params, 1e-8), (other, 2e-3)):
        full = paper_model.with_params(params)
        red = small.with_params(params)
        y_full = full.simulate(heartbeat_pressure) @ full.output_matrix(cap_points).T
        y_red = red.simulate(heartbeat_pressure) @ red.output_matrix(cap_points).T
        np.testing.assert_allclose(y_red, y_full, atol=rtol * np.abs(y_full).max())
    x_full = paper_model.static_state(1.0)
    np.testing.assert_allclose(small.lift(small.static_state(1.0)), x_full,
                               atol=1e-8 * np.abs(x_full).max())
