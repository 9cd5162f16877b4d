"""Evaluation of a tracking run against ground truth, with the errors DESIGN.md defines.

All errors are 3D Euclidean norms in mm. Landmarks are matched to true markers by position,
not by order: for each landmark, the mean of its measurements (or estimates, if it was never
measured) over the frames where it has them is compared with the true marker positions
averaged over the same frames, and the assignment minimizing the total distance is taken
(Hungarian method). A landmark further than ``match_tol_mm`` from its assigned marker is a
false landmark.

- reconstruction error: accepted measurement vs truth;
- one-step prediction error: prediction for frame k made at k-1 vs truth at k (tracking
  phase);
- estimate error: filtered estimate vs truth (tracking phase; also over the frames that
  were not occluded on purpose);
- occlusion-bridging error: estimate (= prediction, no update) vs truth over frames whose
  measurements were withheld;
- consistency: share of landmark-frames of the tracking phase where the truth lies inside the
  estimate's 3-sigma ellipsoid (chi-square, 3 dof, probability 0.9973).

A ground truth that cannot describe the run (all NaN, or far from every landmark) still gives
numbers; ``metrics["warnings"]`` then says that they are not meaningful.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from core.data.estimates import TrackerEstimates
from core.data.recording import GroundTruth

#: landmarks this many marker diameters (median) from every true marker: a ground truth that
#: does not describe the measurements
FAR_TRUTH_DIAMETERS = 3.0
_NO_PAIR = 1e6

#: chi-square quantile of the 3-sigma probability for 3 degrees of freedom (~14.16)
CHI2_3SIGMA_3DOF = float(chi2.ppf(0.9973002039367398, 3))


@dataclass(frozen=True)
class LandmarkMatch:
    """Landmark -> true marker assignment.

    Attributes
    ----------
    marker_of_landmark : (L,) int64
        Index of the true marker for each landmark, -1 for a false landmark.
    distance_mm : (L,) float64
        Distance between the landmark's mean position and its marker's, mm (inf if none).
    """

    marker_of_landmark: np.ndarray
    distance_mm: np.ndarray


def match_landmarks(est: TrackerEstimates, truth: GroundTruth, *,
                    match_tol_mm: float = 2.0) -> LandmarkMatch:
    """Match tracked landmarks to true markers (see the module docstring)."""
    cost = _match_cost(est, truth)
    L = cost.shape[0]
    rows, cols = linear_sum_assignment(cost)
    marker = np.full(L, -1, np.int64)
    dist = np.full(L, np.inf)
    for r, c in zip(rows, cols, strict=True):
        if cost[r, c] <= match_tol_mm:
            marker[r] = c
            dist[r] = cost[r, c]
    return LandmarkMatch(marker, dist)


def _match_cost(est: TrackerEstimates, truth: GroundTruth) -> np.ndarray:
    """(L, M) float64, mm: landmark-to-marker distance of the means; ``_NO_PAIR`` where the
    two never exist on the same frames."""
    gt = truth.positions
    T, L = est.estimate.shape[:2]
    M = gt.shape[1]
    cost = np.full((L, M), _NO_PAIR)
    for j in range(L):
        src = est.measurement[:, j]
        have = np.isfinite(src).all(axis=1)
        if not have.any():
            src = est.estimate[:, j]
            have = np.isfinite(src).all(axis=1)
        if not have.any():
            continue
        mean_l = src[have].mean(axis=0)
        tr = gt[have]  # (F, M, 3)
        ok = np.isfinite(tr).all(axis=2).all(axis=0)  # markers existing on all those frames
        if not ok.any():
            continue
        mean_t = tr[:, ok].mean(axis=0)
        cost[j, ok] = np.linalg.norm(mean_t - mean_l, axis=1)
    return cost


def truth_warnings(est: TrackerEstimates, truth: GroundTruth, *,
                   marker_diameter_mm: float = 5.0) -> list[str]:
    """Why the metrics against ``truth`` would not be meaningful (empty when they are).

    - the truth holds no finite position;
    - the landmarks lie far from every true marker: the median over landmarks of the distance
      to the nearest true marker exceeds ``FAR_TRUTH_DIAMETERS`` marker diameters (a ground
      truth in another frame or unit, or of another recording).
    """
    out: list[str] = []
    if not np.isfinite(truth.positions).any():
        out.append("the ground truth holds no finite marker position (all NaN): these metrics "
                   "are not meaningful")
        return out
    cost = _match_cost(est, truth)
    paired = cost < _NO_PAIR
    rows = paired.any(axis=1)
    if rows.any():
        nearest = np.where(paired, cost, np.inf)[rows].min(axis=1)
        median = float(np.median(nearest))
        limit = FAR_TRUTH_DIAMETERS * marker_diameter_mm
        if median > limit:
            out.append(f"the tracked landmarks lie {median:.3g} mm (median) from the nearest "
                       f"true marker, more than {FAR_TRUTH_DIAMETERS:g} marker diameters "
                       f"({limit:g} mm): the ground truth does not describe these measurements "
                       "(another frame, unit or recording?), and these metrics are not "
                       "meaningful")
    return out


def _stats(err: np.ndarray) -> dict[str, float | int]:
    err = err[np.isfinite(err)]
    if err.size == 0:
        return {"n": 0, "mean": float("nan"), "rms": float("nan"), "p95": float("nan"),
                "max": float("nan")}
    return {
        "n": int(err.size),
        "mean": float(err.mean()),
        "rms": float(np.sqrt(np.mean(err**2))),
        "p95": float(np.percentile(err, 95)),
        "max": float(err.max()),
    }


def truth_for_landmarks(est: TrackerEstimates, truth: GroundTruth,
                        match: LandmarkMatch) -> np.ndarray:
    """(T, L, 3) float64, mm: each matched landmark's true position; NaN for false ones."""
    T, L = est.estimate.shape[:2]
    out = np.full((T, L, 3), np.nan)
    ok = match.marker_of_landmark >= 0
    out[:, ok] = truth.positions[:, match.marker_of_landmark[ok]]
    return out


