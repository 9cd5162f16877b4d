"""The quasi-periodic load: oscillator bank, rate tracking, forecast, period estimation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import uniform_filter1d

from core.errors import EstimationError, IdentificationError
from core.estimation.quasi_periodic import (
    Oscillator,
    QuasiPeriodicFilter,
    QuasiPeriodicLoad,
    RateTracker,
    choose_harmonic_count,
    distinct_harmonics,
    estimate_period,
    fit_harmonics,
    harmonic_design,
    tune_filter_noise,
)
from core.estimation.varying import VaryingKalmanFilter

DT = 1.0 / 30.0


def beat_shape(phase: np.ndarray) -> np.ndarray:
    return 5.0 * np.cos(phase) + 2.0 * np.sin(2 * phase) + 1.0 * np.cos(3 * phase + 0.5)


def quasi_periodic_signal(rng: np.random.Generator, n: int, *, beat_s: float = 0.8,
                          jitter: float = 0.15, drift: float = 0.15,
                          drift_period_s: float = 30.0, resp_period_s: float = 4.0,
                          resp_scale: float = 1.0, noise: float = 0.1
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A heartbeat whose every beat is up to +-jitter longer or shorter than the slowly
    drifting mean beat, plus respiration of the heartbeat's size, plus noise.

    Returns the signal (n,), the slow (mean) heart rate (n,), Hz, and the phase (n,), rad.
    """
    bounds = [0.0]
    while bounds[-1] < n * DT + 3:
        slow = beat_s / (1 + drift * np.sin(2 * np.pi * bounds[-1] / drift_period_s))
        bounds.append(bounds[-1] + slow * (1 + jitter * rng.uniform(-1, 1)))
    b_arr = np.array(bounds)
    t = np.arange(n) * DT
    b = np.searchsorted(b_arr, t, side="right") - 1
    phase = 2 * np.pi * (b + (t - b_arr[b]) / (b_arr[b + 1] - b_arr[b]))
    slow_rate = (1 + drift * np.sin(2 * np.pi * t / drift_period_s)) / beat_s
    amp = np.ptp(beat_shape(np.linspace(0, 2 * np.pi, 400))) / 2
    resp = resp_scale * amp * np.sin(2 * np.pi * t / resp_period_s)
    return beat_shape(phase) + resp + noise * rng.standard_normal(n), slow_rate, phase


def test_oscillator_transition_turns_each_harmonic_by_its_multiple() -> None:
    osc = Oscillator(3, 1.2, 0.5, 3.0)
    A = osc.transition(1.2, DT)
    assert np.allclose(A @ A.T, np.eye(6))
    for h in range(1, 4):
        blk = A[2 * h - 2:2 * h, 2 * h - 2:2 * h]
        assert np.isclose(np.arctan2(blk[1, 0], blk[0, 0]), 2 * np.pi * h * 1.2 * DT)


def test_states_from_coefficients_and_forecast_reproduce_the_harmonic_signal() -> None:
    load = QuasiPeriodicLoad(DT, Oscillator(3, 1.1, 0.5, 3.0), mean_kpa=4.0)
    coef = np.array([[2.0, -1.0], [0.5, 0.7], [-0.3, 0.2]])
    phi0 = 0.7
    s = load.states_from_coefficients([coef], [phi0])
    h = np.arange(1, 4)

    def value(phi: float) -> float:
        return 4.0 + float(coef[:, 0] @ np.cos(h * phi) + coef[:, 1] @ np.sin(h * phi))

    assert np.isclose(load.mean_kpa + load.readout() @ s, value(phi0))
    fc = load.forecast(s, 20)
    want = [value(phi0 + 2 * np.pi * 1.1 * DT * (i + 1)) for i in range(20)]
    assert np.allclose(fc, want, atol=1e-12)


def test_respiration_reads_out_only_when_asked() -> None:
    card, resp = Oscillator(2, 1.2, 0.5, 3.0), Oscillator(1, 0.25, 0.1, 0.5)
    assert QuasiPeriodicLoad(DT, card, resp).readout()[4:].sum() == 0
    assert QuasiPeriodicLoad(DT, card, resp, respiration_in_load=True).readout()[4] == 1


@pytest.mark.parametrize("bad", [dict(n_harmonics=0, rate_hz=1.0, min_rate_hz=0.5,
                                      max_rate_hz=2.0),
                                 dict(n_harmonics=2, rate_hz=3.0, min_rate_hz=0.5,
                                      max_rate_hz=2.0)])
