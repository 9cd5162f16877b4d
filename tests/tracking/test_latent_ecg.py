"""R-peaks of an ECG, and the beat phase and rate they give."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d

from core.errors import TrackingError
from core.tracking.ecg import ecg_phase, r_peaks


def synthetic_ecg(rng: np.random.Generator, fs_hz: float, duration_s: float, *,
                  rr_s: float = 0.8, jitter: float = 0.15, noise_mv: float = 0.05,
                  wander_mv: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An ECG (P, Q, R, S, T waves) with RR intervals +-jitter from beat to beat, band-limited
    to the sampling rate, with baseline wander (respiration and drift) and white noise.

    Returns the times (N,), the ECG (N,), mV, and the R-peak sample indices.
    """
    f0 = 2000.0
    t0 = np.arange(int(duration_s * f0)) / f0
    beats = [0.3]
    while beats[-1] < duration_s + 1:
        beats.append(beats[-1] + rr_s * (1 + jitter * rng.uniform(-1, 1)))
    x = np.zeros_like(t0)
    for b in beats:
        for c, w, a in ((-0.16, 0.025, 0.15), (-0.025, 0.008, -0.12), (0.0, 0.010, 1.2),
                        (0.025, 0.008, -0.25), (0.25, 0.05, 0.3)):
            x += a * np.exp(-0.5 * ((t0 - b - c) / w) ** 2)
    x = gaussian_filter1d(x, 0.4 * f0 / fs_hz)  # the recorder's anti-alias filter
    t = np.arange(int(duration_s * fs_hz)) / fs_hz
    xs = np.interp(t, t0, x)
    xs += (wander_mv * np.sin(2 * np.pi * 0.25 * t) + 0.2 * np.sin(2 * np.pi * 0.07 * t + 1)
           + noise_mv * rng.standard_normal(t.size))
    true = np.array([int(np.argmin(np.abs(t - b))) for b in beats if b < t[-1] - 0.05])
    return t, xs, true


@pytest.mark.parametrize("fs_hz", [250.0, 30.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_r_peaks_are_found_within_a_sample(fs_hz: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    t, x, true = synthetic_ecg(rng, fs_hz, 30.0)
    found = r_peaks(t, x)
    assert found.size == true.size
    assert np.max(np.abs(found - true)) <= 1


def test_r_peaks_follow_a_changing_rate_and_amplitude() -> None:
    rng = np.random.default_rng(5)
    t1, x1, p1 = synthetic_ecg(rng, 250.0, 15.0, rr_s=1.0)
    t2, x2, p2 = synthetic_ecg(rng, 250.0, 15.0, rr_s=0.5)
    t = np.concatenate([t1, t2 + 15.0])
    x = np.concatenate([x1, 0.6 * x2])  # the amplitude falls as the rate doubles
    true = np.concatenate([p1, p2 + t1.size])
    found = r_peaks(t, x)
    assert found.size == true.size
    assert np.max(np.abs(found - true)) <= 1


def test_missing_samples_are_bridged() -> None:
    rng = np.random.default_rng(3)
    t, x, true = synthetic_ecg(rng, 250.0, 20.0)
    x[1000:1010] = np.nan
    found = r_peaks(t, x)
    assert np.max(np.abs(found - true)) <= 1


def test_a_sparse_ecg_is_refused_with_a_message() -> None:
    with pytest.raises(TrackingError, match="samples per second"):
        r_peaks(np.arange(100) * 0.1, np.zeros(100))


def test_phase_and_rate_from_the_last_rr_interval() -> None:
    peaks = np.array([0.0, 1.0, 1.8])
    t = np.array([0.5, 1.0, 1.5, 2.0, 2.7])
    phase, rate = ecg_phase(t, peaks)
    assert np.isnan(phase[0]) and np.isnan(rate[0])
    assert np.allclose(phase[1:], 2 * np.pi * np.array([0.0, 0.5, 0.2 / 0.8, 0.9 / 0.8]))
    assert np.allclose(rate[1:], [1.0, 1.0, 1.25, 1.25])