def evaluate(est: TrackerEstimates, truth: GroundTruth, *,
             match_tol_mm: float = 2.0, marker_diameter_mm: float = 5.0) -> dict[str, Any]:
    """All metrics of a run, as a JSON-ready dict (what ``metrics.json`` holds).

    ``warnings`` (list of str) says why the metrics are not meaningful, when they are not
    (see :func:`truth_warnings`); empty otherwise.
    """
    match = match_landmarks(est, truth, match_tol_mm=match_tol_mm)
    tru = truth_for_landmarks(est, truth, match)
    tracking = est.phase == 1
    norm = lambda a: np.linalg.norm(a - tru, axis=2)  # noqa: E731  (T, L)

    recon = norm(est.measurement)
    pred = norm(est.prediction)
    estim = norm(est.estimate)
    track_mask = tracking[:, None] & np.ones_like(estim, bool)
    occl_mask = (tracking & est.occluded)[:, None] & np.ones_like(estim, bool)

    # consistency: truth inside the 3-sigma ellipsoid of the estimate
    d = est.estimate - tru
    inside = np.full(estim.shape, np.nan)
    valid = np.isfinite(d).all(axis=2) & np.isfinite(est.estimate_cov).all(axis=(2, 3))
    if valid.any():
        cov = est.estimate_cov[valid]
        sol = np.linalg.solve(cov, d[valid][..., None])[..., 0]
        m2 = np.einsum("ni,ni->n", d[valid], sol)
        inside[valid] = m2 <= CHI2_3SIGMA_3DOF
    cons_vals = inside[track_mask & valid]

    # recall: true markers that exist during tracking, and how many got a landmark
    exists = np.isfinite(truth.positions).all(axis=2)  # (T, M)
    present = exists[tracking].any(axis=0) if tracking.any() else exists.any(axis=0)
    matched = np.zeros(truth.positions.shape[1], bool)
    matched[match.marker_of_landmark[match.marker_of_landmark >= 0]] = True
    n_present = int(present.sum())
    out: dict[str, Any] = {
        "landmarks": int(est.landmark_id.size),
        "true_markers": n_present,
        "matched_landmarks": int((match.marker_of_landmark >= 0).sum()),
        "false_landmarks": int((match.marker_of_landmark < 0).sum()),
        "marker_recall": float((matched & present).sum() / n_present) if n_present else 0.0,
        "reconstruction_error_mm": _stats(recon[np.isfinite(recon)]),
        "one_step_prediction_error_mm": _stats(pred[track_mask]),
        "estimate_error_mm": _stats(estim[track_mask]),
        "estimate_error_unoccluded_mm": _stats(estim[track_mask & ~occl_mask]),
        "occlusion_bridging_error_mm": _stats(estim[occl_mask]),
        "consistency_3sigma": float(np.mean(cons_vals)) if cons_vals.size else float("nan"),
        "tracking_frames": int(tracking.sum()),
        "occluded_frames": int((tracking & est.occluded).sum()),
        "warnings": truth_warnings(est, truth, marker_diameter_mm=marker_diameter_mm),
    }
    return out


