"""The rig of 2 or 3 cameras: epipolar geometry and the trifocal point transfer.

All epipolar quantities work on *ideal* pixels (undistorted, ``K [x_n, y_n, 1]``), so lines
are straight and distances are in pixels. ``F[i][j]`` maps a point of view ``i`` to its
epipolar line in view ``j``: ``x_j^T F_ij x_i = 0``.

Transfer (the paper's C2): a pair ``x_i <-> x_j`` predicts the point in view ``k`` as the
intersection of the epipolar lines ``F_ik x_i`` and ``F_jk x_j``. When the two lines are
nearly parallel (the point lies near the plane through the three camera centres) the
intersection is ill-conditioned; then (``|sin angle| < min_sin``) the pair is triangulated
from views ``i, j`` and projected into ``k`` instead, which is well defined whenever the
baseline ``i-j`` is not degenerate.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.data.recording import CameraCalibration
from core.errors import VisionError
from core.vision.camera import Camera, CameraStack, stack_of
from core.vision.triangulation import linear_triangulate


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fundamental_matrix(cam_i: Camera, cam_j: Camera) -> np.ndarray:
    """(3, 3) F with ``x_j^T F x_i = 0`` on ideal homogeneous pixels, scaled to unit norm."""
    R_ji = cam_j.R @ cam_i.R.T
    t_ji = cam_j.t - R_ji @ cam_i.t
    if np.linalg.norm(t_ji) < 1e-9:
        raise VisionError(f"cameras {cam_i.name!r} and {cam_j.name!r} share one centre; "
                          "no epipolar geometry")
    F = np.linalg.inv(cam_j.K).T @ _skew(t_ji) @ R_ji @ np.linalg.inv(cam_i.K)
    return F / np.linalg.norm(F)


def _homog(x: np.ndarray) -> np.ndarray:
    return np.hstack([x, np.ones((x.shape[0], 1))])


class Rig:
    """Two or three calibrated cameras.

    Parameters
    ----------
    cameras : sequence of Camera or CameraCalibration
    """

    def __init__(self, cameras: Sequence[Camera | CameraCalibration]) -> None:
        cams = tuple(c if isinstance(c, Camera) else Camera.from_calibration(c) for c in cameras)
        if not 2 <= len(cams) <= 3:
            raise VisionError(f"a rig has 2 or 3 cameras, got {len(cams)}")
        self.cameras: tuple[Camera, ...] = cams
        n = len(cams)
        self._F = [[fundamental_matrix(cams[i], cams[j]) if i != j else None
                    for j in range(n)] for i in range(n)]
        #: all cameras evaluated together (projections and Jacobians in one pass)
        self.stack: CameraStack = stack_of(cams)

    @property
    def size(self) -> int:
        return len(self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def fundamental(self, i: int, j: int) -> np.ndarray:
        """(3, 3) float64: F_ij with ``x_j^T F_ij x_i = 0`` (ideal pixels)."""
        F = self._F[i][j]
        if F is None:
            raise VisionError(f"no fundamental matrix from a view to itself (view {i})")
        return F

    def working_point(self) -> np.ndarray:
        """(3,) float64, mm: the point closest (least squares) to all optical axes.

        The rig's common point of view; the detector takes the working distance from it.
        """
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for cam in self.cameras:
            d = cam.optical_axis_world
            M = np.eye(3) - np.outer(d, d)
            A += M
            b += M @ cam.center_world
        if np.linalg.cond(A) > 1e10:
            raise VisionError("the optical axes are parallel; the rig has no common point "
                              "of view (give the working point explicitly)")
        return np.linalg.solve(A, b)

    def epipolar_lines(self, i: int, j: int, ideal_i: np.ndarray) -> np.ndarray:
        """Epipolar lines in view ``j`` of points of view ``i``.

        Parameters
        ----------
        ideal_i : (N, 2) float64, ideal px of view i

        Returns
        -------
        (N, 3) float64: lines ``a x + b y + c = 0`` with ``a^2 + b^2 = 1`` (so ``l . x`` is a
        signed distance in px).
        """
        lines = _homog(np.asarray(ideal_i, np.float64).reshape(-1, 2)) @ self.fundamental(i, j).T
        return lines / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)

    def epipolar_distance(self, i: int, j: int, ideal_i: np.ndarray,
                          ideal_j: np.ndarray) -> np.ndarray:
        """(Ni, Nj) float64, px: symmetric epipolar distance of every pair.

        The mean of the distance of ``x_j`` to the line of ``x_i`` in view ``j`` and of
        ``x_i`` to the line of ``x_j`` in view ``i``.
        """
        li = self.epipolar_lines(i, j, ideal_i)  # in view j
        lj = self.epipolar_lines(j, i, ideal_j)  # in view i
        d_j = np.abs(li @ _homog(np.asarray(ideal_j, np.float64).reshape(-1, 2)).T)
        d_i = np.abs(_homog(np.asarray(ideal_i, np.float64).reshape(-1, 2)) @ lj.T)
        return 0.5 * (d_j + d_i)

    def transfer(self, i: int, j: int, k: int, ideal_i: np.ndarray, ideal_j: np.ndarray,
                 *, min_sin: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """Predict the point in view ``k`` of each pair ``x_i <-> x_j``.

        Parameters
        ----------
        ideal_i, ideal_j : (N, 2) float64, ideal px of views i and j (row n pairs with row n)
        min_sin : float
            Below this ``|sin|`` of the angle between the two epipolar lines the intersection
            is replaced by triangulation from views i, j and projection into k.

        Returns
        -------
        ideal_k : (N, 2) float64, ideal px of view k (NaN where neither way is defined)
        parallel : (N,) bool: the lines were nearly parallel (the fallback was used).
        """
        if len({i, j, k}) != 3 or max(i, j, k) >= self.size:
            raise VisionError(f"transfer needs three different views of the rig, got {i, j, k}")
        xi = np.asarray(ideal_i, np.float64).reshape(-1, 2)
        xj = np.asarray(ideal_j, np.float64).reshape(-1, 2)
        li = self.epipolar_lines(i, k, xi)
        lj = self.epipolar_lines(j, k, xj)
        p = np.cross(li, lj)
        sin = p[:, 2]  # unit normals: |n_i x n_j| = |sin angle| = |p_z|
        parallel = np.abs(sin) < min_sin
        out = np.full((xi.shape[0], 2), np.nan)
        good = ~parallel
        out[good] = p[good, :2] / p[good, 2:3]
        if np.any(parallel):
            cams = self.cameras
            norm = np.stack([cams[i].ideal_to_normalized(xi[parallel]),
                             cams[j].ideal_to_normalized(xj[parallel])], axis=1)
            X = linear_triangulate([cams[i], cams[j]], norm)
            h = _homog(X) @ cams[k].P.T
            out[parallel] = h[:, :2] / h[:, 2:3]
        return out, parallel
