"""The cardiac pressure waveform that drives the synthetic heart.

The pressure comes from a three-element Windkessel (characteristic impedance ``Zc`` in series
with a peripheral resistance ``Rp`` parallel to a compliance ``C``) driven by the ventricular
ejection flow ``Q(t)``::

    p = Zc Q + p_c,        C dp_c/dt = Q - p_c / Rp.

Each beat ejects a skewed pulse of flow (fast onset, early peak) lasting ``Ts = ejection_s *
sqrt(RR)``; valve closure adds a short backflow, which makes the dicrotic notch and its
rebound; in diastole the pressure runs off exponentially with ``tau = Rp C``. RR intervals
vary from beat to beat (an AR(1) fluctuation plus respiratory sinus arrhythmia). The result is
mapped affinely so that the median beat minimum and maximum are the configured diastolic and
systolic pressures. The Windkessel is integrated exactly for piecewise-constant flow on a fine
grid (1 ms) with a warm-up before t = 0, so the first frames are already periodic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from core.data.synth.config import PressureConfig

FINE_DT_S = 1e-3
WARMUP_S = 4.0


@dataclass(frozen=True, eq=False)
class PressureTrace:
    """The true pressure on a fine time grid.

    Attributes
    ----------
    time_s : (N,) float64
        Fine time grid, s; starts ``WARMUP_S`` before the recording's t = 0.
    pressure_kpa : (N,) float64
        True pressure, kPa.
    beat_onset_s : (B,) float64
        Onset (start of ejection) of every beat, s.
    """

    time_s: np.ndarray
    pressure_kpa: np.ndarray
    beat_onset_s: np.ndarray

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """(K,) float64, kPa: the true pressure at times ``t_s`` (s), linearly interpolated."""
        return np.interp(t_s, self.time_s, self.pressure_kpa)


def beat_onsets(cfg: PressureConfig, start_s: float, end_s: float,
                rng: np.random.Generator) -> np.ndarray:
    """Beat onset times covering ``[start_s, end_s]`` with beat-to-beat rate variability.

    Returns
    -------
    (B,) float64, s
    """
    rr_mean = 60.0 / cfg.heart_rate_bpm
    n = int(np.ceil((end_s - start_s) / (rr_mean * 0.7))) + 2
    phi = cfg.rate_correlation
    eps = rng.standard_normal(n) * cfg.rate_variability * np.sqrt(1.0 - phi**2)
    fluct = lfilter([1.0], [1.0, -phi], eps)
    onsets = np.empty(n)
    t = start_s
    resp_phase = rng.uniform(0.0, 2.0 * np.pi)
    for k in range(n):
        onsets[k] = t
        rsa = cfg.sinus_arrhythmia * np.sin(2.0 * np.pi * cfg.sinus_arrhythmia_hz * t
                                            + resp_phase)
        t += rr_mean * max(0.6, 1.0 + fluct[k] + rsa)
    return onsets


def ejection_flow(time_s: np.ndarray, onsets_s: np.ndarray, cfg: PressureConfig) -> np.ndarray:
    """Ventricular outflow ``Q(t)`` (arbitrary unit, peak about 1) for the given beat onsets.

    Parameters
    ----------
    time_s : (N,) float64
        Fine, increasing time grid, s.
    onsets_s : (B,) float64
        Beat onsets, s.
    """
    q = np.zeros_like(time_s)
    rr = np.diff(onsets_s, append=onsets_s[-1] + np.median(np.diff(onsets_s)))
    for t0, rr_k in zip(onsets_s, rr, strict=True):
        ts = cfg.ejection_s * np.sqrt(rr_k)
        lo, hi = np.searchsorted(time_s, [t0, t0 + ts + 0.12])
        tau = time_s[lo:hi] - t0
        x = np.clip(tau / ts, 0.0, 1.0)
        # skewed pulse: x^0.7 (1-x)^1.3 peaks at x = 0.35; normalised to a peak of 1
        pulse = x**0.7 * (1.0 - x) ** 1.3 / (0.35**0.7 * 0.65**1.3)
        back = cfg.backflow * np.exp(-(((tau - ts - 0.012) / 0.016) ** 2))
        q[lo:hi] += pulse - back
    return q


def simulate_pressure(cfg: PressureConfig, duration_s: float,
                      rng: np.random.Generator) -> PressureTrace:
    """The true pressure from ``-WARMUP_S`` to ``duration_s`` on a 1 ms grid."""
    t = np.arange(-WARMUP_S, duration_s + 0.5, FINE_DT_S)
    onsets = beat_onsets(cfg, t[0] - 2.0, t[-1], rng)
    q = ejection_flow(t, onsets, cfg)
    # p_c: exact update for piecewise-constant Q with Rp = 1, C = tau
    a = np.exp(-FINE_DT_S / cfg.windkessel_tau_s)
    p_c = lfilter([1.0 - a], [1.0, -a], q, zi=[np.mean(q) * a])[0]
    p = cfg.characteristic_impedance * q + p_c
    lo, hi = _beat_extremes(t, p, onsets)
    # judge the scale on the beats after the first 1.5 s of the warm-up (settled)
    keep = np.isfinite(lo) & (onsets[:-1] >= t[0] + 1.5)
    if not keep.any():
        keep = np.isfinite(lo)
    lo_med = float(np.median(lo[keep]))
    hi_med = float(np.median(hi[keep]))
    scale = (cfg.systolic_kpa - cfg.diastolic_kpa) / (hi_med - lo_med)
    p_kpa = cfg.diastolic_kpa + (p - lo_med) * scale
    inside = (onsets >= t[0]) & (onsets <= t[-1])
    return PressureTrace(time_s=t, pressure_kpa=p_kpa, beat_onset_s=onsets[inside])


def _beat_extremes(t: np.ndarray, p: np.ndarray,
                   onsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.searchsorted(t, onsets)
    lo = np.full(len(onsets) - 1, np.nan)
    hi = np.full(len(onsets) - 1, np.nan)
    for k in range(len(onsets) - 1):
        a, b = idx[k], idx[k + 1]
        if b - a > 2 and a > 0 and b < len(p):
            lo[k] = p[a:b].min()
            hi[k] = p[a:b].max()
    return lo, hi


def measure_pressure(true_kpa: np.ndarray, cfg: PressureConfig,
                     rng: np.random.Generator) -> np.ndarray:
    """The sensor's reading: ``true_kpa`` (T,) plus white noise; (T,) float64, kPa."""
    return true_kpa + rng.normal(0.0, cfg.sensor_noise_kpa, true_kpa.shape)


