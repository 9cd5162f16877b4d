"""Heartbeats found in the measured pressure signal.

Initialization observes the heart for a whole number of beats (two by default, as in the
paper's Section 7.2.2). A beat starts at the systolic upstroke: the pressure rises fastest
there. The detector smooths the pressure, takes its time derivative, and keeps the peaks of
the derivative that stand clearly above the rest (a fraction of the largest rise) and are at
least a minimal beat period apart (a heart rate below 220 bpm). It works on any frame rate
and tolerates missing samples (interpolated in time) and sensor noise.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import find_peaks

from core.errors import TrackingError

MAX_HEART_RATE_BPM = 220.0
#: the smallest pulse pressure (kPa) counted as a heartbeat; cardiac pulses are ~5 kPa
MIN_PULSE_KPA = 0.2


def gap_filled(time_s: object, values: object, name: str, *, min_samples: int
               ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """A sampled signal with its missing samples filled in, for finding beats in it.

    Parameters
    ----------
    time_s : (T,) float64, s: sample times, increasing
    values : (T,) float64: the signal, NaN where missing
    name : str: what the signal is called (for the message)
    min_samples : int: fewer measured samples give None

    Returns
    -------
    (t, x, dt) : the times, the signal linearly interpolated over its gaps, and the median
        sampling interval (s); None with fewer than ``min_samples`` measured samples

    Raises
    ------
    TrackingError
        When ``time_s`` and ``values`` are not 1-D of the same length.
    """
    t = np.asarray(time_s, np.float64)
    x = np.asarray(values, np.float64)
    if t.ndim != 1 or t.shape != x.shape:
        raise TrackingError(f"time_s and {name} must be 1-D of the same length, got "
                            f"{t.shape} and {x.shape}")
    ok = np.isfinite(x)
    if ok.sum() < min_samples:
        return None
    return t, np.interp(t, t[ok], x[ok]), float(np.median(np.diff(t)))


def beat_onsets(time_s: np.ndarray, pressure_kpa: np.ndarray, *,
                min_rise_fraction: float = 0.4) -> np.ndarray:
    """Frame indices of systolic upstrokes (the start of each beat).

    Parameters
    ----------
    time_s : (T,) float64, s
        Frame times, increasing.
    pressure_kpa : (T,) float64, kPa
        Measured pressure; NaN for a missing sample.
    min_rise_fraction : float
        A candidate upstroke must rise at least this fraction as fast as the fastest one.

    Returns
    -------
    (B,) int64
        Frame index of each detected upstroke, increasing.
    """
    filled = gap_filled(time_s, pressure_kpa, "pressure_kpa", min_samples=4)
    if filled is None:
        return np.zeros(0, np.int64)
    t, p, dt = filled
    sigma_frames = max(0.5, 0.015 / dt)  # ~15 ms smoothing: keeps the sharp upstroke
    ps = gaussian_filter1d(p, sigma_frames)
    if np.percentile(ps, 99) - np.percentile(ps, 1) < MIN_PULSE_KPA:
        return np.zeros(0, np.int64)  # no pulsation at all
    dp = np.gradient(ps, t)
    min_gap = max(1, int(np.floor(60.0 / MAX_HEART_RATE_BPM / dt)))
    height = min_rise_fraction * float(np.percentile(dp, 99.5))
    peaks, _ = find_peaks(dp, height=height, distance=min_gap)
    # step back from the steepest point to the foot of the upstroke
    onsets = []
    for k in peaks:
        j = k
        while j > 0 and dp[j - 1] > 0.1 * dp[k]:
            j -= 1
        onsets.append(j)
    return np.unique(np.asarray(onsets, np.int64))


def initialization_window(time_s: np.ndarray, pressure_kpa: np.ndarray, *, beats: int = 2,
                          start_frame: int = 0) -> tuple[int, int]:
    """The frames ``[first, stop)`` covering ``beats`` whole heartbeats after ``start_frame``.

    The window runs from the first beat onset after ``start_frame`` to the onset ``beats``
    beats later, so it spans whole periods: the mean position over it is then the mean over
    the cardiac cycle, not biased towards one phase.

    Raises
    ------
    TrackingError
        When the pressure does not show enough beats after ``start_frame``.
    """
    if beats < 1:
        raise ValueError(f"beats must be >= 1, got {beats}")
    onsets = beat_onsets(time_s, pressure_kpa)
    onsets = onsets[onsets > start_frame]
    if onsets.size < beats + 1:
        raise TrackingError(
            f"the pressure signal shows {max(0, onsets.size - 1)} whole heartbeat(s) after "
            f"frame {start_frame}; initialization needs {beats}. Record longer, check the "
            "pressure column of signals.csv, or set the initialization window in frames"
        )
    return int(onsets[0]), int(onsets[beats])


class PressureForecast:
    """The model's input over the next frames as a tracker knows it at frame ``k``.

    The future is not measured yet: the pressure of one heartbeat earlier stands for it (the
    cardiac cycle repeats), with the beat period taken from the recent pressure signal
    (:func:`beat_onsets` over the last ``window_s``; ``fallback_s`` when it shows fewer than
    two beats). Finding the period costs a smoothing and a peak search, so it is found again
    only every ``refresh_s``: the caller keeps the last ``(frame found, period)`` (it belongs
    to the tracking state, which can go back) and hands it in.

    Parameters
    ----------
    time_s : (T,) float64, s
        Frame times.
    pressure_kpa : (T,) float64, kPa
        The measured pressure (gaps filled).
    input_kpa : (T,) float64, kPa
        The model's input of each frame's step (what is forecast).
    dt_s : float
        The frame period, s.
    refresh_s, window_s, fallback_s : float
        See above, s.
    """

    def __init__(self, time_s: np.ndarray, pressure_kpa: np.ndarray, input_kpa: np.ndarray,
                 dt_s: float, *, refresh_s: float = 0.5, window_s: float = 6.0,
                 fallback_s: float = 0.8) -> None:
        self.time_s = time_s
        self.pressure_kpa = pressure_kpa
        self.input_kpa = input_kpa
        self.dt_s = dt_s
        self.refresh_s = refresh_s
        self.window_s = window_s
        self.fallback_s = fallback_s

    def beat_period(self, k: int, cached: tuple[int, int] | None) -> tuple[int, int]:
        """``(frame found, period in frames)`` at frame ``k``: ``cached`` while recent."""
        dt = self.dt_s
        if cached is not None and k - cached[0] < max(1, int(round(self.refresh_s / dt))):
            return cached
        lo = max(0, k - int(round(self.window_s / dt)))
        on = beat_onsets(self.time_s[lo:k + 1], self.pressure_kpa[lo:k + 1])
        if on.size >= 2:
            period = max(1, int(round(np.median(np.diff(on)))))
        else:
            period = max(1, int(round(self.fallback_s / dt)))
        return (k, period)

    def future(self, k: int, horizon: int, period_frames: int) -> np.ndarray:
        """(horizon,) float64, kPa: the input of frames k+1..k+horizon, one beat earlier."""
        idx = np.arange(k + 1, k + horizon + 1) - period_frames
        idx = np.clip(idx, 0, k)
        return self.input_kpa[idx]
