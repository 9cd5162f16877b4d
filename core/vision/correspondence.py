"""Trinocular correspondence analysis (the paper's Section 4.2) with a two-view fallback.

Selection procedures, applied in this order:

1. Epipolar pre-selection: a pair ``x_0 <-> x_1`` is a possible match only if its symmetric
   epipolar distance is below ``epipolar_gate_px``.
2. C2 (transfer): for each such pair the intersection of the epipolar lines in view 2
   predicts the third point; every view-2 point within ``transfer_gate_px`` makes a candidate
   triplet. The other two transfers (``1,2 -> 0`` and ``0,2 -> 1``) must agree as well: each
   of the paper's three C2 terms must lie within the gate (not only their sum), so that one
   view cannot compensate another.
3. Prediction gate (optional, with predicted landmark positions ``(L, 3)`` and covariances
   ``(L, 3, 3)``): each landmark is projected into each view with the exact projection
   Jacobian, ``S = J P J^T + sigma_px^2 I``; a 2D point is inside the landmark's uncertainty
   region when its squared Mahalanobis distance is below the chi-square quantile (2 dof) of
   ``gate_probability``. A triplet is kept only if all its points lie in one landmark's
   regions (unless ``keep_unassociated``).
4. Conflicts (one 2D point in several candidates) are settled by C1, the sum of the
   distances between the three two-view reconstructions (mm): candidates are accepted in
   increasing C1 while none of their points is used yet, so every 2D point ends in at most
   one correspondence. With predictions, gated candidates come before ungated ones.
5. Landmarks: each accepted correspondence goes to the landmark whose regions contain it
   with the smallest summed Mahalanobis distance, each landmark at most once.
6. Least-squares reconstruction of the accepted triplets (Gauss-Newton on the reprojection
   error); a correspondence whose reprojection RMS exceeds ``max_rms_px`` or that lies behind
   a camera is dropped.

Two-view fallback (beyond the paper; ``n_views == 2``, larger covariance): points left over
are paired across two views within ``two_view_gate_px`` of the epipolar line. Such a pair
is much more ambiguous than a triplet, so it is accepted only when
- with predictions: both points lie in the regions of a landmark that has no
  correspondence yet (nearest such landmark wins, each landmark once) and whose predicted
  position is certain to ``two_view_max_sigma_mm`` (largest standard deviation): two gates
  along one epipolar line leave a long admissible segment when the region is wide;
- without a prediction: the match is mutually unique (each point has exactly one partner
  within the gate among *all* points of the other view), the point lies in front of both
  cameras, and (``two_view_unpredicted="outside_third"``, the default) the third camera
  could not have seen it (it projects behind that camera or outside its image); a point the
  third camera should have seen but did not is rejected, since its absence there is
  evidence that the pair is false. ``"unique"`` drops that last condition, for callers that
  confirm such points over time (the measurement tracker's tentative tracks).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from core.errors import VisionError
from core.vision.detection import Detections
from core.vision.rig import Rig
from core.vision.triangulation import linear_triangulate, triangulate


@dataclass(frozen=True)
class CorrespondenceConfig:
    """Tunables of the correspondence analysis.

    Attributes
    ----------
    epipolar_gate_px : float
        Pre-selection: largest symmetric epipolar distance of a pair, px.
    transfer_gate_px : float
        C2: largest distance of each transferred position from its point, px.
    max_rms_px : float
        Largest reprojection RMS of an accepted correspondence, px.
    sigma_px : float
        Pixel noise (standard deviation per coordinate), px; for covariances and gates.
    gate_probability : float
        Probability mass of a landmark's uncertainty region (chi-square, 2 dof per view).
    keep_unassociated : bool
        With predictions, also return correspondences outside every landmark's region
        (landmark -1), e.g. to find new markers.
    two_view : bool
        Enable the two-view fallback.
    two_view_gate_px : float
        Fallback: largest symmetric epipolar distance of a pair, px.
    two_view_unpredicted : {"outside_third", "unique"}
        Fallback without a prediction: also require that the third camera could not have
        seen the point ("outside_third"), or only the mutual uniqueness ("unique").
    two_view_max_sigma_mm : float
        Fallback: a landmark takes a two-view point only if the largest standard deviation
        of its predicted position is at most this, mm.
    min_transfer_sin : float
        Below this |sin| of the angle between two epipolar lines, transfer by triangulation.
    refine : bool
        Gauss-Newton refinement of the reconstructed points.
    """

    epipolar_gate_px: float = 2.0
    transfer_gate_px: float = 2.0
    max_rms_px: float = 1.5
    sigma_px: float = 0.15
    gate_probability: float = 0.999
    keep_unassociated: bool = False
    two_view: bool = True
    two_view_gate_px: float = 1.0
    two_view_unpredicted: Literal["outside_third", "unique"] = "outside_third"
    two_view_max_sigma_mm: float = 1.5
    min_transfer_sin: float = 0.05
    refine: bool = True


@dataclass(frozen=True, eq=False)
class Correspondences:
    """The reconstructed measurement points of one frame.

    Attributes
    ----------
    points_world : (N, 3) float64, mm, world frame
    cov : (N, 3, 3) float64, mm^2
    pixel_index : (N, C) int64: index of the 2D point in each camera's detections, -1 unused.
    n_views : (N,) int64: 3 for triplets, 2 for the fallback.
    rms_px : (N,) float64, px: reprojection RMS.
    landmark : (N,) int64: index of the predicted landmark it was gated to, -1 for none.
    c1_mm : (N,) float64, mm: the C1 cost (NaN for two-view points).
    """

    points_world: np.ndarray
    cov: np.ndarray
    pixel_index: np.ndarray
    n_views: np.ndarray
    rms_px: np.ndarray
    landmark: np.ndarray
    c1_mm: np.ndarray

    def __len__(self) -> int:
        return int(self.points_world.shape[0])

    @staticmethod
    def empty(n_cameras: int) -> Correspondences:
        return Correspondences(np.zeros((0, 3)), np.zeros((0, 3, 3)),
                               np.zeros((0, n_cameras), np.int64), np.zeros(0, np.int64),
                               np.zeros(0), np.zeros(0, np.int64), np.zeros(0))


@functools.lru_cache(maxsize=64)
def _chi2_quantile(p: float, dof: int) -> float:
    # scipy's ppf costs ~0.2 ms a call; the tracking loop asks for the same few every frame
    from scipy.stats import chi2

    return float(chi2.ppf(p, dof))


def _as_pixels(d: Detections | np.ndarray) -> np.ndarray:
    arr = d.centers_px if isinstance(d, Detections) else np.asarray(d, np.float64)
    arr = arr.reshape(-1, 2) if arr.size else np.zeros((0, 2))
    if not np.all(np.isfinite(arr)):
        raise VisionError("detections hold non-finite pixel coordinates")
    return arr


def prediction_gates(rig: Rig, pixels: Sequence[np.ndarray], predicted: np.ndarray,
                     predicted_cov: np.ndarray, sigma_px: float, gate_probability: float
                     ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Squared Mahalanobis distances of every 2D point to every projected landmark.

    Parameters
    ----------
    pixels : sequence of C (n_c, 2) float64, px, measured image
    predicted : (L, 3) float64, mm, world frame
    predicted_cov : (L, 3, 3) float64, mm^2
    sigma_px, gate_probability : float

    Returns
    -------
    d2 : list of C (L, n_c) float64 (inf where the landmark is behind the camera)
    inside : list of C (L, n_c) bool: inside the landmark's uncertainty region.
    """
    X = np.asarray(predicted, np.float64).reshape(-1, 3)
    P = np.asarray(predicted_cov, np.float64).reshape(-1, 3, 3)
    if P.shape[0] != X.shape[0]:
        raise VisionError(f"predicted_cov has {P.shape[0]} entries for {X.shape[0]} landmarks")
    g = _chi2_quantile(gate_probability, 2)
    d2s, ins = [], []
    for cam, uv in zip(rig.cameras, pixels, strict=True):
        mu, J = cam.project_jacobian(X)
        S = J @ P @ np.swapaxes(J, 1, 2) + sigma_px**2 * np.eye(2)
        Sinv = np.linalg.inv(S)
        diff = uv[None, :, :] - mu[:, None, :]
        d2 = np.einsum("lni,lij,lnj->ln", diff, Sinv, diff)
        d2[cam.depth(X) <= 0] = np.inf
        d2s.append(d2)
        ins.append(d2 <= g)
    return d2s, ins


