"""Calibrating a rig of 2 or 3 cameras from videos of a calibration board.

The steps:

1. **Detection** (:func:`detect_views`): the board's corners in every frame of every camera
   (:class:`core.vision.board_detection.BoardDetector`).
2. **Each camera alone**: ``cv2.calibrateCamera`` on its views, with the principal point at
   the image centre, no tangential terms and ``k1`` only; this gives starting intrinsics and
   the board's pose in each view. Here the views are checked: enough of them, and not all
   with the board in nearly the same orientation (then the focal length cannot be told from
   the distance).
3. **The rig's starting poses**: camera by camera, from the camera already placed with which
   it shares the most frames; the relative pose is the consensus of the per-frame relative
   poses (the one most others agree with within 2 degrees, averaged with them).
4. **One joint bundle adjustment** of every camera (intrinsics and pose) and every board
   pose (:mod:`core.vision.bundle_adjustment`) with a robust loss; then the views whose
   reprojection error is far above the others' (a wrongly decoded marker, a blurred frame)
   and single corners far off are dropped, and the adjustment is run again.

The world frame is the first camera's (x right, y down, z along its optical axis, mm); the
scale is the board's square size.

**The lens model, for long focal lengths.** The rigs here have focal lengths of about
4000 px on 640x480 images (a 9 degree field of view). There, ``k2``, ``k3`` and the
tangential terms move a point at the image corner by hundredths of a pixel: they cannot be
estimated, only traded against the pose, so they are fixed at zero; ``k1`` (about a pixel at
the corner) is estimated. The principal point is nearly equivalent to a small rotation of
the camera and only weakly determined by the data, so it is fixed at the image centre by
default (the camera's rotation absorbs the difference; ``fix_principal_point=False``
estimates it). Measured on the benchmark (3 cameras x 120 frames): fixed, the working volume
is reconstructed to 0.00081 mm RMS and the focal lengths to 0.11 %; estimated, 0.00089 mm
and 0.17 %, with the principal point 12 to 26 px off; on 20 frames it wandered over 100 px.
What the calibration is judged by is that 3D reconstruction (``benchmarks/calibration.py``),
not the intrinsics one by one.

**A symmetric checkerboard** (an odd number of squares both ways) looks the same after a
half turn, so a detector may number its corners from either end, independently in every
view. The numbering of each view is settled against the rig: the relative pose of two cameras
is voted over both numberings of every view, and every view then takes the numbering that
agrees with the board's pose seen by the first camera that saw the frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np

from core.data.board import BoardSpec
from core.data.calibration import CameraCalibration
from core.errors import VisionError
from core.vision.board_detection import BoardDetector, BoardView
from core.vision.bundle_adjustment import (
    INTRINSIC_NAMES,
    LensModel,
    Observations,
    RigSolution,
    bundle_adjust,
    project_observations,
)
from core.vision.camera import Camera
from core.vision.triangulation import triangulate

WORLD_FRAME = ("the first camera's frame ({name}): x right, y down, z along its optical "
               "axis, mm")


class FrameReader(Protocol):
    """What :func:`detect_views` reads frames from (``core.data.CalibrationFrames``)."""

    @property
    def camera_count(self) -> int: ...

    @property
    def frame_count(self) -> int: ...

    def image(self, c: int, k: int) -> np.ndarray: ...


@dataclass(frozen=True)
class RigCalibrationConfig:
    """How the rig is calibrated."""

    lens: LensModel = field(default_factory=LensModel)
    """Which intrinsics are estimated (see :class:`LensModel`)."""
    min_frames: int = 8
    """Fewest frames in which every camera must see the board."""
    min_tilt_spread_deg: float = 5.0
    """The board's orientations in a camera's views must differ by at least this, degrees."""
    outlier_view_factor: float = 4.0
    """A view whose RMS reprojection error exceeds this many times the median view's (and
    ``outlier_floor_px``) is dropped."""
    outlier_floor_px: float = 1.0
    """Views and corners within this reprojection error, px, are never dropped."""
    coverage_grid: tuple[int, int] = (8, 6)
    """Cells across and down in which the image coverage is counted."""
    corner_region: float = 0.15
    """An image corner counts as reached when a board corner lies within this fraction of the
    image's width and height from it."""


