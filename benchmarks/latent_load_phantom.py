"""The latent-load filter as a 3D predictor on the beating-heart phantom.

No pressure, no ECG, no time stamps: the load is identified from the motion of frames 0-599
only (:func:`core.tracking.latent_identify.identify_latent_load`, all four points). Each
coordinate is read off the load's oscillators (``rest + G s + z``: ``G s`` the frequency
response at each harmonic, :func:`core.tracking.latent_fit.fit_state_readout`, the steady state
of any linear model the load drives), plus an AR(1) offset ``z`` per coordinate (its
``phi`` and innovation and the measurement noise from the training residual's
autocovariances); the oscillators are states of the filter with the rate tracked
(:func:`core.tracking.latent.augment_state_space`,
:class:`core.tracking.latent.LatentLoadTracker`); two noise scales (load, AR) by the
innovation likelihood on the training frames; the read-out refitted twice on the load
states the points' own filter estimates over the training frames. Two arrangements:
``per_point`` (one filter per point, its own load states: the three coordinates alone) and
``joint`` (one filter of the four points sharing one load). The filter runs over frames
0-599 measured, then the test frames under three protocols:

- ``onestep``: every frame measured; the error of the prediction of frame k made at k-1,
  frames 600-749;
- ``tenstep``: every frame measured; the 10-step prediction (``predict_ahead``) of frame k
  made at k-10, frames 610-749;
- ``bridge``: frames 650-729 withheld (every point); the error of the estimate (the
  prediction) there.

Beside it, on the same frames, the harmonic fit (the period and the coefficients of six
cardiac harmonics by least squares on frames 0-599, extrapolated). Errors: mean and RMS of
the 3D Euclidean error, mm, per point; and the per-coordinate MSE, mm^2. The phantom gives
no frame rate: ``--fps`` (25 by default) sets the physiological bounds of the period search
(and the rates' clipping range); run with ``--fps 30`` to see that the result does not hinge
on it. ``filter_ms_per_frame`` times the filter alone (prediction, update, rate) on the
bridge protocol. JSON on stdout.

    .venv/bin/python benchmarks/latent_load_phantom.py PATH/measuresPhantom.mat [--fps 25]
    .venv/bin/python benchmarks/latent_load_phantom.py --irregular 11   # synthetic, irregular
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from core.errors import HeartTrackerError  # noqa: E402
from core.estimation.quasi_periodic import estimate_period, harmonic_design  # noqa: E402
from core.estimation.varying import VaryingKalmanFilter  # noqa: E402
from core.tracking.latent import LatentLoadTracker, LatentStateSpace  # noqa: E402
from core.tracking.latent_fit import fit_state_readout  # noqa: E402
from core.tracking.latent_identify import LatentLoadConfig, identify_latent_load  # noqa: E402

TRAIN = 600
PHANTOM_TRACKS = Path(__file__).resolve().parents[1] / "sample_data" / "phantom" / "tracks.csv"
PROTOCOLS = {"onestep": (600, 750), "tenstep": (610, 750), "bridge": (650, 730)}
HORIZON = 10
REFINE_ROUNDS = 2  # refits of the read-out on the points' own filtered states
HF_HARMONICS = 6  # the harmonic-fit baseline's harmonics (its figures in the table)


def load_phantom(path: Path) -> np.ndarray:
    """(T, M, 3) mm from a tracks file (the phantom's: ``sample_data/phantom/tracks.csv``)."""
    from core.data.tracks import load_tracks

    return np.asarray(load_tracks(path, fps=25.0).positions, np.float64)


def irregular_motion(seed: int, fps: float, n: int = 750) -> np.ndarray:
    """(n, 4, 3) mm: a synthetic stand-in for in-vivo motion, four points whose beats vary
    by +-15 % from beat to beat (mean 0.67 s) with a respiration (4.2 s) as large as the
    heartbeat, 0.05 mm noise: where a fixed-period fit fails."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / fps
    bounds = [0.0]
    while bounds[-1] < n * dt + 3:
        bounds.append(bounds[-1] + 0.67 * (1 + 0.15 * rng.uniform(-1, 1)))
    b_arr = np.array(bounds)
    t = np.arange(n) * dt
    b = np.searchsorted(b_arr, t, side="right") - 1
    ph = 2 * np.pi * (b + (t - b_arr[b]) / (b_arr[b + 1] - b_arr[b]))
    beat = np.stack([np.cos(ph + 0.3 * j) + 0.5 * np.sin(2 * ph + 0.2 * j)
                     + 0.25 * np.cos(3 * ph) for j in range(4)], axis=1)
    dirs = rng.standard_normal((4, 3))
    rdir = rng.standard_normal((4, 3)) * 0.3 + np.array([0.0, 0.0, 1.0])
    resp = np.sin(2 * np.pi * t / 4.2)
    return (10 * rng.standard_normal((4, 3))[None] + beat[:, :, None] * dirs[None]
            + resp[:, None, None] * rdir[None] + 0.05 * rng.standard_normal((n, 4, 3)))


def ar1_and_noise(e: np.ndarray) -> tuple[float, float, float]:
    """``phi``, innovation variance and white-noise variance of ``AR(1) + white`` from the
    autocovariances at lags 0-2 (e (T,), centred)."""
    e = e - e.mean()
    g0, g1, g2 = (float(np.mean(e[k:] * e[:e.size - k])) for k in (0, 1, 2))
    phi = float(np.clip(g2 / g1, 0.0, 0.98)) if g1 > 0 else 0.0
    sz = g1 / phi if phi > 0 else 0.0
    sz = float(np.clip(sz, 0.0, 0.95 * g0))
    return phi, max(sz * (1 - phi * phi), 1e-8), max(g0 - sz, 1e-6)


def build_filter(y_train: np.ndarray, ident, load_scale: float = 1.0,
                 ar_scale: float = 1.0):
    """The filter of points (training motion (T, P, 3)): each coordinate read off the
    load's oscillators (:func:`fit_state_readout`, its frequency response at the
    harmonics) plus an AR(1) offset; the load's and the AR innovations' variances scaled by
    the given factors. Returns the filter, its rate tracker, the system and the constants
    (P, 3)."""
    T, P, _ = y_train.shape
    S = ident.states
    flat = y_train.reshape(T, 3 * P)
    G, c, _ = fit_state_readout(flat, S)
    resid = flat - (S @ G.T + c)
    stats = np.array([ar1_and_noise(resid[:, i]) for i in range(3 * P)])
    phi, q, r = stats[:, 0], ar_scale * stats[:, 1], stats[:, 2]
    A = np.diag(phi)
    B = np.hstack([np.zeros((3 * P, 1)), np.eye(3 * P)])  # no pressure column: rows read it
    load = ident.load.with_noise(load_scale * ident.load.cardiac.noise)
    latent = LatentStateSpace.build(A, B, load, hold="mean")
    rows = np.hstack([np.eye(3 * P), G])
    x0 = np.concatenate([np.zeros(3 * P), S[0]])
    P0 = np.eye(latent.n_states) * 1e-2
    P0[latent.load_slice, latent.load_slice] = np.eye(load.n_states) * np.var(
        ident.pseudo_load_kpa)
    # one 3x3 measurement covariance serves all points: the largest per coordinate
    R = np.diag(r.reshape(P, 3).max(axis=0))
    kf = VaryingKalmanFilter(latent.A, latent.B,
                             latent.process_cov(np.diag(np.concatenate([[0.0], q]))), R, x0,
                             P0, landmark_rows={j: rows[3 * j:3 * j + 3] for j in range(P)})
    return kf, LatentLoadTracker(latent, load.nominal_rates_hz), latent, c.reshape(P, 3)


def tune(y_train: np.ndarray, ident, burn_in: int = 100) -> tuple[float, float]:
    """The noise scales with the largest innovation likelihood on the training frames."""
    best: tuple[float, float, float] | None = None
    P = y_train.shape[1]
    for ls in (0.01, 0.03, 0.1, 0.3, 1.0, 3.0):
        for ars in (0.3, 1.0, 3.0):
            kf, tracker, latent, c = build_filter(y_train, ident, ls, ars)
            u = latent.inputs()
            ll = 0.0
            for k in range(y_train.shape[0]):
                kf.predict(u)
                res = kf.update(y_train[k] - c, list(range(P)))
                tracker.after_update(kf)
                if k >= burn_in and res is not None:
                    ll += res.log_likelihood
            if best is None or ll > best[0]:
                best = (ll, ls, ars)
    assert best is not None
    return best[1], best[2]


def training_states(y_train: np.ndarray, ident, scales: tuple[float, float]) -> np.ndarray:
    """(T, ns): the load's states as the points' own filter estimates them over training."""
    kf, tracker, latent, c = build_filter(y_train, ident, *scales)
    u = latent.inputs()
    ids = list(range(y_train.shape[1]))
    out = np.empty((y_train.shape[0], latent.load.n_states))
    for k in range(y_train.shape[0]):
        kf.predict(u)
        kf.update(y_train[k] - c, ids)
        tracker.after_update(kf)
        out[k] = kf.x[latent.load_slice]
    return out


def fit_points(y_train: np.ndarray, ident, rounds: int = REFINE_ROUNDS):
    """The noise scales and the load states the read-out is fitted on, for these points:
    the identification's states (filtered from the pseudo-load alone) first, then
    ``rounds`` times the states the points' own filter estimates over the training frames
    (the read-out fitted on the noisier first states is attenuated, errors in the
    variables; each round refits it and the noise scales)."""
    from dataclasses import replace

    idn = ident
    scales = tune(y_train, idn)
    for _ in range(rounds):
        idn = replace(ident, states=training_states(y_train, idn, scales))
        scales = tune(y_train, idn)
    return idn, scales


def run(y: np.ndarray, ident, scales: tuple[float, float],
        withheld: tuple[int, int] | None, horizon: int = 0
        ) -> tuple[np.ndarray, np.ndarray, float]:
    """One-step (T, P, 3) and ``horizon``-step predictions (T, P, 3) of points (T, P, 3),
    and the filter's time per frame, ms."""
    kf, tracker, latent, c = build_filter(y[:TRAIN], ident, *scales)
    T, P, _ = y.shape
    ids = list(range(P))
    one = np.full((T, P, 3), np.nan)
    ahead = np.full((T, P, 3), np.nan)
    u = latent.inputs()
    uh = np.tile(u, (max(horizon, 1), 1))
    t0 = time.perf_counter()
    for k in range(T):
        one[k] = kf.predict(u) + c
        if withheld is None or not withheld[0] <= k < withheld[1]:
            kf.update(y[k] - c, ids)
            tracker.after_update(kf)
        if horizon and k + horizon < T:
            m, _ = kf.predict_ahead(horizon, uh, project=True)
            ahead[k + horizon] = m[-1] + c
    return one, ahead, 1e3 * (time.perf_counter() - t0) / T