def find_correspondences(
    rig: Rig,
    detections: Sequence[Detections | np.ndarray],
    config: CorrespondenceConfig | None = None,
    *,
    predicted: np.ndarray | None = None,
    predicted_cov: np.ndarray | None = None,
) -> Correspondences:
    """Find and reconstruct the correspondences of one frame.

    Parameters
    ----------
    rig : Rig
    detections : sequence of C Detections or (n_c, 2) float64 arrays, px, measured image
    config : CorrespondenceConfig
    predicted : (L, 3) float64, mm, world frame, or None
        Predicted landmark positions; enables the prediction gate.
    predicted_cov : (L, 3, 3) float64, mm^2, or None
        Their covariances (required with ``predicted``).

    Returns
    -------
    Correspondences
    """
    cfg = config or CorrespondenceConfig()
    C = rig.size
    if len(detections) != C:
        raise VisionError(f"expected detections of {C} cameras, got {len(detections)}")
    pix = [_as_pixels(d) for d in detections]
    norm = [cam.undistort_points(p) for cam, p in zip(rig.cameras, pix, strict=True)]
    ideal = [(np.hstack([x, np.ones((x.shape[0], 1))]) @ cam.K.T)[:, :2]
             for cam, x in zip(rig.cameras, norm, strict=True)]
    gated = predicted is not None
    if gated:
        if predicted_cov is None:
            raise VisionError("predicted_cov is required with predicted positions")
        d2, inside = prediction_gates(rig, pix, np.asarray(predicted), predicted_cov, cfg.sigma_px,
                                      cfg.gate_probability)
        n_land = d2[0].shape[0]
    else:
        d2, inside, n_land = [], [], 0
    used = [np.zeros(p.shape[0], bool) for p in pix]
    rows: list[tuple[np.ndarray, int, float]] = []  # (index per camera, landmark, c1)
    land_taken = np.zeros(n_land, bool)

    if C == 3 and all(p.shape[0] for p in pix):
        rows += _triplets(rig, cfg, pix, norm, ideal, d2, inside, used, land_taken, gated)
    if cfg.two_view or C == 2:
        blocked = land_taken.copy()
        if gated:
            sig2 = np.linalg.eigvalsh(np.asarray(predicted_cov, np.float64).reshape(-1, 3, 3))
            blocked |= sig2[:, -1] > cfg.two_view_max_sigma_mm**2
        rows += _pairs(rig, cfg, pix, norm, ideal, d2, inside, used, blocked, gated)
    if not rows:
        return Correspondences.empty(C)
    idx = np.array([r[0] for r in rows], np.int64)
    land = np.array([r[1] for r in rows], np.int64)
    c1 = np.array([r[2] for r in rows], np.float64)
    uv = np.full((idx.shape[0], C, 2), np.nan)
    nn = np.full((idx.shape[0], C, 2), np.nan)
    for c in range(C):
        sel = idx[:, c] >= 0
        uv[sel, c] = pix[c][idx[sel, c]]
        nn[sel, c] = norm[c][idx[sel, c]]
    tri = triangulate(rig.cameras, uv, sigma_px=cfg.sigma_px, refine=cfg.refine, normalized=nn)
    ok = tri.in_front & (tri.rms_px <= cfg.max_rms_px)
    return Correspondences(points_world=tri.points_world[ok], cov=tri.cov[ok],
                           pixel_index=idx[ok], n_views=tri.n_views[ok], rms_px=tri.rms_px[ok],
                           landmark=land[ok], c1_mm=c1[ok])


