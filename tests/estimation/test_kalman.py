"""Kalman filter: against a textbook reference, Joseph-form stability, occlusion, prediction
horizons, steady-state gains, landmarks coming and going, errors."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import ConfigError, EstimationError
from core.estimation import (
    FilterConfig,
    KalmanFilter,
    predict,
    quasi_static_system,
    random_stable_system,
    simulate,
    update,
)


def reference_step(x, P, A, B, u, Cw, y, H, R):
    """Textbook Kalman filter, straight from the equations (explicit inverse)."""
    x = A @ x + B @ np.atleast_1d(u)
    P = A @ P @ A.T + B @ Cw @ B.T
    if y is None:
        return x, P
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x = x + K @ (y - H @ x)
    I_KH = np.eye(len(x)) - K @ H
    P = I_KH @ P @ I_KH.T + K @ R @ K.T
    return x, P


def make_filter(system, cw=0.5, cv=0.01, config=None, **kwargs):
    n = system.n
    return KalmanFilter(
        system.A,
        system.B,
        cw,
        cv,
        np.zeros(n),
        0.3 * np.eye(n),
        landmark_rows=system.rows_by_id(),
        config=config or FilterConfig(),
        **kwargs,
    )


def cached_and_full(n_nodes: int, n_landmarks: int, amplitude: float, frames: int, seed: int):
    """A quasi-static system, its simulated measurements, and two filters of it: one that
    stores steady-state gains and one that runs the full recursion every frame."""
    s = quasi_static_system(n_nodes=n_nodes, n_landmarks=n_landmarks, seed=seed)
    u = amplitude * np.sin(0.3 * np.arange(frames))
    _, Y = simulate(s, u, 1.0, 0.0081, np.zeros(s.n), seed=seed)
    cached = make_filter(s, cw=1.0, cv=0.0081)
    full = make_filter(s, cw=1.0, cv=0.0081, config=FilterConfig(cache_gains=False))
    return s, u, Y, cached, full


def test_pure_functions_equal_textbook_reference():
    rng = np.random.default_rng(1)
    s = random_stable_system(7, 3, spectral_radius=0.8, seed=1)
    x, P = rng.standard_normal(7), np.eye(7)
    Cw = np.array([[0.7]])
    R = 0.02 * np.eye(9)
    for k in range(30):
        u = np.sin(0.3 * k)
        y = rng.standard_normal(9)
        xr, Pr = reference_step(x, P, s.A, s.B, u, Cw, y, s.H, R)
        x, P = predict(x, P, s.A, s.B, u, s.B @ Cw @ s.B.T)
        res = update(x, P, y, s.H, R)
        x, P = res.x, res.P
        np.testing.assert_allclose(x, xr, atol=1e-10, rtol=0)
        np.testing.assert_allclose(P, Pr, atol=1e-10, rtol=0)
    # innovation diagnostics are the textbook ones
    assert res.S.shape == (9, 9)
    assert res.nis == pytest.approx(res.innovation @ np.linalg.solve(res.S, res.innovation))
    sign, logdet = np.linalg.slogdet(res.S)
    expected_ll = -0.5 * (res.nis + logdet + 9 * np.log(2 * np.pi))
    assert res.log_likelihood == pytest.approx(expected_ll, rel=1e-12)


@pytest.mark.parametrize("cache", [True, False])
def test_filter_equals_reference_with_occlusion_and_landmark_changes(cache):
    rng = np.random.default_rng(2)
    s = random_stable_system(8, 4, spectral_radius=0.5, seed=2)
    kf = make_filter(s, cw=0.5, cv=0.01, config=FilterConfig(cache_gains=cache))
    x, P = np.zeros(8), 0.3 * np.eye(8)
    Cw = np.array([[0.5]])
    ids = list(range(4))
    rows = s.rows_by_id()
    for k in range(120):
        u = 3 * np.cos(0.2 * k)
        if k == 60:
            kf.drop_landmark(1)
            ids.remove(1)
        if k == 80:
            rows[7] = rng.standard_normal((3, 8))
            kf.add_landmark(7, rows[7])
            ids.append(7)
        seen = [] if k in (30, 31, 32, 95) else ids[: 1 + (k // 40) % len(ids)]
        y = rng.standard_normal((len(seen), 3))
        H = np.concatenate([rows[j] for j in seen]) if seen else None
        R = 0.01 * np.eye(3 * len(seen))
        x, P = reference_step(x, P, s.A, s.B, u, Cw, y.reshape(-1) if seen else None, H, R)
        kf.predict(u)
        kf.update(y, seen)
        np.testing.assert_allclose(kf.x, x, atol=1e-10, rtol=0)
        np.testing.assert_allclose(kf.P, P, atol=1e-10, rtol=0)
    if cache:
        assert kf.cached_steps > 0  # the cached path was exercised


@pytest.mark.slow
def test_joseph_form_keeps_covariance_spd_over_100000_steps():
    """Badly scaled states, very precise measurements, every 13th frame missing: the plain
    (I - K H) P update loses symmetry and definiteness here; the filter must not."""
    n = 6
    s = random_stable_system(n, 1, spectral_radius=0.95, seed=5)
    D = np.diag(10.0 ** np.linspace(-3, 3, n))
    Di = np.linalg.inv(D)
    kf = KalmanFilter(
        D @ s.A @ Di,
        D @ s.B,
        1.0,
        1e-10,
        np.zeros(n),
        np.eye(n),
        landmark_rows={0: s.landmark_rows[0] @ Di},
        config=FilterConfig(cache_gains=False),
    )
    y = np.zeros((1, 3))
    for k in range(100_000):
        kf.predict(0.0)
        if k % 13:
            kf.update(y, [0])
    P = kf.P
    assert np.array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0
    np.linalg.cholesky(P)  # succeeds


def test_occlusion_is_prediction_only_and_covariance_grows():
    s = quasi_static_system(n_nodes=20, n_landmarks=6, seed=3)
    kf = make_filter(
        s,
        cw=1.0,
        cv=0.0081,
        state_noise_mask=s.displacement_mask,
        state_noise_mm2=1e-4,
    )
    _, Y = simulate(s, np.ones(60), 1.0, 0.0081, np.zeros(s.n), seed=3)
    ids = np.arange(6)
    for k in range(40):
        if k:
            kf.predict(1.0)
        kf.update(Y[k], ids)
    traces = [np.trace(kf.landmark_covs().sum(axis=0))]
    for _ in range(5):
        x_before, P_before = kf.x.copy(), kf.P.copy()
        kf.predict(1.0)
        # the estimate of an occluded frame is its prediction
        np.testing.assert_allclose(kf.x, s.A @ x_before + s.B[:, 0], atol=1e-12)
        np.testing.assert_allclose(kf.P, s.A @ P_before @ s.A.T + kf.Q, atol=1e-12)
        assert kf.update(np.zeros((0, 3)), []) is None
        traces.append(np.trace(kf.landmark_covs().sum(axis=0)))
    assert np.all(np.diff(traces) > 0)


def test_predict_ahead_equals_repeated_predict():
    s = random_stable_system(6, 3, spectral_radius=0.6, seed=4)
    kf = make_filter(s)
    kf.update(np.ones((3, 3)), [0, 1, 2])
    u_future = np.array([0.5, -1.0, 2.0, 0.0])
    means, covs = kf.predict_ahead(4, u_future)
    lm_means, lm_covs = kf.predict_ahead(4, u_future, project=True)
    x_now = kf.x.copy()
    for i, u in enumerate(u_future):
        kf.predict(u)
        np.testing.assert_allclose(means[i], kf.x, atol=1e-12)
        np.testing.assert_allclose(covs[i], kf.P, atol=1e-12)
        np.testing.assert_allclose(lm_means[i], kf.landmark_means(), atol=1e-12)
        np.testing.assert_allclose(lm_covs[i], kf.landmark_covs(), atol=1e-12)
    assert lm_means.shape == (4, 3, 3) and lm_covs.shape == (4, 3, 3, 3)
    # predict_ahead did not touch the state it started from
    kf2 = make_filter(s)
    kf2.update(np.ones((3, 3)), [0, 1, 2])
    kf2.predict_ahead(3, np.zeros(3))
    np.testing.assert_array_equal(kf2.x, x_now)


def test_predict_returns_one_step_landmark_prediction():
    s = random_stable_system(5, 2, spectral_radius=0.5, seed=6)
    kf = make_filter(s)
    kf.update(np.ones((2, 3)), [0, 1])
    x_post = kf.x.copy()
    pred = kf.predict(2.0)
    expected = s.landmark_rows @ (s.A @ x_post + 2.0 * s.B[:, 0])
    np.testing.assert_allclose(pred, expected, atol=1e-12)
    assert pred.shape == (2, 3)


def test_cached_gain_equals_full_recursion_and_falls_back_on_pattern_change():
    s, u, Y, cached, full = cached_and_full(15, 8, 10.0, 150, seed=7)
    ids = np.arange(8)
    used = []
    for k in range(150):
        if k:
            cached.predict(u[k - 1])
            full.predict(u[k - 1])
        seen = ids if (k // 50) != 1 or k % 50 < 5 else ids[:3]  # pattern change at k = 55
        if k in (100, 101):  # occlusion, then back to all landmarks
            seen = ids[:0]
        rc = cached.update(Y[k][seen], seen)
        rf = full.update(Y[k][seen], seen)
        used.append(cached.used_cached_gain)
        np.testing.assert_allclose(cached.x, full.x, atol=1e-9)
        np.testing.assert_allclose(cached.P, full.P, atol=1e-9 * np.abs(full.P).max())
        covs_full = full.landmark_covs()
        np.testing.assert_allclose(
            cached.landmark_covs(), covs_full, rtol=0, atol=1e-8 * np.abs(covs_full).max()
        )
        if rc is not None:
            assert rc.nis == pytest.approx(rf.nis, rel=1e-6)
    used = np.array(used)
    assert used[20:50].all()  # converged within 20 frames, cached from then on
    assert not used[55]  # the new pattern starts with the full recursion
    assert used[80:100].all()  # ... and converges too
    assert not used[102]  # after the occlusion: full recursion again
    assert used[130:].all()  # and the stored all-landmark gain is found again


def test_state_noise_adds_on_masked_states_only():
    s = quasi_static_system(n_nodes=10, n_landmarks=2, seed=8)
    base = make_filter(s, cw=1.0)
    noisy = make_filter(
        s, cw=1.0, state_noise_mask=s.displacement_mask, state_noise_mm2=0.01
    )
    diff = noisy.Q - base.Q
    np.testing.assert_allclose(np.diag(diff), 0.01 * s.displacement_mask, atol=1e-15)
    np.testing.assert_allclose(diff - np.diag(np.diag(diff)), 0, atol=1e-15)


def test_errors_on_wrong_shapes_and_non_spd():
    s = random_stable_system(4, 2, seed=9)
    with pytest.raises(EstimationError, match="P0 is not positive definite"):
        KalmanFilter(s.A, s.B, 1.0, 0.01, np.zeros(4), -np.eye(4))
    with pytest.raises(EstimationError, match=r"A must have shape \(4, 4\)"):
        KalmanFilter(s.A[:3], s.B, 1.0, 0.01, np.zeros(4), np.eye(4))
    with pytest.raises(EstimationError, match="measurement_cov"):
        KalmanFilter(s.A, s.B, 1.0, -np.eye(3), np.zeros(4), np.eye(4))
    kf = make_filter(s)
    with pytest.raises(EstimationError, match=r"y_measured must have shape \(2, 3\)"):
        kf.update(np.zeros((2, 2)), [0, 1])
    with pytest.raises(EstimationError, match="not a current landmark"):
        kf.update(np.zeros((1, 3)), [5])
    with pytest.raises(EstimationError, match="same landmark twice"):
        kf.update(np.zeros((2, 3)), [1, 1])
    kf.update(np.zeros((1, 3)), [0])
    with pytest.raises(EstimationError, match="update called twice"):
        kf.update(np.zeros((1, 3)), [0])
    with pytest.raises(EstimationError, match="already used"):
        kf.add_landmark(0, np.zeros((3, 4)))
    kf.drop_landmark(1)
    with pytest.raises(EstimationError, match="never reused"):
        kf.add_landmark(1, np.zeros((3, 4)))
    with pytest.raises(EstimationError, match="u must have 1 entries"):
        kf.predict([1.0, 2.0])
    with pytest.raises(EstimationError, match="R is not positive definite"):
        update(np.zeros(4), np.eye(4), np.zeros(3), s.H[:3], -np.eye(3))
    with pytest.raises(EstimationError, match="NaN"):
        update(np.zeros(4), np.eye(4), np.array([0.0, np.nan, 0.0]), s.H[:3], np.eye(3))


def test_per_measurement_covariances_equal_reference():
    rng = np.random.default_rng(12)
    s = random_stable_system(5, 3, spectral_radius=0.5, seed=12)
    kf = make_filter(s, cw=0.5)
    x, P = np.zeros(5), 0.3 * np.eye(5)
    for k in range(10):
        G = rng.standard_normal((2, 3, 3))
        covs = 0.01 * (G @ G.transpose(0, 2, 1) + np.eye(3))
        y = rng.standard_normal((2, 3))
        ids = [2, 0]  # unsorted on purpose
        H = np.concatenate([s.landmark_rows[2], s.landmark_rows[0]])
        R = np.zeros((6, 6))
        R[:3, :3], R[3:, 3:] = covs
        x, P = reference_step(x, P, s.A, s.B, 0.1 * k, np.array([[0.5]]), y.reshape(-1), H, R)
        kf.predict(0.1 * k)
        kf.update(y, ids, measurement_cov=covs)
        np.testing.assert_allclose(kf.x, x, atol=1e-10)
        np.testing.assert_allclose(kf.P, P, atol=1e-10)


def test_landmarks_added_and_dropped_in_steady_state():
    s, u, Y, cached, full = cached_and_full(10, 5, 5.0, 120, seed=13)
    rows = s.rows_by_id()
    for kf in (cached, full):
        kf.drop_landmark(4)
    ids = [0, 1, 2, 3]
    for k in range(120):
        if k == 60:  # in steady state: a new landmark joins, one leaves
            for kf in (cached, full):
                kf.add_landmark(10, rows[4])
                kf.drop_landmark(1)
            ids = [0, 2, 3, 10]
        y = np.array([Y[k][j if j < 10 else 4] for j in ids])
        for kf in (cached, full):
            if k:
                kf.predict(u[k - 1])
            if k == 60:
                assert kf.landmark_covs().shape == (4, 3, 3)
            kf.update(y, ids)
        if k in (59, 119):
            assert cached.used_cached_gain
        np.testing.assert_allclose(cached.x, full.x, atol=1e-9)
        np.testing.assert_allclose(cached.landmark_covs(), full.landmark_covs(), atol=1e-12)
    assert cached.landmark_ids == [0, 2, 3, 10]


def test_predict_ahead_on_the_steady_state_kept_and_equal_to_the_full_recursion():
    _, u, Y, cached, full = cached_and_full(10, 5, 5.0, 120, seed=13)
    ids = [0, 1, 2, 3, 4]
    kept = []
    for k in range(120):
        if k == 90:  # a landmark leaves: the kept covariances are not those of the old H
            for kf in (cached, full):
                kf.drop_landmark(3)
            ids = [0, 1, 2, 4]
        for kf in (cached, full):
            if k:
                kf.predict(u[k - 1])
            kf.update(np.array([Y[k][j] for j in ids]), ids)
        uf = u[k:k + 3] if k + 3 <= u.size else np.zeros(3)
        m_c, c_c = cached.predict_ahead(3, uf, project=True)
        m_f, c_f = full.predict_ahead(3, uf, project=True)
        np.testing.assert_allclose(m_c, m_f, atol=1e-9)
        np.testing.assert_allclose(c_c, c_f, atol=1e-12)
        if cached.used_cached_gain:
            kept.append(c_c)
            assert not c_c.flags.writeable  # shared between frames: nobody may change it
    assert len(kept) > 50
    # one computation per steady state: the same array frame after frame
    assert kept[-1] is kept[-2] and kept[-1].shape == (3, 4, 3, 3)
    assert kept[0].shape == (3, 5, 3, 3)


def test_run_filter_records_one_step_predictions():
    from core.estimation import run_filter

    s = random_stable_system(6, 3, spectral_radius=0.5, seed=14)
    u = np.cos(0.4 * np.arange(30))
    _, Y = simulate(s, u, 0.5, 0.01, np.zeros(6), seed=14)
    Y[10:13, 1] = np.nan
    run = run_filter(make_filter(s), u, Y, store_covariances=True)
    for k in range(1, 30):
        expected = s.landmark_rows @ (s.A @ run.x_post[k - 1] + s.B[:, 0] * u[k - 1])
        np.testing.assert_allclose(run.predicted_landmarks[k], expected, atol=1e-12)
    assert run.dof[11] == 6 and run.dof[20] == 9
    with pytest.raises(EstimationError, match=r"measurements must have shape \(N, 3, 3\)"):
        run_filter(make_filter(s), u, Y[:, :2])


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("convergence_tol", 0.0, "convergence_tol"),
        ("max_cached_patterns", 0, "max_cached_patterns"),
    ],
)
def test_config_rejects_bad_values(field, value, match):
    with pytest.raises(ConfigError, match=match):
        FilterConfig(**{field: value})


def test_noise_lives_in_the_filter_and_a_failed_change_keeps_it():
    s = quasi_static_system(n_nodes=10, n_landmarks=2, seed=8)
    R = np.diag([0.01, 0.02, 0.04])
    kf = make_filter(s, cw=1.0, cv=R, state_noise_mask=s.displacement_mask,
                     state_noise_mm2=0.01)
    np.testing.assert_array_equal(kf.R, R)
    assert kf.state_noise_mm2 == 0.01
    Q = kf.Q.copy()
    kf.set_noise(process_cov=2.0)  # R and q stay as they are
    np.testing.assert_array_equal(kf.R, R)
    assert kf.state_noise_mm2 == 0.01 and not np.array_equal(kf.Q, Q)
    Q = kf.Q.copy()
    for bad, match in (({"state_noise_mm2": -1.0}, "state_noise_mm2"),
                       ({"process_cov": 3.0, "measurement_cov": np.eye(3) * 1e-320},
                        "overflow"),
                       ({"process_cov": 3.0, "measurement_cov": -np.eye(3)},
                        "measurement_cov")):
        with pytest.raises(EstimationError, match=match):
            kf.set_noise(**bad)
        np.testing.assert_array_equal(kf.R, R)  # all or nothing
        np.testing.assert_array_equal(kf.Q, Q)
        assert kf.state_noise_mm2 == 0.01
    with pytest.raises(ValueError):
        kf.R[0, 0] = 1.0  # read it here, change it with set_noise


def test_snapshot_restore_replays_exactly_and_reset_starts_over():
    s = quasi_static_system(n_nodes=10, n_landmarks=4, seed=15)
    u = 5 * np.sin(0.3 * np.arange(80))
    _, Y = simulate(s, u, 1.0, 0.0081, np.zeros(s.n), seed=15)
    ids = np.arange(4)
    kf = make_filter(s, cw=1.0, cv=0.0081)
    snaps = {}
    for k in range(80):
        if k:
            kf.predict(u[k - 1])
        kf.update(Y[k], ids)
        snaps[k] = (kf.snapshot(), kf.x.copy(), kf.P.copy())
    assert kf.used_cached_gain
    for k0 in (10, 50):  # before and on the steady state
        kf.restore(snaps[k0][0])
        np.testing.assert_array_equal(kf.x, snaps[k0][1])
        for k in range(k0 + 1, k0 + 20):
            kf.predict(u[k - 1])
            kf.update(Y[k], ids)
            np.testing.assert_allclose(kf.x, snaps[k][1], atol=1e-12)
            np.testing.assert_allclose(kf.P, snaps[k][2], atol=1e-12)
    # after a noise change a restored steady state is not resumed
    kf.set_noise(process_cov=4.0)
    kf.restore(snaps[60][0])
    kf.predict(u[60])
    np.testing.assert_allclose(kf.P, s.A @ snaps[60][2] @ s.A.T + kf.Q, atol=1e-12)
    # reset = a fresh filter
    fresh = make_filter(s, cw=4.0, cv=0.0081)
    kf.reset(np.zeros(s.n), 0.3 * np.eye(s.n))
    for k in range(5):
        for f in (kf, fresh):
            if k:
                f.predict(u[k - 1])
            f.update(Y[k], ids)
        np.testing.assert_allclose(kf.x, fresh.x, atol=1e-12)


@pytest.mark.parametrize("cache", [True, False])
def test_many_measurements_few_states_equal_reference(cache):
    """3 m > 2 n switches the update to its state-space form: same numbers, also NIS,
    log-likelihood, S and gain, on the full and on the stored-gain path."""
    rng = np.random.default_rng(16)
    s = random_stable_system(3, 5, spectral_radius=0.5, seed=16)
    G = rng.standard_normal((3, 3))
    Rc = 0.02 * (G @ G.T + np.eye(3))
    kf = KalmanFilter(
        s.A,
        s.B,
        0.5,
        Rc,
        np.zeros(3),
        0.3 * np.eye(3),
        landmark_rows=s.rows_by_id(),
        config=FilterConfig(cache_gains=cache),
    )
    x, P = np.zeros(3), 0.3 * np.eye(3)
    for k in range(60):
        u = np.sin(0.3 * k)
        seen = [0, 1, 2, 3, 4] if k % 30 < 25 else [1, 3]
        y = rng.standard_normal((len(seen), 3))
        H = np.concatenate([s.landmark_rows[j] for j in seen])
        R = np.kron(np.eye(len(seen)), Rc)
        x_ref, P_ref = reference_step(x, P, s.A, s.B, u, np.array([[0.5]]), None, None, None)
        S_ref = H @ P_ref @ H.T + R
        r_ref = y.reshape(-1) - H @ x_ref
        x, P = reference_step(x, P, s.A, s.B, u, np.array([[0.5]]), y.reshape(-1), H, R)
        kf.predict(u)
        res = kf.update(y, seen)
        np.testing.assert_allclose(kf.x, x, atol=1e-10)
        np.testing.assert_allclose(kf.P, P, atol=1e-10)
        np.testing.assert_allclose(res.S, S_ref, atol=1e-10)
        np.testing.assert_allclose(res.gain, P_ref @ H.T @ np.linalg.inv(S_ref), atol=1e-10)
        nis = r_ref @ np.linalg.solve(S_ref, r_ref)
        assert res.nis == pytest.approx(nis, rel=1e-8)
        ll = -0.5 * (nis + np.linalg.slogdet(S_ref)[1] + r_ref.size * np.log(2 * np.pi))
        assert res.log_likelihood == pytest.approx(ll, rel=1e-8)
    assert (kf.cached_steps > 0) == cache
