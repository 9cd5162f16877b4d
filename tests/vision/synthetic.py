"""Synthetic rigs and images with known geometry for the vision tests (not a test module)."""

from __future__ import annotations

import cv2
import numpy as np

from core.vision.camera import Camera
from core.vision.rig import Rig

MARKER_BGR = (40, 180, 60)      # inside the default MarkerSpec HSV range
TISSUE_BGR = (60, 60, 170)      # reddish, outside it
HIGHLIGHT_BGR = (250, 250, 250)


def look_at(center: np.ndarray, target: np.ndarray,
            up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R (world -> camera) and t of a camera at ``center`` looking at ``target``."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def make_rig(*, distortion: bool = True, n: int = 3, distance_mm: float = 300.0,
             f_px: float = 800.0, elevation_deg: float = 55.0) -> Rig:
    """A surround rig of ``n`` cameras around the origin, 120 degrees apart."""
    cams = []
    dists = [np.array([-0.12, 0.05, 0.001, -0.0015, -0.01]),
             np.array([0.08, -0.03, -0.001, 0.001]),
             np.array([-0.05, 0.02, 0.0005, 0.0007, 0.0, 0.01, 0.0, 0.0])]
    el = np.deg2rad(elevation_deg)
    for k in range(n):
        az = np.deg2rad(30.0 + 120.0 * k)
        c = distance_mm * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        R, t = look_at(c, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        K = np.array([[f_px, 0, 320.0 + 3 * k], [0, f_px * 1.01, 240.0 - 2 * k], [0, 0, 1]])
        cams.append(Camera(f"cam{k}", 640, 480, K, dists[k] if distortion else np.zeros(0), R, t))
    return Rig(cams)


def disk_outline(center: np.ndarray, normal: np.ndarray, diameter_mm: float,
                 n: int = 128) -> np.ndarray:
    """(n, 3) points on the rim of a 3D disk, mm."""
    nrm = normal / np.linalg.norm(normal)
    a = np.cross(nrm, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(nrm, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(nrm, a)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return center + 0.5 * diameter_mm * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b)


def render(cam: Camera, centers: np.ndarray, normals: np.ndarray | None = None, *,
           diameter_mm: float = 5.0, ss: int = 8, noise: float = 0.0, seed: int = 0,
           highlights: list[tuple[np.ndarray, float]] | None = None) -> np.ndarray:
    """Anti-aliased image of 3D marker disks (supersampled ``ss`` times, area-averaged).

    ``highlights``: (centre_px (2,), radius_px) white circles drawn over the markers.
    """
    H, W = cam.height, cam.width
    big = np.empty((H * ss, W * ss, 3), np.uint8)
    big[:] = TISSUE_BGR
    shift = 4
    for k, X in enumerate(np.asarray(centers).reshape(-1, 3)):
        nrm = (cam.center_world - X) if normals is None else normals[k]
        rim = disk_outline(X, nrm, diameter_mm)
        if np.any(cam.depth(rim) <= 0):
            continue
        uv = cam.project(rim)
        hi = ((uv + 0.5) * ss - 0.5) * (1 << shift)
        cv2.fillPoly(big, [np.round(hi).astype(np.int32)], MARKER_BGR, lineType=cv2.LINE_8,
                     shift=shift)
    for ctr, rad in highlights or []:
        hi = ((np.asarray(ctr) + 0.5) * ss - 0.5) * (1 << shift)
        cv2.circle(big, tuple(int(v) for v in np.round(hi)), int(round(rad * ss * (1 << shift))),
                   HIGHLIGHT_BGR, -1, lineType=cv2.LINE_8, shift=shift)
    img = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
    if noise > 0:
        rng = np.random.default_rng(seed)
        img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    return img


def marker_field(n: int = 26, seed: int = 0, spread_mm: float = 30.0,
                 spacing_mm: float = 8.0) -> np.ndarray:
    """(n, 3) marker centres on a gently curved surface near the origin, >= spacing apart."""
    rng = np.random.default_rng(seed)
    pts: list[np.ndarray] = []
    for _ in range(100000):
        if len(pts) == n:
            return np.array(pts)
        p = rng.uniform(-spread_mm, spread_mm, 2)
        if all(np.linalg.norm(p - q[:2]) > spacing_mm for q in pts):
            pts.append(np.array([p[0], p[1], 0.004 * (p @ p)]))
    raise ValueError(f"cannot place {n} markers {spacing_mm} mm apart in +-{spread_mm} mm")