#: the waves of one synthetic ECG beat (a lead-II-like shape): name, centre relative to the R
#: peak (s; the T wave's offset scales with sqrt(RR), as the QT interval does), amplitude (mV)
#: and width (standard deviation, s)
ECG_WAVES = (
    ("P", -0.16, 0.15, 0.025),
    ("Q", -0.03, -0.12, 0.010),
    ("R", 0.0, 1.60, 0.012),
    ("S", 0.035, -0.30, 0.012),
    ("T", 0.28, 0.22, 0.045),
)
#: baseline wander at the breathing rate, mV (amplitude)
ECG_WANDER_MV = 0.05
#: white noise of the ECG amplifier, mV (standard deviation)
ECG_NOISE_MV = 0.01


def synthetic_ecg(trace: PressureTrace, time_s: np.ndarray, cfg: PressureConfig,
                  rng: np.random.Generator) -> np.ndarray:
    """A plausible ECG sampled once per frame, its R peaks at the pressure's beat onsets.

    Each beat is a sum of Gaussian waves (:data:`ECG_WAVES`) centred on its onset (the R
    peak), built on the pressure's fine grid. A frame's sample is the mean of the ECG over the
    frame's interval (an acquisition that averages over the frame, so that a narrow R wave is
    not missed at camera frame rates): the R peak of a beat is the largest sample in the frame
    that holds its onset (or, for an onset on a frame boundary, in one of the two frames).
    Baseline wander at the breathing rate and white noise are added.

    Parameters
    ----------
    trace : PressureTrace
        The true pressure, with its beat onsets (s).
    time_s : (T,) float64, s
        Frame times, evenly spaced.
    cfg : PressureConfig
        The waveform's configuration (its breathing rate sets the wander's).
    rng : numpy.random.Generator
        The ECG's own random stream.

    Returns
    -------
    (T,) float64, mV
    """
    t = trace.time_s
    onsets = trace.beat_onset_s
    rr = np.diff(onsets, append=onsets[-1] + np.median(np.diff(onsets)))
    ecg = np.zeros_like(t)
    for t0, rr_k in zip(onsets, rr, strict=True):
        for name, offset, amp, width in ECG_WAVES:
            c = t0 + (offset * np.sqrt(rr_k) if name == "T" else offset)
            lo, hi = np.searchsorted(t, [c - 5 * width, c + 5 * width])
            ecg[lo:hi] += amp * np.exp(-0.5 * ((t[lo:hi] - c) / width) ** 2)
    dt = float(np.median(np.diff(time_s))) if time_s.size > 1 else FINE_DT_S
    area = np.concatenate([[0.0], np.cumsum(ecg) * FINE_DT_S])
    edges = np.concatenate([t, [t[-1] + FINE_DT_S]]) - 0.5 * FINE_DT_S
    frame_mean = (np.interp(time_s + dt / 2, edges, area)
                  - np.interp(time_s - dt / 2, edges, area)) / dt
    phase = rng.uniform(0.0, 2.0 * np.pi)
    wander = ECG_WANDER_MV * np.sin(2.0 * np.pi * cfg.sinus_arrhythmia_hz * time_s + phase)
    return frame_mean + wander + rng.normal(0.0, ECG_NOISE_MV, time_s.shape)
