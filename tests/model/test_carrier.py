"""Carrier motion: responses, modes and their identification from a model residual."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import ModelError
from core.model.carrier import (
    PressureResponses,
    affine_basis,
    fit_carrier,
    mode_basis,
    response_system,
)

DT = 1 / 30


def _pressure(T: int, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(T) * DT
    return 12 + 3 * np.maximum(np.sin(2 * np.pi * 1.2 * t), 0) ** 3 + 0.02 * rng.normal(size=T)


def test_responses_have_unit_gain_and_the_right_dynamics() -> None:
    for spec in [("lag", 0.05), ("oscillator", 5.0, 0.3)]:
        r = PressureResponses.build((spec,), DT)
        step = r.simulate(np.r_[np.zeros(1), np.ones(200)])[:, 0]
        assert step[0] == pytest.approx(0.0, abs=1e-12)
        assert step[-1] == pytest.approx(1.0, abs=1e-6)
    lag = PressureResponses.build((("lag", 0.1),), DT).simulate(np.r_[0.0, np.ones(30)])[:, 0]
    # exact first-order step response at t = k dt
    np.testing.assert_allclose(lag[1:], 1 - np.exp(-np.arange(1, 31) * DT / 0.1), atol=1e-12)
    osc = PressureResponses.build((("oscillator", 5.0, 0.3),), DT).simulate(
        np.r_[0.0, np.ones(60)])[:, 0]
    assert osc.max() > 1.2  # an underdamped response overshoots
    with pytest.raises(ModelError, match="unknown"):
        response_system(("spline", 1.0), DT)


def test_modes_are_what_they_say() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (10, 3))
    c = pts.mean(axis=0)
    aff = affine_basis(pts, c, 10.0)
    np.testing.assert_allclose(aff[:, :, 0], np.tile([1.0, 0, 0], (10, 1)))  # x translation
    # gradient mode M[0, 1]: u_x = (y - c_y) / ell
    np.testing.assert_allclose(aff[:, 0, 4], (pts[:, 1] - c[1]) / 10.0)
    quad = mode_basis(pts, c, 10.0, degree=2)
    assert quad.shape == (10, 3, 30)
    np.testing.assert_allclose(quad[:, 2, 12 + 12], ((pts[:, 0] - c[0]) / 10.0) ** 2)


def test_fit_recovers_a_pressure_driven_field_and_the_ar_statistics() -> None:
    rng = np.random.default_rng(1)
    T, L = 80, 26
    pts = rng.uniform(-20, 20, (L, 3)) * np.array([1, 1, 0.2])
    p = _pressure(T, rng)
    specs = (("oscillator", 5.0, 0.5), ("lag", 0.03))
    s = PressureResponses.build(specs, DT).simulate(p)
    centre = pts.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((pts - centre) ** 2, axis=1))))
    G = rng.normal(scale=0.2, size=(30, 2))
    field = np.einsum("lcm,mk,tk->tlc", mode_basis(pts, centre, scale, 2), G, s)
    # an AR(1) affine drift on top, phi = 0.8
    z = np.zeros((T, 12))
    for k in range(1, T):
        z[k] = 0.8 * z[k - 1] + rng.normal(scale=0.01, size=12)
    drift = np.einsum("lcm,tm->tlc", affine_basis(pts, centre, scale), z)
    resid = field + drift + 3.0  # a constant belongs to the rest positions
    car = fit_carrier(resid, p, pts, DT, n_responses=2)
    assert len(car.responses.specs) == 2  # (similar responses are nearly collinear)
    pred = car.displacement(pts, p)
    err = (pred - pred.mean(axis=0)) - (field - field.mean(axis=0))
    assert np.sqrt(np.mean(err**2)) < 0.02 * np.sqrt(np.mean(field**2)) + 0.01
    assert car.affine_decay == pytest.approx(0.8, abs=0.15)
    # the innovations also hold what the pressure part misses: within a small factor
    assert 0.5e-4 < car.affine_noise_mm2 < 4e-4
    assert car.rms_after_mm < 0.2 * car.rms_before_mm
    # the known part about the window's mean pressure is small next to the field itself
    assert np.abs(car.displacement(pts, p).mean(axis=0)).max() < 0.2 * np.abs(field).max()


def test_too_little_data_is_a_clear_error() -> None:
    rng = np.random.default_rng(2)
    with pytest.raises(ModelError, match="too few"):
        fit_carrier(rng.normal(size=(5, 26, 3)), _pressure(5, rng), rng.normal(size=(26, 3)),
                    DT)