@dataclass(frozen=True, eq=False)
class CameraViews:
    """One camera's input: its name, its source (for messages), its image size and views."""

    name: str
    source: str
    width: int
    height: int
    views: dict[int, BoardView]


@dataclass(frozen=True, eq=False)
class RigCalibration:
    """The calibrated rig and the report of how well it fits.

    Attributes
    ----------
    cameras : tuple of CameraCalibration
        World frame = the first camera's; ``frames`` holds the source each came from.
    report : dict
        JSON-ready: per camera RMS, frames, outliers, coverage; triangulation residual.
    residuals : tuple of (M_c, 4) float64 arrays
        Per camera, for every corner used: its detected pixel (x, y) and its reprojection
        residual (dx, dy), px (for the plot).
    warnings : tuple of str
    """

    cameras: tuple[CameraCalibration, ...]
    report: dict[str, Any]
    residuals: tuple[np.ndarray, ...]
    warnings: tuple[str, ...]


def detect_views(frames: FrameReader, board: BoardSpec, *,
                 progress: Callable[[int, int], None] | None = None
                 ) -> list[dict[int, BoardView]]:
    """The board's views in every frame of every camera: per camera ``{frame: view}``."""
    from concurrent.futures import ThreadPoolExecutor

    C, n = frames.camera_count, frames.frame_count
    out: list[dict[int, BoardView]] = [{} for _ in range(C)]
    detectors = [BoardDetector(board) for _ in range(C)]

    def one(c: int, k: int) -> BoardView | None:
        return detectors[c].detect(frames.image(c, k))

    with ThreadPoolExecutor(max_workers=min(C, 2)) as pool:
        for k in range(n):
            views = list(pool.map(lambda c, k=k: one(c, k), range(C)))
            for c, v in enumerate(views):
                if v is not None:
                    out[c][k] = v
            if progress is not None:
                progress(k + 1, n)
    return out


# --------------------------------------------------------------------------- poses


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _consensus(Ts: list[np.ndarray]) -> np.ndarray:
    """The pose most of ``Ts`` agree with (within 2 degrees and 2 % of the distance)."""
    Rs = np.stack([T[:3, :3] for T in Ts])
    ts = np.stack([T[:3, 3] for T in Ts])
    cos = (np.einsum("iab,jab->ij", Rs, Rs) - 1.0) / 2.0  # trace(Ri^T Rj) = sum Ri * Rj
    dt = np.linalg.norm(ts[:, None] - ts[None], axis=2)
    scale = np.maximum(np.linalg.norm(ts, axis=1), 1.0)[:, None]
    agree = (cos > np.cos(np.radians(2.0))) & (dt < 0.02 * scale)
    best = int(np.argmax(agree.sum(axis=1)))
    members = [Ts[j] for j in np.flatnonzero(agree[best])]
    U, _, Vt = np.linalg.svd(sum(T[:3, :3] for T in members))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = np.median(np.stack([T[:3, 3] for T in members]), axis=0)
    return out


def _flip_transform(board: BoardSpec) -> np.ndarray:
    """Board -> board: the half turn that renumbers corner j as N - 1 - j."""
    w, h = board.size_mm
    F = np.diag([-1.0, -1.0, 1.0, 1.0])
    F[:2, 3] = [w, h]
    return F


def _flipped(view: BoardView, board: BoardSpec) -> BoardView:
    ids = board.corner_count - 1 - view.ids
    order = np.argsort(ids)
    return BoardView(ids=ids[order], pixels=view.pixels[order])


def _symmetric(board: BoardSpec) -> bool:
    return board.kind == "checkerboard" and board.squares_x % 2 == 1 \
        and board.squares_y % 2 == 1


# --------------------------------------------------------------------------- the steps


