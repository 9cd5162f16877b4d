"""Reconstruction of 3D points from 2 or 3 views: linear least squares, then Gauss-Newton.

Linear step (the paper's Section 4.1): for every view ``c`` of a point with normalized
undistorted coordinates ``(x, y)`` and ``P_c = [R_c | t_c]`` the two rows
``(x r3 - r1) . X = t1 - x t3`` and ``(y r3 - r2) . X = t2 - y t3`` are stacked, and the
inhomogeneous least-squares problem is solved for all points at once with batched 3x3 normal
equations (``np.linalg.solve`` on an (N, 3, 3) stack). Working in normalized coordinates (not
pixels) keeps the system well conditioned; a missing view simply contributes no rows.

Refinement: Gauss-Newton on the reprojection error in the *measured* (distorted) pixels, using
the camera's exact projection Jacobian. Its normal matrix gives the covariance of the point
for isotropic pixel noise ``sigma_px``: ``cov = sigma_px^2 (J^T J)^-1`` (first-order
propagation, checked against Monte Carlo in the tests).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.errors import VisionError
from core.vision.camera import Camera, CameraStack, stack_of
from core.vision.geometry_kernels import gauss_newton


@dataclass(frozen=True, eq=False)
class Triangulation:
    """Reconstructed points with their quality.

    Attributes
    ----------
    points_world : (N, 3) float64, mm, world frame
    residuals_px : (N, C) float64, px: reprojection error norm per view; NaN where unused.
    rms_px : (N,) float64, px: RMS of the per-view reprojection errors.
    cov : (N, 3, 3) float64, mm^2: covariance from the pixel noise.
    n_views : (N,) int64: views used.
    in_front : (N,) bool: the point lies in front of every camera that saw it.
    """

    points_world: np.ndarray
    residuals_px: np.ndarray
    rms_px: np.ndarray
    cov: np.ndarray
    n_views: np.ndarray
    in_front: np.ndarray


def linear_triangulate(
    cameras: Sequence[Camera], normalized: np.ndarray, used: np.ndarray | None = None
) -> np.ndarray:
    """Batched linear least-squares triangulation.

    Parameters
    ----------
    cameras : sequence of C Camera
    normalized : (N, C, 2) float64
        Normalized undistorted coordinates of each point in each view (any value where unused).
    used : (N, C) bool or None
        Which views each point uses (at least two); all when None.

    Returns
    -------
    (N, 3) float64, mm, world frame. NaN where fewer than two views are used or the rays
    are parallel.
    """
    x = np.asarray(normalized, np.float64)
    n, c = x.shape[0], x.shape[1]
    if c != len(cameras):
        raise VisionError(f"normalized has {c} views for {len(cameras)} cameras")
    if used is None:
        used = np.ones((n, c), bool)
    Rs = np.stack([cam.R for cam in cameras])  # (C, 3, 3)
    ts = np.stack([cam.t for cam in cameras])  # (C, 3)
    w = used.astype(np.float64)
    xs = np.where(used, x[..., 0], 0.0)
    ys = np.where(used, x[..., 1], 0.0)
    # rows: (x r3 - r1), (y r3 - r2); right-hand sides t1 - x t3, t2 - y t3
    A1 = xs[..., None] * Rs[None, :, 2, :] - Rs[None, :, 0, :]  # (N, C, 3)
    A2 = ys[..., None] * Rs[None, :, 2, :] - Rs[None, :, 1, :]
    b1 = ts[None, :, 0] - xs * ts[None, :, 2]
    b2 = ts[None, :, 1] - ys * ts[None, :, 2]
    A1 = A1 * w[..., None]
    A2 = A2 * w[..., None]
    b1 = b1 * w
    b2 = b2 * w
    M = np.einsum("nci,ncj->nij", A1, A1) + np.einsum("nci,ncj->nij", A2, A2)
    r = np.einsum("nci,nc->ni", A1, b1) + np.einsum("nci,nc->ni", A2, b2)
    ok = used.sum(axis=1) >= 2
    det = np.linalg.det(M)
    scale = np.einsum("nii->n", M) ** 3
    ok &= np.abs(det) > 1e-14 * np.maximum(scale, 1e-300)
    out = np.full((n, 3), np.nan)
    if np.any(ok):
        out[ok] = np.linalg.solve(M[ok], r[ok][..., None])[..., 0]
    return out


def triangulate(
    cameras: Sequence[Camera] | CameraStack,
    pixels: np.ndarray,
    *,
    sigma_px: float = 0.3,
    refine: bool = True,
    iterations: int = 3,
    normalized: np.ndarray | None = None,
    initial: np.ndarray | None = None,
    initial_projection: tuple[np.ndarray, np.ndarray] | None = None,
    tol_mm: float = 0.0,
    view_sigma_scale: np.ndarray | None = None,
) -> Triangulation:
    """Reconstruct points from their measured pixels in 2 or 3 views.

    Parameters
    ----------
    cameras : sequence of C Camera (or their CameraStack)
    pixels : (N, C, 2) float64, px, measured (distorted) image coordinates; NaN where a view
        does not see the point.
    sigma_px : float
        Standard deviation of the pixel noise per coordinate, px (for ``cov``).
    refine : bool
        Gauss-Newton refinement of the reprojection error after the linear step.
    iterations : int
        Most Gauss-Newton iterations.
    normalized : (N, C, 2) float64 or None
        The undistorted normalized coordinates of ``pixels`` when the caller has them already.
    initial : (N, 3) float64, mm, or None
        Starting points for Gauss-Newton instead of the linear solution (tracking has a
        prediction within a fraction of a millimetre, so the undistortion and the linear
        step can be skipped; the reprojection error is nearly quadratic in the point there
        and two iterations reach its minimum). Requires ``refine``.
    initial_projection : ``(pixels (C, N, 2), jacobians (C, N, 2, 3))`` of ``initial`` in
        every camera (``CameraStack.project_jacobian``) when the caller has them, or None
    tol_mm : float
        Stop once no point moves by more than this, mm (0: always ``iterations``); the
        residuals of that last step are then updated to first order, not re-evaluated.
    view_sigma_scale : (N, C) float64 or None
        Pixel noise of each point in each view as a multiple of ``sigma_px`` (a detection
        known to be less precise weighs less: weighted least squares, and the covariance
        follows). The reported residuals stay in pixels.

    Returns
    -------
    Triangulation
    """
    stack = stack_of(cameras)
    uv = np.asarray(pixels, np.float64)
    if uv.ndim != 3 or uv.shape[1] != len(stack) or uv.shape[2] != 2:
        raise VisionError(f"pixels must have shape (N, {len(stack)}, 2), got {uv.shape}")
    if not sigma_px > 0:
        raise VisionError(f"sigma_px must be positive, got {sigma_px}")
    n, c = uv.shape[0], uv.shape[1]
    used = np.all(np.isfinite(uv), axis=2)
    nv = used.sum(axis=1)
    if initial is not None:
        if not refine:
            raise VisionError("a start point needs the Gauss-Newton refinement (refine=True)")
        X = np.array(initial, np.float64).reshape(n, 3)
        X[nv < 2] = np.nan
    else:
        if normalized is None:
            normalized = np.zeros_like(uv)
            for k, cam in enumerate(stack.cameras):
                sel = used[:, k]
                if np.any(sel):
                    normalized[sel, k] = cam.undistort_points(uv[sel, k])
        X = linear_triangulate(stack.cameras, normalized, used)
    w = used.T.astype(np.float64)  # (C, N): 0 unused, else the inverse variance factor
    if view_sigma_scale is not None:
        f = np.asarray(view_sigma_scale, np.float64).reshape(n, c)
        w = w / np.where(used, f, 1.0).T ** 2
    given = initial_projection if initial is not None else None
    proj0, J0 = ((np.zeros((0, 0, 2)), np.zeros((0, 0, 2, 3))) if given is None else
                 (np.ascontiguousarray(given[0], np.float64),
                  np.ascontiguousarray(given[1], np.float64)))
    # (compiled: core.vision.geometry_kernels; numpy's per-call cost was most of the time)
    pts, res, rms, cov, in_front = gauss_newton(
        stack.R, stack.t, stack.lens_table, *stack.lens_flags,
        np.ascontiguousarray(np.swapaxes(uv, 0, 1)), np.ascontiguousarray(w),
        np.ascontiguousarray(X, np.float64), iterations if refine else 0, float(tol_mm),
        proj0, J0, float(sigma_px))
    return Triangulation(points_world=pts, residuals_px=res, rms_px=rms, cov=cov,
                         n_views=nv.astype(np.int64), in_front=in_front)
