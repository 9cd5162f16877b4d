"""Heartbeat detection in the pressure signal."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import TrackingError
from core.tracking.heartbeats import beat_onsets, initialization_window


def _pressure(fps: float, bpm: float, seconds: float, rng: np.random.Generator,
              jitter: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A cardiac-like waveform: fast systolic rise, slow decay, a dicrotic notch."""
    t = np.arange(int(seconds * fps)) / fps
    onsets = [0.3]
    while onsets[-1] < seconds:
        onsets.append(onsets[-1] + 60 / bpm * (1 + jitter * rng.standard_normal()))
    p = np.full_like(t, 10.0)
    for o in onsets:
        s = t - o
        rise = np.clip(s / 0.08, 0, 1)
        pulse = rise * np.exp(-np.clip(s - 0.08, 0, None) / 0.35)
        notch = -0.6 * np.exp(-(((s - 0.35) / 0.03) ** 2))
        p += np.where(s >= 0, 5.0 * pulse + notch, 0.0)
    p += rng.normal(scale=0.05, size=t.shape)
    true_onsets = np.array([int(np.ceil(o * fps)) for o in onsets if o * fps < t.size - 1])
    return t, p, true_onsets


@pytest.mark.parametrize(("fps", "bpm"), [(30.0, 72.0), (90.0, 110.0), (30.0, 55.0)])
def test_onsets_found_at_the_upstrokes(fps: float, bpm: float) -> None:
    t, p, truth = _pressure(fps, bpm, 12.0, np.random.default_rng(0))
    found = beat_onsets(t, p)
    assert found.size == truth.size
    assert np.abs(found - truth).max() <= max(2, int(0.04 * fps))


def test_window_spans_whole_beats_and_survives_missing_samples() -> None:
    t, p, truth = _pressure(30.0, 72.0, 10.0, np.random.default_rng(1))
    p[40:44] = np.nan
    a, b = initialization_window(t, p, beats=2)
    assert abs(a - truth[0]) <= 2 and abs(b - truth[2]) <= 2
    a3, b3 = initialization_window(t, p, beats=2, start_frame=b)
    assert a3 >= b


def test_flat_pressure_is_a_clear_error() -> None:
    t = np.arange(300) / 30.0
    with pytest.raises(TrackingError, match="whole heartbeat"):
        initialization_window(t, np.full(300, 12.0))
    with pytest.raises(TrackingError, match="needs 2"):
        initialization_window(t[:40], _pressure(30.0, 60.0, 40 / 30, np.random.default_rng(2))[1])


def test_a_signal_with_gaps_is_filled_in_and_a_sparse_one_is_none() -> None:
    from core.tracking.heartbeats import gap_filled

    t = np.arange(6) / 10.0
    x = np.array([0.0, np.nan, 2.0, 3.0, np.nan, 5.0])
    filled = gap_filled(t, x, "ecg_mv", min_samples=4)
    assert filled is not None
    tt, xx, dt = filled
    np.testing.assert_allclose(xx, np.arange(6.0))
    np.testing.assert_array_equal(tt, t)
    assert dt == pytest.approx(0.1)
    assert gap_filled(t, x, "ecg_mv", min_samples=5) is None
    with pytest.raises(TrackingError, match="time_s and ecg_mv"):
        gap_filled(t, x[:5], "ecg_mv", min_samples=1)