def test_bad_oscillators_are_refused(bad: dict) -> None:
    with pytest.raises(EstimationError):
        Oscillator(**bad)


def test_rate_tracker_locks_onto_a_rate_ten_percent_off() -> None:
    """No jitter, no noise: the tracked rate converges to the true one."""
    rng = np.random.default_rng(0)
    true_f = 1.25
    t = np.arange(900) * DT
    y = beat_shape(2 * np.pi * true_f * t) + 0.02 * rng.standard_normal(t.size)
    load = QuasiPeriodicLoad(DT, Oscillator(3, 1.1 * true_f, 0.6, 2.5, noise=1e-3))
    coef, mean, _ = fit_harmonics(y[:60], 1 / (1.1 * true_f * DT), 3)
    f = QuasiPeriodicFilter(load, 4e-4, states=load.states_from_coefficients([coef[0]], [0.0]),
                            offset=mean, gain=0.05)
    _, _, rates = f.run(y)
    assert abs(rates[-1, 0] / true_f - 1) < 0.005
    # gain 0: the rate is the nominal one, 10 % off
    f0 = QuasiPeriodicFilter(load, 4e-4, offset=mean, gain=0.0)
    assert np.allclose(f0.run(y)[2], 1.1 * true_f)


def test_rate_tracker_clips_to_the_range_and_ignores_occluded_frames() -> None:
    load = QuasiPeriodicLoad(DT, Oscillator(2, 1.0, 0.8, 1.2))
    rt = RateTracker(load, gain=1.0)
    s = load.states_from_coefficients([np.array([[1.0, 0.0], [0.2, 0.0]])], [0.0])
    turned = load.transition([1.0]) @ s
    assert np.allclose(rt.update(s, s), 1.0)  # no correction (occlusion): unchanged
    rt.update(s, turned)  # a forward correction of a whole step
    assert np.isclose(rt.rates_hz[0], 1.2)  # clipped to the upper bound
    rt.lock(0, 0.5)
    assert np.isclose(rt.rates_hz[0], 0.8)
    rt.update(s, turned)
    assert np.isclose(rt.rates_hz[0], 0.8)  # locked: not tracked


def _identify_signal(y: np.ndarray) -> tuple[QuasiPeriodicLoad, np.ndarray, float, float,
                                             np.ndarray]:
    """Period, respiration, shape and noise from a training window of the signal."""
    pc, _ = estimate_period(y, 0.3 / DT, 2.0 / DT)
    low = uniform_filter1d(y, int(round(pc)), mode="nearest")
    pr, _ = estimate_period(low, 2.0 / DT, 10.0 / DT, n_harmonics=2)
    card = Oscillator(3, 1 / (pc * DT), 0.7 / (pc * DT), 1.35 / (pc * DT))
    resp = Oscillator(2, 1 / (pr * DT), 0.7 / (pr * DT), 1.35 / (pr * DT))
    load = QuasiPeriodicLoad(DT, card, resp, mean_kpa=float(y.mean()),
                             respiration_in_load=True)
    T = y.size
    D = np.hstack([np.ones((T, 1)), harmonic_design(T, pc, 3), harmonic_design(T, pr, 2)])
    c, *_ = np.linalg.lstsq(D, y, rcond=None)
    s0 = load.states_from_coefficients([c[1:7].reshape(3, 2), c[7:].reshape(2, 2)], [0, 0])
    tuned, r, _ = tune_filter_noise(load, y, states=s0)
    return tuned, s0, r, pc, c


def mean_period_frames(phase: np.ndarray) -> float:
    return 2 * np.pi * (phase.size - 1) / (phase[-1] - phase[0])


