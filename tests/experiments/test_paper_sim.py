"""The paper's simulation (Section 7.1 / Table 1): relations, noise floors, scaling, outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.errors import ConfigError
from core.experiments.paper_sim import (
    METHOD_LABELS,
    PAPER_TABLE_1,
    PaperSimConfig,
    PaperSimResult,
    build_paper_model,
    run_paper_simulation,
)

SHORT = dict(duration_s=10.0)


@pytest.fixture(scope="module")
def default_result() -> PaperSimResult:
    return run_paper_simulation(PaperSimConfig(), seed=0)


def test_paper_setup_sizes(default_result: PaperSimResult) -> None:
    # 30 landmarks, each with its inner-wall twin: 60 nodes, 360 states (the paper's count)
    assert default_result.n_states == 360
    assert default_result.spectral_radius < 1.0
    # the model is the scaled equivalent of E = 5 MPa (bounds stop at 2 MPa)
    assert default_result.model_scale == pytest.approx(5.0)
    z = default_result.truth_mm[:, 2]
    assert 3.0 < z.max() - z.min() < 5.0  # +-2 mm of motion as configured


def test_three_methods_in_the_papers_order(default_result: PaperSimResult) -> None:
    e = default_result.errors
    meas, arx, phys = (e[k].mean_abs_z_mm for k in ("measurements", "arx", "physics"))
    assert phys < arx < meas
    assert phys <= PAPER_TABLE_1["physics"][0]
    # at 30 Hz the ratio is bounded by about 1/sqrt(1 - a^2) = 2.4 (module notes)
    assert default_result.ratio_arx_to_physics > 1.5
    # the measurements improve on the open-loop model
    assert phys < e["open_loop"].mean_abs_z_mm


def test_filter_does_real_work_under_strong_pressure_noise() -> None:
    """With sigma_w = 40 kPa the noise-driven motion is large: open loop is far off, the filter
    follows it from the measurements, ARX (from one noisy coordinate) only partly."""
    r = run_paper_simulation(PaperSimConfig(pressure_noise_var_kpa2=1600.0, **SHORT), seed=3)
    e = {k: v.mean_abs_z_mm for k, v in r.errors.items()}
    assert e["physics"] < 0.6 * e["open_loop"]
    assert e["physics"] < e["arx"] < e["measurements"]


def test_measurement_row_is_one_coordinate_half_normal(default_result: PaperSimResult) -> None:
    sigma = np.sqrt(default_result.config.measurement_noise_var_mm2)
    e = default_result.errors["measurements"]
    assert e.mean_abs_z_mm == pytest.approx(sigma * np.sqrt(2 / np.pi), rel=0.08)
    assert e.std_abs_z_mm == pytest.approx(sigma * np.sqrt(1 - 2 / np.pi), rel=0.1)
    # the 3D norm is about twice as large (chi with 3 dof: 1.596 sigma)
    assert e.mean_norm_mm == pytest.approx(1.596 * sigma, rel=0.08)


def test_physics_error_is_what_the_filter_expects(default_result: PaperSimResult) -> None:
    """Above the pressure-noise floor, and as large as the filter's own covariance says."""
    cfg = default_result.config
    pm = build_paper_model(cfg)
    hzb = abs(float(pm.H[3 * pm.observed + 2] @ pm.B_per_kpa[:, 0]))
    # no predictor that does not know w_k can beat |H_z B| sigma_w sqrt(2/pi)
    floor = hzb * np.sqrt(cfg.pressure_noise_var_kpa2) * np.sqrt(2 / np.pi)
    phys = default_result.errors["physics"].mean_abs_z_mm
    assert floor < phys
    # the simulation meets the filter's assumptions exactly, so the filter is consistent
    # (the errors are correlated over ~10 frames: about 90 independent samples, 8 % spread)
    expected = default_result.physics_predicted_std_z_mm * np.sqrt(2 / np.pi)
    assert phys == pytest.approx(expected, rel=0.25)
    assert default_result.physics_predicted_std_z_mm > floor / np.sqrt(2 / np.pi)


def test_without_pressure_noise_the_filter_equals_the_truth() -> None:
    r = run_paper_simulation(PaperSimConfig(pressure_noise_var_kpa2=0.0, **SHORT), seed=1)
    assert r.errors["physics"].mean_abs_z_mm < 1e-3
    assert r.errors["open_loop"].mean_abs_z_mm < 1e-9
    assert r.errors["arx"].mean_abs_z_mm > 5 * r.errors["physics"].mean_abs_z_mm


