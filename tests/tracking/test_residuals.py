import numpy as np
import pytest

from core.tracking.residuals import ResidualModel, ResidualStates, identify_residual_model


def _ar1_plus_white(phi: float, s: np.ndarray, white: float, frames: int, landmarks: int,
                    seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = np.zeros((frames, landmarks, 3))
    d[0] = rng.normal(0, np.sqrt(s), (landmarks, 3))
    q = np.sqrt(s * (1 - phi**2))
    for k in range(1, frames):
        d[k] = phi * d[k - 1] + rng.normal(0, 1, (landmarks, 3)) * q
    return d + rng.normal(0, white, d.shape)


def test_identification_recovers_decay_and_stationary_variance() -> None:
    s = np.array([0.01, 0.04, 0.02])
    nu = _ar1_plus_white(0.85, s, 0.05, 400, 26, seed=0)
    nu[::7, 3] = np.nan  # missing measurements are skipped
    m = identify_residual_model(nu, burn_in=0)
    assert m is not None
    assert m.decay == pytest.approx(0.85, abs=0.03)
    np.testing.assert_allclose(m.stationary_mm2, s, rtol=0.15)
    # the driving noise keeps the stationary variance
    np.testing.assert_allclose(np.diag(m.noise_mm2), m.stationary_mm2 * (1 - m.decay**2),
                               rtol=1e-12)


def test_white_innovations_leave_the_offsets_off() -> None:
    rng = np.random.default_rng(1)
    assert identify_residual_model(rng.normal(0, 0.05, (300, 26, 3)), burn_in=0) is None
    assert identify_residual_model(np.full((300, 4, 3), np.nan)) is None
    assert identify_residual_model(np.zeros((5, 4, 3))) is None  # too short
    with pytest.raises(ValueError, match="shape"):
        identify_residual_model(np.zeros((50, 3)))


def test_the_offset_filter_is_the_scalar_kalman_filter() -> None:
    model = ResidualModel(0.9, np.array([0.04, 0.04, 0.04]))
    st = ResidualStates(fit_every=8, history=8)
    st.model = model
    st.sync(np.array([0, 1]))
    np.testing.assert_allclose(st.cov[0], np.eye(3) * 0.04)  # a new landmark: stationary
    st.mean[:] = [[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]]
    st.predict()
    p = 0.81 * 0.04 + 0.04 * (1 - 0.81)
    np.testing.assert_allclose(st.cov[0], np.eye(3) * p)
    np.testing.assert_allclose(st.mean[0], [0.09, 0, 0])
    r = 0.01
    S = st.cov + np.eye(3) * r
    nu = np.array([[0.05, -0.02, 0.0], [0.3, 0.3, 0.3]])
    delta = st.update(np.array([True, False]), nu, S)
    k = p / (p + r)
    np.testing.assert_allclose(delta[0], k * nu[0])
    np.testing.assert_allclose(delta[1], 0.0)  # not measured: unchanged
    np.testing.assert_allclose(st.cov[0], np.eye(3) * (1 - k) * p)
    np.testing.assert_allclose(st.cov[1], np.eye(3) * p)
    # a dropped landmark is forgotten, the others keep their offsets
    kept = st.mean[1].copy()
    st.sync(np.array([1, 5]))
    np.testing.assert_allclose(st.mean[0], kept)
    np.testing.assert_allclose(st.mean[1], 0.0)


def test_online_learning_fits_once_it_is_due_and_ahead_covariance_grows() -> None:
    st = ResidualStates(fit_every=50, history=200)
    st.sync(np.arange(10))
    assert st.summary() == "learning"
    st.predict()  # no model yet: nothing moves
    assert not st.mean.any() and not st.cov.any()
    nu = _ar1_plus_white(0.9, np.full(3, 0.02), 0.03, 49, 10, seed=2)
    zero = np.zeros((10, 3))
    for k in range(49):
        st.observe(k, nu[k], nu[k], zero)
    assert st.model is None
    st.observe(49, nu[-1], nu[-1], zero)
    assert st.model is not None and st.fitted_frame == 49
    assert st.summary()["decay_per_frame"] == pytest.approx(st.model.decay, abs=1e-4)
    # without measurements the covariance grows to the stationary one
    c1 = st.model.ahead_cov(np.zeros((3, 3)), 1)
    c50 = st.model.ahead_cov(np.zeros((3, 3)), 50)
    assert np.all(np.diag(c1) < np.diag(c50))
    np.testing.assert_allclose(st.model.ahead_cov(np.zeros((3, 3)), 10**4),
                               np.diag(st.model.stationary_mm2), rtol=1e-9)
    with pytest.raises(ValueError):
        ResidualStates(fit_every=4, history=10)


def test_momentum_learns_the_share_of_a_correction_that_recurs() -> None:
    """Innovations that repeat 0.5 of the previous frame's correction: the momentum goes
    there while the offsets are on, carries that share into the next prediction, ignores a
    landmark's first frame after a gap, and stays zero while the offsets are off."""
    rng = np.random.default_rng(6)
    st = ResidualStates(fit_every=40, history=200)
    st.sync(np.arange(8))
    st.model = ResidualModel(0.9, np.full(3, 0.01))
    persistent = _ar1_plus_white(0.9, np.full(3, 0.01), 0.01, 402, 8, seed=7)  # offsets on
    corr = np.zeros((8, 3))
    for k in range(400):
        c_new = rng.normal(0, 0.05, (8, 3))
        nu = 0.5 * corr + rng.normal(0, 0.01, (8, 3)) - st.momentum * corr
        st.observe(k, persistent[k], nu, c_new)
        corr = c_new
    assert st.model is not None
    assert st.momentum == pytest.approx(0.5, abs=0.05)
    # the next prediction carries momentum x the last correction (landmarks measured twice)
    st.mean[:] = 0.0
    st.predict()
    np.testing.assert_allclose(st.mean, st.momentum * corr, atol=1e-12)
    # a landmark unmeasured on one frame: its next correction is its drift, not carried
    nu = np.zeros((8, 3))
    nu[2] = np.nan
    st.observe(400, persistent[400], nu, np.zeros((8, 3)))
    st.observe(401, persistent[401], np.zeros((8, 3)), np.ones((8, 3)))
    st.mean[:] = 0.0
    st.predict()
    assert not st.mean[2].any() and st.mean[3].all()
    off = ResidualStates(fit_every=40, history=200)
    off.sync(np.arange(8))
    for k in range(200):
        c = rng.normal(0, 0.05, (8, 3))
        off.observe(k, c, c, c)
    assert off.model is None and off.momentum == 0.0
