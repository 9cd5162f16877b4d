"""One-step prediction with an exact model (the setting of the paper's Table 1, on this
room's own quasi-static test system): consistent, and better than ARX(9) and holding the
last measurement."""

from __future__ import annotations

import numpy as np
import pytest

from core.estimation import (
    KalmanFilter,
    fit_arx,
    hold_last_prediction,
    quasi_static_system,
    run_filter,
    simulate,
)


@pytest.fixture(scope="module")
def experiment():
    s = quasi_static_system(n_nodes=20, n_landmarks=30, seed=0)
    static = np.linalg.solve(np.eye(s.n) - s.A, s.B[:, 0])  # response to a unit pressure
    N = 600
    u = 10 * np.sin(2 * np.pi * np.arange(N) / 125)
    cw, cv = 0.01, 0.0081
    X, Y = simulate(s, u, cw, cv, static * u[0], seed=60)
    kf = KalmanFilter(
        s.A, s.B, cw, cv, static * u[0], 0.1 * np.eye(s.n), landmark_rows=s.rows_by_id()
    )
    run = run_filter(kf, u, Y, store_covariances=True)
    truth = np.einsum("lin,kn->kli", s.landmark_rows, X)
    return u, Y, truth, run


def test_one_step_predictions_are_consistent(experiment):
    _, _, truth, run = experiment
    later = slice(100, None)
    err_z = run.predicted_landmarks[later, :, 2] - truth[later, :, 2]
    var_z = run.predicted_landmark_covs[later, :, 2, 2]
    # squared z error / predicted variance is chi-square(1): mean 1; 3-sigma coverage 0.997.
    # All landmarks share one input noise, so ~500 independent frames: std of the mean ~0.06.
    assert np.mean(err_z**2 / var_z) == pytest.approx(1.0, abs=0.2)
    assert np.mean(err_z**2 / var_z < 9.0) > 0.98
    assert run.nis[later].sum() / run.dof[later].sum() == pytest.approx(1.0, abs=0.05)


def test_one_step_predictions_beat_arx_and_hold(experiment):
    u, Y, truth, run = experiment
    fit, test = slice(0, 300), slice(300, None)
    arx = fit_arx(Y[fit, :, 2], u[fit])  # ARX(9) per landmark z, pressure as input
    err_arx = np.abs(arx.predict_one_step(Y[:, :, 2], u)[test] - truth[test, :, 2]).mean()
    err_hold = np.abs(hold_last_prediction(Y[:, :, 2])[test] - truth[test, :, 2]).mean()
    err_kf = np.abs(run.predicted_landmarks[test, :, 2] - truth[test, :, 2]).mean()
    err_meas = np.abs(Y[test, :, 2] - truth[test, :, 2]).mean()
    assert err_meas == pytest.approx(0.09 * np.sqrt(2 / np.pi), rel=0.05)
    assert err_kf < 0.7 * err_arx
    assert err_arx < err_hold