def _assign_landmarks(cand_pts: list[np.ndarray], d2: list[np.ndarray],
                      inside: list[np.ndarray], views: Sequence[int]) -> tuple[np.ndarray,
                                                                            np.ndarray]:
    """(M, L) cost of candidate m for landmark l (inf outside the regions)."""
    cost = None
    ok = None
    for v, pts in zip(views, cand_pts, strict=True):
        c = d2[v][:, pts].T
        o = inside[v][:, pts].T
        cost = c if cost is None else cost + c
        ok = o if ok is None else ok & o
    assert cost is not None and ok is not None
    return np.where(ok, cost, np.inf), ok


def _triplets(rig: Rig, cfg: CorrespondenceConfig, pix: list[np.ndarray],
              norm: list[np.ndarray], ideal: list[np.ndarray], d2: list[np.ndarray],
              inside: list[np.ndarray], used: list[np.ndarray], land_taken: np.ndarray,
              gated: bool) -> list[tuple[np.ndarray, int, float]]:
    D01 = rig.epipolar_distance(0, 1, ideal[0], ideal[1])
    a, b = np.nonzero(D01 <= cfg.epipolar_gate_px)
    if a.size == 0:
        return []
    p2, _ = rig.transfer(0, 1, 2, ideal[0][a], ideal[1][b], min_sin=cfg.min_transfer_sin)
    dist2 = np.linalg.norm(p2[:, None, :] - ideal[2][None, :, :], axis=2)
    ii, c = np.nonzero(dist2 <= cfg.transfer_gate_px)
    if ii.size == 0:
        return []
    a, b = a[ii], b[ii]
    t0, _ = rig.transfer(1, 2, 0, ideal[1][b], ideal[2][c], min_sin=cfg.min_transfer_sin)
    t1, _ = rig.transfer(0, 2, 1, ideal[0][a], ideal[2][c], min_sin=cfg.min_transfer_sin)
    e0 = np.linalg.norm(t0 - ideal[0][a], axis=1)
    e1 = np.linalg.norm(t1 - ideal[1][b], axis=1)
    e2 = dist2[ii, c]
    keep = (e0 <= cfg.transfer_gate_px) & (e1 <= cfg.transfer_gate_px)
    a, b, c = a[keep], b[keep], c[keep]
    if a.size == 0:
        return []
    cams = rig.cameras
    X01 = linear_triangulate([cams[0], cams[1]], np.stack([norm[0][a], norm[1][b]], 1))
    X12 = linear_triangulate([cams[1], cams[2]], np.stack([norm[1][b], norm[2][c]], 1))
    X02 = linear_triangulate([cams[0], cams[2]], np.stack([norm[0][a], norm[2][c]], 1))
    c1 = (np.linalg.norm(X01 - X12, axis=1) + np.linalg.norm(X12 - X02, axis=1)
          + np.linalg.norm(X01 - X02, axis=1))
    c1 = np.where(np.isfinite(c1), c1, np.inf)
    del e2
    if gated:
        cost, ok = _assign_landmarks([a, b, c], d2, inside, (0, 1, 2))
        in_any: np.ndarray = np.asarray(ok.any(axis=1))
        if not cfg.keep_unassociated:
            a, b, c, c1, cost = a[in_any], b[in_any], c[in_any], c1[in_any], cost[in_any]
            in_any = in_any[in_any]
        order = np.lexsort((c1, ~in_any))
    else:
        cost = np.zeros((a.size, 0))
        order = np.argsort(c1, kind="stable")
    accepted = []
    for m in order:
        if not np.isfinite(c1[m]) or used[0][a[m]] or used[1][b[m]] or used[2][c[m]]:
            continue
        used[0][a[m]] = used[1][b[m]] = used[2][c[m]] = True
        accepted.append(m)
    out = []
    acc = np.array(accepted, np.int64)
    land = np.full(acc.size, -1, np.int64)
    if gated and acc.size:
        sub = cost[acc]
        for k in np.argsort(sub, axis=None, kind="stable"):
            m, lm = divmod(int(k), sub.shape[1])
            if not np.isfinite(sub[m, lm]):
                break
            if land[m] >= 0 or land_taken[lm]:
                continue
            land[m] = lm
            land_taken[lm] = True
    for k, m in enumerate(acc):
        if gated and land[k] < 0 and not cfg.keep_unassociated:
            used[0][a[m]] = used[1][b[m]] = used[2][c[m]] = False
            continue
        out.append((np.array([a[m], b[m], c[m]]), int(land[k]), float(c1[m])))
    return out


