"""Running a :class:`KalmanFilter` over a stored sequence, keeping what analysis needs.

Conventions: frame ``k`` has measurements ``measurements[k]`` of the landmarks marked in
``visible[k]``; ``inputs[k]`` drives the step from frame k to frame k + 1. The filter's state
when the run starts is the prior of frame 0. So ``predicted_landmarks[k]`` (k >= 1) is the
one-step prediction of frame k made at frame k - 1, before frame k's update: the quantity of
the paper's prediction error (Table 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from core.errors import EstimationError
from core.estimation._checks import FloatArray
from core.estimation.kalman import KalmanFilter


@dataclass(frozen=True)
class FilterRun:
    """What a filter run produced, frame by frame (N frames, L landmarks, n states).

    Attributes
    ----------
    x_prior, x_post : (N, n) float64
        Predicted and filtered state means (full coordinates).
    P_prior, P_post : (N, n, n) float64 or None
        Their covariances, when stored.
    predicted_landmarks : (N, L, 3) float64, mm
        One-step predictions of every landmark (row 0: the initial state's).
    estimated_landmarks : (N, L, 3) float64, mm
        Filtered landmark positions.
    predicted_landmark_covs : (N, L, 3, 3) float64, mm^2 or None
        Covariances of the predictions, when stored.
    log_likelihood : (N,) float64
        Innovation log-likelihood per frame (0 for frames without measurements).
    nis : (N,) float64
        Normalized innovation squared per frame (0 without measurements).
    dof : (N,) int64
        Measured coordinates per frame (3 per measured landmark).
    """

    x_prior: FloatArray
    x_post: FloatArray
    P_prior: FloatArray | None
    P_post: FloatArray | None
    predicted_landmarks: FloatArray
    estimated_landmarks: FloatArray
    predicted_landmark_covs: FloatArray | None
    log_likelihood: FloatArray
    nis: FloatArray
    dof: np.ndarray


def run_filter(
    kf: KalmanFilter,
    inputs: ArrayLike,
    measurements: ArrayLike,
    visible: ArrayLike | None = None,
    *,
    store_covariances: bool = False,
) -> FilterRun:
    """Filter a sequence of frames.

    Parameters
    ----------
    kf : KalmanFilter
        A filter in its prior phase (fresh, or right after ``predict``); it is advanced.
    inputs : (N, p), (N - 1, p), (N,) or (N - 1,) float64
        Inputs; ``inputs[k]`` drives frame k -> k + 1 (an N-th entry is ignored).
    measurements : (N, L, 3) float64, mm
        Landmark measurements; column j is ``kf.landmark_ids[j]``. Invisible ones may be NaN.
    visible : (N, L) bool, optional
        Which landmarks are measured in each frame; default: the finite entries.
    store_covariances : bool
        Keep the (N, n, n) state covariances and landmark covariances (memory!).
    """
    if kf.phase != "prior":
        raise EstimationError("run_filter needs a filter in its prior phase (call predict first)")
    y = np.asarray(measurements, dtype=np.float64)
    ids = np.asarray(kf.landmark_ids, dtype=np.int64)
    if y.ndim != 3 or y.shape[1:] != (ids.size, 3):
        raise EstimationError(
            f"measurements must have shape (N, {ids.size}, 3) for the filter's landmarks, "
            f"got {y.shape}"
        )
    N = y.shape[0]
    vis = np.all(np.isfinite(y), axis=2) if visible is None else np.asarray(visible, dtype=bool)
    if vis.shape != (N, ids.size):
        raise EstimationError(f"visible must have shape ({N}, {ids.size}), got {vis.shape}")
    u = np.asarray(inputs, dtype=np.float64)
    if u.ndim == 1:
        u = u[:, None]
    if u.ndim != 2 or u.shape[0] < N - 1 or u.shape[1] != kf.n_inputs:
        raise EstimationError(
            f"inputs must have shape ({N - 1} or {N}, {kf.n_inputs}), got {np.shape(inputs)}"
        )
    n = kf.n_full
    x_prior = np.empty((N, n))
    x_post = np.empty((N, n))
    P_prior = np.empty((N, n, n)) if store_covariances else None
    P_post = np.empty((N, n, n)) if store_covariances else None
    pred_lm = np.empty((N, ids.size, 3))
    est_lm = np.empty((N, ids.size, 3))
    pred_covs = np.empty((N, ids.size, 3, 3)) if store_covariances else None
    loglik = np.zeros(N)
    nis = np.zeros(N)
    dof = np.zeros(N, dtype=np.int64)
    for k in range(N):
        pred_lm[k] = kf.predict(u[k - 1]) if k > 0 else kf.landmark_means()
        x_prior[k] = kf.x
        if store_covariances:
            P_prior[k] = kf.P  # type: ignore[index]
            pred_covs[k] = kf.landmark_covs()  # type: ignore[index]
        seen = vis[k]
        result = kf.update(y[k, seen], ids[seen])
        if result is not None:
            loglik[k] = result.log_likelihood
            nis[k] = result.nis
            dof[k] = result.innovation.size
        x_post[k] = kf.x
        est_lm[k] = kf.landmark_means()
        if store_covariances:
            P_post[k] = kf.P  # type: ignore[index]
    return FilterRun(x_prior, x_post, P_prior, P_post, pred_lm, est_lm, pred_covs, loglik, nis, dof)
