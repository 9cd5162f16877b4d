"""A beat-template load: each beat adds the same load curve from its onset on, the beats
superposed.

A ventricle's pressure is a linear system's answer to its beats: each beat's ejection
raises it, and in diastole it runs off over a time constant longer than a beat, so a beat's
tail still lies under the next ones (a three-element Windkessel; the synthetic world's
pressure is one, :mod:`core.data.synth.pressure`). So the load is written as ::

    p(t) = c_0 + sum over beats b with t_b <= t of  g(t - t_b),

``g`` a curve in seconds since the beat's onset: hat functions every ``step_s`` over the
first ``span_s`` (the ejection, the notch, the early run-off), then an exponential tail
``exp(-(tau - span_s) / tail_s)``. It differs from a few harmonics of a beat phase (the
latent load of :mod:`core.estimation.quasi_periodic`) where the beats vary: a phase
stretches the whole beat with its RR interval, while here the ejection keeps its duration
and only the diastole ends earlier or later, starting the next beat from wherever the run-off
had got to. The coefficients are linear, so a least-squares fit on a window finds ``g``
(:func:`fit_beat_kernel`).

Where the onsets come from an ECG (its R-peaks, :func:`core.tracking.ecg.r_peaks` and
:func:`core.tracking.ecg.subsample_peak_times`), a tracker knows a beat only once its peak
was seen: ``known_s`` gives that time for each onset; until then the next beat is expected
one RR interval (the last) after the last known one (:func:`beat_kernel_features`).

``benchmarks/load_models.py`` measures what such a load gives the tracker; the tracker does
not use it yet (the README says where it wins and where it loses).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from core.errors import TrackingError

__all__ = ["beat_kernel_features", "fit_beat_kernel", "kernel_knots"]

STEP_S = 0.05
SPAN_S = 0.7
TAIL_S = 0.8
REACH_TAILS = 12.0
"""A beat counts until ``span_s + REACH_TAILS * tail_s`` after its onset (its tail is then
below 1e-5 of its start): a long run costs what a short one does per frame."""


def kernel_knots(step_s: float = STEP_S, span_s: float = SPAN_S) -> np.ndarray:
    """(K,) s: the hat functions' centres, 0 to ``span_s`` every ``step_s``."""
    if not (step_s > 0 and span_s >= step_s):
        raise TrackingError(f"the beat kernel needs 0 < step_s <= span_s, got step_s={step_s}"
                            f", span_s={span_s}")
    return np.arange(0.0, span_s + 1e-9, step_s)


def _curve_columns(tau: np.ndarray, knots: np.ndarray, step_s: float, span_s: float,
                   tail_s: float) -> np.ndarray:
    """(N, K + 1): the hats and the tail at delays ``tau`` (s, >= 0)."""
    hats = np.maximum(0.0, 1.0 - np.abs(tau[:, None] - knots[None, :]) / step_s)
    tail = np.where(tau > span_s, np.exp(-(tau - span_s) / tail_s), 0.0)
    return np.column_stack([hats, tail])


def beat_kernel_features(time_s: ArrayLike, onsets_s: ArrayLike, *,
                         known_s: ArrayLike | None = None, step_s: float = STEP_S,
                         span_s: float = SPAN_S, tail_s: float = TAIL_S) -> np.ndarray:
    """The load's regressors at each time: a constant, then the superposed beat curves.

    Parameters
    ----------
    time_s : (T,) float64, s
    onsets_s : (B,) float64, s, increasing
        The beats' onsets.
    known_s : (B,) float64, s, optional
        When each onset becomes known. Row ``k`` then uses only the onsets known by
        ``time_s[k]``; after the last known one, beats one RR interval apart (the last two
        known onsets') stand in for those not known yet. None: every onset is known (offline).
    step_s, span_s, tail_s : float, s
        The curve's hat spacing and extent, and the tail's time constant.

    Returns
    -------
    (T, K + 2) float64: column 0 the constant 1, columns 1..K the hats, the last the tail.
    """
    t = np.asarray(time_s, np.float64).ravel()
    on = np.asarray(onsets_s, np.float64).ravel()
    if on.size > 1 and np.any(np.diff(on) <= 0):
        raise TrackingError("the beat onsets must increase")
    if not tail_s > 0:
        raise TrackingError(f"the beat kernel's tail_s must be positive, got {tail_s}")
    knots = kernel_knots(step_s, span_s)
    out = np.zeros((t.size, knots.size + 2))
    out[:, 0] = 1.0
    reach = span_s + REACH_TAILS * tail_s
    if known_s is None:
        for o in on:
            m = (t >= o) & (t < o + reach)
            out[m, 1:] += _curve_columns(t[m] - o, knots, step_s, span_s, tail_s)
        return out
    known = np.asarray(known_s, np.float64).ravel()
    if known.shape != on.shape:
        raise TrackingError(f"known_s has {known.size} times for {on.size} onsets")
    for k, tk in enumerate(t):
        beats = on[(known <= tk) & (on > tk - reach - 60.0)]  # (60 s: any RR interval)
        if beats.size >= 2:
            rr = beats[-1] - beats[-2]
            ahead = beats[-1] + rr * np.arange(1, int((tk - beats[-1]) // rr) + 1)
            beats = np.concatenate([beats, ahead])
        beats = beats[(beats <= tk) & (beats > tk - reach)]
        if beats.size:
            out[k, 1:] = _curve_columns(tk - beats, knots, step_s, span_s, tail_s).sum(0)
    return out


def fit_beat_kernel(features: ArrayLike, target: ArrayLike, rows: ArrayLike | None = None
                    ) -> np.ndarray:
    """(K + 2,) the coefficients fitting ``target`` on ``rows`` by least squares.

    Parameters
    ----------
    features : (T, K + 2) float64: :func:`beat_kernel_features`
    target : (T,) or (len(rows),) float64: the load over the rows (a pressure, or the
        pseudo-load the motion gives)
    rows : int or bool index, optional: the frames fitted (default all)

    Raises
    ------
    TrackingError
        Fewer rows than coefficients, or non-finite values.
    """
    F = np.asarray(features, np.float64)
    y = np.asarray(target, np.float64).ravel()
    if rows is not None:
        F = F[rows]
        if y.size != F.shape[0]:
            y = y[rows]
    if F.shape[0] != y.size:
        raise TrackingError(f"{F.shape[0]} feature rows for {y.size} target values")
    if F.shape[0] < F.shape[1]:
        raise TrackingError(f"the beat kernel has {F.shape[1]} coefficients and only "
                            f"{F.shape[0]} frames to fit them on: give a longer window")
    if not (np.all(np.isfinite(F)) and np.all(np.isfinite(y))):
        raise TrackingError("the beat kernel's fit needs finite features and target")
    coef, *_ = np.linalg.lstsq(F, y, rcond=1e-10)
    return coef
