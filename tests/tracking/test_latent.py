"""The filter's system driven by a latent load: the augmentation, and a filter end to end."""

from __future__ import annotations

import numpy as np
import pytest

from core.estimation import KalmanFilter
from core.estimation.quasi_periodic import Oscillator, QuasiPeriodicLoad
from core.estimation.varying import VaryingKalmanFilter
from core.model.carrier import CarrierMotion, PressureResponses, affine_basis
from core.model.params import MaterialParams
from core.model.state_space import HeartModel
from core.model.validation import LameCase, cap_landmarks
from core.tracking.latent import (
    LatentLoadTracker,
    LatentStateSpace,
    augment_state_space,
    augment_system,
)
from core.tracking.latent_fit import (
    ecg_phase_offset,
    fit_mode_gains,
    fit_state_readout,
    refine_pseudo_load,
    select_responses,
)
from core.tracking.latent_identify import identify_latent_load, with_pseudo_load
from core.tracking.system import build_system, step_inputs

DT = 1.0 / 30.0


def _load(respiration: bool = False) -> QuasiPeriodicLoad:
    card = Oscillator(3, 1.2, 0.8, 1.8, noise=1e-3)
    resp = Oscillator(1, 0.25, 0.15, 0.4, noise=1e-3) if respiration else None
    return QuasiPeriodicLoad(DT, card, resp, mean_kpa=5.0)


