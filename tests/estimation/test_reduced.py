"""Model reduction: the reduced filter tracks like the full one; eigenvalue truncation would not."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import EstimationError
from core.estimation import KalmanFilter, quasi_static_system, reduce_system, simulate


@pytest.fixture(scope="module")
def system():
    return quasi_static_system(n_nodes=30, n_landmarks=10, seed=11)


@pytest.mark.parametrize("method", ["pod", "balanced"])
def test_reduction_meets_its_tolerance_with_few_states(system, method):
    red = reduce_system(system.A, system.B, method=method, H=system.H, tolerance=1e-8)
    assert red.k <= 12  # one scalar input, spectral radius ~0.25: few directions
    assert red.relative_error <= 1e-8
    np.testing.assert_allclose(red.W.T @ red.V, np.eye(red.k), atol=1e-8)
    # the impulse response (states for the POD, outputs for balanced), measured here
    C = np.eye(system.n) if method == "pod" else system.H
    X, Xr, err, ref = system.B, red.B, 0.0, 0.0
    for _ in range(100):
        err += np.sum((C @ (red.V @ Xr) - C @ X) ** 2)
        ref += np.sum((C @ X) ** 2)
        X, Xr = system.A @ X, red.A @ Xr
    assert np.sqrt(err / ref) == pytest.approx(red.relative_error, rel=1e-3, abs=1e-12)
    assert np.sqrt(err / ref) <= 1e-8


def test_reduced_filter_matches_full_filter(system):
    N = 150
    u = 10 * np.sin(0.3 * np.arange(N))
    _, Y = simulate(system, u, 1.0, 0.0081, np.zeros(system.n), seed=11)
    red = reduce_system(system.A, system.B, tolerance=1e-9)
    kwargs = dict(landmark_rows=system.rows_by_id())
    full = KalmanFilter(
        system.A, system.B, 1.0, 0.0081, np.zeros(system.n), 0.1 * np.eye(system.n), **kwargs
    )
    small = KalmanFilter(
        system.A,
        system.B,
        1.0,
        0.0081,
        np.zeros(system.n),
        0.1 * np.eye(system.n),
        reduction=red,
        **kwargs,
    )
    ids = np.arange(10)
    for k in range(N):
        if k:
            p_full = full.predict(u[k - 1])
            p_small = small.predict(u[k - 1])
            if k > 30:  # after the initial transient outside the reachable subspace
                np.testing.assert_allclose(p_small, p_full, atol=1e-6)
                np.testing.assert_allclose(small.landmark_covs(), full.landmark_covs(), atol=1e-9)
        seen = ids if k % 40 < 35 else ids[:4]
        full.update(Y[k][seen], seen)
        small.update(Y[k][seen], seen)
    assert small.x.shape == (system.n,) and small.x_internal.shape == (red.k,)
    # a landmark added later is predicted as well (the POD does not depend on H)
    rows = system.landmark_rows[3] * 0.5 + system.landmark_rows[4] * 0.5
    full.add_landmark(99, rows)
    small.add_landmark(99, rows)
    np.testing.assert_allclose(small.landmark_means([99]), full.landmark_means([99]), atol=1e-6)


def test_eigenvalue_truncation_would_fail_where_pod_succeeds(system):
    """Keeping the slowest eigenvectors of A (same k) misses the input response: proof that
    the choice of projection matters for this non-normal A."""
    red = reduce_system(system.A, system.B, tolerance=1e-8)
    evals, evecs = np.linalg.eig(system.A)
    keep = np.argsort(-np.abs(evals))[: red.k]
    Q, _ = np.linalg.qr(np.concatenate([evecs[:, keep].real, evecs[:, keep].imag], axis=1))
    Q = Q[:, : red.k]
    A_e, B_e = Q.T @ system.A @ Q, Q.T @ system.B
    X, Xe, err, ref = system.B, B_e, 0.0, 0.0
    for _ in range(50):
        err += np.sum((Q @ Xe - X) ** 2)
        ref += np.sum(X**2)
        X, Xe = system.A @ X, A_e @ Xe
    assert np.sqrt(err / ref) > 1e3 * red.relative_error


def test_reduction_errors(system):
    with pytest.raises(EstimationError, match="stable"):
        reduce_system(2 * np.eye(3), np.ones(3))
    with pytest.raises(EstimationError, match="needs the outputs H"):
        reduce_system(system.A, system.B, method="balanced")
    with pytest.raises(EstimationError, match="max_states"):
        reduce_system(system.A, system.B, tolerance=1e-12, max_states=2)
