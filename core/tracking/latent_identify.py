"""The latent load identified from measured 3D motion alone: no pressure, no ECG needed.

Input: an initialization window of landmark positions (T frames x L landmarks x 3, mm, NaN
where not measured). Output: a :class:`~core.estimation.quasi_periodic.QuasiPeriodicLoad`
(heartbeat, and respiration where found), a pseudo-load series over the window (kPa) that
stands in for the measured pressure in the parameter identification, and the oscillator
bank's state at the window's end. Steps:

1. **Motion components.** Coordinates measured on fewer than half the frames are left out,
   gaps in the others are interpolated in time, and the centred coordinates are reduced to
   their leading principal components (PCA over the L x 3 coordinates).
2. **Beat period.** :func:`~core.estimation.quasi_periodic.estimate_period` (the variance a
   harmonic fit explains, summed over the components) in the physiological range, on the
   components high-passed over ~0.25 s so that a respiration as large as the heartbeat does
   not hide it. It finds the mean period of beats that vary by +-15 %.
3. **Respiration.** The running mean over exactly one beat period removes every cardiac
   harmonic; respiration is what remains: present where a two-harmonic fit at a period of
   2-12 s explains at least half of that slow part and its size is at least a tenth of the
   heartbeat's (peak to peak), and the window holds two of its periods.
4. **Pseudo-load.** The cardiac motion (the coordinates minus that running mean) has one
   dominant component; its score, refined for the period once more, is the load's shape in
   time. **Scale**: a load of a scalar gain can be traded exactly against the stiffness (only
   ``E / p`` is identifiable, see :mod:`core.model.identification`), so the scale is fixed by
   convention: the pseudo-load rises from 0 kPa (2nd percentile) to a nominal pulse of
   ``pulse_kpa`` = 10 kPa (98th percentile), and E absorbs the gain. The sign: the pulse's
   larger excursion from its mean points upwards (a systolic peak is sharper than the
   diastolic trough). Only the motion the model predicts has to be right.
5. **Harmonic count.** As many as the frame rate allows (up to ``n_harmonics``), more where
   BIC on the window's coordinates finds them: harmonics above the frame-rate limit are
   aliased, but sampled they stay distinct periodic components (the phantom's sharp beat
   has 20 at 16.8 frames a beat); the period is then sharpened with all of them.
6. **Harmonic shape and noise.** Harmonic coefficients by least squares at the found period
   start a :class:`~core.estimation.quasi_periodic.QuasiPeriodicFilter`; its process and
   measurement noise come from the innovation likelihood on the window
   (:func:`~core.estimation.quasi_periodic.tune_filter_noise`); run over the window with the
   rate tracked, it gives the states and rates at the window's end. The window's states
   (what each point's read-out is fitted on) are the filter's, or the harmonic shape
   locked to the fixed period where that predicts the motion better out of sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.ndimage import gaussian_filter1d, uniform_filter1d

from core.errors import IdentificationError
from core.estimation.quasi_periodic import (
    Oscillator,
    QuasiPeriodicFilter,
    QuasiPeriodicLoad,
    choose_harmonic_count,
    distinct_harmonics,
    estimate_period,
    fit_harmonics,
    tune_filter_noise,
)

__all__ = ["LatentLoadConfig", "LatentLoadIdentification", "identify_latent_load",
           "with_pseudo_load"]


@dataclass(frozen=True)
class LatentLoadConfig:
    """Settings of :func:`identify_latent_load`.

    Attributes
    ----------
    min_rate_bpm, max_rate_bpm : float
        The heart-rate range searched, beats per minute.
    n_harmonics : int
        Harmonics of the heartbeat (fewer where the frame rate allows fewer).
    max_harmonics : int
        More harmonics, up to this many, where BIC on the window's motion finds them,
        aliased ones above the frame-rate limit included (up to the harmonics the window
        tells apart, :func:`~core.estimation.quasi_periodic.distinct_harmonics`).
    rate_range : float
        The tracked rate is bounded to ``[1 / (1 + r), 1 + r]`` times the identified one
        (and to the physiological range).
    pulse_kpa : float
        The pseudo-load's nominal pulse, kPa (fixes the load-stiffness scale).
    min_respiration_s, max_respiration_s : float
        The respiration periods searched, s.
    respiration_harmonics : int
    rate_gain : float
        The rate tracker's integral gain per step.
    """

    min_rate_bpm: float = 40.0
    max_rate_bpm: float = 200.0
    n_harmonics: int = 8
    max_harmonics: int = 24
    rate_range: float = 0.35
    pulse_kpa: float = 10.0
    min_respiration_s: float = 2.0
    max_respiration_s: float = 12.0
    respiration_harmonics: int = 2
    rate_gain: float = 0.04


@dataclass(frozen=True, eq=False)
class LatentLoadIdentification:
    """What :func:`identify_latent_load` found.

    Attributes
    ----------
    load : QuasiPeriodicLoad
        The model, noise included (load in kPa; respiration in the respiration signal's mm).
    measurement_var : float
        Variance of the pseudo-load around the model, kPa^2 (for the load's own filter).
    pseudo_load_kpa : (T,) float64, kPa
        The load over the window: the stand-in for a measured pressure.
    respiration_mm : (T,) float64 or None, mm
        The respiration component's score over the window (None without respiration).
    states : (T, n) float64
        The oscillator bank's filtered states over the window (heartbeat on the pseudo-load,
        respiration on ``respiration_mm``); the last row starts tracking.
    rates_hz : (C,) float64
        The tracked rates at the window's end, Hz.
    period_frames : float
        The mean beat period, frames.
    respiration_period_frames : float or None
    cardiac_direction : (F,) float64
        Unit vector over the used coordinates: the dominant cardiac motion.
    coordinates : (F,) int64
        Which of the L x 3 coordinates (flat, landmark-major) were used.
    report : dict
        Figures for the initialization report.
    """

    load: QuasiPeriodicLoad
    measurement_var: float
    pseudo_load_kpa: np.ndarray
    respiration_mm: np.ndarray | None
    states: np.ndarray
    rates_hz: np.ndarray
    period_frames: float
    respiration_period_frames: float | None
    cardiac_direction: np.ndarray
    coordinates: np.ndarray
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def final_states(self) -> np.ndarray:
        return self.states[-1].copy()


def _fill(Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates measured on at least half the frames, gaps interpolated: (T, F), ids."""
    T = Y.shape[0]
    flat = Y.reshape(T, -1)
    ok = np.isfinite(flat)
    keep = np.flatnonzero(ok.sum(axis=0) >= max(4, T // 2))
    if keep.size == 0:
        raise IdentificationError(
            "no landmark coordinate is measured on half the initialization window: the "
            "latent load needs tracked motion; lengthen the window or check the tracks")
    out = np.empty((T, keep.size))
    k = np.arange(T)
    for j, c in enumerate(keep):
        m = ok[:, c]
        out[:, j] = np.interp(k, k[m], flat[m, c])
    return out, keep


def _components(X: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Leading principal component scores (T, n) and directions (n, F) of centred X."""
    Xc = X - X.mean(axis=0)
    U, S, Vt = np.linalg.svd(Xc, full_matrices=False)
    n = min(n, int(np.sum(S > 1e-9 * max(S[0], 1e-300))))
    if n == 0:
        raise IdentificationError("the landmarks do not move over the initialization window")
    return U[:, :n] * S[:n], Vt[:n]


def identify_latent_load(positions_mm: ArrayLike, dt_s: float,
                         config: LatentLoadConfig = LatentLoadConfig()
                         ) -> LatentLoadIdentification:
    """Identify the heartbeat's latent load (and respiration) from measured motion.

    Parameters
    ----------
    positions_mm : (T, L, 3) float64, mm
        The landmarks' measured positions over the initialization window (NaN = missed).
    dt_s : float
        Frame period, s.
    config : LatentLoadConfig

    Returns
    -------
    LatentLoadIdentification

    Raises
    ------
    IdentificationError
        A window too short for two of the slowest beats, no moving landmark, or no
        periodic motion in the heart-rate range.
    """
    Y = np.asarray(positions_mm, np.float64)
    if Y.ndim != 3 or Y.shape[2] != 3:
        raise IdentificationError(f"positions_mm must have shape (T, L, 3), got {Y.shape}")
    if not dt_s > 0:
        raise IdentificationError(f"dt_s must be > 0, got {dt_s}")
    T = Y.shape[0]
    X, coords = _fill(Y)
    scores, _ = _components(X, 3)
    fps = 1.0 / dt_s
    p_min = max(2.5, 60.0 / config.max_rate_bpm * fps)
    p_max = 60.0 / config.min_rate_bpm * fps
    p_max = min(p_max, T / 2.5)
    if p_max <= p_min:
        raise IdentificationError(
            f"the initialization window ({T} frames at {fps:.3g} frames/s) is too short to "
            "see two heartbeats: lengthen it")
    n_h = int(max(1, min(config.n_harmonics, np.floor(p_min / 2.2))))
    # 2. the beat period, on high-passed components
    sig = max(0.5, 0.25 * fps)
    hp = scores - gaussian_filter1d(scores, sig, axis=0, mode="nearest")
    period, _ = estimate_period(hp, p_min, p_max, n_harmonics=min(n_h, 3))
    # 3. respiration: what a running mean over one beat keeps
    w = max(1, int(round(period)))
    low = uniform_filter1d(X, w, axis=0, mode="nearest")
    cardiac = X - low
    resp_period: float | None = None
    resp_signal: np.ndarray | None = None
    r_min, r_max = config.min_respiration_s * fps, min(config.max_respiration_s * fps, T / 2.0)
    card_scores, card_dirs = _components(cardiac, 1)
    card_ptp = float(np.percentile(card_scores[:, 0], 98) - np.percentile(card_scores[:, 0], 2))
    report: dict[str, Any] = {}
    if r_max > max(r_min, 2 * period):
        low_scores, _ = _components(low, 1)
        rp, explained = estimate_period(low_scores, max(r_min, 2 * period), r_max,
                                        n_harmonics=config.respiration_harmonics)
        size = float(np.percentile(low_scores[:, 0], 98) - np.percentile(low_scores[:, 0], 2))
        report["respiration_explained"] = round(explained, 3)
        report["respiration_to_heartbeat"] = round(size / max(card_ptp, 1e-12), 3)
        if explained >= 0.5 and size >= 0.1 * card_ptp:
            resp_period = rp
            resp_signal = low_scores[:, 0] - low_scores[:, 0].mean()
    # 4. the pseudo-load: the dominant cardiac component, refined, scaled, signed
    u = card_scores[:, 0]
    period, explained_c = estimate_period(u, max(p_min, 0.8 * period),
                                          min(p_max, 1.25 * period), n_harmonics=n_h)
    # the harmonic count: as many as the frame rate allows, up to ``n_harmonics``; more where
    # BIC on the window's coordinates says so, up to the harmonics the window tells apart
    # (aliased ones above the frame-rate limit included: the phantom's sharp beat)
    n_h = int(max(1, min(config.n_harmonics, np.floor(period / 2.1))))
    h_lim = distinct_harmonics(period, T, cap=config.max_harmonics)
    if h_lim > n_h:
        # harmonic h's phase drifts h times as fast as the fundamental's: the period found
        # with a few harmonics on one component is sharpened with all of them on every
        # coordinate (on the phantom 16.7882 -> 16.7866 frames: 0.35 rad of the 20th
        # harmonic's phase over 600 frames). BIC on a fixed period counts the harmonics of
        # beats that vary short (one of two at +-15 %), hence only ever more than n_h. A
        # high-pass first (a running mean over one beat, or a Gaussian of a beat's width)
        # distorts the harmonics or the window's ends enough to halve the phantom's count;
        # a breath left in only makes the count smaller.
        sharp, _ = estimate_period(X, 0.995 * period, 1.005 * period, n_harmonics=h_lim)
        n_bic = choose_harmonic_count(X, sharp, h_lim)
        if n_bic > n_h:
            period, n_h = sharp, n_bic
    coef, mean, _ = fit_harmonics(u, period, n_h)
    ph = np.linspace(0.0, 2 * np.pi, 256, endpoint=False)
    h = np.arange(1, n_h + 1)
    beat = (coef[0, :, 0] @ np.cos(np.outer(h, ph)) + coef[0, :, 1] @ np.sin(np.outer(h, ph)))
    sign = 1.0 if beat.max() >= -beat.min() else -1.0
    u = sign * u
    lo_u, hi_u = np.percentile(u, 2), np.percentile(u, 98)
    if not hi_u > lo_u:
        raise IdentificationError("the heartbeat motion is too small to identify a load")
    scale = config.pulse_kpa / (hi_u - lo_u)
    p_kpa = scale * (u - lo_u)
    # 5. the load model, its noise, its states over the window
    f_c = 1.0 / (period * dt_s)
    r = config.rate_range
    card = Oscillator(n_h, f_c, max(f_c / (1 + r), config.min_rate_bpm / 60.0),
                      min(f_c * (1 + r), config.max_rate_bpm / 60.0))
    resp = None
    if resp_period is not None:
        f_r = 1.0 / (resp_period * dt_s)
        resp = Oscillator(config.respiration_harmonics, f_r, f_r / (1 + r), f_r * (1 + r))
    load = QuasiPeriodicLoad(dt_s, card, resp, mean_kpa=float(np.mean(p_kpa)))
    tuned, r_var, states_c, rates_c, states_rule = _cardiac_fit(card, p_kpa, period, dt_s,
                                                                config, cardiac)
    states, rates = states_c, rates_c
    resp_noise = None
    if resp is not None and resp_signal is not None:
        resp_load = QuasiPeriodicLoad(dt_s, resp, None, mean_kpa=0.0)
        coef_r, _, _ = fit_harmonics(resp_signal, resp_period, config.respiration_harmonics)
        sr = resp_load.states_from_coefficients([coef_r[0]], [0.0])
        tuned_r, rr_var, _ = tune_filter_noise(resp_load, resp_signal, states=sr,
                                               gain=config.rate_gain)
        fr = QuasiPeriodicFilter(tuned_r, rr_var, states=sr, gain=config.rate_gain,
                                 cov=np.eye(resp_load.n_states) * np.var(resp_signal))
        states_r, rates_r = _filtered(fr, resp_signal)
        states = np.hstack([states_c, states_r])
        rates = np.concatenate([rates_c, rates_r])
        resp_noise = tuned_r.cardiac.noise
    load = load.with_noise(tuned.cardiac.noise, resp_noise)
    direction = np.zeros(coords.size)
    direction[:] = sign * card_dirs[0]
    report.update({
        "period_frames": round(period, 4),
        "rate_bpm": round(60.0 * f_c, 2),
        "heartbeat_explained": round(explained_c, 3),
        "respiration_period_s": None if resp_period is None else round(resp_period * dt_s, 3),
        "harmonics": n_h,
        "harmonics_limit": h_lim,
        "window_states": states_rule,
        "pulse_kpa": config.pulse_kpa,
        "kpa_per_motion_unit": scale,
        "load_noise_kpa2": tuned.cardiac.noise.tolist(),
        "load_measurement_var_kpa2": r_var,
    })
    return LatentLoadIdentification(load, r_var, p_kpa, resp_signal, states, rates, period,
                                    resp_period, direction, coords, report)


def _cardiac_fit(card: Oscillator, p_kpa: np.ndarray, period: float, dt_s: float,
                 config: LatentLoadConfig, motion: np.ndarray | None = None
                 ) -> tuple[QuasiPeriodicLoad, float, np.ndarray, np.ndarray, str]:
    """The heartbeat's shape, noise, states over the window and final rate, from a load.

    The window's states are what the motion's read-out off the oscillators is fitted on
    (:func:`core.tracking.latent_fit.fit_state_readout`). Two candidates: the load filter's
    own states (each harmonic's phasor estimated from the one-dimensional load, its rate
    tracked), or the load's harmonic shape at the fixed period (every harmonic locked to one
    phase that runs with the window's mean period). A weak harmonic of the load has a noisy
    filtered phasor, and a read-out fitted on it carries that noise into every point it
    moves (on the phantom, 20 harmonics of which the load's 4th-20th are small: 0.068 mm
    one-step error against 0.060 locked); a beat that varies is followed only by the filtered
    states. Of the two, the one on which a least-squares fit explains more of ``motion``
    (T, F; the window's cardiac coordinates), out of sample (:func:`_unexplained`), is
    taken; without ``motion``, the filtered.

    Returns
    -------
    tuned load, its measurement variance, states (T, 2H), final rates, which states
    ("filtered" or "locked")
    """
    coef_p, _, _ = fit_harmonics(p_kpa, period, card.n_harmonics)
    card_only = QuasiPeriodicLoad(dt_s, card, None, mean_kpa=float(np.mean(p_kpa)))
    s0 = card_only.states_from_coefficients([coef_p[0]], [0.0])
    tuned, r_var, _ = tune_filter_noise(card_only, p_kpa, states=s0, gain=config.rate_gain)
    f = QuasiPeriodicFilter(tuned, r_var, states=s0, gain=config.rate_gain,
                            cov=np.eye(card_only.n_states) * np.var(p_kpa))
    states, rates = _filtered(f, p_kpa)
    if motion is None:
        return tuned, r_var, states, rates, "filtered"
    phases = 2.0 * np.pi * np.arange(p_kpa.size) / period
    locked = np.array([card_only.states_from_coefficients([coef_p[0]], [ph]) for ph in phases])
    if _unexplained(motion, locked) < _unexplained(motion, states):
        return tuned, r_var, locked, rates, "locked"
    return tuned, r_var, states, rates, "filtered"


def _unexplained(motion: np.ndarray, states: np.ndarray) -> float:
    """What a least-squares fit of ``motion`` (T, F) on ``states`` (T, n) and a constant
    leaves, out of sample: fitted on either half of the window, the residual sum of squares
    on the other (in sample, the filtered states, which follow the load's noise, would
    always win)."""
    T = states.shape[0]
    D = np.hstack([np.ones((T, 1)), states])
    halves = (slice(0, T // 2), slice(T // 2, T))
    out = 0.0
    for fit, test in (halves, halves[::-1]):
        c, *_ = np.linalg.lstsq(D[fit], motion[fit], rcond=None)
        out += float(np.sum((motion[test] - D[test] @ c) ** 2))
    return out


def with_pseudo_load(ident: LatentLoadIdentification, pseudo_load_kpa: np.ndarray,
                     config: LatentLoadConfig = LatentLoadConfig()
                     ) -> LatentLoadIdentification:
    """The identification redone for the heartbeat with another pseudo-load (e.g. one
    refined through the model, :func:`core.tracking.latent_fit.refine_pseudo_load`): the same
    period and respiration, the shape, noise and states of the new load."""
    from dataclasses import replace

    p = np.asarray(pseudo_load_kpa, np.float64)
    tuned, r_var, states_c, rates_c, _ = _cardiac_fit(ident.load.cardiac, p,
                                                      ident.period_frames, ident.load.dt_s,
                                                      config)
    nc = states_c.shape[1]
    states = np.hstack([states_c, ident.states[:, nc:]])
    rates = np.concatenate([rates_c, ident.rates_hz[1:]])
    load = replace(ident.load.with_noise(tuned.cardiac.noise), mean_kpa=float(np.mean(p)))
    report = dict(ident.report, load_noise_kpa2=tuned.cardiac.noise.tolist(),
                  load_measurement_var_kpa2=r_var, refined_through_model=True)
    return replace(ident, load=load, measurement_var=r_var, pseudo_load_kpa=p,
                   states=states, rates_hz=rates, report=report)


def _filtered(f: QuasiPeriodicFilter, signal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    out = np.empty((signal.size, f.x.size))
    for k in range(signal.size):
        f.predict()
        f.update(signal[k])
        out[k] = f.x
    return out, f.rates.rates_hz.copy()