def harmonic_fit(y: np.ndarray, period: float, n_harmonics: int = 6) -> np.ndarray:
    """(T, 3): the fixed-period harmonic fit of frames 0-599, over all frames."""
    T = y.shape[0]
    D = np.hstack([np.ones((T, 1)), harmonic_design(T, period, n_harmonics)])
    coef, *_ = np.linalg.lstsq(D[:TRAIN], y[:TRAIN], rcond=None)
    return D @ coef


def errors(pred: np.ndarray, truth: np.ndarray, frames: tuple[int, int]) -> dict[str, float]:
    sl = slice(*frames)
    d = pred[sl] - truth[sl]
    e = np.linalg.norm(d, axis=1)
    return {"mean_mm": round(float(e.mean()), 4), "rms_mm": round(float(np.sqrt(np.mean(e**2))),
                                                                   4),
            "mse_per_coord_mm2": round(float(np.mean(d**2)), 5)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("path", type=Path, nargs="?", default=PHANTOM_TRACKS,
                    help="a tracks file (default: the phantom, sample_data/phantom/tracks.csv)")
    ap.add_argument("--irregular", type=int, metavar="SEED", default=None,
                    help="instead of the phantom, a synthetic irregular motion (beats +-15 %%, "
                    "respiration) made with this seed")
    ap.add_argument("--fps", type=float, default=25.0, help="assumed frame rate, frames/s")
    ap.add_argument("--harmonics", type=int, default=8, help="heartbeat harmonics (at most)")
    args = ap.parse_args(argv)
    if args.irregular is not None:
        Y = irregular_motion(args.irregular, args.fps)
    else:
        try:
            Y = load_phantom(args.path)
        except HeartTrackerError as exc:
            print(exc, file=sys.stderr)
            return 2
    dt = 1.0 / args.fps
    t0 = time.perf_counter()
    ident = identify_latent_load(Y[:TRAIN], dt, LatentLoadConfig(n_harmonics=args.harmonics))
    t_ident = time.perf_counter() - t0
    # the baseline's period: the same search range as the identification's
    period_h, _ = estimate_period(Y[:TRAIN].reshape(TRAIN, -1), max(2.5, 0.3 / dt),
                                  min(1.5 / dt, TRAIN / 2.5), n_harmonics=HF_HARMONICS)
    out: dict = {"input": "irregular" if args.irregular is not None else "phantom",
                 "fps_assumed": args.fps, "identification": ident.report,
                 "identification_s": round(t_ident, 2)}
    times = {}
    groups = {"per_point": [[j] for j in range(Y.shape[1])], "joint": [list(range(Y.shape[1]))]}
    for name, sets in groups.items():
        res: dict[str, dict] = {}
        ms = []
        for pts in sets:
            y = Y[:, pts]
            idn, scales = fit_points(y[:TRAIN], ident)
            one, ahead, t_one = run(y, idn, scales, None, HORIZON)
            bridge, _, t_bridge = run(y, idn, scales, PROTOCOLS["bridge"])
            ms += [t_bridge]
            for i, j in enumerate(pts):
                res[str(j)] = {"onestep": errors(one[:, i], Y[:, j], PROTOCOLS["onestep"]),
                               "tenstep": errors(ahead[:, i], Y[:, j], PROTOCOLS["tenstep"]),
                               "bridge": errors(bridge[:, i], Y[:, j], PROTOCOLS["bridge"]),
                               "noise_scales": list(scales)}
        out[name] = res
        times[name] = round(float(np.mean(ms)), 3)
    out["harmonic_fit"] = {str(j): {n: errors(harmonic_fit(Y[:, j], period_h), Y[:, j], fr)
                                    for n, fr in PROTOCOLS.items()}
                           for j in range(Y.shape[1])}
    out["filter_ms_per_frame"] = times
    out["harmonic_fit_period_frames"] = round(period_h, 4)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
