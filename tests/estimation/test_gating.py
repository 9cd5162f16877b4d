"""Mahalanobis gate: its acceptance rate is the chi-square probability, and it is exact."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from core.errors import EstimationError
from core.estimation import (
    chi2_threshold,
    mahalanobis_distance_matrix,
    mahalanobis_gate,
)


def random_covs(rng, L, scale=1.0):
    G = rng.standard_normal((L, 3, 3))
    return scale * (G @ G.transpose(0, 2, 1) + 0.1 * np.eye(3))


def test_threshold_is_the_chi_square_quantile():
    assert chi2_threshold(0.99) == pytest.approx(11.344866730144373)
    assert chi2.cdf(chi2_threshold(0.9, dof=2), 2) == pytest.approx(0.9)
    with pytest.raises(EstimationError, match="probability"):
        chi2_threshold(1.0)


@pytest.mark.parametrize("probability", [0.9, 0.99])
def test_true_measurements_pass_with_the_gate_probability(probability):
    rng = np.random.default_rng(20)
    L = 20000
    P = random_covs(rng, L)
    R = 0.2 * np.eye(3)
    mean = rng.standard_normal((L, 3)) * 10
    S = P + R
    y = mean + np.einsum("lij,lj->li", np.linalg.cholesky(S), rng.standard_normal((L, 3)))
    gate = mahalanobis_gate(y, mean, P, R, probability=probability)
    # binomial standard deviation of the rate is sqrt(p (1-p) / L) < 0.0022
    assert gate.accepted.mean() == pytest.approx(probability, abs=0.01)
    assert gate.threshold == pytest.approx(chi2.ppf(probability, 3))


def test_gate_distance_is_exact_and_rejects_outliers():
    rng = np.random.default_rng(21)
    P = random_covs(rng, 5)
    R = random_covs(rng, 5, 0.1)
    mean = rng.standard_normal((5, 3))
    y = mean + rng.standard_normal((5, 3))
    gate = mahalanobis_gate(y, mean, P, R)
    for j in range(5):
        d = y[j] - mean[j]
        assert gate.distance_sq[j] == pytest.approx(d @ np.linalg.solve(P[j] + R[j], d))
    far = mean + 100.0
    assert not mahalanobis_gate(far, mean, P, R).accepted.any()
    assert mahalanobis_gate(mean, mean, P, R).accepted.all()


def test_distance_matrix_matches_one_by_one():
    rng = np.random.default_rng(22)
    P = random_covs(rng, 4)
    mean = rng.standard_normal((4, 3))
    pts = rng.standard_normal((6, 3))
    D = mahalanobis_distance_matrix(pts, mean, P, 0.05)
    assert D.shape == (6, 4)
    for i in range(6):
        d = mahalanobis_gate(np.repeat(pts[i : i + 1], 4, axis=0), mean, P, 0.05).distance_sq
        np.testing.assert_allclose(D[i], d, rtol=1e-12)


def test_gate_errors():
    P = np.tile(np.eye(3), (2, 1, 1))
    with pytest.raises(EstimationError, match=r"measured must have shape \(L, 3\)"):
        mahalanobis_gate(np.zeros((2, 2)), np.zeros((2, 3)), P, 0.1)
    with pytest.raises(EstimationError, match="not positive definite"):
        mahalanobis_gate(np.zeros((2, 3)), np.zeros((2, 3)), -P, 0.1)
