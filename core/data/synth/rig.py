"""The synthetic camera rig (the paper's surround trinocular setup) and per-pixel rays.

Cameras stand on a circle around the vertical axis, 120 degrees apart, each ``distance_mm``
from the apex and tilted ``tilt_deg`` from the vertical, so that their optical axes cross at
about 70 degrees. Each camera's pose, intrinsics and distortion are jittered by the seed, as
a real rig would be. Image "down" is the projection of world -z, so the patch's far side is
at the top of every image.

Rays are the exact inverse of the written calibration, distortion included: the pixel centres
are undistorted iteratively until they reproject to 1e-9 px, so rendering by ray-casting
each pixel is consistent with ``cv2.projectPoints`` on the written ``K, dist, R, t``.
"""

from __future__ import annotations

import cv2
import numpy as np

from core.data.recording import CameraCalibration
from core.data.synth.config import RigConfig

# EPS is the reprojection error in pixels; COUNT bounds the iterations
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9)


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    rvec = np.asarray(axis, np.float64) * angle
    return cv2.Rodrigues(rvec)[0]


def make_rig(cfg: RigConfig, rng: np.random.Generator) -> list[CameraCalibration]:
    """The cameras of the rig, named ``cam0``, ``cam1``, ... with frames ``camN.mp4``."""
    if cfg.camera_count not in (2, 3):
        raise ValueError(f"camera_count must be 2 or 3, got {cfg.camera_count}")
    cams: list[CameraCalibration] = []
    tilt = np.deg2rad(cfg.tilt_deg)
    for i in range(cfg.camera_count):
        az = np.deg2rad(cfg.azimuth0_deg + 120.0 * i)
        centre = cfg.distance_mm * np.array(
            [np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        centre = centre + rng.normal(0.0, cfg.pose_jitter_mm, 3)
        target = rng.normal(0.0, 1.5, 3) * np.array([1.0, 1.0, 0.3])
        z_c = target - centre
        z_c /= np.linalg.norm(z_c)
        down = np.array([0.0, 0.0, -1.0])
        y_c = down - (down @ z_c) * z_c
        y_c /= np.linalg.norm(y_c)
        x_c = np.cross(y_c, z_c)
        R = np.stack([x_c, y_c, z_c])
        jitter_axis = rng.normal(size=3)
        jitter_axis /= np.linalg.norm(jitter_axis)
        R = _rotation_about(jitter_axis, np.deg2rad(cfg.angle_jitter_deg)
                            * rng.uniform(0.3, 1.0)) @ R
        t = -R @ centre
        fx = cfg.focal_px * (1.0 + rng.normal(0.0, 0.01))
        fy = fx * (1.0 + rng.normal(0.0, 0.002))
        cx = (cfg.width - 1) / 2.0 + rng.uniform(-5.0, 5.0)
        cy = (cfg.height - 1) / 2.0 + rng.uniform(-5.0, 5.0)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        if cfg.calibration == "P":
            dist = np.zeros(0)
        else:
            dist = np.asarray(cfg.distortion, np.float64) * rng.uniform(0.85, 1.15, 5)
        cams.append(CameraCalibration(
            name=f"cam{i}", width=cfg.width, height=cfg.height, K=K, dist=dist, R=R, t=t,
            frames=f"cam{i}.mp4", source=cfg.calibration))
    return cams


def pixel_rays(cam: CameraCalibration, px: np.ndarray) -> np.ndarray:
    """Unit viewing rays in the world frame through distorted pixel positions.

    Parameters
    ----------
    cam : CameraCalibration
        The camera.
    px : (N, 2) float64
        Pixel positions (x right, y down; (0, 0) is the centre of the top-left pixel).

    Returns
    -------
    (N, 3) float64
        Unit directions, world frame, from the camera centre.
    """
    px = np.asarray(px, np.float64).reshape(-1, 2)
    if cam.dist.size and np.any(cam.dist != 0):
        und = undistort_normalized(px, cam.K, cam.dist)
    else:
        und = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, None).reshape(-1, 2)
    inv = 1.0 / np.sqrt(und[:, 0] ** 2 + und[:, 1] ** 2 + 1.0)
    xc, yc = und[:, 0] * inv, und[:, 1] * inv
    R = cam.R
    # world direction = R^T [xc, yc, inv]
    return np.stack([R[0, i] * xc + R[1, i] * yc + R[2, i] * inv for i in range(3)], axis=1)


def undistort_normalized(px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Normalised undistorted coordinates (N, 2) of distorted pixels ``px`` (N, 2).

    Vectorised fixed-point inversion of OpenCV's model for (k1, k2, p1, p2[, k3]), iterated
    until the distorted image of the result matches ``px`` to 1e-9 px; other coefficient
    counts go to ``cv2.undistortPoints`` with the same tolerance.
    """
    if dist.size not in (4, 5):
        pts = np.ascontiguousarray(px, np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, K, dist, None, None, None,
                                   _UNDISTORT_CRITERIA).reshape(-1, 2)
    k1, k2, p1, p2 = dist[:4]
    k3 = dist[4] if dist.size == 5 else 0.0
    xd = (px[:, 0] - K[0, 2] - K[0, 1] * (px[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    yd = (px[:, 1] - K[1, 2]) / K[1, 1]
    x, y = xd.copy(), yd.copy()
    tol = 1e-9 / max(K[0, 0], K[1, 1])
    for _ in range(60):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        ex = x * radial + dx - xd
        ey = y * radial + dy - yd
        if max(np.abs(ex).max(), np.abs(ey).max()) < tol:
            break
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    return np.stack([x, y], axis=1)


def project(cam: CameraCalibration, points_world: np.ndarray) -> np.ndarray:
    """Distorted pixel positions (N, 2) of world points (N, 3), mm (``cv2.projectPoints``)."""
    rvec = cv2.Rodrigues(cam.R)[0]
    dist = cam.dist if cam.dist.size else np.zeros(5)
    pts = np.ascontiguousarray(points_world, np.float64).reshape(-1, 1, 3)
    uv, _ = cv2.projectPoints(pts, rvec, cam.t.astype(np.float64), cam.K, dist)
    return uv.reshape(-1, 2)
