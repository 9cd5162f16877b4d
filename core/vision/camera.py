"""One calibrated camera: projection with OpenCV distortion, undistortion, Jacobians.

The camera model is OpenCV's (``x_c = R X + t``, then the full distortion model with up to 14
coefficients ``k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]]``, then ``K``), written
in plain vectorized numpy. The Jacobian of the projection is written out analytically (the
tracking loop evaluates it ten times a frame); the forward model also evaluates for complex
arguments, and the tests check the analytic derivative against its complex-step derivative
to machine precision.

Choices where OpenCV is silent or differs:

- ``K[0, 1]`` (skew) is honoured: ``u = fx x + s y + cx``. ``cv2.projectPoints`` ignores the
  skew, so the two agree only for ``s = 0`` (always so for K/R/t calibrations; a decomposed
  P-matrix camera has a skew of rounding size).
- Undistortion starts from ``cv2.undistortPoints`` and is refined by Newton iterations on the
  full forward model, so that ``project(undistort(u)) == u`` to ~1e-10 px even for strong
  distortion (OpenCV's own fixed-point iteration stops after 5 steps).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.data.recording import CameraCalibration
from core.errors import VisionError
from core.vision.geometry_kernels import lens_table, project_all

_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)


def _tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """OpenCV's tilted-sensor projection matrix (``computeTiltProjectionMatrix``)."""
    cx, sx = np.cos(tau_x), np.sin(tau_x)
    cy, sy = np.cos(tau_y), np.sin(tau_y)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cx, sx], [0.0, -sx, cx]])
    rot_y = np.array([[cy, 0.0, -sy], [0.0, 1.0, 0.0], [sy, 0.0, cy]])
    rot_xy = rot_y @ rot_x
    proj_z = np.array([[rot_xy[2, 2], 0.0, -rot_xy[0, 2]],
                       [0.0, rot_xy[2, 2], -rot_xy[1, 2]],
                       [0.0, 0.0, 1.0]])
    return proj_z @ rot_xy


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated pinhole camera with OpenCV distortion.

    Attributes
    ----------
    name : str
        Camera name.
    width, height : int
        Image size, px.
    K : (3, 3) float64
        Intrinsics, px.
    dist : (14,) float64
        Distortion coefficients padded with zeros to OpenCV's full length.
    R : (3, 3) float64
        Rotation world -> camera (``R_cam_world``).
    t : (3,) float64
        Translation world -> camera, mm.
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        K = np.asarray(self.K, np.float64)
        R = np.asarray(self.R, np.float64)
        t = np.asarray(self.t, np.float64).reshape(-1)
        d = np.asarray(self.dist, np.float64).reshape(-1)
        if K.shape != (3, 3) or R.shape != (3, 3) or t.shape != (3,):
            raise VisionError(f"camera {self.name!r}: K and R must be 3x3 and t of length 3")
        if d.size not in _DIST_LENGTHS:
            raise VisionError(f"camera {self.name!r}: {d.size} distortion coefficients; OpenCV "
                              f"accepts {_DIST_LENGTHS}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(R)) and np.all(np.isfinite(t))
                and np.all(np.isfinite(d))):
            raise VisionError(f"camera {self.name!r}: calibration holds non-finite values")
        if abs(np.linalg.det(R) - 1.0) > 1e-6:
            raise VisionError(f"camera {self.name!r}: R is not a rotation (det {np.linalg.det(R)})")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise VisionError(f"camera {self.name!r}: focal lengths must be positive")
        full = np.zeros(14)
        full[: d.size] = d
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "dist", full)
        object.__setattr__(self, "_has_dist", bool(np.any(full != 0)))
        object.__setattr__(self, "_K_inv", np.linalg.inv(K))
        object.__setattr__(self, "_lens", _Lens.of([self]).squeezed())
        object.__setattr__(self, "_stack", CameraStack([self]))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_calibration(cls, cal: CameraCalibration) -> Camera:
        """Build from a recording's :class:`core.data.CameraCalibration`."""
        return cls(name=cal.name, width=int(cal.width), height=int(cal.height), K=cal.K,
                   dist=cal.dist, R=cal.R, t=cal.t)

    # ------------------------------------------------------------------ properties
    @property
    def has_distortion(self) -> bool:
        return bool(self._has_dist)  # type: ignore[attr-defined]

    @property
    def P(self) -> np.ndarray:
        """(3, 4) float64: ``K [R | t]``, maps world mm to ideal (undistorted) pixels."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def P_normalized(self) -> np.ndarray:
        """(3, 4) float64: ``[R | t]``, maps world mm to normalized camera coordinates."""
        return np.hstack([self.R, self.t[:, None]])

    @property
    def center_world(self) -> np.ndarray:
        """(3,) float64, mm: the camera centre in the world frame."""
        return -self.R.T @ self.t

    @property
    def optical_axis_world(self) -> np.ndarray:
        """(3,) float64: unit viewing direction (camera +z) in the world frame."""
        return self.R[2].copy()

    @property
    def focal_px(self) -> float:
        """Geometric mean focal length ``sqrt(fx fy)``, px."""
        return float(np.sqrt(self.K[0, 0] * self.K[1, 1]))

    # ------------------------------------------------------------------ forward model
    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points, mm -> (N, 3) camera-frame points, mm."""
        return points_world @ self.R.T + self.t

    def depth(self, points_world: np.ndarray) -> np.ndarray:
        """(N,) float64, mm: z in the camera frame (positive in front of the camera)."""
        return points_world @ self.R[2] + self.t[2]

    def _distort_to_pixels(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalized undistorted coordinates -> pixels (works for complex input)."""
        u, v, _ = _distort(self._lens, xn, yn, jacobian=False)  # type: ignore[attr-defined]
        return u, v

    def _project_any(self, points_world: np.ndarray) -> np.ndarray:
        pc = points_world @ self.R.T + self.t
        z = pc[:, 2]
        u, v = self._distort_to_pixels(pc[:, 0] / z, pc[:, 1] / z)
        return np.stack([u, v], axis=-1)

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Project world points into the (distorted) image.

        Parameters
        ----------
        points_world : (N, 3) float64, mm, world frame

        Returns
        -------
        (N, 2) float64, px: (x, y) = (column, row) of the measured image. Points behind the
        camera are projected too (check :meth:`depth`).
        """
        X = _points(points_world)
        return self._project_any(X)

    def project_jacobian(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Projection and its Jacobian with respect to the world point.

        Parameters
        ----------
        points_world : (N, 3) float64, mm, world frame

        Returns
        -------
        pixels : (N, 2) float64, px
        jacobian : (N, 2, 3) float64, px/mm: ``d pixel / d X``.
        """
        uv, J = self._stack.project_jacobian(_points(points_world))  # type: ignore[attr-defined]
        return uv[0], J[0]

    def normalized_to_pixels(self, normalized: np.ndarray) -> np.ndarray:
        """(N, 2) normalized undistorted coordinates -> (N, 2) distorted pixels, px."""
        xn = np.asarray(normalized, np.float64).reshape(-1, 2)
        u, v = self._distort_to_pixels(xn[:, 0], xn[:, 1])
        return np.stack([u, v], axis=-1)

    # ------------------------------------------------------------------ inverse model
    def undistort_points(self, pixels: np.ndarray, *, iterations: int = 8) -> np.ndarray:
        """Undistort measured pixels to normalized camera coordinates.

        Parameters
        ----------
        pixels : (N, 2) float64, px, measured (distorted) image
        iterations : int
            Newton steps on the full forward model after OpenCV's initial estimate.

        Returns
        -------
        (N, 2) float64: normalized coordinates ``(x_c / z_c, y_c / z_c)``.
        """
        uv = _pixels(pixels)
        if uv.shape[0] == 0:
            return np.zeros((0, 2))
        if not self._has_dist:  # type: ignore[attr-defined]
            h = np.hstack([uv, np.ones((uv.shape[0], 1))]) @ self._K_inv.T  # type: ignore[attr-defined]
            return h[:, :2] / h[:, 2:3]
        import cv2

        x = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist).reshape(-1, 2)
        x = x.astype(np.float64)
        for _ in range(iterations):
            u, v, (j00, j01, j10, j11) = _distort(self._lens, x[:, 0], x[:, 1],  # type: ignore[attr-defined]
                                                  jacobian=True)
            r = np.stack([u - uv[:, 0], v - uv[:, 1]], axis=-1)  # (N, 2)
            J = np.stack([np.stack([j00, j01], -1), np.stack([j10, j11], -1)], -2)
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            ok = np.abs(det) > 1e-300
            det = np.where(ok, det, 1.0)
            dx = (J[:, 1, 1] * r[:, 0] - J[:, 0, 1] * r[:, 1]) / det
            dy = (-J[:, 1, 0] * r[:, 0] + J[:, 0, 0] * r[:, 1]) / det
            step = np.where(ok[:, None], np.stack([dx, dy], axis=-1), 0.0)
            x = x - step
            if np.max(np.abs(r)) < 1e-11:
                break
        return x

    def undistort_to_ideal(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) measured pixels -> (N, 2) ideal pixels ``K [x_n, y_n, 1]`` (no distortion)."""
        x = self.undistort_points(pixels)
        h = np.hstack([x, np.ones((x.shape[0], 1))]) @ self.K.T
        return h[:, :2] / h[:, 2:3]

    def ideal_to_normalized(self, ideal: np.ndarray) -> np.ndarray:
        """(N, 2) ideal pixels -> (N, 2) normalized coordinates."""
        uv = _pixels(ideal)
        h = np.hstack([uv, np.ones((uv.shape[0], 1))]) @ self._K_inv.T  # type: ignore[attr-defined]
        return h[:, :2] / h[:, 2:3]

    def in_image(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """(N,) bool: pixels inside the image, at least ``margin_px`` from its border."""
        uv = np.asarray(pixels, np.float64).reshape(-1, 2)
        return ((uv[:, 0] >= -0.5 + margin_px) & (uv[:, 0] <= self.width - 0.5 - margin_px)
                & (uv[:, 1] >= -0.5 + margin_px) & (uv[:, 1] <= self.height - 0.5 - margin_px))


def _points(points_world: np.ndarray) -> np.ndarray:
    X = np.asarray(points_world, np.float64)
    if X.ndim == 1 and X.shape[0] == 3:
        X = X[None]
    if X.ndim != 2 or X.shape[1] != 3:
        raise VisionError(f"points_world must have shape (N, 3), got {X.shape}")
    return X


def _pixels(pixels: np.ndarray) -> np.ndarray:
    uv = np.asarray(pixels, np.float64)
    if uv.ndim == 1 and uv.shape[0] == 2:
        uv = uv[None]
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise VisionError(f"pixels must have shape (N, 2), got {uv.shape}")
    return uv


# ---------------------------------------------------------------------- the shared numeric core


@dataclass(frozen=True, eq=False)
class _Lens:
    """Intrinsics and distortion of C cameras as (C, 1) columns (scalars for one camera)
    that broadcast against (C, N) coordinates. Coefficient groups that are zero in every
    camera are skipped (``rational``: k4-k6, ``prism``: s1-s4, ``tilt``: tau_x, tau_y)."""

    fx: np.ndarray
    fy: np.ndarray
    skew: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    coef: tuple[np.ndarray, ...]  # k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4
    tilt: tuple[np.ndarray, ...] | None  # the 9 entries of the tilt matrix
    distorted: bool
    rational: bool
    prism: bool

    @staticmethod
    def of(cameras: Sequence[Camera]) -> _Lens:
        K = np.stack([c.K for c in cameras])
        d = np.stack([c.dist for c in cameras])
        tilt = None
        if np.any(d[:, 12:] != 0):
            T = np.stack([_tilt_matrix(c.dist[12], c.dist[13]) for c in cameras])
            tilt = tuple(T[:, i, j, None] for i in range(3) for j in range(3))
        return _Lens(K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 1, None], K[:, 0, 2, None],
                     K[:, 1, 2, None], tuple(d[:, i, None] for i in range(12)), tilt,
                     bool(np.any(d != 0)), bool(np.any(d[:, 5:8] != 0)),
                     bool(np.any(d[:, 8:12] != 0)))

    def squeezed(self) -> _Lens:
        """The one-camera lens with scalar coefficients (for (N,) coordinates)."""
        def one(a: np.ndarray) -> np.ndarray:
            return a.reshape(())
        return _Lens(one(self.fx), one(self.fy), one(self.skew), one(self.cx), one(self.cy),
                     tuple(one(c) for c in self.coef),
                     None if self.tilt is None else tuple(one(c) for c in self.tilt),
                     self.distorted, self.rational, self.prism)


def _distort(p: _Lens, xn: np.ndarray, yn: np.ndarray, *, jacobian: bool
             ) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...] | None]:
    """Normalized undistorted coordinates -> pixels ``u, v``, and with ``jacobian`` the four
    entries ``du/dxn, du/dyn, dv/dxn, dv/dyn`` (OpenCV's model, differentiated term by
    term). Works for complex input (the tests' complex-step check of the derivative)."""
    if p.distorted:
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = p.coef
        r2 = xn * xn + yn * yn
        xy = xn * yn
        num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if p.rational:
            den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
            radial = num / den
        else:
            radial = num
        xd = xn * radial + 2 * p1 * xy + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xy
        if p.prism:
            xd = xd + r2 * (s1 + s2 * r2)
            yd = yd + r2 * (s3 + s4 * r2)
        if jacobian:
            d_radial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            if p.rational:
                d_radial = (d_radial - radial * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / den
            a = radial + 2 * xn * xn * d_radial + 2 * p1 * yn + 6 * p2 * xn
            b = 2 * xy * d_radial + 2 * p1 * xn + 2 * p2 * yn
            c = b
            d = radial + 2 * yn * yn * d_radial + 6 * p1 * yn + 2 * p2 * xn
            if p.prism:
                d_sx = 2 * (s1 + 2 * s2 * r2)  # d(s1 r2 + s2 r4) / d r2, times 2
                d_sy = 2 * (s3 + 2 * s4 * r2)
                a, b, c, d = a + xn * d_sx, b + yn * d_sx, c + xn * d_sy, d + yn * d_sy
        if p.tilt is not None:
            t00, t01, t02, t10, t11, t12, t20, t21, t22 = p.tilt
            w = t20 * xd + t21 * yd + t22
            xt = (t00 * xd + t01 * yd + t02) / w
            yt = (t10 * xd + t11 * yd + t12) / w
            if jacobian:
                g00, g01 = (t00 - xt * t20) / w, (t01 - xt * t21) / w
                g10, g11 = (t10 - yt * t20) / w, (t11 - yt * t21) / w
                a, b, c, d = (g00 * a + g01 * c, g00 * b + g01 * d,
                              g10 * a + g11 * c, g10 * b + g11 * d)
            xd, yd = xt, yt
    else:
        xd, yd = xn, yn
        if jacobian:
            a = d = np.ones(np.shape(xn))
            b = c = np.zeros(np.shape(xn))
    u = p.fx * xd + p.skew * yd + p.cx
    v = p.fy * yd + p.cy
    if not jacobian:
        return u, v, None
    return u, v, (p.fx * a + p.skew * c, p.fx * b + p.skew * d, p.fy * c, p.fy * d)


class CameraStack:
    """The cameras of a rig evaluated together, in one compiled pass for all views (the
    tracking loop projects its landmarks into every camera several times a frame, and at a
    few dozen points numpy's cost is per operation, not per point).

    Parameters
    ----------
    cameras : sequence of C Camera

    Attributes
    ----------
    R, t : (C, 3, 3), (C, 3): the cameras' poses
    lens_table : (C, N_LENS) float64: intrinsics and distortion as the kernels of
        :mod:`core.vision.geometry_kernels` take them
    lens_flags : (distorted, rational, prism, tilted): the coefficient groups some camera uses
    """

    def __init__(self, cameras: Sequence[Camera]) -> None:
        self.cameras = tuple(cameras)
        self.R = np.stack([c.R for c in self.cameras])  # (C, 3, 3)
        self.t = np.stack([c.t for c in self.cameras])  # (C, 3)
        self._lens = _Lens.of(self.cameras)
        dist = np.stack([c.dist for c in self.cameras])
        tilt = np.stack([_tilt_matrix(c.dist[12], c.dist[13]) for c in self.cameras])
        self.lens_table = lens_table(np.stack([c.K for c in self.cameras]), dist, tilt)
        self.lens_flags = (self._lens.distorted, self._lens.rational, self._lens.prism,
                           self._lens.tilt is not None)

    def __len__(self) -> int:
        return len(self.cameras)

    def depth(self, points_world: np.ndarray) -> np.ndarray:
        """(C, N) float64, mm: the points' depth in every camera."""
        return self.R[:, 2] @ _points(points_world).T + self.t[:, 2, None]

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """(C, N, 2) float64, px: the points in every (distorted) image."""
        px, _ = project_all(self.R, self.t, self.lens_table, *self.lens_flags,
                            np.ascontiguousarray(_points(points_world)), False)
        return px

    def project_jacobian(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Projections (C, N, 2), px, and their Jacobians ``d pixel / d X`` (C, N, 2, 3),
        px/mm, of (N, 3) world points in every camera (compiled:
        :mod:`core.vision.geometry_kernels`)."""
        return project_all(self.R, self.t, self.lens_table, *self.lens_flags,
                           np.ascontiguousarray(_points(points_world)), True)


def stack_of(cameras: Sequence[Camera] | CameraStack) -> CameraStack:
    """The :class:`CameraStack` of these cameras (built once per tuple of cameras)."""
    if isinstance(cameras, CameraStack):
        return cameras
    return _stack_of(tuple(cameras))


@functools.lru_cache(maxsize=64)
def _stack_of(cameras: tuple[Camera, ...]) -> CameraStack:
    return CameraStack(cameras)