def first_frames(est: TrackerEstimates, truth: GroundTruth, stop: int
                 ) -> tuple[TrackerEstimates, GroundTruth]:
    """The frames ``0 .. stop - 1`` of a run and of its ground truth.

    Parameters
    ----------
    est : TrackerEstimates
        A run of T frames.
    truth : GroundTruth
        Its ground truth (at least T frames; only the first ``stop`` are kept).
    stop : int
        Frames kept, ``0 <= stop <= T``.

    Returns
    -------
    (TrackerEstimates, GroundTruth)
        Both cut to ``stop`` frames (the truth's ``extras`` are left out: they need not be
        per frame).
    """
    T = est.time_s.shape[0]
    if not 0 <= stop <= T:
        raise ValueError(f"stop must lie in 0..{T} (the run's frames), got {stop}")
    if truth.positions.shape[0] < stop:
        raise ValueError(f"the ground truth has {truth.positions.shape[0]} frames, fewer than "
                         f"the {stop} asked for")
    cut = TrackerEstimates(
        est.time_s[:stop], est.landmark_id, est.reference, est.estimate[:stop],
        est.estimate_cov[:stop], est.prediction[:stop], est.measurement[:stop],
        est.phase[:stop], est.occluded[:stop],
        None if est.ahead_prediction is None else est.ahead_prediction[:stop],
        None if est.ahead_cov is None else est.ahead_cov[:stop])
    visible = None if truth.visible is None else truth.visible[:stop]
    return cut, GroundTruth(truth.positions[:stop], visible)


def evaluate_so_far(est: TrackerEstimates, truth: GroundTruth, processed_frames: int, *,
                    match_tol_mm: float = 2.0) -> dict[str, Any]:
    """:func:`evaluate` of a run in progress: its first ``processed_frames`` frames.

    What the app's Metrics tab shows while a session tracks; at the end of a run it is
    ``metrics.json``'s evaluation of the same estimates (the frames not processed yet hold
    no estimates, and leaving them out leaves out their ground truth too).

    Parameters
    ----------
    est : TrackerEstimates
        The run (e.g. ``TrackingSession.estimates()``, all frames of the recording).
    truth : GroundTruth
        Its ground truth.
    processed_frames : int
        Frames ``0 .. processed_frames - 1`` are evaluated (a session at frame ``k`` has
        processed ``k + 1``).
    match_tol_mm : float, mm
        As :func:`evaluate`.
    """
    cut, tr = first_frames(est, truth, processed_frames)
    return evaluate(cut, tr, match_tol_mm=match_tol_mm)


def landmark_markers(est: TrackerEstimates, truth: GroundTruth, *,
                     match_tol_mm: float = 2.0) -> dict[int, int]:
    """The true marker of each matched landmark, by :func:`match_landmarks`.

    Returns
    -------
    dict of int to int
        Landmark id -> marker index (column of ``truth.positions``); false landmarks are
        left out.
    """
    match = match_landmarks(est, truth, match_tol_mm=match_tol_mm)
    return {int(i): int(m) for i, m in zip(est.landmark_id, match.marker_of_landmark,
                                           strict=True) if m >= 0}
