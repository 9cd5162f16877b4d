"""Correspondences of predicted landmarks: the tracking-mode correspondence analysis.

When every landmark comes with a predicted position and covariance (physics-based tracking),
the paper's prediction gate (Section 4.2, third selection procedure) leaves at most a few 2D
points per landmark and view, so the correspondence analysis reduces to an assignment:

1. each landmark is projected into every view with the exact projection Jacobian; a 2D point
   is a candidate of the landmark when its squared Mahalanobis distance under
   ``S = J P J^T + sigma_px^2 I`` lies below the chi-square quantile (2 dof) of
   ``gate_probability``;
2. in each view, every 2D point goes to at most one landmark and every landmark gets at most
   one point: the assignment of smallest total distance (Hungarian method) among the
   candidates, so two markers close together cannot swap or share a point;
3. each landmark's points are reconstructed together (least squares on all its views,
   vectorized over the landmarks). The consistency of the triplet (the role of the paper's C1
   and C2 in the general analysis) is checked by the reprojection error: a point whose RMS
   exceeds ``max_rms_px`` loses the view with the largest residual and is reconstructed from
   the other two (flagged ``n_views == 2``, with its larger covariance), or is dropped when
   that does not help either.

This is the same selection as :func:`core.vision.correspondence.find_correspondences` with
a prediction, for the case where every candidate triplet is gated by a landmark; it is
faster because it never forms the triplets of points that no landmark claims.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from core.errors import VisionError
from core.vision.correspondence import _chi2_quantile
from core.vision.detection import Detections
from core.vision.geometry_kernels import gate_view, projected_covs
from core.vision.rig import Rig
from core.vision.triangulation import triangulate

_TOL_MM = 1e-3  # Gauss-Newton stops when no point moves further (the noise is ~0.03 mm)
PARTIAL_SIGMA_SCALE = 2.5
"""Pixel noise of a highlight-cut detection against a whole one: on the hard scenario their
centres are off by 0.84 and 0.35 px RMS."""


@dataclass(frozen=True, eq=False)
class LandmarkMeasurements:
    """One reconstructed measurement per predicted landmark (NaN where none).

    Attributes
    ----------
    points_world : (L, 3) float64, mm
    cov : (L, 3, 3) float64, mm^2 (from the pixel noise)
    n_views : (L,) int64: 0 (none), 2 or 3
    rms_px : (L,) float64: reprojection RMS
    pixel_index : (L, C) int64: the detection used in each view, -1 for none
    """

    points_world: np.ndarray
    cov: np.ndarray
    n_views: np.ndarray
    rms_px: np.ndarray
    pixel_index: np.ndarray


def measure_landmarks(
    rig: Rig,
    detections: Sequence[Detections | np.ndarray],
    predicted: np.ndarray,
    predicted_cov: np.ndarray,
    *,
    sigma_px: float = 0.15,
    gate_probability: float = 0.999,
    max_rms_px: float = 1.5,
    two_view: bool = True,
    projections: tuple[np.ndarray, np.ndarray] | None = None,
    projected_cov: np.ndarray | None = None,
    depth: np.ndarray | None = None,
    refine_iterations: int = 3,
    partial_sigma_scale: float = PARTIAL_SIGMA_SCALE,
) -> LandmarkMeasurements:
    """Assign detections to predicted landmarks per view and reconstruct each landmark.

    Parameters
    ----------
    rig : Rig
    detections : C Detections or (n_c, 2) float64 arrays, px, measured image
    predicted : (L, 3) float64, mm, world: predicted landmark positions
    predicted_cov : (L, 3, 3) float64, mm^2: their covariances
    sigma_px : float: pixel noise per coordinate, px
    gate_probability : float: probability mass of each view's gate
    max_rms_px : float: largest reprojection RMS of an accepted point, px
    two_view : bool: allow points seen (or kept) in two views only
    projections : ``(mu (C, L, 2), J (C, L, 2, 3))`` of ``predicted`` in every camera, when
        the caller has them already (``CameraStack.project_jacobian``)
    projected_cov : (C, L, 2, 2) float64 or None: ``J P J^T`` of every landmark in every
        view (:func:`core.vision.geometry_kernels.projected_covs`), without the pixel noise
    depth : (C, L) float64 or None: the predictions' depths in every camera, mm
    refine_iterations : int: most Gauss-Newton steps. The reconstruction starts from the
        prediction (no undistortion, no linear step): the reprojection error is nearly
        quadratic around it, and two steps reach the minimum to far below the pixel noise;
        iterating stops once no point moves by more than a micrometre
    partial_sigma_scale : float: pixel noise of a detection whose outline was partly hidden
        (``Detections.partial``), as a multiple of ``sigma_px``; such views weigh less in
        the reconstruction and widen its covariance
    """
    X = np.asarray(predicted, np.float64).reshape(-1, 3)
    P = np.asarray(predicted_cov, np.float64).reshape(-1, 3, 3)
    L, C = X.shape[0], rig.size
    if len(detections) != C:
        raise VisionError(f"expected detections of {C} cameras, got {len(detections)}")
    if P.shape[0] != L:
        raise VisionError(f"predicted_cov has {P.shape[0]} entries for {L} landmarks")
    gate = _chi2_quantile(float(gate_probability), 2)
    idx = np.full((L, C), -1, np.int64)
    uv = np.full((L, C, 2), np.nan)
    scale = np.ones((L, C))
    if L == 0:
        return LandmarkMeasurements(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, np.int64),
                                    np.zeros(0), idx)
    mu_all, J_all = rig.stack.project_jacobian(X) if projections is None else projections
    # projected covariance of every landmark in every view (the pixel noise is added below)
    S_all = projected_covs(J_all, P) if projected_cov is None else projected_cov
    behind = (rig.stack.depth(X) if depth is None else depth) <= 0  # (C, L)
    for c, det in enumerate(detections):
        pix = det.centers_px if isinstance(det, Detections) else np.asarray(det, np.float64)
        pix = np.ascontiguousarray(pix, np.float64).reshape(-1, 2)
        if pix.shape[0] == 0:
            continue
        d2, match, unique = gate_view(S_all[c], mu_all[c], pix, behind[c], sigma_px**2, gate)
        if unique:  # no landmark or point shared
            li = np.flatnonzero(match >= 0)
            pi = match[li]
        else:
            inside = d2 <= gate
            rows = np.flatnonzero(inside.any(axis=1))
            cols = np.flatnonzero(inside.any(axis=0))
            cost = np.where(inside[np.ix_(rows, cols)], d2[np.ix_(rows, cols)], 1e9)
            r, k = linear_sum_assignment(cost)
            ok = cost[r, k] < 1e9
            li, pi = rows[r[ok]], cols[k[ok]]
        if li.size == 0:
            continue
        idx[li, c] = pi
        uv[li, c] = pix[pi]
        if isinstance(det, Detections) and det.partial.any():
            scale[li, c] = np.where(det.partial[pi], partial_sigma_scale, 1.0)
    nv = (idx >= 0).sum(axis=1)
    min_views = 2 if (two_view or C == 2) else 3
    cand = np.flatnonzero(nv >= min_views)
    pts = np.full((L, 3), np.nan)
    cov = np.full((L, 3, 3), np.nan)
    rms = np.full(L, np.nan)
    n_out = np.zeros(L, np.int64)
    if cand.size:
        tri = triangulate(rig.stack, uv[cand], sigma_px=sigma_px, initial=X[cand],
                          initial_projection=(mu_all[:, cand], J_all[:, cand]),
                          iterations=refine_iterations, tol_mm=_TOL_MM,
                          view_sigma_scale=scale[cand])
        good = tri.in_front & (tri.rms_px <= max_rms_px)
        bad3 = ~good & (tri.n_views == 3) & (two_view or C == 2) & tri.in_front
        if np.any(bad3):  # drop each bad triplet's worst view and try the pair
            sub = cand[bad3]
            worst = np.nanargmax(tri.residuals_px[bad3], axis=1)
            uv2 = uv[sub].copy()
            uv2[np.arange(sub.size), worst] = np.nan
            tri2 = triangulate(rig.stack, uv2, sigma_px=sigma_px, initial=X[sub],
                               initial_projection=(mu_all[:, sub], J_all[:, sub]),
                               iterations=refine_iterations, tol_mm=_TOL_MM,
                               view_sigma_scale=scale[sub])
            ok2 = tri2.in_front & (tri2.rms_px <= max_rms_px)
            keep = sub[ok2]
            pts[keep] = tri2.points_world[ok2]
            cov[keep] = tri2.cov[ok2]
            rms[keep] = tri2.rms_px[ok2]
            n_out[keep] = 2
            idx[sub[ok2], worst[ok2]] = -1
            idx[sub[~ok2]] = -1
        sel = cand[good]
        pts[sel] = tri.points_world[good]
        cov[sel] = tri.cov[good]
        rms[sel] = tri.rms_px[good]
        n_out[sel] = tri.n_views[good]
        drop = cand[~good & ~bad3]
        idx[drop] = -1
    idx[n_out == 0] = -1
    return LandmarkMeasurements(pts, cov, n_out, rms, idx)