def _pairs(rig: Rig, cfg: CorrespondenceConfig, pix: list[np.ndarray], norm: list[np.ndarray],
           ideal: list[np.ndarray], d2: list[np.ndarray], inside: list[np.ndarray],
           used: list[np.ndarray], land_taken: np.ndarray, gated: bool
           ) -> list[tuple[np.ndarray, int, float]]:
    C = rig.size
    cams = rig.cameras
    cands = []  # (cost, i, j, a, b, landmark)
    for i in range(C):
        for j in range(i + 1, C):
            if pix[i].shape[0] == 0 or pix[j].shape[0] == 0:
                continue
            D = rig.epipolar_distance(i, j, ideal[i], ideal[j])
            near = D <= cfg.two_view_gate_px
            a, b = np.nonzero(near & ~used[i][:, None] & ~used[j][None, :])
            if a.size == 0:
                continue
            X = linear_triangulate([cams[i], cams[j]], np.stack([norm[i][a], norm[j][b]], 1))
            front = np.isfinite(X).all(axis=1)
            Xf = np.where(front[:, None], X, 0.0)
            front &= (cams[i].depth(Xf) > 0) & (cams[j].depth(Xf) > 0)
            if gated:
                cost, ok = _assign_landmarks([a, b], d2, inside, (i, j))
                cost[:, land_taken] = np.inf
                for m, lm in zip(*np.nonzero(np.isfinite(cost) & front[:, None]), strict=True):
                    cands.append((float(cost[m, lm]), i, j, int(a[m]), int(b[m]), int(lm)))
            if not gated or cfg.keep_unassociated:
                unique = (near.sum(axis=1)[a] == 1) & (near.sum(axis=0)[b] == 1)
                ks = [k for k in range(C) if k not in (i, j)]
                seen_by_third = np.zeros(a.size, bool)
                for k in ks:
                    uvk = cams[k].project(Xf)
                    seen_by_third |= (cams[k].depth(Xf) > 0) & cams[k].in_image(uvk)
                ok = unique & front
                if cfg.two_view_unpredicted == "outside_third":
                    ok &= ~seen_by_third
                if gated:
                    ok &= ~np.any(np.isfinite(_assign_landmarks([a, b], d2, inside, (i, j))[0]),
                                  axis=1)
                for m in np.flatnonzero(ok):
                    # ungated pairs rank after every gated one
                    cands.append((1e12 + float(D[a[m], b[m]]), i, j, int(a[m]), int(b[m]), -1))
    cands.sort(key=lambda t: t[0])
    out = []
    for _, i, j, a_, b_, lm in cands:
        if used[i][a_] or used[j][b_] or (lm >= 0 and land_taken[lm]):
            continue
        used[i][a_] = used[j][b_] = True
        if lm >= 0:
            land_taken[lm] = True
        idx = np.full(C, -1, np.int64)
        idx[i], idx[j] = a_, b_
        out.append((idx, lm, float("nan")))
    return out