def _single_camera(cam: CameraViews, board: BoardSpec, cfg: RigCalibrationConfig
                   ) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """Starting K, dist (5,) and the board's pose in each view (board -> camera, 4x4)."""
    frames = sorted(cam.views)
    if not frames:
        raise VisionError(f"{cam.source}: the board was never detected in any frame; check "
                          "--board, --squares and --dictionary against the printed board, "
                          "and that the board is in view and in focus")
    if len(frames) < cfg.min_frames:
        raise VisionError(f"{cam.source}: the board was found in only {len(frames)} frames; "
                          f"at least {cfg.min_frames} are needed (move the board through the "
                          "whole view, tilting it)")
    obj = [board.corners_board[cam.views[k].ids].astype(np.float32) for k in frames]
    img = [cam.views[k].pixels.astype(np.float32) for k in frames]
    flags = (cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K2
             | cv2.CALIB_FIX_K3)
    try:
        # Zhang's start (homographies, the principal point at the centre), then refined
        _, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, (cam.width, cam.height),
                                                       None, None, flags=flags)
    except cv2.error as e:
        raise VisionError(f"{cam.source}: OpenCV cannot calibrate this camera from its "
                          f"{len(frames)} views ({e.err})") from None
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise VisionError(f"{cam.source}: the single-camera calibration failed (no finite "
                          "focal length); tilt the board more between frames")
    poses = {k: _pose(r, t) for k, r, t in zip(frames, rvecs, tvecs, strict=True)}
    normals = np.stack([T[:3, 2] for T in poses.values()])
    cosines = np.clip(normals @ normals.T, -1.0, 1.0)
    spread = float(np.degrees(np.arccos(cosines.min())))
    if spread < cfg.min_tilt_spread_deg:
        raise VisionError(f"{cam.source}: the board's orientation differs by at most "
                          f"{spread:.1f} degrees over its {len(frames)} views (nearly parallel: "
                          "the focal length cannot be told from the distance); tilt the board "
                          "by 10 to 40 degrees in different directions")
    return K, dist.reshape(-1)[:5].astype(np.float64), poses


