"""The beat-template load (core.tracking.beat_kernel) and the ECG's R-peaks between samples."""

from __future__ import annotations

import numpy as np
import pytest

from core.data.synth.config import PressureConfig
from core.data.synth.pressure import simulate_pressure
from core.data.synth.scenarios import SCENARIOS
from core.data.synth.world import build_world
from core.errors import TrackingError
from core.tracking.beat_kernel import beat_kernel_features, fit_beat_kernel, kernel_knots
from core.tracking.ecg import r_peaks, subsample_peak_times
from tests.benchmark_kit import load_benchmark

FPS = 30.0


def _onsets(rng: np.random.Generator, n: int = 14) -> np.ndarray:
    return np.cumsum(rng.uniform(0.7, 0.95, n)) - 0.5


def test_a_load_in_the_kernels_span_is_recovered_and_forecast() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(300) / FPS
    on = _onsets(rng)
    F = beat_kernel_features(t, on)
    assert F.shape == (t.size, kernel_knots().size + 2)
    truth = rng.normal(size=F.shape[1])
    load = F @ truth
    coef = fit_beat_kernel(F, load, np.arange(120))  # fitted on the first 4 s only
    np.testing.assert_allclose(F @ coef, load, atol=1e-8)  # and right on the later beats
    # the superposition: a beat's tail still lies under the next one
    single = beat_kernel_features(t, on[:1])
    assert np.any((F[:, -1] > single[:, -1] + 1e-3) & (single[:, -1] > 0))


def test_each_row_uses_only_what_is_known_by_then() -> None:
    t = np.arange(240) / FPS
    # beats one RR apart, each known at its onset: what is expected is what comes (offline)
    regular = 0.21 + 0.8 * np.arange(10)  # (off the frames: no tie at a frame time)
    np.testing.assert_allclose(beat_kernel_features(t, regular, known_s=regular),
                               beat_kernel_features(t, regular))
    # a late beat: from one RR after the last known beat on, the expected beat stands in
    on = np.array([0.2, 1.0, 1.8, 2.75, 3.5])
    known = on + 0.1
    late = beat_kernel_features(t, on, known_s=known)
    k = int(np.searchsorted(t, 2.68))  # after the expected 2.6, before 2.75 is known
    np.testing.assert_allclose(late[k], beat_kernel_features(t[k:k + 1], [0.2, 1.0, 1.8, 2.6])[0])
    # (what it expected is not what came: the row differs from the offline one)
    assert not np.allclose(late[k], beat_kernel_features(t, on)[k])
    j = int(np.searchsorted(t, 2.86))  # once known, the onset itself
    np.testing.assert_allclose(late[j], beat_kernel_features(t[j:j + 1], on[:4])[0])
    # before two beats are known, nothing is expected
    assert np.all(late[t < 0.3, 1:] == 0.0)


def test_the_kernel_forecasts_varying_beats_better_than_a_stretched_phase() -> None:
    """On a Windkessel pressure whose beats vary (the synthetic world's), a template in time
    since the onset, fitted on three beats, forecasts the later beats better than harmonics
    of a phase that stretches every beat with its RR interval."""
    phase_features = load_benchmark("load_models").phase_harmonic_features
    for seed in (0, 1):
        trace = simulate_pressure(PressureConfig(), 20.0, np.random.default_rng(seed))
        t = np.arange(0.0, 20.0, 1.0 / FPS)
        p = trace.at(t)
        on = trace.beat_onset_s
        fit, test = (t >= on[on >= 0][0]) & (t < 2.6), t >= 2.6
        errors = []
        for F in (beat_kernel_features(t, on), phase_features(t, on)):
            coef = fit_beat_kernel(F, p, fit)
            errors.append(float(np.sqrt(np.mean((F @ coef - p)[test] ** 2))))
        kernel, phase = errors
        assert kernel < 0.75 * phase, (seed, kernel, phase)


def test_bad_kernel_input_is_refused() -> None:
    t = np.arange(50) / FPS
    with pytest.raises(TrackingError, match="must increase"):
        beat_kernel_features(t, [0.5, 0.2])
    with pytest.raises(TrackingError, match="known_s has 1 times for 2 onsets"):
        beat_kernel_features(t, [0.2, 0.9], known_s=[0.3])
    with pytest.raises(TrackingError, match="step_s <= span_s"):
        kernel_knots(0.0, 0.7)
    with pytest.raises(TrackingError, match="tail_s must be positive"):
        beat_kernel_features(t, [0.2], tail_s=0.0)
    F = beat_kernel_features(t, [0.2, 0.9])
    with pytest.raises(TrackingError, match="only 10 frames to fit them on"):
        fit_beat_kernel(F, np.zeros(50), np.arange(10))
    with pytest.raises(TrackingError, match="finite"):
        fit_beat_kernel(F, np.full(50, np.nan))


def test_r_peaks_between_samples_find_the_beat_onsets() -> None:
    """The synthetic ECG's R-peaks lie on the beats' onsets; a frame-rate sample puts them
    up to half a frame off, the centroid of the three samples around a peak much closer."""
    world = build_world(SCENARIOS["standard"], 0, 360)
    t, ecg = world.time_s, world.signals.ecg_mv
    peaks = r_peaks(t, ecg)
    onsets = world.pressure.beat_onset_s

    def off(times: np.ndarray) -> np.ndarray:
        d = times[:, None] - onsets[None, :]
        return d[np.arange(d.shape[0]), np.argmin(np.abs(d), axis=1)]

    on_sample = off(t[peaks])
    between = off(subsample_peak_times(t, ecg, peaks))
    assert peaks.size >= 12 and np.all(np.abs(between) < 0.5 / FPS)
    assert abs(between.mean()) < 0.006 and between.std() < 0.004
    assert between.std() < 0.6 * on_sample.std()
    # a peak on the first sample keeps its time; no peaks, no times
    assert subsample_peak_times(t, ecg, [0])[0] == t[0]
    assert subsample_peak_times(t, ecg, []).size == 0
