"""The beat phase from an ECG: R-peaks, and the phase and rate they give every frame.

Where ``signals.csv`` has an ``ecg_mv`` column, its R-peaks mark the beats more sharply than
any motion does. The detector (in the manner of Pan and Tompkins):

1. the baseline (wander from respiration and electrode drift) is removed by a running median
   over 0.6 s (wider than a QRS complex, narrower than a beat);
2. a band-limited derivative: the central difference of the signal smoothed over ~10 ms
   (Gaussian), squared and integrated over a 100 ms window: a QRS, the steepest part of an
   ECG, stands out; P and T waves, slower, do not;
3. an adaptive threshold: a quarter of the way from a running estimate of the noise peaks'
   level to one of the signal peaks' (exponential averages, started from the first two
   seconds), so that the detector follows a changing amplitude;
4. a refractory period of 200 ms (no heart beats faster than 300 bpm) between detections,
   and a search back: where no beat came for 1.66 mean RR intervals, the largest candidate
   in the gap above half the threshold is taken (the amplitude fell);
5. the R-peak itself is the sample of the largest baseline-free value within the detected
   QRS window (+-60 ms of the integrated energy's peak), so it lies on a sample of the input.

From the R-peaks, each frame's beat phase is ``2 pi (t - t_last) / RR`` with the last R-peak
before the frame and the last whole RR interval (causal: only what was known at that frame),
and the rate is ``1 / RR``. Frames before the second R-peak have no phase (NaN).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.ndimage import gaussian_filter1d, median_filter, uniform_filter1d

from core.errors import TrackingError
from core.tracking.heartbeats import gap_filled

__all__ = ["ecg_phase", "r_peaks", "subsample_peak_times"]

REFRACTORY_S = 0.2
#: where between the noise and the signal peaks' levels the threshold lies
THRESHOLD = 0.25


def r_peaks(time_s: ArrayLike, ecg_mv: ArrayLike) -> np.ndarray:
    """Sample indices of the R-peaks of an ECG.

    Parameters
    ----------
    time_s : (N,) float64, s
        Sample times, increasing (equally spaced; the median spacing is used).
    ecg_mv : (N,) float64, mV
        The ECG; NaN for a missing sample (interpolated).

    Returns
    -------
    (B,) int64
        Index of each R-peak, increasing.

    Raises
    ------
    TrackingError
        When the signal is too short or too sparsely sampled for a QRS to be seen.
    """
    filled = gap_filled(time_s, ecg_mv, "ecg_mv", min_samples=8)
    if filled is None:
        return np.zeros(0, np.int64)
    t, x, dt = filled
    if not 0 < dt <= 0.05:
        raise TrackingError(f"the ECG is sampled every {dt * 1e3:.0f} ms; R-peaks need at "
                            "least 20 samples per second")
    xb = _baseline_free(x, dt)
    d = np.gradient(gaussian_filter1d(xb, max(0.5, 0.01 / dt)) if dt < 0.01 else xb, t)
    energy = uniform_filter1d(d * d, max(1, int(round(0.1 / dt))), mode="nearest")
    refractory = max(1, int(round(REFRACTORY_S / dt)))
    # local maxima of the energy, at least a refractory period apart (the larger wins)
    from scipy.signal import find_peaks

    cand, _ = find_peaks(energy, distance=refractory)
    if cand.size == 0:
        return np.zeros(0, np.int64)
    start = cand[t[cand] - t[0] < 2.0]
    first = energy[start] if start.size else energy[cand[:2]]
    signal_level = float(np.max(first))
    noise_level = float(np.median(energy))
    half = max(1, int(round(0.06 / dt)))
    peaks: list[int] = []
    seen: list[int] = []  # candidates already judged, for the search back

    def accept(k: int) -> bool:
        lo, hi = max(0, k - half), min(x.size, k + half + 1)
        r = lo + int(np.argmax(np.abs(xb[lo:hi])))
        if peaks and r - peaks[-1] < refractory:
            return False
        peaks.append(r)
        return True

    for k in cand:
        if len(peaks) >= 2:
            rr = float(np.mean(np.diff(peaks[-9:])))
            if k - peaks[-1] > 1.66 * rr:
                # a beat was missed (the amplitude fell): search back with half the threshold
                thr = noise_level + THRESHOLD * (signal_level - noise_level)
                back = [j for j in seen if j - peaks[-1] >= refractory
                        and k - j >= refractory and energy[j] > 0.5 * thr]
                if back:
                    j = max(back, key=lambda i: energy[i])
                    if accept(j):
                        signal_level = 0.75 * signal_level + 0.25 * float(energy[j])
        thr = noise_level + THRESHOLD * (signal_level - noise_level)
        if energy[k] > thr and (not peaks or k - peaks[-1] >= refractory) and accept(k):
            signal_level = 0.875 * signal_level + 0.125 * float(energy[k])
        else:
            noise_level = 0.875 * noise_level + 0.125 * float(energy[k])
        seen.append(int(k))
    return np.unique(np.asarray(peaks, np.int64))


def _baseline_free(x: np.ndarray, dt: float) -> np.ndarray:
    """The ECG less its baseline (a running median over 0.6 s)."""
    return x - median_filter(x, size=max(3, int(round(0.6 / dt)) | 1), mode="nearest")


def subsample_peak_times(time_s: ArrayLike, ecg_mv: ArrayLike, peaks: ArrayLike
                         ) -> np.ndarray:
    """(B,) s: each R-peak's time between samples, from the peak's sample and its two
    neighbours.

    :func:`r_peaks` puts an R-peak on a sample. An ECG sampled once a frame (the recording
    format's, each sample the mean over its frame's interval) is then off by up to half a
    frame (17 ms at 30 fps), which is much on a pressure that rises within 50 ms. The R wave
    spreads over the neighbouring samples by where in the frame it fell: the centroid of the
    three baseline-free samples ``(a, b, c)`` around the peak, ``t_peak + dt (c - a) / (a +
    b + c)`` (bounded to half a sample; on the synthetic ECG about 3 ms early, spread 3 ms,
    against a spread of 7 ms on the sample), finds it. A peak on the first or last sample,
    or whose three samples do not add up to a positive wave, keeps its sample's time.
    """
    filled = gap_filled(time_s, ecg_mv, "ecg_mv", min_samples=8)
    pk = np.asarray(peaks, np.int64).ravel()
    if filled is None or pk.size == 0:
        return np.asarray(time_s, np.float64)[pk] if pk.size else np.zeros(0)
    t, x, dt = filled
    xb = _baseline_free(x, dt)
    out = t[pk].astype(np.float64)
    inner = (pk >= 1) & (pk <= t.size - 2)
    k = pk[inner]
    sign = np.sign(xb[k])
    a, b, c = sign * xb[k - 1], sign * xb[k], sign * xb[k + 1]
    total = a + b + c
    ok = total > 0.5 * b
    shift = np.where(ok, (c - a) / np.where(ok, total, 1.0), 0.0)
    out[inner] += dt * np.clip(shift, -0.5, 0.5)
    return out


def ecg_phase(time_s: ArrayLike, peak_times_s: ArrayLike
              ) -> tuple[np.ndarray, np.ndarray]:
    """Beat phase (rad, 0 at an R-peak) and rate (Hz) of each frame, from R-peak times.

    Parameters
    ----------
    time_s : (T,) float64, s
        The frames' times.
    peak_times_s : (B,) float64, s
        R-peak times, increasing.

    Returns
    -------
    phase_rad : (T,) float64
        ``2 pi (t - t_last) / RR_last`` (not wrapped past 2 pi: a late beat keeps counting);
        NaN before the second R-peak.
    rate_hz : (T,) float64
        ``1 / RR_last``; NaN before the second R-peak.
    """
    t = np.asarray(time_s, np.float64)
    tp = np.asarray(peak_times_s, np.float64)
    phase = np.full(t.shape, np.nan)
    rate = np.full(t.shape, np.nan)
    if tp.size < 2:
        return phase, rate
    i = np.searchsorted(tp, t, side="right") - 1  # last peak at or before each frame
    ok = i >= 1
    rr = tp[i[ok]] - tp[i[ok] - 1]
    phase[ok] = 2.0 * np.pi * (t[ok] - tp[i[ok]]) / rr
    rate[ok] = 1.0 / rr
    return phase, rate
