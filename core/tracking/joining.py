"""How a marker becomes a landmark, and how a late landmark's rest position settles.

A marker measured on some frames (by the discovery beside the tracking, or picked by a
person) joins the model with (see :mod:`core.tracking.landmarks`):

- its reference position: the mean measured position;
- its rows of H, evaluated at the reference, or, for a marker just beyond the patch's edge,
  at the nearest point inside (the shape functions must not extrapolate);
- its rest position: the reference minus the mean model displacement over the frames it was
  measured on (the filtered states of those frames);
- the rest position's uncertainty, from the scatter of the per-frame values, and its own
  model error beyond the model's common one (a random walk of its rest position).

Once joined, every accepted measurement refines that rest position with a three-state filter
of its own (:func:`refine_rest`) before the main filter sees what is left.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from core.errors import ModelError, TrackingError
from core.tracking.frame_step import StepOutcome
from core.tracking.landmarks import LandmarkRegistry
from core.tracking.system import TrackingSystem

if TYPE_CHECKING:
    from core.tracking.latent import LatentSystem

INSIDE_MM = 1.0
"""A point counts as inside the patch within this distance of the hull and the wall, mm."""
BISECTION_STEPS = 20
"""Steps of the search for the nearest point inside, towards the patch's centre."""
MIN_REST_SPREAD_MM = 0.1
"""The per-frame rest positions' scatter assumed when too few frames give one, mm."""
REST_FLOOR_MM = 0.05
"""The rest position's uncertainty never falls below this standard deviation, mm."""
EXTRA_ERROR_PER_FRAME = 0.1
"""The share of a landmark's own model error its rest position may move per frame."""


@dataclass(frozen=True, eq=False)
class JoinedLandmark:
    """What a new landmark starts with (:func:`join_numerics`).

    Attributes
    ----------
    reference_mm : (3,) float64, mm, world
    rest_mm : (3,) float64, mm, world
    rows : (3, n) float64: its rows of H
    pressure_rows : (3, K) float64, mm/kPa
    rest_cov_mm2 : (3, 3) float64, mm^2
    extra_error_mm2 : (3, 3) float64, mm^2 per frame
    last_measured : int: the last frame of its series
    """

    reference_mm: np.ndarray
    rest_mm: np.ndarray
    rows: np.ndarray
    pressure_rows: np.ndarray
    rest_cov_mm2: np.ndarray
    extra_error_mm2: np.ndarray
    last_measured: int