@pytest.mark.parametrize("seed", [1, 2])
def test_tracked_load_follows_the_rate_and_beats_a_fixed_period_fit(seed: int) -> None:
    """Beats +-15 % from beat to beat, a mean rate drifting +-15 % and respiration as large
    as the heartbeat: the tracked rate follows the mean rate, and the one-step and 10-step
    predictions beat the fixed-period harmonic fit by far."""
    rng = np.random.default_rng(seed)
    n, train = 900, 600
    y, slow_rate, _ = quasi_periodic_signal(rng, n)
    load, s0, r, pc, coef = _identify_signal(y[:train])
    f = QuasiPeriodicFilter(load, r, states=s0, cov=np.eye(load.n_states) * np.var(y[:train]))
    one, ahead, rates = f.run(y, horizon=10)
    test = np.arange(train, n)
    rate_err = np.mean(np.abs(rates[test, 0] / slow_rate[test] - 1))
    fixed_err = np.mean(np.abs(1 / (pc * DT) / slow_rate[test] - 1))
    assert rate_err < 0.08
    assert rate_err < 0.6 * fixed_err
    D = np.hstack([np.ones((n, 1)), harmonic_design(n, pc, 3),
                   harmonic_design(n, 1 / (load.respiration.rate_hz * DT), 2)])
    fit_err = np.mean(np.abs(D[test] @ coef - y[test]))
    one_err = np.mean(np.abs(one[test, 0] - y[test]))
    ten_err = np.mean(np.abs(ahead[test, 0] - y[test]))
    assert one_err < 0.25 * fit_err
    assert ten_err < 0.8 * fit_err
    assert one_err < ten_err


def test_estimate_period_finds_the_fundamental_not_a_multiple() -> None:
    rng = np.random.default_rng(4)
    y, _, phase = quasi_periodic_signal(rng, 600, resp_scale=0.0, drift=0.0)
    p, explained = estimate_period(y, 8, 120)
    assert abs(p / mean_period_frames(phase) - 1) < 0.02
    assert explained > 0.5


def test_distinct_harmonics_stop_where_two_sampled_frequencies_merge() -> None:
    # an integer period: harmonic h and period - h alias onto one frequency, and P/2 onto
    # its own mirror image: 4 frames a beat leave one harmonic, 24 leave 11
    assert distinct_harmonics(4.0, 600, cap=30) == 1
    assert distinct_harmonics(24.0, 600, cap=30) == 11
    # a non-integer period keeps the aliased ones apart, as far as the window resolves them
    assert distinct_harmonics(16.7866, 600, cap=30) == 30
    assert distinct_harmonics(16.7866, 600, cap=20) == 20
    short = distinct_harmonics(16.7866, 60, cap=30)
    assert 8 <= short < 30
    # every harmonic counted lies at least cycles / window from every other (and mirrors)
    P, W = 16.7866, 60
    f = np.array([(h / P) % 1 for h in range(1, short + 1)])
    pts = np.concatenate([f, (-f) % 1])
    d = np.abs(pts[:, None] - pts[None])
    d = np.minimum(d, 1 - d)[~np.eye(pts.size, dtype=bool)]
    assert d.min() >= 2.0 / W


def test_choose_harmonic_count_finds_aliased_harmonics_and_not_noise() -> None:
    rng = np.random.default_rng(2)
    P, T = 16.7866, 600
    D = harmonic_design(T, P, 12)
    coef = rng.normal(size=(24, 3)) / np.repeat(np.arange(1, 13), 2)[:, None]
    y = D @ coef + 0.05 * rng.standard_normal((T, 3))
    assert choose_harmonic_count(y, P, 20) == 12  # 9-12 above the frame-rate limit
    assert choose_harmonic_count(0.05 * rng.standard_normal((T, 3)), P, 20) == 1
    y[5, 0] = np.nan  # a channel with a gap is left out
    assert choose_harmonic_count(y, P, 20) == 12


def test_estimate_period_refuses_a_window_too_short() -> None:
    with pytest.raises(IdentificationError, match="longer window"):
        estimate_period(np.zeros(50), 5, 40)


def test_varying_filter_predicts_with_the_new_transition_and_turns_the_state() -> None:
    load = QuasiPeriodicLoad(DT, Oscillator(1, 1.0, 0.5, 2.0, noise=1e-4))
    s = np.array([1.0, 0.0])
    kf = VaryingKalmanFilter(load.transition(), np.eye(2), np.eye(2) * 1e-4, 0.01, s,
                             np.eye(2) * 1e-2, landmark_rows={0: np.vstack([np.eye(2),
                                                                             np.zeros(2)])})
    kf.set_transition(load.transition([1.5]))
    kf.predict(np.zeros(2))
    assert np.allclose(kf.x, load.transition([1.5]) @ s)
    ahead, _ = kf.predict_ahead(3, np.zeros((3, 2)))
    assert np.allclose(ahead[-1], np.linalg.matrix_power(load.transition([1.5]), 4) @ s)
    R = load.transition([2.0])
    P = kf.P_internal.copy()
    kf.transform(R)
    assert np.allclose(kf.x, R @ load.transition([1.5]) @ s)
    assert np.allclose(kf.P_internal, R @ P @ R.T)