def test_at_100_hz_arx_is_more_than_2_5_times_worse() -> None:
    r = run_paper_simulation(PaperSimConfig(dt_s=0.01, **SHORT), seed=2)
    assert r.errors["physics"].mean_abs_z_mm <= PAPER_TABLE_1["physics"][0]
    assert r.ratio_arx_to_physics > 2.5
    assert r.one_step_pole == pytest.approx(0.32 / 0.33)


def test_scaled_model_has_the_same_dynamics() -> None:
    cfg = PaperSimConfig(youngs_modulus_kpa=1500.0, beta_kpa_per_mm=450.0, **SHORT)
    plain, scaled = build_paper_model(cfg, scale=1.0), build_paper_model(cfg, scale=1.5)
    assert plain.scale == 1.0 and scaled.scale == 1.5
    np.testing.assert_allclose(scaled.A, plain.A, atol=1e-9 * np.abs(plain.A).max())
    np.testing.assert_allclose(scaled.B_per_kpa, plain.B_per_kpa,
                               atol=1e-9 * np.abs(plain.B_per_kpa).max())
    assert scaled.static_z_per_kpa_mm == pytest.approx(plain.static_z_per_kpa_mm, rel=1e-9)
    # linear elasticity: wall and foundation twice as stiff, half the displacement
    stiff = build_paper_model(
        PaperSimConfig(youngs_modulus_kpa=3000.0, beta_kpa_per_mm=900.0, **SHORT), scale=3.0
    )
    assert stiff.static_z_per_kpa_mm == pytest.approx(plain.static_z_per_kpa_mm / 2, rel=1e-9)


def test_seeded_and_reproducible() -> None:
    a = run_paper_simulation(PaperSimConfig(**SHORT), seed=4)
    b = run_paper_simulation(PaperSimConfig(**SHORT), seed=4)
    c = run_paper_simulation(PaperSimConfig(**SHORT), seed=5)
    assert a.to_json() == b.to_json()
    assert a.errors["physics"] != c.errors["physics"]


def test_json_has_every_key(default_result: PaperSimResult) -> None:
    data = json.loads(json.dumps(default_result.to_json()))
    for key in ("config", "seed", "methods", "ratio_arx_to_physics", "paper_ratio_arx_to_physics",
                "pressure_amplitude_kpa", "model_scale", "spectral_radius", "static_z_per_kpa_mm",
                "one_step_pole", "physics_predicted_std_z_mm", "observed_index",
                "observed_point_mm", "n_states", "n_steps", "burn_in_steps", "truth_z_range_mm",
                "assumptions"):
        assert key in data, key
    assert set(data["methods"]) == set(METHOD_LABELS)
    for key, m in data["methods"].items():
        assert set(m) == {"label", "mean_abs_z_mm", "std_abs_z_mm", "mean_norm_mm",
                          "std_norm_mm", "paper_mean_mm", "paper_std_mm"}
        if key in PAPER_TABLE_1:
            assert (m["paper_mean_mm"], m["paper_std_mm"]) == PAPER_TABLE_1[key]
    assert data["config"]["youngs_modulus_kpa"] == 5000.0
    assert data["n_states"] == 360


def test_assumptions_name_every_doubtful_value(default_result: PaperSimResult) -> None:
    text = "\n".join(default_result.assumptions)
    for needle in ("100 g/m^3", "Ns^2/m^-1", "10000 kPa", "p + w", "0.0081", "Time step",
                   "ARX", "sqrt(2/pi)", "s = 5"):
        assert needle in text, needle
    assert len(default_result.assumptions) >= 10


def test_table_lists_methods_and_paper_numbers(default_result: PaperSimResult) -> None:
    table = default_result.table()
    for label in METHOD_LABELS.values():
        assert label in table
    for mean, std in PAPER_TABLE_1.values():
        assert f"{mean:.4f}" in table and f"{std:.4f}" in table


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"poisson_ratio": 0.5}, "poisson_ratio"),
        ({"burn_in_s": 0.1}, "burn_in_s"),
        ({"dt_s": 0.0}, "dt_s"),
        ({"observed_landmark": 30}, "observed_landmark"),
        ({"wall_thickness_mm": 60.0}, "wall_thickness_mm"),
        ({"pressure_amplitude_kpa": -1.0}, "pressure_amplitude_kpa"),
    ],
)
def test_config_rejects_bad_values(changes: dict[str, float], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        PaperSimConfig(**changes)
