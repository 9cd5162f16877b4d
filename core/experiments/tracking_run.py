"""A whole tracking run over a recording, with the paper's evaluation (Section 7.2).

What ``heart-tracker track`` and ``benchmarks/tracking.py`` run: initialization, then the
physics-based loop to the last frame with the requested simulated occlusions, then the
metrics against the ground truth (when the recording has one) and the comparison of the
one-step prediction with the baselines:

- ARX(9) with the pressure as exogenous input (the paper's comparison), fitted by least
  squares per coordinate on the initialization window's measurements; it predicts from its
  measured history, and where measurements are missing (occlusion, rejection) it feeds its
  own predictions back, which is how such a predictor bridges an occlusion;
- holding the last measurement.

Both baselines see exactly the measurements the tracker accepted, so the comparison is about
prediction, not about detection.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.data.estimates import TrackerEstimates
from core.data.evaluation import evaluate, match_landmarks, truth_for_landmarks
from core.data.recording import Recording
from core.errors import IdentificationError
from core.estimation import ArxConfig, fit_arx, hold_last_prediction
from core.tracking import FrameRange, InitializationReport, TrackingConfig, TrackingSession


@dataclass
class RunResult:
    """Everything a run produced."""

    estimates: TrackerEstimates
    report: InitializationReport
    metrics: dict[str, Any] | None
    timings_ms: dict[str, dict[str, float]]
    init_seconds: float
    messages: list[str] = field(default_factory=list)


def arx_one_step(measurement: np.ndarray, pressure_kpa: np.ndarray, fit: tuple[int, int],
                 order: int = 9) -> np.ndarray:
    """One-step ARX(order) predictions (T, L, 3) of the landmarks, fitted on frames ``fit``.

    Missing measurements are replaced by the model's own predictions in its history.
    """
    T, L, _ = measurement.shape
    y = measurement.reshape(T, 3 * L)
    a, b = fit
    cols = np.flatnonzero(np.isfinite(y[a:b]).mean(axis=0) > 0.8)
    pred = np.full((T, 3 * L), np.nan)
    if cols.size == 0:
        return pred.reshape(T, L, 3)
    try:
        model = fit_arx(y[a:b, cols], pressure_kpa[a:b], ArxConfig(order=order))
    except IdentificationError:
        return pred.reshape(T, L, 3)
    hist = y[:, cols].copy()
    u = np.asarray(pressure_kpa, np.float64)[:, None]
    lag = model.lag
    # start the recursion at the end of the fit window, history from the measurements
    start = max(b, lag)
    for k in range(start - lag, start):
        miss = np.isnan(hist[k])
        if miss.any():  # patch the fit window's gaps by holding the previous value
            hist[k, miss] = hist[k - 1, miss] if k > 0 else np.nanmean(hist[a:b], axis=0)[miss]
    for k in range(start, T):
        p = model.predict_at(hist, u, k)
        pred[k, cols] = p
        miss = np.isnan(hist[k])
        hist[k, miss] = p[miss]
    return pred.reshape(T, L, 3)


def compare_predictors(est: TrackerEstimates, recording: Recording, fit: tuple[int, int]
                       ) -> dict[str, Any]:
    """One-step prediction error (mm, 3D) of the tracker, ARX(9) (where the recording has a
    pressure) and hold-last vs the truth."""
    gt = recording.ground_truth
    assert gt is not None
    match = match_landmarks(est, gt)
    truth = truth_for_landmarks(est, gt, match)
    tracking = est.phase == 1
    preds = {"physics_based": est.prediction}
    if recording.signals.has_pressure:  # ARX(9) takes the pressure as its input
        preds["arx9"] = arx_one_step(est.measurement, recording.signals.pressure_filled(), fit)
    preds["hold_last"] = hold_last_prediction(est.measurement)
    # "visible": the frame and the 9 before it were measured (a clean history for ARX(9));
    # "occluded": frames whose measurements were withheld on purpose
    measured = np.isfinite(est.measurement).all(axis=2)  # (T, L)
    T = measured.shape[0]
    clean = np.zeros_like(measured)
    for k in range(9, T):
        clean[k] = measured[k - 9:k + 1].all(axis=0)
    occl = (tracking & est.occluded)[:, None] & np.ones_like(measured)
    visible = tracking[:, None] & ~occl & clean
    out: dict[str, Any] = {}
    for name, pr in preds.items():
        err = np.linalg.norm(pr - truth, axis=2)
        row: dict[str, float] = {}
        for label, mask in (("visible", visible), ("occluded", occl)):
            e = err[mask]
            e = e[np.isfinite(e)]
            row[f"{label}_mean_mm"] = float(e.mean()) if e.size else float("nan")
            row[f"{label}_rms_mm"] = float(np.sqrt(np.mean(e**2))) if e.size else float("nan")
            row[f"{label}_n"] = int(e.size)
        out[name] = row
    return out


def run_recording(recording: Recording, config: TrackingConfig | None = None, *,
                  occlusions: Sequence[FrameRange] = (),
                  progress: Callable[[int, int], None] | None = None) -> RunResult:
    """Initialize, track to the end with the given total occlusions, evaluate."""
    session = TrackingSession(recording, config)
    for r in occlusions:
        if r.stop > recording.frame_count:
            raise ValueError(f"occlusion {r} ends after the last frame "
                             f"({recording.frame_count - 1})")
        session.occlusions.add_total(r)
    t0 = time.perf_counter()
    report = session.start_initialization()
    init_s = time.perf_counter() - t0
    stages: dict[str, list[float]] = {}
    first = session.frame
    total = recording.frame_count - 1 - first
    while not session.finished:
        res = session.step()
        for k, v in res.timings_ms.items():
            stages.setdefault(k, []).append(v)
        if progress is not None:
            progress(session.frame - first, total)
    est = session.estimates()
    timings = {k: {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
                   "mean": float(np.mean(v))} for k, v in stages.items()}
    metrics = None
    if recording.ground_truth is not None:
        metrics = evaluate(est, recording.ground_truth)
        metrics["one_step_prediction_comparison"] = compare_predictors(est, recording,
                                                                       report.window)
        metrics["initialization"] = report.summary()
        metrics["initialization_s"] = init_s
        if session.residuals is not None:
            metrics["residual_offsets"] = session.residuals.summary()
        if session.carrier_noise is not None:
            metrics["carrier_noise"] = session.carrier_noise.summary()
        metrics["time_per_frame_ms"] = timings
        metrics["occlusions"] = [str(r) for r in occlusions]
    return RunResult(est, report, metrics, timings, init_s, list(session.messages))
