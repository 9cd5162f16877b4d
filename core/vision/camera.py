"""One calibrated camera: projection with OpenCV distortion, undistortion, Jacobians.

The camera model is OpenCV's (``x_c = R X + t``, then the full distortion model with up to 14
coefficients ``k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]]``, then ``K``), written
in plain vectorized numpy so that it can be evaluated for complex arguments. The Jacobian of
the projection is computed by the complex-step method (one complex evaluation of the same
code, exact to machine precision, no separate derivative code to keep in sync).

Choices where OpenCV is silent or differs:

- ``K[0, 1]`` (skew) is honoured: ``u = fx x + s y + cx``. ``cv2.projectPoints`` ignores the
  skew, so the two agree only for ``s = 0`` (always so for K/R/t calibrations; a decomposed
  P-matrix camera has a skew of rounding size).
- Undistortion starts from ``cv2.undistortPoints`` and is refined by Newton iterations on the
  full forward model, so that ``project(undistort(u)) == u`` to ~1e-10 px even for strong
  distortion (OpenCV's own fixed-point iteration stops after 5 steps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.data.recording import CameraCalibration
from core.errors import VisionError

_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)
_STEP = 1e-30  # complex-step size; exact for analytic functions, no cancellation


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
        object.__setattr__(self, "_tilt", _tilt_matrix(full[12], full[13])
                           if np.any(full[12:] != 0) else None)
        object.__setattr__(self, "_K_inv", np.linalg.inv(K))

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
        K = self.K
        if self._has_dist:  # type: ignore[attr-defined]
            k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = self.dist[:12]
            r2 = xn * xn + yn * yn
            r4 = r2 * r2
            r6 = r4 * r2
            radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
            a1 = 2 * xn * yn
            xd = xn * radial + p1 * a1 + p2 * (r2 + 2 * xn * xn) + s1 * r2 + s2 * r4
            yd = yn * radial + p1 * (r2 + 2 * yn * yn) + p2 * a1 + s3 * r2 + s4 * r4
            T = self._tilt  # type: ignore[attr-defined]
            if T is not None:
                w = T[2, 0] * xd + T[2, 1] * yd + T[2, 2]
                xd, yd = ((T[0, 0] * xd + T[0, 1] * yd + T[0, 2]) / w,
                          (T[1, 0] * xd + T[1, 1] * yd + T[1, 2]) / w)
        else:
            xd, yd = xn, yn
        return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]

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
        X = _points(points_world)
        n = X.shape[0]
        Xc = np.repeat(X[None].astype(np.complex128), 3, axis=0)  # (3, N, 3)
        Xc[0, :, 0] += 1j * _STEP
        Xc[1, :, 1] += 1j * _STEP
        Xc[2, :, 2] += 1j * _STEP
        out = self._project_any(Xc.reshape(3 * n, 3)).reshape(3, n, 2)
        return out[0].real.copy(), np.moveaxis(out.imag / _STEP, 0, -1)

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
        n = x.shape[0]
        for _ in range(iterations):
            xc = np.repeat(x[None].astype(np.complex128), 2, axis=0)
            xc[0, :, 0] += 1j * _STEP
            xc[1, :, 1] += 1j * _STEP
            u, v = self._distort_to_pixels(xc[..., 0].reshape(-1), xc[..., 1].reshape(-1))
            u, v = u.reshape(2, n), v.reshape(2, n)
            r = np.stack([u[0].real - uv[:, 0], v[0].real - uv[:, 1]], axis=-1)  # (N, 2)
            J = np.empty((n, 2, 2))
            J[:, 0, 0] = u[0].imag / _STEP
            J[:, 0, 1] = u[1].imag / _STEP
            J[:, 1, 0] = v[0].imag / _STEP
            J[:, 1, 1] = v[1].imag / _STEP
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