def _pnp(view: BoardView, board: BoardSpec, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    ok, r, t = cv2.solvePnP(board.corners_board[view.ids], view.pixels, K, dist,
                            flags=cv2.SOLVEPNP_ITERATIVE)
    return _pose(r, t)


def _place_cameras(cams: list[CameraViews], poses: list[dict[int, np.ndarray]],
                   flips: list[dict[int, np.ndarray]] | None) -> list[np.ndarray]:
    """Camera poses (world = camera 0 -> camera, 4x4), camera by camera."""
    C = len(cams)
    T_cam: list[np.ndarray | None] = [None] * C
    T_cam[0] = np.eye(4)
    while any(T is None for T in T_cam):
        best: tuple[int, int, int] | None = None
        for p in range(C):
            if T_cam[p] is None:
                continue
            for c in range(C):
                if T_cam[c] is not None:
                    continue
                shared = len(poses[p].keys() & poses[c].keys())
                if best is None or shared > best[0]:
                    best = (shared, p, c)
        assert best is not None
        shared, p, c = best
        if shared < 3:
            raise VisionError(f"{cams[c].source}: the board is seen together with the other "
                              f"cameras in only {shared} frames; at least 3 are needed to "
                              "place this camera in the rig")
        rel = []
        for k in sorted(poses[p].keys() & poses[c].keys()):
            rel.append(poses[c][k] @ _inv(poses[p][k]))
            if flips is not None:
                rel.append(flips[c][k] @ _inv(poses[p][k]))
        T_pc = _consensus(rel)  # camera p -> camera c
        Tp = T_cam[p]
        assert Tp is not None
        T_cam[c] = T_pc @ Tp
    return [T for T in T_cam if T is not None]


def calibrate_rig(cams: Sequence[CameraViews], board: BoardSpec,
                  config: RigCalibrationConfig | None = None) -> RigCalibration:
    """Calibrate the rig from the board's views in each camera (see the module doc).

    Raises
    ------
    VisionError
        Naming the camera's source: the board never or too rarely seen, all its views
        nearly parallel, a camera that never sees the board together with the others.
    """
    t0 = time.perf_counter()
    cfg = config or RigCalibrationConfig()
    cams = list(cams)
    if not 2 <= len(cams) <= 3:
        raise VisionError(f"a rig has 2 or 3 cameras; got {len(cams)}")
    singles = [_single_camera(c, board, cfg) for c in cams]
    poses = [s[2] for s in singles]
    flips = None
    if _symmetric(board):
        flips = [{k: _pnp(_flipped(v, board), board, s[0], s[1]) for k, v in c.views.items()}
                 for c, s in zip(cams, singles, strict=True)]
    T_cam = _place_cameras(cams, poses, flips)
    views = [dict(c.views) for c in cams]
    frames = sorted(set().union(*(v.keys() for v in views)))
    # board poses (board -> world) from the first camera seeing each frame; flips settled
    board_world: dict[int, np.ndarray] = {}
    for k in frames:
        seen = [c for c in range(len(cams)) if k in views[c]]
        ref = seen[0]
        Tw = _inv(T_cam[ref]) @ poses[ref][k]
        board_world[k] = Tw
        if flips is None:
            continue
        for c in seen[1:]:
            predicted = T_cam[c] @ Tw
            if _angle_deg(flips[c][k][:3, :3], predicted[:3, :3]) < _angle_deg(
                    poses[c][k][:3, :3], predicted[:3, :3]):
                views[c][k] = _flipped(views[c][k], board)
    index = {k: i for i, k in enumerate(frames)}
    cam_i, frame_i, pts, px, view_key = [], [], [], [], []
    for c, vs in enumerate(views):
        for k, v in vs.items():
            cam_i.append(np.full(len(v), c))
            frame_i.append(np.full(len(v), index[k]))
            pts.append(board.corners_board[v.ids])
            px.append(v.pixels)
            view_key.append(np.full(len(v), k))
    obs = Observations(np.concatenate(cam_i), np.concatenate(frame_i), np.concatenate(pts),
                       np.concatenate(px))
    obs_frame_number = np.concatenate(view_key)
    intr = np.zeros((len(cams), 9))
    for c, (K, dist, _) in enumerate(singles):
        intr[c, :4] = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        intr[c, 4:] = dist
    intr[:, 4:][:, ~cfg.lens.free()[4:]] = 0.0
    rvec_cam = np.stack([cv2.Rodrigues(T[:3, :3])[0].ravel() for T in T_cam])
    t_cam = np.stack([T[:3, 3] for T in T_cam])
    rvec_cam[0] = 0.0  # the world frame
    t_cam[0] = 0.0
    init = RigSolution(
        intrinsics=intr, rvec_cam=rvec_cam, t_cam=t_cam,
        rvec_board=np.stack([cv2.Rodrigues(board_world[k][:3, :3])[0].ravel() for k in frames]),
        t_board=np.stack([board_world[k][:3, 3] for k in frames]))
    first = bundle_adjust(obs, init, cfg.lens, loss="soft_l1", loss_scale_px=1.0)
    # drop views far above the others, and single corners far off; adjust again
    res = np.linalg.norm(first.residuals_px, axis=1)
    keep = np.ones(len(obs), bool)
    dropped: list[list[int]] = [[] for _ in cams]
    for c in range(len(cams)):
        sel = obs.camera == c
        ks = np.unique(obs_frame_number[sel])
        rms = {int(k): float(np.sqrt(np.mean(res[sel & (obs_frame_number == k)] ** 2)))
               for k in ks}
        med = float(np.median(list(rms.values())))
        limit = max(cfg.outlier_view_factor * med, cfg.outlier_floor_px)
        for k, r in rms.items():
            if r > limit:
                keep[sel & (obs_frame_number == k)] = False
                dropped[c].append(k)
    sigma = float(np.sqrt(np.mean(res[keep] ** 2))) if np.any(keep) else 1.0
    corner_limit = max(5.0 * sigma, cfg.outlier_floor_px)
    keep &= res <= corner_limit
    used_frames = np.unique(obs.frame[keep])
    remap = -np.ones(len(frames), np.int64)
    remap[used_frames] = np.arange(used_frames.size)
    obs2 = obs.subset(keep)
    obs2 = Observations(obs2.camera, remap[obs2.frame], obs2.points_board, obs2.pixels)
    s1 = first.solution
    init2 = RigSolution(s1.intrinsics, s1.rvec_cam, s1.t_cam, s1.rvec_board[used_frames],
                        s1.t_board[used_frames])
    for c in range(len(cams)):
        if not np.any(obs2.camera == c):
            raise VisionError(f"{cams[c].source}: every view of the board was rejected as an "
                              "outlier; the detections do not fit one rig")
    final = bundle_adjust(obs2, init2, cfg.lens, loss="soft_l1",
                          loss_scale_px=max(3.0 * sigma, 0.1))
    sol = final.solution
    frame_numbers = obs_frame_number[keep]
    out_cams = []
    for c, cam in enumerate(cams):
        out_cams.append(CameraCalibration(
            name=cam.name, width=cam.width, height=cam.height, K=sol.K(c), dist=sol.dist(c),
            R=sol.R(c), t=sol.t_cam[c].copy(), frames=cam.source))
    report, residuals, warnings = _report(cams, out_cams, obs2, frame_numbers, final, board,
                                          cfg, dropped, views)
    report["iterations"] = first.iterations + final.iterations
    report["time_s"] = time.perf_counter() - t0
    return RigCalibration(cameras=tuple(out_cams), report=report, residuals=residuals,
                          warnings=tuple(warnings))


# --------------------------------------------------------------------------- the report


def _report(cams: list[CameraViews], out_cams: list[CameraCalibration], obs: Observations,
            frame_numbers: np.ndarray, final: Any, board: BoardSpec,
            cfg: RigCalibrationConfig, dropped: list[list[int]],
            views: list[dict[int, BoardView]]) -> tuple[dict[str, Any], tuple[np.ndarray, ...],
                                                        list[str]]:
    res = project_observations(final.solution, obs) - obs.pixels
    warnings: list[str] = []
    per_cam = []
    residuals = []
    gx, gy = cfg.coverage_grid
    for c, cam in enumerate(cams):
        sel = obs.camera == c
        px = obs.pixels[sel]
        r = res[sel]
        residuals.append(np.hstack([px, r]))
        # coverage: every detected corner, used or not, counts for where the board went
        all_px = np.concatenate([v.pixels for v in cam.views.values()])
        cx = np.clip((all_px[:, 0] / cam.width * gx).astype(int), 0, gx - 1)
        cy = np.clip((all_px[:, 1] / cam.height * gy).astype(int), 0, gy - 1)
        covered = np.zeros((gy, gx), bool)
        covered[cy, cx] = True
        fx, fy = cfg.corner_region * cam.width, cfg.corner_region * cam.height
        reached = {}
        for label, (ox, oy) in (("top_left", (0, 0)), ("top_right", (cam.width, 0)),
                                ("bottom_left", (0, cam.height)),
                                ("bottom_right", (cam.width, cam.height))):
            near = (np.abs(all_px[:, 0] - ox) <= fx) & (np.abs(all_px[:, 1] - oy) <= fy)
            reached[label] = bool(np.any(near))
        missing = [k.replace("_", " ") for k, v in reached.items() if not v]
        if missing:
            warnings.append(f"{cam.source}: the board never reached the image's "
                            f"{' and '.join(missing)} corner{'s' if len(missing) > 1 else ''}; "
                            "the distortion there is extrapolated (move the board into every "
                            "corner of the view)")
        intr = final.solution.intrinsics[c]
        per_cam.append({
            "name": cam.name, "source": cam.source, "image_size": [cam.width, cam.height],
            "frames_detected": len(cam.views),
            "frames_used": int(np.unique(frame_numbers[sel]).size),
            "outlier_frames_dropped": sorted(int(k) for k in dropped[c]),
            "corners_used": int(sel.sum()),
            "reprojection_rms_px": float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))),
            "reprojection_max_px": float(np.max(np.linalg.norm(r, axis=1))),
            "coverage": float(covered.mean()),
            "image_corners_reached": reached,
            "intrinsics": {n: float(v) for n, v in zip(INTRINSIC_NAMES, intr, strict=True)},
        })
    tri = _triangulation_residual(out_cams, obs, frame_numbers, board)
    report = {
        "method": "ChArUco/checkerboard detection, per-camera intrinsics, one joint bundle "
                  "adjustment of every camera and board pose",
        "world_frame": WORLD_FRAME.format(name=cams[0].name),
        "board": board.to_json(),
        "lens_model": {"estimated": [n for n, f in zip(INTRINSIC_NAMES, cfg.lens.free(),
                                                        strict=True) if f],
                       "fixed": [n for n, f in zip(INTRINSIC_NAMES, cfg.lens.free(),
                                                    strict=True) if not f]},
        "frames_total": int(max((max(v) for v in views if v), default=-1) + 1),
        "frames_used": int(np.unique(frame_numbers).size),
        "cameras": per_cam,
        "triangulation": tri,
        "warnings": warnings,
    }
    return report, tuple(residuals), warnings


