"""The heartbeat's load from an ECG: a beat template started at each R-peak.

With the latent load and an ECG (``TrackingConfig.ecg_beat == "template"``), the heartbeat's
load is not only a few harmonics of a phase (:mod:`core.estimation.quasi_periodic`): each
R-peak starts one beat template (:mod:`core.tracking.beat_kernel`: a load curve in seconds
since the beat's onset, the beats superposed), and that curve is a known input of the
filter, on the pressure's column beside the load's mean. The oscillators then carry what the
template leaves: the identification is redone on the pseudo-load less the template
(:func:`~core.tracking.latent_identify.with_pseudo_load`).

- **The R-peaks** are :func:`~core.tracking.ecg.r_peaks` on the whole lead, placed between
  samples (:func:`~core.tracking.ecg.subsample_peak_times`). An R-peak is known
  :data:`TEMPLATE_DELAY_FRAMES` after its sample (the next sample shows it was the peak and
  places it): a frame uses only the R-peaks known by its time, and after the last one the
  beats expected one RR interval apart (:func:`~core.tracking.beat_kernel.beat_kernel_features`).
- **The template** is fitted on the window to the pseudo-load the motion gives (the frames
  from the window's first R-peak on: earlier ones hold a beat the ECG did not show), with the
  R-peaks as known then; its mean over the window is taken off, so that the load's mean
  stays the oscillators'.
- **The forecast** over a horizon uses the R-peaks known at the frame it starts from.

On the synthetic ``standard`` scenario (frames 100-179 withheld) this bridged the occlusion
with 0.24, 0.18 and 0.17 mm on seeds 0-2 where the phase alone gave 0.22, 0.51 and 0.33 mm,
fed to the pressure-driven tracker (``benchmarks/load_models.py``, model
``kernel_ecg_motion_causal1``; see the README for the tracker's own figures).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import TrackingError
from core.tracking.beat_kernel import beat_kernel_features, fit_beat_kernel
from core.tracking.ecg import r_peaks, subsample_peak_times
from core.tracking.system import step_inputs

__all__ = ["TEMPLATE_DELAY_FRAMES", "EcgTemplate", "ecg_peaks", "fit_ecg_template"]

TEMPLATE_DELAY_FRAMES = 1
"""An R-peak is known this many frames after its sample."""
MIN_WINDOW_PEAKS = 2
"""The fewest R-peaks the window holds for a template to be fitted."""


def ecg_peaks(time_s: np.ndarray, ecg_mv: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray] | None:
    """``(peak_s, known_s)``: the R-peaks between samples and when each is known (its
    sample's time plus :data:`TEMPLATE_DELAY_FRAMES` frames); None with fewer than two."""
    t = np.asarray(time_s, np.float64)
    try:
        idx = r_peaks(t, ecg_mv)
    except TrackingError:
        return None
    if idx.size < 2:
        return None
    dt = float(np.median(np.diff(t)))
    peak_s = subsample_peak_times(t, ecg_mv, idx)
    if np.any(np.diff(peak_s) <= 0):  # two peaks moved past each other: keep the samples'
        peak_s = t[idx]
    return peak_s, t[idx] + TEMPLATE_DELAY_FRAMES * dt


@dataclass(frozen=True, eq=False)
class EcgTemplate:
    """A beat template fitted on the window, and the R-peaks it starts at.

    Attributes
    ----------
    peak_s : (B,) float64, s: the R-peaks (between samples)
    known_s : (B,) float64, s: when each is known
    coef : (K + 2,) float64: :func:`~core.tracking.beat_kernel.fit_beat_kernel`'s
    offset_kpa : float: the fitted curve's mean over the window (taken off)
    window_rms_kpa : float: the pseudo-load's RMS difference from the template over the
        fitted frames, kPa
    """

    peak_s: np.ndarray
    known_s: np.ndarray
    coef: np.ndarray
    offset_kpa: float
    window_rms_kpa: float

    def values(self, time_s: np.ndarray, known_by_s: float | None = None) -> np.ndarray:
        """(N,) kPa: the template at ``time_s``, each time with the R-peaks known by then
        (or, with ``known_by_s``, by that time: a forecast)."""
        t = np.asarray(time_s, np.float64).ravel()
        known = self.known_s
        if known_by_s is not None:
            known = np.where(self.known_s <= known_by_s, -np.inf, np.inf)
        F = beat_kernel_features(t, self.peak_s, known_s=known)
        return np.asarray(F @ self.coef) - self.offset_kpa

    def step_series(self, time_s: np.ndarray, hold: str) -> np.ndarray:
        """(T,) kPa: each frame's step input of the template (as
        :func:`~core.tracking.system.step_inputs` holds a pressure), causal."""
        return step_inputs(self.values(time_s), hold)

    def ahead(self, time_s: np.ndarray, k: int, horizon: int, hold: str) -> np.ndarray:
        """(H,) kPa: the step inputs of frames ``k+1 .. k+H`` as forecast at frame ``k``
        (the R-peaks known by then); times past the last frame continue its spacing."""
        t = np.asarray(time_s, np.float64)
        dt = float(t[1] - t[0]) if t.size > 1 else 1.0
        times = t[k] + dt * np.arange(0, horizon + 1)
        inside = k + np.arange(0, horizon + 1) < t.size
        times[inside] = t[k:k + horizon + 1][: int(inside.sum())]
        v = self.values(times, known_by_s=float(t[k]))
        return v[1:] if hold == "end" else 0.5 * (v[:-1] + v[1:])


def fit_ecg_template(time_s: np.ndarray, ecg_mv: np.ndarray | None, window: tuple[int, int],
                     pseudo_load_kpa: np.ndarray) -> EcgTemplate | None:
    """The template fitted to the window's pseudo-load; None without an ECG, or with fewer
    than :data:`MIN_WINDOW_PEAKS` R-peaks in the window, or too few frames after the
    first."""
    if ecg_mv is None:
        return None
    t = np.asarray(time_s, np.float64)
    found = ecg_peaks(t, np.asarray(ecg_mv, np.float64))
    if found is None:
        return None
    peak_s, known_s = found
    a, b = window
    tw = t[a:b]
    inside = (peak_s >= tw[0]) & (peak_s < tw[-1])
    if inside.sum() < MIN_WINDOW_PEAKS:
        return None
    F = beat_kernel_features(tw, peak_s, known_s=known_s)
    rows = tw >= peak_s[inside][0]
    q = np.asarray(pseudo_load_kpa, np.float64)
    try:
        coef = fit_beat_kernel(F, q, rows)
    except TrackingError:
        return None
    fitted = F @ coef
    rms = float(np.sqrt(np.mean((fitted - q)[rows] ** 2)))
    return EcgTemplate(peak_s, known_s, coef, float(np.mean(fitted)), rms)