def join_numerics(series: Sequence[tuple[int, np.ndarray]],
                  system: TrackingSystem | LatentSystem,
                  state_means: Iterable[tuple[int, np.ndarray, np.ndarray]],
                  state_now: np.ndarray, lag_outputs_now: np.ndarray, *,
                  margin_mm: float) -> JoinedLandmark:
    """Reference, rows, rest position and uncertainties of a marker that joins.

    Parameters
    ----------
    series : list of (frame, (3,) float64 mm)
        The marker's measured positions, world.
    system : TrackingSystem or LatentSystem
        The system the filter runs on (its rows).
    state_means : iterable of (frame, (n,) float64, (K,) float64 kPa)
        Recent filtered states and the carrier's lagged pressure responses per frame.
    state_now, lag_outputs_now : (n,) float64, (K,) float64
        The state and lag responses now (for a marker measured on none of those frames).
    margin_mm : float
        How far outside the intervention area a marker may be.

    Raises
    ------
    TrackingError
        The marker lies outside the modelled patch (or its wall).
    """
    frames = np.array([f for f, _ in series])
    Y = np.array([y for _, y in series])
    ref = Y.mean(axis=0)
    geom = system.model.geometry
    if not geom.contains(ref[None], tolerance_mm=margin_mm)[0]:
        raise TrackingError(
            f"the marker at ({ref[0]:.1f}, {ref[1]:.1f}, {ref[2]:.1f}) mm lies outside the "
            f"modelled patch (more than {margin_mm:g} mm beyond the intervention area of the "
            "initialization); only markers on the patch can become landmarks")
    # a marker just beyond the patch's edge: the model is evaluated at the nearest point
    # inside (the shape functions must not extrapolate), its own error is estimated below
    at = ref
    if not geom.contains(ref[None], tolerance_mm=INSIDE_MM)[0]:
        centre = geom.reference_positions_mm.mean(axis=0)
        lo, hi = 0.0, 1.0
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            if geom.contains((ref + mid * (centre - ref))[None], tolerance_mm=INSIDE_MM)[0]:
                hi = mid
            else:
                lo = mid
        at = ref + hi * (centre - ref)
    try:
        rows = system.rows(at[None])
    except ModelError:
        raise TrackingError(
            f"the marker at ({ref[0]:.1f}, {ref[1]:.1f}, {ref[2]:.1f}) mm cannot be "
            "modelled (it lies outside the patch's wall)") from None
    prow = system.pressure_rows(ref)[0]
    states = {f: (x, lg) for f, x, lg in state_means}
    pairs = [(y, rows @ states[int(f)][0] + prow @ states[int(f)][1])
             for f, y in zip(frames, Y, strict=True) if int(f) in states]
    disp = [d for _, d in pairs]
    mean_disp = (np.mean(disp, axis=0) if disp
                 else rows @ state_now + prow @ lag_outputs_now)
    rest = ref - mean_disp
    # how well those frames fix the rest position: the scatter of the per-frame values
    # (reference error and model error included), never below a tenth of a millimetre
    per_frame = np.array([y - d for y, d in pairs]) if pairs else Y - mean_disp
    spread = (np.cov(per_frame.T) if per_frame.shape[0] > 3
              else np.eye(3) * MIN_REST_SPREAD_MM**2)
    n = max(per_frame.shape[0], 1)
    rest_cov = spread / n + np.eye(3) * REST_FLOOR_MM**2
    # the landmark's own error beyond the model's common one; as a random walk of the rest
    # position, a tenth of it per frame (it changes over a few frames, like the motion)
    extra = (EXTRA_ERROR_PER_FRAME * np.clip(spread - system.model_error_mm2, 0.0, None)
             * np.eye(3))
    return JoinedLandmark(ref, rest, rows, prow, rest_cov, extra, int(frames.max()))


def refine_rest(landmarks: LandmarkRegistry, ids: np.ndarray, outcome: StepOutcome,
                pred: np.ndarray, pred_cov: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Refine the rest position of landmarks that joined late (their own small filter).

    The rest position is a constant with covariance ``P_r``; a measurement updates it by
    ``K = P_r S^-1`` of the innovation, ``S`` the innovation covariance, before the main
    filter sees what is left. Landmarks of the initialization have ``P_r = 0``.

    Parameters
    ----------
    landmarks : LandmarkRegistry
        Its landmarks' rest positions and covariances are updated.
    ids : (L,) int64
        The landmarks of this frame, in the filter's order.
    outcome : StepOutcome
        The frame's accepted measurements.
    pred, pred_cov : (L, 3) float64 mm, (L, 3, 3) float64 mm^2
        The predicted positions and their covariances.
    rest : (L, 3) float64, mm
        The rest positions (with the known offsets) the prediction was made with.

    Returns
    -------
    (L, 3) float64, mm
        ``rest`` with the refinements added (``rest`` itself when nothing changed).
    """
    out = rest
    # (one vectorized test: most landmarks have no rest uncertainty, and numpy's cost
    # per call made a per-landmark test the most expensive line of the frame)
    rest_var = np.einsum("lii->l", landmarks.rest_covs()) if ids.size else np.zeros(0)
    active = np.flatnonzero(np.isfinite(outcome.measurement[:, 0]) & (rest_var > 1e-12))
    for j in active:
        lm = landmarks[int(ids[j])]
        Pr = lm.rest_cov_mm2
        S = pred_cov[j] + outcome.measurement_cov[j]
        K = np.linalg.solve(S.T, Pr.T).T
        delta = K @ (outcome.measurement[j] - pred[j])
        lm.rest_mm = lm.rest_mm + delta
        Pr = (np.eye(3) - K) @ Pr
        keep = np.trace(Pr) > 1e-8 or lm.extra_error_mm2.any()
        lm.rest_cov_mm2 = 0.5 * (Pr + Pr.T) if keep else np.zeros((3, 3))
        if out is rest:
            out = rest.copy()
        out[j] = out[j] + delta
    return out
