"""RTS smoother: smaller error than the filter on simulated data, exact on the last frame."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import EstimationError
from core.estimation import (
    KalmanFilter,
    quasi_static_system,
    random_stable_system,
    rts_smooth,
    run_filter,
    simulate,
)


def test_smoother_reduces_error_versus_filter():
    s = random_stable_system(10, 3, spectral_radius=0.95, seed=30)
    N = 300
    u = 5 * np.sin(0.2 * np.arange(N))
    X, Y = simulate(s, u, 4.0, 0.04, np.zeros(s.n), seed=30)
    Y[100:110] = np.nan  # an occlusion
    kf = KalmanFilter(
        s.A, s.B, 4.0, 0.04, np.zeros(s.n), 0.1 * np.eye(s.n), landmark_rows=s.rows_by_id()
    )
    run = run_filter(kf, u, Y, store_covariances=True)
    sm = rts_smooth(run, s.A)
    truth = np.einsum("lin,kn->kli", s.landmark_rows, X)
    est = np.einsum("lin,kn->kli", s.landmark_rows, sm.x)
    err_filter = np.linalg.norm(run.estimated_landmarks - truth, axis=2).mean()
    err_smooth = np.linalg.norm(est - truth, axis=2).mean()
    assert err_smooth < 0.8 * err_filter
    # in the occlusion the smoother uses the frames after it: much better
    occl = slice(100, 110)
    assert (
        np.linalg.norm(est[occl] - truth[occl], axis=2).mean()
        < 0.6 * np.linalg.norm(run.estimated_landmarks[occl] - truth[occl], axis=2).mean()
    )
    np.testing.assert_array_equal(sm.x[-1], run.x_post[-1])
    # smoothed covariances are not larger than the filtered ones
    assert np.all(
        np.trace(sm.P, axis1=1, axis2=2) <= np.trace(run.P_post, axis1=1, axis2=2) + 1e-12
    )


def test_smoother_needs_covariances():
    s = quasi_static_system(n_nodes=5, n_landmarks=2, seed=31)
    kf = KalmanFilter(s.A, s.B, 1.0, 0.01, np.zeros(s.n), np.eye(s.n), landmark_rows=s.rows_by_id())
    run = run_filter(kf, np.zeros(10), np.zeros((10, 2, 3)))
    with pytest.raises(EstimationError, match="store_covariances"):
        rts_smooth(run, s.A)
