"""The surgical instrument: a grey shaft (a capsule: cylinder with a hemispherical tip).

The shaft's axis starts at the tip ``T`` and runs toward the handle along ``e`` (rising by
``axis_rise_deg``), far beyond the field. During the sweep it translates across the field
perpendicular to its own horizontal direction, ``height_mm`` above the apex, so that by
parallax it hides different markers in different cameras.

The same closest-approach geometry serves the renderer (distance of each viewing ray to the
axis) and the ground truth (the fraction of each marker disk whose line of sight to a camera
passes within the shaft radius).
"""

from __future__ import annotations

import numpy as np

from core.data.synth.config import InstrumentConfig


def instrument_pose(cfg: InstrumentConfig, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                       np.ndarray]:
    """Tip positions, axis direction and presence over time.

    Parameters
    ----------
    cfg : InstrumentConfig
        The instrument.
    t_s : (T,) float64
        Times, s.

    Returns
    -------
    tip : (T, 3) float64, mm, world frame
    axis : (3,) float64, unit, from the tip toward the handle
    present : (T,) bool
    """
    a = np.deg2rad(cfg.axis_deg)
    r = np.deg2rad(cfg.axis_rise_deg)
    e = np.array([np.cos(a) * np.cos(r), np.sin(a) * np.cos(r), np.sin(r)])
    e_h = np.array([np.cos(a), np.sin(a), 0.0])
    perp = np.array([-np.sin(a), np.cos(a), 0.0])
    t = np.asarray(t_s, np.float64)
    span = max(cfg.sweep_end_s - cfg.sweep_start_s, 1e-9)
    prog = np.clip((t - cfg.sweep_start_s) / span, 0.0, 1.0)
    offset = (2.0 * prog - 1.0) * cfg.sweep_half_width_mm
    base = np.array([0.0, 0.0, cfg.height_mm]) - cfg.tip_reach_mm * e_h
    tip = base[None, :] + offset[:, None] * perp[None, :]
    present = cfg.enabled & (t >= cfg.sweep_start_s) & (t <= cfg.sweep_end_s)
    return tip, e, present


def ray_axis_closest(origin: np.ndarray, dirs: np.ndarray, tip: np.ndarray,
                     axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest approach of rays ``origin + s d`` to the half-line ``tip + u e`` (u >= 0).

    Parameters
    ----------
    origin : (3,) float
        Ray origin (camera centre), mm.
    dirs : (N, 3) float
        Unit ray directions.
    tip : (3,) float
        Tip of the axis, mm.
    axis : (3,) float
        Unit axis direction from the tip toward the handle.

    Returns
    -------
    s : (N,) ray parameter of the closest point, mm
    v : (N, 3) vector from the axis to the ray at the closest approach, mm
    on_cylinder : (N,) bool, False where the tip (u = 0) is closest
    """
    w0 = (origin - tip).astype(dirs.dtype)
    e = axis.astype(dirs.dtype)
    bd = dirs @ e
    dw = dirs @ w0
    ew = np.dtype(dirs.dtype).type(e @ w0)
    den = np.maximum(1.0 - bd * bd, 1e-9)
    s = (bd * ew - dw) / den
    u = ew + s * bd
    on_cyl = u > 0.0
    s = np.where(on_cyl, s, -dw)
    u = np.where(on_cyl, u, 0.0)
    v = w0[None, :] + s[:, None] * dirs - u[:, None] * e[None, :]
    return s, v, on_cyl


def covered_fraction(cam_center: np.ndarray, points: np.ndarray, tip: np.ndarray,
                     axis: np.ndarray, radius_mm: float) -> np.ndarray:
    """Fraction of sample points hidden from the camera by the shaft.

    Parameters
    ----------
    cam_center : (3,) float64
        Camera centre, mm, world frame.
    points : (M, K, 3) float64
        K sample points on each of M marker disks, mm, world frame.
    tip : (3,) float64
        Tip position, mm.
    axis : (3,) float64
        Unit axis direction.
    radius_mm : float
        Shaft radius, mm.

    Returns
    -------
    (M,) float64 in 0..1
    """
    seg = points - cam_center
    length = np.linalg.norm(seg, axis=-1)
    d = seg / length[..., None]
    s, v, _ = ray_axis_closest(cam_center, d.reshape(-1, 3), tip, axis)
    s = s.reshape(length.shape)
    dist = np.linalg.norm(v, axis=-1).reshape(length.shape)
    blocked = (dist < radius_mm) & (s > 0.0) & (s < length)
    return blocked.mean(axis=-1)


def disk_samples(centers: np.ndarray, normals: np.ndarray, radius_mm: float,
                 count: int = 32) -> np.ndarray:
    """Equal-area sample points on marker disks (sunflower pattern).

    Parameters
    ----------
    centers, normals : (..., 3) float64
        Disk centres (mm) and unit normals.
    radius_mm : float
        Disk radius, mm.
    count : int
        Samples per disk.

    Returns
    -------
    (..., count, 3) float64, mm
    """
    ref = np.where(np.abs(normals[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]),
                   np.array([0.0, 1.0, 0.0]))
    e1 = np.cross(normals, ref)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(normals, e1)
    k = np.arange(count)
    r = radius_mm * np.sqrt((k + 0.5) / count)
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    c = (r * np.cos(phi))[:, None]
    s = (r * np.sin(phi))[:, None]
    return centers[..., None, :] + c * e1[..., None, :] + s * e2[..., None, :]