def _load_series(load: QuasiPeriodicLoad, s0: np.ndarray, n: int, rates=None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free oscillator states (n, ns) from s0 at the given rates, and the load (n,)."""
    A = load.transition(rates)
    S = np.empty((n, s0.size))
    S[0] = s0
    for k in range(1, n):
        S[k] = A @ S[k - 1]
    return S, load.mean_kpa + S @ load.readout()


@pytest.mark.parametrize("hold", ["mean", "end"])
def test_augmented_system_is_the_base_driven_by_the_load(hold: str) -> None:
    """Simulating the augmented system equals simulating the base system with the load's
    read-out as its pressure, in the tracker's input convention (step_inputs)."""
    rng = np.random.default_rng(0)
    n = 5
    A = rng.normal(size=(n, n)) * 0.2
    B = rng.normal(size=(n, 3))
    load = _load()
    s0 = load.states_from_coefficients([np.array([[2.0, 1.0], [0.5, -0.3], [0.1, 0.2]])],
                                       [0.3])
    S, p = _load_series(load, s0, 60, [1.31])
    u = step_inputs(p, hold)
    x = rng.normal(size=n)
    xa = np.concatenate([x, s0])
    other = rng.normal(size=(60, 2))  # the base's other inputs stay as they were
    A_aug, B_aug = augment_state_space(A, B, load, rates_hz=[1.31], hold=hold)
    for k in range(1, 60):
        x = A @ x + B @ np.concatenate([[u[k]], other[k]])
        ua = np.concatenate([[load.mean_kpa], other[k], np.zeros(load.n_states)])
        xa = A_aug @ xa + B_aug @ ua
        assert np.allclose(xa[:n], x, atol=1e-10)
        assert np.allclose(xa[n:], S[k], atol=1e-10)


def test_load_innovations_enter_like_a_load_change() -> None:
    """An innovation w of the load at step k moves the base state by b c^T N w."""
    load = _load()
    A = np.eye(2) * 0.5
    B = np.array([[1.0], [2.0]])
    for hold, frac in (("end", 1.0), ("mean", 0.5)):
        A_aug, B_aug = augment_state_space(A, B, load, hold=hold)
        w = np.zeros(load.n_states)
        w[0] = 1.0  # the fundamental's x: a unit load change
        dx = B_aug[:, 1:] @ w
        assert np.allclose(dx[:2], frac * B[:, 0])
        assert np.allclose(dx[2:], w)


@pytest.fixture(scope="module")
def tracking_system():
    pts = cap_landmarks(LameCase(), 26)
    model = HeartModel.build(pts, normal_hint=np.array([0.0, 0.0, 1.0]), layout="paper",
                             params=MaterialParams(E_kpa=12.0, nu=0.4, eta2=0.05, beta=0.3))
    rng = np.random.default_rng(1)
    responses = PressureResponses.build((("lag", 0.05), ("oscillator", 3.0, 0.5)), DT)
    carrier = CarrierMotion(pts.mean(axis=0), responses, rng.normal(size=(12, 2)) * 0.02,
                            DT, reference_pressure_kpa=4.0)
    return build_system(model, carrier, reduced_order=10), pts


def test_latent_system_positions_equal_the_pressure_driven_session_formula(
        tracking_system) -> None:
    """Driven by the same load, the latent system's rows give what the session computes
    with a measured pressure: H x + pressure_rows @ lag_outputs (the carrier's part)."""
    system, pts = tracking_system
    load = _load(respiration=True)
    lat = augment_system(system, load, hold="mean")
    s0 = load.states_from_coefficients([np.array([[2.0, 1.0], [0.5, -0.3], [0.1, 0.2]]),
                                        np.array([[1.0, 0.0]])], [0.3, 1.0])
    S, p = _load_series(load, s0, 40)
    u = step_inputs(p, "mean")
    # the session's way: model + carrier affine states driven by the pressure, lags outside
    x = system.initial_state(float(u[0]))
    lags = system.initial_lags(float(u[0]))
    xl = lat.initial_state(S[0])
    assert np.allclose(xl[:system.n_states], x)
    H = system.rows(pts)
    prow = system.pressure_rows(pts)
    Hl = lat.rows(pts)
    ul = lat.inputs()
    for k in range(1, 40):
        x = system.A @ x + system.B @ system.inputs(float(u[k]))
        lags = system.step_lags(lags, float(u[k]))
        xl = lat.A @ xl + lat.B @ ul
        session = (H @ x).reshape(-1, 3) + prow @ system.lag_outputs(lags)
        latent = (Hl @ xl).reshape(-1, 3) + prow @ lat.known_lag_outputs()
        assert np.allclose(latent, session, atol=1e-9)


def test_reduced_transition_is_the_projection_at_any_rate(tracking_system) -> None:
    system, pts = tracking_system
    lat = augment_system(system, _load(), hold="mean")
    red = lat.reduction
    assert red is not None
    for rates in ([1.2], [1.0], [1.7]):
        assert np.allclose(lat.reduced_transition(rates),
                           red.W.T @ lat.transition(rates) @ red.V, atol=1e-12)
    assert np.allclose(red.B, red.W.T @ lat.B)
    assert lat.rows(pts).shape == (3 * pts.shape[0], lat.n_states)


def test_respiration_moves_the_patch_through_the_affine_modes(tracking_system) -> None:
    system, pts = tracking_system
    load = _load(respiration=True)
    G = np.zeros((12, 2))
    G[2, 0] = 1.5  # 1.5 mm in z per unit of the respiration's x state
    lat = augment_system(system, load, respiration_gains=G)
    x = np.zeros(lat.n_states)
    x[lat.load_slice.start + load.component_slice(1).start] = 1.0
    assert np.allclose((lat.rows(pts) @ x).reshape(-1, 3), [0.0, 0.0, 1.5])


def test_tracker_sets_the_transition_only_when_the_rate_moved() -> None:
    load = _load()
    A, B = np.eye(1) * 0.5, np.ones((1, 1))
    lat = LatentStateSpace.build(A, B, load)
    kf = VaryingKalmanFilter(lat.A, lat.B, lat.process_cov(np.zeros((1, 1))), 0.01,
                             np.zeros(lat.n_states), np.eye(lat.n_states),
                             landmark_rows={0: np.zeros((3, lat.n_states))})
    tr = LatentLoadTracker(lat, [1.2])
    assert tr.apply(kf)
    assert not tr.apply(kf)
    first = lat.transition([1.2])
    # a small move: the mean follows it, the covariance keeps its transition
    tr.rates.rates_hz[0] = 1.2 * (1 + 1e-3)
    assert tr.apply(kf)
    assert np.allclose(kf.mean_transition, lat.transition(tr.rates_hz))
    assert np.allclose(kf.A, first) and not np.allclose(kf.A, kf.mean_transition)
    # beyond covariance_relative_change (from the covariance's rate): both
    tr.rates.rates_hz[0] = 1.2 * (1 + 1.5 * tr.covariance_relative_change)
    assert tr.apply(kf)
    assert np.allclose(kf.A, lat.transition(tr.rates_hz)) and kf.A is kf.mean_transition
    # the ECG's phase: the fundamental turns to it, harmonic h turns h times as far
    kf.reset(np.concatenate([[0.0], load.states_from_coefficients(
        [np.array([[1.0, 0.0], [0.5, 0.0], [0.2, 0.0]])], [0.0])]), np.eye(lat.n_states))
    delta = tr.align_phase(kf, 0.4)
    assert np.isclose(delta, 0.4)
    z = load.phasors(kf.x[lat.load_slice])
    assert np.allclose(np.angle(z), [0.4, 0.8, 1.2])


def test_a_mean_only_transition_keeps_the_stored_gains() -> None:
    """``set_transition(covariance=False)``: the mean is predicted with the new transition,
    the covariance recursion and the stored steady state go on as before (bit for bit)."""
    load = _load()
    A, B = np.eye(1) * 0.5, np.ones((1, 1))
    lat = LatentStateSpace.build(A, B, load)
    rows = {0: np.ones((3, lat.n_states)) * 0.1}

    def make() -> VaryingKalmanFilter:
        return VaryingKalmanFilter(lat.A, lat.B, lat.process_cov(np.zeros((1, 1))), 0.01,
                                   np.zeros(lat.n_states), np.eye(lat.n_states),
                                   landmark_rows=rows)

    kf, ref = make(), make()
    y = np.array([[0.3, -0.2, 0.1]])
    for _ in range(400):  # to a stored steady state
        for f in (kf, ref):
            f.predict(lat.inputs())
            f.update(y, [0])
    assert kf.used_cached_gain
    A_new = lat.transition([1.2 * 1.01])
    x0 = kf.x.copy()
    kf.set_transition(A_new, covariance=False)
    kf.predict(lat.inputs())
    ref.predict(lat.inputs())
    np.testing.assert_allclose(kf.x, A_new @ x0 + lat.B @ lat.inputs())
    assert np.array_equal(kf.P, ref.P)  # the covariance's own transition
    kf.update(y, [0])
    assert kf.used_cached_gain  # still on the stored gains
    kf.set_transition(A_new)  # the covariance too: the stored gains go
    kf.predict(lat.inputs())
    kf.update(y, [0])
    assert not kf.used_cached_gain


# --------------------------------------------------------------------------------------
# End to end: a small linear model driven by a hidden quasi-periodic pressure
# --------------------------------------------------------------------------------------

N_FRAMES, TRAIN, L, SIGMA = 900, 600, 2, 0.05
TRUE_RESPONSES = (("oscillator", 4.0, 0.6), ("lag", 0.08))


def hidden_world(seed: int, jitter: float):
    """Two landmarks whose motion is a second-order and a first-order response of a
    pressure (beats +-jitter), that pressure plus an unmeasured load noise (0.3 kPa)
    driving the wall, measured with 0.05 mm noise; the pressure sensor has 0.1 kPa noise."""
    rng = np.random.default_rng(seed)
    bounds = [0.0]
    while bounds[-1] < N_FRAMES * DT + 3:
        bounds.append(bounds[-1] + 0.8 * (1 + jitter * rng.uniform(-1, 1)))
    b_arr = np.array(bounds)
    t = np.arange(N_FRAMES) * DT
    b = np.searchsorted(b_arr, t, side="right") - 1
    ph = 2 * np.pi * (b + (t - b_arr[b]) / (b_arr[b + 1] - b_arr[b]))
    p = 2 + 4 * (1 - np.cos(ph)) + 1.5 * np.sin(2 * ph)
    resp = PressureResponses.build(TRUE_RESPONSES, DT)
    G = rng.normal(size=(3 * L, 2)) * 0.3
    rest = rng.normal(size=3 * L) * 10
    truth = resp.simulate(p + 0.3 * rng.standard_normal(N_FRAMES)) @ G.T + rest
    Y = truth + SIGMA * rng.standard_normal(truth.shape)
    return truth, Y, p + 0.1 * rng.standard_normal(N_FRAMES), resp, G, rest


def _run(kf, inputs, Y, offset, withheld=None, tracker=None) -> np.ndarray:
    """One-step predictions (T, 3L) of a filter over all frames."""
    out = np.empty_like(Y)
    for k in range(Y.shape[0]):
        out[k] = kf.predict(inputs(k)).reshape(-1) + offset
        if withheld is None or not withheld[0] <= k < withheld[1]:
            kf.update((Y[k] - offset).reshape(L, 3), list(range(L)))
            if tracker is not None:
                tracker.after_update(kf)
    return out


def _mean_error(pred: np.ndarray, truth: np.ndarray, frames: slice) -> float:
    return float(np.mean(np.linalg.norm((pred[frames] - truth[frames]).reshape(-1, L, 3),
                                        axis=2)))


def _filters(seed: int, jitter: float):
    truth, Y, p_meas, resp, G, rest = hidden_world(seed, jitter)
    rows = G @ resp.Cd

    def pressure_filter():
        x0 = resp.equilibrium(p_meas[0])
        return KalmanFilter(resp.Ad, resp.Bd[:, None], 0.1, np.eye(3) * SIGMA**2, x0,
                            np.eye(x0.size) * 1e-4,
                            landmark_rows={j: rows[3 * j:3 * j + 3] for j in range(L)})

    # from the motion alone: load, responses, the load refined through them, gains
    ident = identify_latent_load(Y[:TRAIN].reshape(TRAIN, L, 3), DT)
    model, _, _, _ = select_responses(Y[:TRAIN], ident.pseudo_load_kpa, DT, n_responses=2)
    p2, G2, c2, _ = refine_pseudo_load(Y[:TRAIN], ident.pseudo_load_kpa, model)
    ident = with_pseudo_load(ident, p2)
    lat = LatentStateSpace.build(model.Ad, model.Bd[:, None], ident.load, hold="end")
    m = model.Ad.shape[0]
    rows2 = np.zeros((3 * L, lat.n_states))
    rows2[:, :m] = G2 @ model.Cd

    def latent_filter():
        x0 = np.zeros(lat.n_states)
        x0[:m] = model.equilibrium(p2[0])
        x0[lat.load_slice] = ident.states[0]
        P0 = np.eye(lat.n_states) * 1e-2
        P0[lat.load_slice, lat.load_slice] = np.eye(ident.load.n_states) * np.var(p2)
        kf = VaryingKalmanFilter(lat.A, lat.B, lat.process_cov(np.zeros((1, 1))),
                                 np.eye(3) * SIGMA**2, x0, P0,
                                 landmark_rows={j: rows2[3 * j:3 * j + 3] for j in range(L)})
        return kf, LatentLoadTracker(lat, ident.load.nominal_rates_hz)

    return truth, Y, p_meas, rest, pressure_filter, latent_filter, lat.inputs(), c2


@pytest.mark.slow
@pytest.mark.parametrize(("jitter", "max_ratio", "max_bridge_vs_hold"),
                         [(0.05, 1.8, 0.2), (0.15, 3.5, 0.4)])
def test_latent_filter_predicts_nearly_as_well_as_with_the_pressure(
        jitter: float, max_ratio: float, max_bridge_vs_hold: float) -> None:
    """Given only the motion, the latent-load filter predicts one step within a small
    factor of the filter given the measured pressure (which knows the load of the very
    step it predicts), and bridges a 40-frame occlusion far better than holding."""
    truth, Y, p_meas, rest, pressure_filter, latent_filter, u, c2 = _filters(0, jitter)
    test = slice(TRAIN, N_FRAMES)
    one_p = _run(pressure_filter(), lambda k: p_meas[k], Y, rest)
    kf, tr = latent_filter()
    one_l = _run(kf, lambda k: u, Y, c2, tracker=tr)
    ratio = _mean_error(one_l, truth, test) / _mean_error(one_p, truth, test)
    assert ratio < max_ratio
    occ = (700, 740)
    kf, tr = latent_filter()
    bridged = _run(kf, lambda k: u, Y, c2, withheld=occ, tracker=tr)
    held = np.repeat(Y[occ[0] - 1][None], occ[1] - occ[0], axis=0)
    sl = slice(*occ)
    hold_err = float(np.mean(np.linalg.norm((held - truth[sl]).reshape(-1, L, 3), axis=2)))
    assert _mean_error(bridged, truth, sl) < max_bridge_vs_hold * hold_err


def test_ecg_phase_offset_is_where_the_r_peak_lies_in_the_load_cycle() -> None:
    load = _load()
    s0 = load.states_from_coefficients([np.array([[1.0, 0.0], [0.3, 0.1], [0.1, 0.0]])],
                                       [0.0])
    S, _ = _load_series(load, s0, 90)
    # the fundamental's phase runs 2 pi 1.2 dt k; an ECG whose R-peak lies 0.7 rad later
    ecg = 2 * np.pi * 1.2 * DT * np.arange(90) - 0.7
    ecg[:5] = np.nan
    assert np.isclose(ecg_phase_offset(S, load, ecg), 0.7)


def test_a_linear_response_is_read_off_the_oscillators_in_steady_state() -> None:
    """The steady state of any LTI response of the load is linear in the oscillator states
    (its frequency response at each harmonic): the read-out fits it to round-off."""
    load = _load()
    s0 = load.states_from_coefficients([np.array([[2.0, 1.0], [0.5, -0.3], [0.1, 0.2]])],
                                       [0.3])
    S, p = _load_series(load, s0, 300)
    resp = PressureResponses.build((("oscillator", 3.0, 0.4), ("lag", 0.1)), DT)
    y = resp.simulate(p) @ np.array([[1.0, -0.5], [0.2, 0.8]]).T
    G, c, rms = fit_state_readout(y[150:], S[150:])  # after the transient
    assert rms < 1e-6 * np.std(y)
    # the same read-out predicts the response at other phases
    assert np.allclose(S[100:150] @ G.T + c, y[100:150], atol=1e-5)


def test_mode_gains_are_recovered() -> None:
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(10, 3)) * 15
    basis = affine_basis(pts, pts.mean(axis=0), 15.0)
    Z = rng.normal(size=(200, 2))
    Z -= Z.mean(axis=0)
    G_true = rng.normal(size=(12, 2))
    R = np.einsum("lcm,mq,tq->tlc", basis, G_true, Z) + 0.01 * rng.normal(size=(200, 10, 3))
    R[rng.random((200, 10)) < 0.1] = np.nan
    assert np.allclose(fit_mode_gains(R, Z, basis), G_true, atol=0.02)
