"""Prediction and bridging on real 3D point tracks: the baselines, on fixed protocols, JSON out.

By default on the bundled beating-heart phantom (``sample_data/phantom/tracks.csv``, 4 points x
750 frames, frame rate not stated: 25 fps assumed, which only the harmonic fit's search band
uses). Every predictor is identified on the training frames only (0-599 on the phantom) and
then runs online through the rest, frame by frame, seeing only what the protocol lets it
see. The protocols, with B the end of the training window (600 on the phantom):

``onestep``   one-step prediction of every point, frames B .. T-1 (600-749);
``tenstep``   K-step prediction (K = 10, made at frame k-K from frames <= k-K), frames
              B+K .. T-1 (610-749);
``bridge``    every point withheld on frames B+50 .. B+129 (650-729): error of the estimate
              there;
``poi_aps``   the point of interest (point 3 on the phantom) withheld on frames B .. B+99
              (600-699), the other points measured: error of its estimate there.

The baselines (each fitted on the training frames only, none tuned on test frames):

``hold``      the last measurement, held;
``ar``        an AR model per coordinate (order 9, the paper's ARX order, with an intercept,
              least squares on the training frames), recursive: fed with its own predictions
              where nothing is measured;
``ar_bic``    the same with the order chosen by BIC on the training frames (1 .. 40);
``harmonic``  an open-loop cardiac harmonic fit per coordinate: the period found on the
              training frames (largest variance explained by 3 harmonics, in 30-240 beats per
              minute; the shortest period that explains as much, so that no subharmonic wins),
              refined by least squares; the harmonic count by BIC up to the frame-rate limit;
              the phase runs on with that fixed period from the training frames' clock,
              never re-anchored to a test measurement;
``harmonic_aliased`` the same with harmonics above the frame-rate limit too (sampled, they
              are distinct periodic components folded below it), the count by BIC up to
              what the training frames tell apart, the period sharpened with them;
``map``       for the point of interest, an affine map from the other points' positions at
              the same frame (least squares on the training frames); it only estimates a
              withheld point whose neighbours are measured (``poi_aps``).

Errors against the file's measurements, per point and for the point of interest: the mean
and RMS of the 3D Euclidean error (mm) and the mean squared error per coordinate (mm^2, the
phantom source's metric; the mean of the x, y, z MSEs, each also given).

``tracker``   the physics-based tracker (:class:`TrackerPredictor`): the latent load (a
              heartbeat whose rate is tracked) and the patch model of the points, identified
              on the training frames, run through the same loop as a recording's.

``--synthetic NAME[:SEED]`` runs the same on point tracks of a synthetic scenario instead
(:func:`synthetic_tracks`: its true marker motion, beats that vary by 3.5 % (15 % in
``irregular``) and, in ``breathing`` and ``irregular``, respiration, with white measurement
noise): the nearest thing here to the in-vivo motion the phantom's regular beat is not.

Adding a predictor: a class with ``name``, ``fit`` and ``start`` (see
:class:`Predictor` and :class:`OnlineRun`), registered in :data:`PREDICTORS`.

Usage::

    .venv/bin/python benchmarks/real_tracks.py [--tracks PATH | --synthetic NAME[:SEED]]
        [--fps F] [--train A:B]
        [--poi ID] [--horizon K] [--bridge A:B] [--poi-frames A:B]
        [--predictors hold,ar,ar_bic,harmonic,harmonic_aliased,map,tracker]
        [--out results.json] [--markdown]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.blas import single_threaded_blas  # noqa: E402

single_threaded_blas()

from core.data.tracks import PointTracks, load_tracks  # noqa: E402
from core.errors import HeartTrackerError, IdentificationError, RecordingError  # noqa: E402
from core.estimation.arx import ArxConfig, ArxModel, fit_arx  # noqa: E402

DEFAULT_TRACKS = Path(__file__).resolve().parents[1] / "sample_data" / "phantom" / "tracks.csv"
PHANTOM_FPS = 25.0
"""The frame rate assumed for the phantom, whose source states none."""

FloatArray = np.ndarray


# ---------------------------------------------------------------------------- the interface


class OnlineRun(Protocol):
    """One pass of a fitted predictor through the frames, in order, from the first frame.

    Per frame k the harness calls :meth:`predict` (before frame k's measurements exist),
    then :meth:`update` with what is measured of frame k, then, where a protocol needs it,
    :meth:`ahead`.
    """

    def predict(self, k: int) -> FloatArray:
        """(M, 3) mm: the one-step prediction of frame k from frames < k (NaN = none)."""
        ...

    def update(self, k: int, measured: FloatArray) -> FloatArray:
        """Take frame k's measurements (M, 3) mm, NaN where withheld or not measured; return
        the estimate (M, 3) mm of frame k (NaN = none)."""
        ...

    def ahead(self, k: int, horizon: int) -> FloatArray:
        """(horizon, M, 3) mm: predictions of frames k+1 .. k+horizon from frames <= k."""
        ...


class Predictor(Protocol):
    """A prediction method: identified once, on the training frames, then run online."""

    name: str

    def fit(self, train: PointTracks) -> dict[str, Any]:
        """Identify from the training frames only (``train.positions`` (N, M, 3) mm, NaN =
        not measured, with their times, frame rate and point ids); return what was
        identified, for the report (JSON-able)."""
        ...

    def start(self, first_frame: int, time_s: FloatArray) -> OnlineRun:
        """A fresh run from ``first_frame``; ``time_s`` (T,) are every frame's times (the
        clock, known ahead; no measurement)."""
        ...


# ---------------------------------------------------------------------------- hold


class HoldPredictor:
    """The last measurement of each point, held (one step, k steps and through a gap)."""

    name = "hold"

    def fit(self, train: PointTracks) -> dict[str, Any]:
        self._m = train.point_count
        return {}

    def start(self, first_frame: int, time_s: FloatArray) -> OnlineRun:
        return _HoldRun(np.full((self._m, 3), np.nan))


@dataclass
class _HoldRun:
    last: FloatArray

    def predict(self, k: int) -> FloatArray:
        return self.last.copy()

    def update(self, k: int, measured: FloatArray) -> FloatArray:
        ok = np.all(np.isfinite(measured), axis=1)
        self.last[ok] = measured[ok]
        return self.last.copy()

    def ahead(self, k: int, horizon: int) -> FloatArray:
        return np.broadcast_to(self.last, (horizon, *self.last.shape)).copy()


# ---------------------------------------------------------------------------- AR


class ArPredictor:
    """An AR model per coordinate (x, y, z of each point separately), recursive.

    ``y_k = sum_i a_i y_{k-i} + c``, least squares on the training frames (through
    :func:`core.estimation.arx.fit_arx` with no input). Online, the history holds the
    measurement where there is one and the model's own prediction where there is none; the
    estimate of a withheld frame is that prediction.
    """

    def __init__(self, order: int | Literal["bic"] = 9, *, name: str = "ar") -> None:
        self.order = order
        self.name = name

    def fit(self, train: PointTracks) -> dict[str, Any]:
        N, M, _ = train.positions.shape
        y = np.asarray(train.positions).reshape(N, 3 * M)
        order = choose_ar_order(y) if self.order == "bic" else int(self.order)
        self.model: ArxModel = fit_arx(y, np.zeros((N, 1)), ArxConfig(order=order, input_order=0))
        self._m = M
        return {"order": order, "order_rule": "BIC" if self.order == "bic" else "given",
                "intercept": True, "rank_min": int(self.model.rank.min()),
                "parameters": order + 1}

    def start(self, first_frame: int, time_s: FloatArray) -> OnlineRun:
        return _ArRun(self.model, self._m, first_frame, time_s.size)


AR_MAX_ORDER = 40
"""Highest order :func:`choose_ar_order` tries (and at most a tenth of the training frames)."""


def choose_ar_order(y: FloatArray) -> int:
    """The AR order, 1 .. :data:`AR_MAX_ORDER`, by BIC on the one-step residuals.

    One order for every column of ``y`` (N, d) (NaN = missing); each order's residuals are
    counted on the same frames (those after the largest order tried).
    """
    N = y.shape[0]
    p_max = max(1, min(AR_MAX_ORDER, N // 10))
    zeros = np.zeros((N, 1))
    bic = []
    for p in range(1, p_max + 1):
        model = fit_arx(y, zeros, ArxConfig(order=p, input_order=0))
        r = (y - model.predict_one_step(y, zeros))[p_max:]
        ok = np.isfinite(r)
        n = ok.sum(axis=0)
        rss = np.maximum(np.sum(np.where(ok, r, 0.0) ** 2, axis=0), 1e-300)
        bic.append(float(np.sum(n * np.log(rss / n) + (p + 1) * np.log(n))))
    return int(np.argmin(bic)) + 1


class _ArRun:
    def __init__(self, model: ArxModel, m: int, first: int, T: int) -> None:
        self.model, self.m, self.first = model, m, first
        self.hist = np.full((T, 3 * m), np.nan)  # measured, else own prediction
        self.zeros = np.zeros((T + 64, 1))

    def _predict_flat(self, k: int) -> FloatArray:
        lag = self.model.lag
        past = self.hist[k - lag : k]
        if k - lag < self.first or not np.all(np.isfinite(past)):
            return np.full(3 * self.m, np.nan)
        return self.model.predict_at(self.hist, self.zeros, k)

    def predict(self, k: int) -> FloatArray:
        return self._predict_flat(k).reshape(self.m, 3)

    def update(self, k: int, measured: FloatArray) -> FloatArray:
        flat = measured.reshape(-1).copy()
        pred = self._predict_flat(k)
        missing = ~np.isfinite(flat)
        flat[missing] = pred[missing]
        if k > self.first:  # no model yet (too little history): hold the last value
            still = ~np.isfinite(flat)
            flat[still] = self.hist[k - 1, still]
        self.hist[k] = flat
        return flat.reshape(self.m, 3)

    def ahead(self, k: int, horizon: int) -> FloatArray:
        lag = self.model.lag
        past = self.hist[k + 1 - lag : k + 1]
        if k + 1 - lag < self.first or not np.all(np.isfinite(past)):
            return np.full((horizon, self.m, 3), np.nan)
        out = self.model.predict_ahead(past, np.zeros((lag, 1)), np.zeros((horizon, 1)))
        return out.reshape(horizon, self.m, 3)


# ---------------------------------------------------------------------------- harmonic


BEAT_BAND_BPM = (30.0, 240.0)
"""Heart rates searched for the period, beats per minute."""
SEARCH_HARMONICS = 3
"""Harmonics that score a candidate period."""
MAX_HARMONICS = 10
NYQUIST_MARGIN = 0.95
"""Highest harmonic kept below this share of the Nyquist frequency."""
PERIOD_TIE = 1e-3
"""A shorter period whose explained variance is within this share of the best one wins."""
PERIOD_CANDIDATES = 5
"""Local optima of the period search that are refined."""


def harmonic_design(t_s: FloatArray, period_s: float, harmonics: int) -> FloatArray:
    """(N, 1 + 2 H): a constant, then cos and sin of h 2 pi t / period for h = 1..H."""
    w = 2.0 * np.pi * t_s[:, None] * np.arange(1, harmonics + 1)[None, :] / period_s
    X = np.empty((t_s.size, 1 + 2 * harmonics))
    X[:, 0] = 1.0
    X[:, 1::2] = np.cos(w)
    X[:, 2::2] = np.sin(w)
    return X


def _rss(t_s: FloatArray, y: FloatArray, ok: FloatArray, period_s: float,
         harmonics: int) -> FloatArray:
    """Residual sum of squares per column of a harmonic least-squares fit; (d,)."""
    X = harmonic_design(t_s, period_s, harmonics)
    out = np.empty(y.shape[1])
    for j in range(y.shape[1]):
        r = ok[:, j]
        theta, *_ = np.linalg.lstsq(X[r], y[r, j], rcond=None)
        out[j] = np.sum((y[r, j] - X[r] @ theta) ** 2)
    return out


def _max_harmonics(period_s: float, fps: float) -> int:
    return int(min(MAX_HARMONICS, math.floor(NYQUIST_MARGIN * 0.5 * fps * period_s)))


def find_period(t_s: FloatArray, y: FloatArray, fps: float) -> float:
    """The heartbeat period (s) of ``y`` (N, d) sampled at ``t_s`` (N,) s, NaN = missing.

    The candidate periods span :data:`BEAT_BAND_BPM` (and at most a third of the data's
    duration, at least 2.5 frames); each is scored by the variance that
    :data:`SEARCH_HARMONICS` harmonics of it explain in all columns together, on a grid 4x
    finer in frequency than the record resolves. The best :data:`PERIOD_CANDIDATES` local
    maxima are refined by a bounded least-squares search; of these, the shortest period whose
    score is within :data:`PERIOD_TIE` of the best wins (twice the period explains as much
    when the higher harmonics are weak, and must not win).
    """
    ok = np.isfinite(y)
    yc = np.where(ok, y - np.nanmean(y, axis=0), 0.0)
    total = float(np.sum(yc**2))
    if total <= 0.0:
        raise IdentificationError("the training frames do not move; no period to find")
    duration = float(t_s[-1] - t_s[0])
    lo = max(60.0 / BEAT_BAND_BPM[1], 2.5 / fps)
    hi = min(60.0 / BEAT_BAND_BPM[0], duration / 3.0)
    if hi <= lo:
        raise IdentificationError(f"{duration:.3g} s of training frames are too short to find "
                                  "a heartbeat period; train on at least three beats")
    periods = 1.0 / np.arange(1.0 / hi, 1.0 / lo, 0.25 / duration)[::-1]  # ascending

    def rss(p: float) -> float:
        h = max(1, min(SEARCH_HARMONICS, _max_harmonics(p, fps)))
        return float(np.sum(_rss(t_s, y, ok, p, h)))

    grid = np.array([rss(p) for p in periods])
    padded = np.concatenate([[np.inf], grid, [np.inf]])
    minima = np.flatnonzero((padded[1:-1] <= padded[:-2]) & (padded[1:-1] <= padded[2:]))
    minima = minima[np.argsort(grid[minima])][:PERIOD_CANDIDATES]
    refined = [_refine_period(rss, periods, int(i)) for i in minima]
    best = max(1.0 - f / total for _, f in refined)
    good = [p for p, f in refined if 1.0 - f / total >= best - PERIOD_TIE * max(best, 1e-12)]
    return float(min(good))


def _refine_period(rss: Callable[[float], float], periods: FloatArray,
                   i: int) -> tuple[float, float]:
    """Least-squares period (s) near the grid point ``periods[i]`` and its residual."""
    from scipy.optimize import minimize_scalar

    a, b = periods[max(i - 1, 0)], periods[min(i + 1, periods.size - 1)]
    res = minimize_scalar(rss, bounds=(a, b), method="bounded",
                          options={"xatol": 1e-10 * periods[i]})
    p, f = float(res.x), float(res.fun)
    if f > rss(periods[i]):
        p, f = float(periods[i]), rss(periods[i])
    # Brent stops near 1e-8 relative; the residual is quadratic about its minimum, so one
    # parabola through three close points polishes the period (kept only if it helps)
    step = 1e-6 * p
    lo_f, hi_f = rss(p - step), rss(p + step)
    curv = hi_f - 2.0 * f + lo_f
    if curv > 0:
        polished = p - 0.5 * step * (hi_f - lo_f) / curv
        if abs(polished - p) < step and (fp := rss(polished)) < f:
            p, f = polished, fp
    return p, f


ALIASED_MAX_HARMONICS = 48
"""The most harmonics of the aliased harmonic fit (BIC chooses fewer on the phantom: 20)."""


def choose_harmonics(t_s: FloatArray, y: FloatArray, period_s: float, fps: float,
                     h_max: int | None = None) -> int:
    """The harmonic count, 1 .. ``h_max`` (default the frame-rate limit), by BIC summed over
    the columns."""
    ok = np.isfinite(y)
    n = ok.sum(axis=0)
    h_max = max(1, _max_harmonics(period_s, fps) if h_max is None else int(h_max))
    bic = []
    for h in range(1, h_max + 1):
        rss = np.maximum(_rss(t_s, y, ok, period_s, h), 1e-300)
        bic.append(float(np.sum(n * np.log(rss / n) + (1 + 2 * h) * np.log(n))))
    return int(np.argmin(bic)) + 1


class HarmonicPredictor:
    """An open-loop harmonic fit per coordinate: ``c + sum_h a_h cos + b_h sin (2 pi h t/P)``.

    P from :func:`find_period`, H from :func:`choose_harmonics`, both on the training frames;
    coefficients by least squares on them. A prediction or estimate of frame k is the fit at
    its time ``t_k``: the phase continues with the training period, and test measurements
    are never used.

    ``aliased``: H by BIC up to the harmonics the training frames tell apart once sampled
    (:func:`core.estimation.quasi_periodic.distinct_harmonics`, at most
    :data:`ALIASED_MAX_HARMONICS`), above the frame-rate limit too: sampled, harmonic h of
    a sharp beat is a distinct periodic component at ``h / P`` cycles a frame folded below
    the limit. The period is then sharpened with the H harmonics (harmonic h's phase drifts
    h times as fast as the fundamental's) and H chosen again.
    """

    def __init__(self, harmonics: int | None = None, *, aliased: bool = False) -> None:
        self.harmonics = harmonics
        self.aliased = bool(aliased)
        self.name = "harmonic_aliased" if aliased else "harmonic"

    def fit(self, train: PointTracks) -> dict[str, Any]:
        from core.estimation.quasi_periodic import distinct_harmonics

        N, M, _ = train.positions.shape
        y = np.asarray(train.positions).reshape(N, 3 * M)
        time_s, fps = np.asarray(train.time_s), train.fps
        self.period_s = find_period(time_s, y, fps)
        if self.aliased and not self.harmonics:
            ok = np.isfinite(y)
            for _ in range(2):
                lim = distinct_harmonics(self.period_s * fps, N, cap=ALIASED_MAX_HARMONICS)
                self.h = choose_harmonics(time_s, y, self.period_s, fps, lim)
                h = self.h

                def rss(p: float, h: int = h) -> float:
                    return float(np.sum(_rss(time_s, y, ok, p, h)))

                # many harmonics make the residual's minima narrow: a grid (0.02 % steps over
                # +-0.5 %), then the refinement between the best point's neighbours
                grid = self.period_s * (1.0 + np.linspace(-0.005, 0.005, 51))
                i = int(np.argmin([rss(p) for p in grid]))
                self.period_s, _ = _refine_period(rss, grid, i)
        else:
            self.h = self.harmonics or choose_harmonics(time_s, y, self.period_s, fps)
        X = harmonic_design(time_s, self.period_s, self.h)
        ok = np.isfinite(y)
        self.theta = np.empty((X.shape[1], y.shape[1]))
        for j in range(y.shape[1]):
            self.theta[:, j], *_ = np.linalg.lstsq(X[ok[:, j]], y[ok[:, j], j], rcond=None)
        self._m, self._fps = M, fps
        return {"period_s": self.period_s, "period_frames": self.period_s * fps,
                "rate_bpm": 60.0 / self.period_s, "harmonics": self.h,
                "harmonics_rule": ("given" if self.harmonics else
                                   "BIC, aliased too" if self.aliased else "BIC")}

    def value(self, t_s: FloatArray) -> FloatArray:
        """(n, M, 3) mm: the fit at times ``t_s`` (n,) s."""
        X = harmonic_design(np.atleast_1d(t_s), self.period_s, self.h)
        return (X @ self.theta).reshape(-1, self._m, 3)

    def start(self, first_frame: int, time_s: FloatArray) -> OnlineRun:
        return _HarmonicRun(self, time_s)


@dataclass
class _HarmonicRun:
    fit: HarmonicPredictor
    time_s: FloatArray

    def _t(self, ks: FloatArray) -> FloatArray:
        ks = np.asarray(ks)
        T, dt = self.time_s.size, 1.0 / self.fit._fps
        return np.where(ks < T, self.time_s[np.minimum(ks, T - 1)],
                        self.time_s[-1] + (ks - T + 1) * dt)

    def predict(self, k: int) -> FloatArray:
        return self.fit.value(self._t(np.array([k])))[0]

    def update(self, k: int, measured: FloatArray) -> FloatArray:
        ok = np.all(np.isfinite(measured), axis=1)
        return np.where(ok[:, None], measured, self.predict(k))

    def ahead(self, k: int, horizon: int) -> FloatArray:
        return self.fit.value(self._t(np.arange(k + 1, k + 1 + horizon)))


# ---------------------------------------------------------------------------- same-time map


class MapPredictor:
    """An affine map from the other points at the same frame to the point of interest.

    ``p_poi = A [p_j, j != poi] + b``, least squares on the training frames where every
    point is measured. It estimates the point of interest on a frame where it is withheld and
    all others are measured; it predicts nothing (NaN), so it takes part only in ``poi_aps``.
    """

    name = "map"

    def __init__(self, poi_column: int) -> None:
        self.poi = poi_column

    def fit(self, train: PointTracks) -> dict[str, Any]:
        M = train.point_count
        pos = np.asarray(train.positions)
        others = [m for m in range(M) if m != self.poi]
        full = np.all(np.isfinite(pos), axis=(1, 2))
        if full.sum() < 3 * len(others) + 1:
            raise IdentificationError(f"{int(full.sum())} training frames with every point "
                                      "measured; too few for the same-time map")
        X = np.concatenate([pos[full][:, others].reshape(-1, 3 * len(others)),
                            np.ones((int(full.sum()), 1))], axis=1)
        self.coef, _, rank, _ = np.linalg.lstsq(X, pos[full, self.poi], rcond=None)
        self._others, self._m = others, M
        return {"inputs": 3 * len(others) + 1, "rank": int(rank), "frames": int(full.sum())}

    def start(self, first_frame: int, time_s: FloatArray) -> OnlineRun:
        return _MapRun(self)


@dataclass
class _MapRun:
    fit: MapPredictor

    def predict(self, k: int) -> FloatArray:
        return np.full((self.fit._m, 3), np.nan)

    def update(self, k: int, measured: FloatArray) -> FloatArray:
        est = measured.copy()
        others = measured[self.fit._others]
        if np.all(np.isnan(est[self.fit.poi])) and np.all(np.isfinite(others)):
            est[self.fit.poi] = np.append(others.reshape(-1), 1.0) @ self.fit.coef
        return est

    def ahead(self, k: int, horizon: int) -> FloatArray:
        return np.full((horizon, self.fit._m, 3), np.nan)


# ---------------------------------------------------------------------------- protocols


Kind = Literal["onestep", "ahead", "estimate"]


@dataclass(frozen=True)
class BenchProtocol:
    """One protocol: which frames are scored, on what, and what is withheld.

    Attributes
    ----------
    name : str
    kind : {"onestep", "ahead", "estimate"}
        Scored output: the one-step prediction of a frame, its ``horizon``-step prediction
        (made at frame k - horizon), or the estimate after the frame's update.
    frames : (int, int)
        Scored frames ``start <= k < stop``.
    withheld : tuple of int
        Point columns withheld on the scored frames (none: all measured).
    horizon : int
        Steps ahead for ``kind == "ahead"``.
    """

    name: str
    kind: Kind
    frames: tuple[int, int]
    withheld: tuple[int, ...] = ()
    horizon: int = 0

    def scored(self, point_count: int) -> tuple[int, ...]:
        """Columns scored: the withheld ones, or every point when nothing is withheld."""
        return self.withheld or tuple(range(point_count))


def phantom_protocols(train_stop: int, frame_count: int, point_count: int, poi_column: int, *,
                      horizon: int = 10,
                      bridge: tuple[int, int] | None = None,
                      poi_frames: tuple[int, int] | None = None) -> list[BenchProtocol]:
    """The four protocols, placed after the training window ``[.., train_stop)``."""
    B, T = train_stop, frame_count
    bridge = bridge or (B + 50, min(B + 130, T))
    poi_frames = poi_frames or (B, min(B + 100, T))
    protos = [BenchProtocol("onestep", "onestep", (B, T)),
              BenchProtocol("tenstep" if horizon == 10 else f"{horizon}step", "ahead",
                            (B + horizon, T), horizon=horizon),
              BenchProtocol("bridge", "estimate", bridge, withheld=tuple(range(point_count))),
              BenchProtocol("poi_aps", "estimate", poi_frames, withheld=(poi_column,))]
    for p in protos:
        if not 0 <= p.frames[0] < p.frames[1] <= T:
            raise RecordingError(None, f"protocol {p.name}: frames {p.frames[0]}:{p.frames[1]} "
                                       f"do not lie after the training window inside the "
                                       f"{T} frames; shorten the training window")
    return protos


def run_protocol(predictor: Predictor, tracks: PointTracks, protocol: BenchProtocol,
                 first_frame: int) -> FloatArray:
    """Run a fitted predictor from ``first_frame`` to the protocol's last scored frame.

    Returns
    -------
    (S, M, 3) float64, mm
        The scored output on the protocol's frames ``start .. stop-1``.
    """
    start, stop = protocol.frames
    M = tracks.point_count
    withheld = protocol.withheld
    run = predictor.start(first_frame, np.asarray(tracks.time_s))
    out = np.full((stop - start, M, 3), np.nan)
    h = protocol.horizon
    for k in range(first_frame, stop):
        measured = np.array(tracks.positions[k])
        if start <= k < stop and withheld:
            measured[list(withheld)] = np.nan
        pred = run.predict(k)
        est = run.update(k, measured)
        if protocol.kind == "onestep" and k >= start:
            out[k - start] = pred
        elif protocol.kind == "estimate" and k >= start:
            out[k - start] = est
        elif protocol.kind == "ahead" and start <= k + h < stop:
            out[k + h - start] = run.ahead(k, h)[h - 1]
    return out


def error_stats(pred: FloatArray, truth: FloatArray) -> dict[str, Any] | None:
    """Mean and RMS 3D error (mm), per-coordinate MSE (mm^2), over frames with a truth.

    ``pred`` and ``truth`` are (S, 3) mm; None when the predictor gave nothing on some scored
    frame (it does not take part in the protocol).
    """
    ok = np.all(np.isfinite(truth), axis=1)
    if not ok.any():
        return None
    p, t = pred[ok], truth[ok]
    if not np.all(np.isfinite(p)):
        return None
    d = p - t
    e = np.linalg.norm(d, axis=1)
    mse = np.mean(d**2, axis=0)
    return {"mean_mm": float(e.mean()), "rms_mm": float(np.sqrt(np.mean(e**2))),
            "max_mm": float(e.max()), "mse_mm2": float(mse.mean()),
            "mse_xyz_mm2": [float(v) for v in mse], "frames": int(ok.sum())}


def score(out: FloatArray, tracks: PointTracks, protocol: BenchProtocol) -> dict[str, Any]:
    """Errors per scored point and over all scored points together."""
    start, stop = protocol.frames
    truth = np.asarray(tracks.positions[start:stop])
    cols = protocol.scored(tracks.point_count)
    per_point = {str(int(tracks.point_id[m])): error_stats(out[:, m], truth[:, m])
                 for m in cols}
    both = error_stats(out[:, list(cols)].reshape(-1, 3), truth[:, list(cols)].reshape(-1, 3))
    return {"per_point": per_point, "all_scored": both}


# ---------------------------------------------------------------------------- the run


# ---------------------------------------------------------------------------- the tracker


class TrackerPredictor:
    """The physics-based tracker on point tracks (:class:`core.tracking.tracks_session.
    PointTrackSession`): the latent load and the model identified on the training frames
    (``init_frames`` = the training window), then the same loop as for a recording, fed one
    frame at a time (withheld points as not measured). Its k-step prediction is the loop's
    own horizon (``horizon`` frames, at least the protocol's)."""

    name = "tracker"

    def __init__(self, horizon: int = 10) -> None:
        self.horizon = int(horizon)
        self.train: PointTracks | None = None
        self.summary: dict[str, Any] = {}

    def fit(self, train: PointTracks) -> dict[str, Any]:
        self.train = train
        # identified here to report what was found; each run identifies the same again
        # (deterministic) on a session spanning every frame's clock
        run = self.start(0, np.asarray(train.time_s))
        self.summary = run.summary
        return self.summary

    def start(self, first_frame: int, time_s: FloatArray) -> OnlineRun:
        from core.tracking.config import TrackingConfig
        from core.tracking.tracks_session import PointTrackSession

        train = self.train
        assert train is not None, "fit first"
        N = train.frame_count
        T = len(time_s)
        pos = np.full((T, train.point_count, 3), np.nan)
        pos[:N] = train.positions
        tracks = PointTracks(pos, train.point_id, np.asarray(time_s), train.fps, train.source)
        session = PointTrackSession(
            tracks, TrackingConfig(init_frames=(first_frame, first_frame + N),
                                   horizon=self.horizon))
        report = session.start_initialization()
        summary = {"window": list(report.window),
                   "latent_load": report.identification.get("latent_load"),
                   "residual_rms_mm": report.identification.get("residual_rms_mm"),
                   "measurement_cov_mm2": np.diag(report.measurement_cov_mm2).tolist(),
                   "state_noise_mm2": report.state_noise_mm2}
        return _TrackerRun(session, first_frame + N, summary)


class _TrackerRun:
    def __init__(self, session: Any, first_tracked: int, summary: dict[str, Any]) -> None:
        self.session = session
        self.first = first_tracked
        self.summary = summary
        est = session.estimates()
        self._window_est = np.array(est.estimate)
        self._window_pred = np.array(est.prediction)
        self._last = session.last_result.record

    def predict(self, k: int) -> FloatArray:
        if k < self.first:
            return self._window_pred[k]
        rec = self._last
        assert rec.frame == k - 1 and rec.ahead is not None
        return np.array(rec.ahead[0])

    def update(self, k: int, measured: FloatArray) -> FloatArray:
        if k < self.first:
            return self._window_est[k]
        self.session.give(k, measured)
        res = self.session.step()
        self._last = res.record
        return np.array(res.record.estimate)

    def ahead(self, k: int, horizon: int) -> FloatArray:
        rec = self._last
        assert rec.frame == k
        if rec.ahead is None or horizon > rec.ahead.shape[0]:
            raise ValueError(f"the tracker predicts {self.session.horizon} frames ahead, "
                             f"{horizon} were asked for")
        return np.array(rec.ahead[:horizon])


PREDICTORS: dict[str, Callable[[int], Predictor]] = {
    "hold": lambda poi: HoldPredictor(),
    "ar": lambda poi: ArPredictor(order=9),
    "ar_bic": lambda poi: ArPredictor(order="bic", name="ar_bic"),
    "harmonic": lambda poi: HarmonicPredictor(),
    "harmonic_aliased": lambda poi: HarmonicPredictor(aliased=True),
    "map": lambda poi: MapPredictor(poi),
    "tracker": lambda poi: TrackerPredictor(),
}
"""Factories from the point of interest's column; a new predictor joins here."""


def default_poi(tracks: PointTracks, train: tuple[int, int]) -> int:
    """Column of the point nearest the centroid of the others' mean training positions."""
    mean = np.nanmean(tracks.positions[train[0] : train[1]], axis=0)
    M = mean.shape[0]
    d = [np.linalg.norm(mean[m] - np.delete(mean, m, axis=0).mean(axis=0)) for m in range(M)]
    return int(np.argmin(d))


@dataclass
class BenchResult:
    """What :func:`benchmark` measured (``as_json`` for the file)."""

    setup: dict[str, Any]
    fitted: dict[str, dict[str, Any]] = field(default_factory=dict)
    results: dict[str, dict[str, Any]] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return {"setup": self.setup, "fitted": self.fitted, "results": self.results,
                "poi_mean_mm": self.poi_table()}

    def poi_table(self) -> dict[str, dict[str, float | None]]:
        """Point of interest's mean 3D error, predictor -> protocol -> mm (None = n/a)."""
        poi = str(self.setup["poi"])
        table: dict[str, dict[str, float | None]] = {}
        for name, per in self.results.items():
            row: dict[str, float | None] = {}
            for proto, res in per.items():
                stats = res["per_point"].get(poi)
                row[proto] = None if stats is None else stats["mean_mm"]
            table[name] = row
        return table


def benchmark(tracks: PointTracks, train: tuple[int, int], predictors: Sequence[str],
              *, poi_column: int | None = None, horizon: int = 10,
              bridge: tuple[int, int] | None = None,
              poi_frames: tuple[int, int] | None = None,
              factories: dict[str, Callable[[int], Predictor]] | None = None) -> BenchResult:
    """Fit every predictor on the training frames, then run every protocol."""
    factories = factories or PREDICTORS
    a, b = train
    T = tracks.frame_count
    if not 0 <= a < b < T:
        raise RecordingError(tracks.source, f"training window {a}:{b} must leave test frames "
                                            f"inside the {T} frames")
    poi = default_poi(tracks, train) if poi_column is None else poi_column
    protos = phantom_protocols(b, T, tracks.point_count, poi, horizon=horizon, bridge=bridge,
                               poi_frames=poi_frames)
    train_tracks = tracks.window(a, b)
    setup = {"tracks": tracks.source.name if tracks.source else None, "frames": T,
             "points": [int(i) for i in tracks.point_id], "fps": tracks.fps,
             "train": [a, b], "poi": int(tracks.point_id[poi]),
             "protocols": {p.name: {"kind": p.kind, "frames": list(p.frames),
                                    "withheld": [int(tracks.point_id[m]) for m in p.withheld],
                                    **({"horizon": p.horizon} if p.kind == "ahead" else {})}
                           for p in protos}}
    result = BenchResult(setup)
    for name in predictors:
        if name not in factories:
            raise RecordingError(None, f"no predictor {name!r}; choose from "
                                       f"{', '.join(factories)}")
        pred = factories[name](poi)
        result.fitted[name] = pred.fit(train_tracks)
        result.results[name] = {p.name: score(run_protocol(pred, tracks, p, a), tracks, p)
                                for p in protos}
    return result


def markdown_table(result: BenchResult) -> str:
    """The point of interest's mean (RMS) 3D error and MSE per protocol, as a markdown table."""
    poi = str(result.setup["poi"])
    protos = list(result.setup["protocols"])
    lines = [f"| point {poi}: mean / RMS mm (MSE mm^2) | " + " | ".join(protos) + " |",
             "| --- |" + " --- |" * len(protos)]
    for name, per in result.results.items():
        cells = []
        for p in protos:
            s = per[p]["per_point"].get(poi)
            cells.append("-" if s is None else
                         f"{s['mean_mm']:.3f} / {s['rms_mm']:.3f} ({s['mse_mm2']:.4f})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


SYNTHETIC_FRAMES = 750
SYNTHETIC_POINTS = 6
SYNTHETIC_NOISE_MM = 0.05


def synthetic_tracks(spec: str, frames: int = SYNTHETIC_FRAMES,
                     points: int = SYNTHETIC_POINTS, noise_mm: float = SYNTHETIC_NOISE_MM
                     ) -> PointTracks:
    """Point tracks of synthetic scenario ``NAME[:SEED]`` (seed 0 by default): the true
    motion of its first ``points`` markers present on every frame, at the scenario's frame
    rate, plus white noise of ``noise_mm`` per coordinate (its own seeded stream)."""
    from core.data.synth.scenarios import SCENARIOS
    from core.data.synth.world import build_world

    name, _, seed_text = spec.partition(":")
    if name not in SCENARIOS:
        raise RecordingError(None, f"--synthetic {spec}: no scenario {name!r}; the "
                                   f"scenarios: {', '.join(SCENARIOS)}")
    try:
        seed = int(seed_text) if seed_text else 0
    except ValueError:
        raise RecordingError(None, f"--synthetic {spec}: the seed must be an integer") from None
    cfg = SCENARIOS[name]
    world = build_world(cfg, seed, frames)
    pos = world.ground_truth.positions
    whole = np.flatnonzero(np.all(np.isfinite(pos[:, :, 0]), axis=0))[:points]
    rng = np.random.default_rng([seed, 7])
    noisy = pos[:, whole] + rng.normal(0.0, noise_mm, (frames, whole.size, 3))
    return PointTracks(noisy, np.arange(whole.size), world.time_s.copy(), float(cfg.fps))


def _range(text: str) -> tuple[int, int]:
    parts = text.split(":")
    try:
        a, b = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: write A:B (frames A..B-1)") from None
    if not 0 <= a < b:
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 <= A < B")
    return a, b


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracks", type=Path, default=DEFAULT_TRACKS,
                        help="tracks file (CSV or NPZ); default: the bundled phantom")
    parser.add_argument("--synthetic", default=None, metavar="NAME[:SEED]",
                        help="point tracks of a synthetic scenario instead (its true marker "
                             "motion plus noise; beats that vary)")
    parser.add_argument("--fps", type=float, default=None,
                        help=f"frame rate (needed without time_s; the phantom: "
                             f"{PHANTOM_FPS:g} assumed)")
    parser.add_argument("--train", type=_range, default=(0, 600),
                        help="training (identification) frames A:B (default 0:600)")
    parser.add_argument("--poi", type=int, default=None,
                        help="id of the point of interest (default: the point nearest the "
                             "centroid of the others)")
    parser.add_argument("--horizon", type=int, default=10, help="steps of the k-step protocol")
    parser.add_argument("--bridge", type=_range, default=None,
                        help="frames with every point withheld (default B+50:B+130)")
    parser.add_argument("--poi-frames", type=_range, default=None,
                        help="frames with the point of interest withheld (default B:B+100)")
    parser.add_argument("--predictors", default=",".join(PREDICTORS),
                        help="comma-separated predictors to run")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here too")
    parser.add_argument("--markdown", action="store_true",
                        help="also print the point of interest's table (to stderr)")
    args = parser.parse_args(argv)
    try:
        fps = args.fps
        if fps is None and args.tracks == DEFAULT_TRACKS:
            fps = PHANTOM_FPS
        if args.synthetic is not None:
            if args.tracks != DEFAULT_TRACKS:
                raise RecordingError(None, "give --tracks or --synthetic, not both")
            tracks = synthetic_tracks(args.synthetic)
        else:
            tracks = load_tracks(args.tracks, fps=fps)
        poi = None
        if args.poi is not None:
            tracks.require_points([args.poi], what=f"--poi {args.poi}")
            poi = tracks.column_of(args.poi)
        if args.horizon < 1:
            raise RecordingError(None, f"--horizon must be >= 1, got {args.horizon}")
        if args.out is not None and args.out.exists():
            raise RecordingError(args.out, "exists already; choose another file")
        result = benchmark(tracks, args.train, [s.strip() for s in args.predictors.split(",")],
                           poi_column=poi, horizon=args.horizon, bridge=args.bridge,
                           poi_frames=args.poi_frames)
    except HeartTrackerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(result.as_json(), indent=1)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n", encoding="utf-8")
    if args.markdown:
        print(markdown_table(result), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