def rigid_alignment(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation and translation that bring points ``A`` closest to ``B`` (least squares,
    no scale; Kabsch).

    Parameters
    ----------
    A, B : (N, 3) float64: corresponding points

    Returns
    -------
    R : (3, 3) float64, a rotation; t : (3,) float64, with ``R @ A[i] + t ~ B[i]``
    """
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def _triangulation_residual(cams: list[CameraCalibration], obs: Observations,
                            frame_numbers: np.ndarray, board: BoardSpec) -> dict[str, Any]:
    """Board corners seen by 2+ cameras, triangulated with the calibrated rig, against the
    board's true geometry fitted rigidly to them frame by frame: RMS, mm."""
    cameras = [Camera.from_calibration(c) for c in cams]
    C = len(cams)
    pixels, board_pts, frame_of = [], [], []
    for k in np.unique(frame_numbers):
        sel = frame_numbers == k
        keys, inverse = np.unique(obs.points_board[sel] @ np.array([1.0, 1e4, 0.0]),
                                  return_inverse=True)
        pix = np.full((keys.size, C, 2), np.nan)
        pts = np.zeros((keys.size, 3))
        pix[inverse, obs.camera[sel]] = obs.pixels[sel]
        pts[inverse] = obs.points_board[sel]
        multi = np.sum(np.isfinite(pix[:, :, 0]), axis=1) >= 2
        if multi.sum() >= 4:
            pixels.append(pix[multi])
            board_pts.append(pts[multi])
            frame_of.append(np.full(int(multi.sum()), k))
    if not pixels:
        return {"frames": 0, "corners": 0, "rms_mm": None, "max_mm": None}
    X_all = triangulate(cameras, np.concatenate(pixels)).points_world
    which = np.concatenate(frame_of)
    pts_all = np.concatenate(board_pts)
    errors = []
    for k in np.unique(which):
        sel = which == k
        R, t = rigid_alignment(pts_all[sel], X_all[sel])
        errors.append(np.linalg.norm(pts_all[sel] @ R.T + t - X_all[sel], axis=1))
    e = np.concatenate(errors)
    return {"frames": len(errors), "corners": int(e.size),
            "rms_mm": float(np.sqrt(np.mean(e ** 2))), "max_mm": float(e.max())}


def summary_lines(cal: RigCalibration) -> list[str]:
    """The report as lines for a terminal."""
    lines = []
    for c in cal.report["cameras"]:
        i = c["intrinsics"]
        dropped = c["outlier_frames_dropped"]
        shown = ", ".join(map(str, dropped[:8])) + (", ..." if len(dropped) > 8 else "")
        lines.append(f"{c['name']}: reprojection RMS {c['reprojection_rms_px']:.3f} px over "
                     f"{c['frames_used']} frames ({c['corners_used']} corners; "
                     f"{len(dropped)} outlier frames dropped{': ' + shown if dropped else ''}); "
                     f"f = {i['fx']:.1f}, {i['fy']:.1f} px, centre ({i['cx']:.1f}, "
                     f"{i['cy']:.1f}) px, k1 = {i['k1']:.4g}; coverage "
                     f"{100 * c['coverage']:.0f} % of the image")
    tri = cal.report["triangulation"]
    if tri["rms_mm"] is not None:
        lines.append(f"triangulated board corners: {tri['rms_mm']:.4f} mm RMS from the "
                     f"board's shape ({tri['corners']} corners in {tri['frames']} frames; "
                     f"max {tri['max_mm']:.4f} mm)")
    lines.append(f"world frame: {cal.report['world_frame']}")
    return lines


__all__ = ["CameraViews", "FrameReader", "RigCalibration", "RigCalibrationConfig",
           "rigid_alignment",
           "WORLD_FRAME", "calibrate_rig", "detect_views", "summary_lines"]
