"""Noise identification recovers the simulated noise variances.

Stated tolerances (seeded data, checked for several seeds while writing): the measurement
covariance within 5 % (20,000 residuals), the process-noise variance within 15 % by the
innovation likelihood and within 30 % by the NIS (1,500 frames): the NIS criterion is
dominated by the measurement noise and so is less sensitive to the process noise.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import IdentificationError
from core.estimation import (
    KalmanFilter,
    identify_process_noise,
    measurement_noise_from_residuals,
    random_stable_system,
    simulate,
)


def test_measurement_noise_from_residuals():
    rng = np.random.default_rng(50)
    G = rng.standard_normal((3, 3))
    cov = 0.01 * (G @ G.T + np.eye(3))
    r = rng.multivariate_normal([0.1, 0.0, -0.2], cov, size=20000)
    est = measurement_noise_from_residuals(r)
    np.testing.assert_allclose(est.cov, cov, atol=0.05 * np.abs(cov).max())
    assert est.variance == pytest.approx(np.trace(cov) / 3, rel=0.05)
    np.testing.assert_allclose(est.mean, [0.1, 0.0, -0.2], atol=0.01)
    with pytest.raises(IdentificationError, match="too few"):
        measurement_noise_from_residuals(r[:3])


@pytest.fixture(scope="module")
def data():
    s = random_stable_system(6, 4, spectral_radius=0.6, seed=3)
    N = 1500
    u = 10 * np.sin(0.25 * np.arange(N))
    _, Y = simulate(s, u, 2.0, 0.01, np.zeros(6), seed=51)
    Y[200:230, :2] = np.nan  # partial occlusion

    def factory(variance):
        return KalmanFilter(
            s.A, s.B, variance, 0.01, np.zeros(6), np.eye(6), landmark_rows=s.rows_by_id()
        )

    return factory, u, Y


def test_process_noise_by_likelihood(data):
    factory, u, Y = data
    est = identify_process_noise(factory, u, Y, log10_bounds=(-3, 3), grid_points=7)
    assert est.variance == pytest.approx(2.0, rel=0.15)
    assert est.nis_ratio == pytest.approx(1.0, abs=0.05)
    assert np.argmax(est.objective) in (3, 4)  # the grid peak is next to log10(2) = 0.3


def test_process_noise_by_nis(data):
    factory, u, Y = data
    est = identify_process_noise(factory, u, Y, method="nis", log10_bounds=(-3, 3), grid_points=7)
    assert est.variance == pytest.approx(2.0, rel=0.30)
    assert est.nis_ratio == pytest.approx(1.0, abs=1e-3)


def test_process_noise_search_range_errors(data):
    factory, u, Y = data
    with pytest.raises(IdentificationError, match="edge of the search range"):
        identify_process_noise(factory, u, Y, log10_bounds=(2, 4), grid_points=3)
