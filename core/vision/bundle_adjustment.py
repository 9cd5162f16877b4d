"""One joint bundle adjustment of a camera rig and a calibration board's poses.

Unknowns: every camera's intrinsics (the free ones of ``fx, fy, cx, cy, k1, k2, p1, p2,
k3``, see :class:`LensModel`), every camera's pose except the first one's (the world frame
*is* the first camera's: ``R = I``, ``t = 0``, which removes the gauge freedom), and the
board's pose in every frame. The board's geometry is known (its square size, in mm), so the
solution is metric. Residuals: the reprojection error of every detected corner, px.

The Jacobian is analytic and sparse (a corner depends on one camera and one board pose
only; checked against finite differences in the tests). The solver is Levenberg-Marquardt
on the normal equations with a robust loss (SciPy's ``soft_l1``, by reweighting): the normal
matrix has only a few hundred rows (6 per board pose plus about 10 per camera), so it is
factored densely in milliseconds, and the adjustment converges in 10 to 30 steps.
``scipy.optimize.least_squares`` with ``jac_sparsity`` was tried first and measured: its
sparse trust-region steps (LSMR) crawl along the directions that long focal lengths leave
nearly free (focal length against distance, principal point against rotation), so it had
not converged after 200 evaluations on 40 frames (10 to 35 s, focal lengths 0.25 % off the
converged ones); tightening LSMR's tolerances made it converge in about 80 evaluations but
still took over 10 s for 40 frames, where this takes well under one.

The projection is OpenCV's pinhole model with the distortion ``k1 k2 p1 p2 k3``, so the
result is written as ``K`` and ``dist`` that ``cv2.projectPoints`` (and
:class:`core.vision.camera.Camera`) reproduce exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse

from core.errors import VisionError

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class LensModel:
    """Which intrinsics the adjustment estimates; the others stay at their initial values.

    The default suits long focal lengths (thousands of pixels on a small sensor: a field of
    view of about ten degrees), where the image barely shows perspective and the terms of
    the lens model trade off against the pose: ``k2``, ``k3`` and the tangential terms move a
    pixel at the image corner by hundredths of a pixel and are fixed at zero; ``k1`` (about a
    pixel there) is estimated.
    """

    fix_principal_point: bool = True
    """Keep ``cx, cy`` at their initial value (the image centre). A shift of the principal
    point is then absorbed by a rotation of the camera; at a 9 degree field of view the two
    differ by less than 1 % of the shift at the image edge. Estimated (False), the principal
    point is so weakly determined that it wanders: 12 to 26 px off on the benchmark's 120
    frames, over 100 px on 20 frames, with no gain in the 3D reconstruction."""
    radial_terms: int = 1
    """How many radial terms are estimated: 0 (none), 1 (``k1``), 2 (``k1, k2``) or 3."""
    tangential: bool = False
    """Estimate the tangential terms ``p1, p2``."""

    def free(self) -> np.ndarray:
        """(9,) bool: which of :data:`INTRINSIC_NAMES` are estimated."""
        if not 0 <= self.radial_terms <= 3:
            raise VisionError(f"radial_terms must lie in 0..3, got {self.radial_terms}")
        f = np.zeros(9, bool)
        f[:2] = True
        f[2:4] = not self.fix_principal_point
        f[4] = self.radial_terms >= 1
        f[5] = self.radial_terms >= 2
        f[6:8] = self.tangential
        f[8] = self.radial_terms >= 3
        return f


@dataclass(frozen=True, eq=False)
class Observations:
    """Detected board corners, one row each.

    Attributes
    ----------
    camera : (N,) int64
        Camera index.
    frame : (N,) int64
        Board pose index (one per frame used).
    points_board : (N, 3) float64, mm, board frame
        The corner on the board.
    pixels : (N, 2) float64, px
        Where it was detected.
    """

    camera: np.ndarray
    frame: np.ndarray
    points_board: np.ndarray
    pixels: np.ndarray

    def __len__(self) -> int:
        return int(self.camera.size)

    def subset(self, keep: np.ndarray) -> Observations:
        return Observations(self.camera[keep], self.frame[keep], self.points_board[keep],
                            self.pixels[keep])


@dataclass(frozen=True, eq=False)
class RigSolution:
    """Cameras and board poses; camera ``c`` maps world to camera by ``R[c] X + t[c]``.

    Attributes
    ----------
    intrinsics : (C, 9) float64
        ``fx, fy, cx, cy`` (px) and ``k1, k2, p1, p2, k3`` per camera.
    rvec_cam : (C, 3) float64, rad
        Rodrigues vector of ``R_cam_world``; row 0 is zero.
    t_cam : (C, 3) float64, mm
        ``t_cam_world``; row 0 is zero.
    rvec_board : (F, 3) float64, rad
        Rodrigues vector of ``R_world_board`` per frame.
    t_board : (F, 3) float64, mm
        ``t_world_board`` per frame.
    """

    intrinsics: np.ndarray
    rvec_cam: np.ndarray
    t_cam: np.ndarray
    rvec_board: np.ndarray
    t_board: np.ndarray

    def K(self, c: int) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix of camera ``c``."""
        fx, fy, cx, cy = self.intrinsics[c, :4]
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def dist(self, c: int) -> np.ndarray:
        """(5,) float64: OpenCV's ``k1, k2, p1, p2, k3`` of camera ``c``."""
        return self.intrinsics[c, 4:].copy()

    def R(self, c: int) -> np.ndarray:
        """(3, 3) float64 ``R_cam_world`` of camera ``c``."""
        return rotation_matrices(self.rvec_cam[c][None])[0]


def rotation_matrices(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues vectors (N, 3), rad, as rotation matrices (N, 3, 3)."""
    rvec = np.asarray(rvec, np.float64).reshape(-1, 3)
    theta = np.linalg.norm(rvec, axis=1)
    small = theta < 1e-12
    k = rvec / np.where(small, 1.0, theta)[:, None]
    Kx = np.zeros((len(rvec), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -k[:, 2], k[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = k[:, 2], -k[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3)[None] + s * Kx + (1.0 - c) * (Kx @ Kx)


def project_observations(sol: RigSolution, obs: Observations) -> np.ndarray:
    """(N, 2) float64, px: where the solution puts every observed corner."""
    return _project(sol, obs, jacobian=False)[0]


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def _rotation_jacobian(rvec: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) ``T`` with ``d(R(r) p)/dr = -R [p]x T`` (Gallego and Yezzi's formula;
    ``T = I`` at ``r = 0``)."""
    theta2 = np.sum(rvec * rvec, axis=1)
    T = np.broadcast_to(np.eye(3), (len(rvec), 3, 3)).copy()
    big = theta2 > 1e-20
    if np.any(big):
        r = rvec[big]
        Rt = np.swapaxes(R[big], 1, 2)
        T[big] = (np.einsum("ni,nj->nij", r, r)
                  + (Rt - np.eye(3)[None]) @ _skew(r)) / theta2[big][:, None, None]
    return T


def _project(sol: RigSolution, obs: Observations, *, jacobian: bool
             ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Pixels (N, 2) and, with ``jacobian``, their derivatives: ``intr`` (N, 2, 9),
    ``cam`` (N, 2, 6) and ``board`` (N, 2, 6), poses as (rvec, t)."""
    Rb = rotation_matrices(sol.rvec_board)
    Rc = rotation_matrices(sol.rvec_cam)
    # camera <- board per (camera, frame) pair, then one 3x3 product per corner
    R = np.einsum("cij,fjk->cfik", Rc, Rb)
    t = np.einsum("cij,fj->cfi", Rc, sol.t_board) + sol.t_cam[:, None, :]
    Xc = np.einsum("nij,nj->ni", R[obs.camera, obs.frame], obs.points_board) \
        + t[obs.camera, obs.frame]
    p = sol.intrinsics[obs.camera]
    z = Xc[:, 2]
    x, y = Xc[:, 0] / z, Xc[:, 1] / z
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = p.T
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    uv = np.stack([fx * xd + cx, fy * yd + cy], axis=1)
    if not jacobian:
        return uv, {}
    n = len(obs)
    J_i = np.zeros((n, 2, 9))
    J_i[:, 0, 0], J_i[:, 1, 1] = xd, yd
    J_i[:, 0, 2], J_i[:, 1, 3] = 1.0, 1.0
    for col, (gx, gy) in ((4, (x * r2, y * r2)), (5, (x * r2 ** 2, y * r2 ** 2)),
                          (6, (2.0 * x * y, r2 + 2.0 * y * y)),
                          (7, (r2 + 2.0 * x * x, 2.0 * x * y)),
                          (8, (x * r2 ** 3, y * r2 ** 3))):
        J_i[:, 0, col], J_i[:, 1, col] = fx * gx, fy * gy
    D = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    # d(xd, yd)/d(x, y)
    a = radial + 2.0 * x * x * D + 2.0 * p1 * y + 6.0 * p2 * x
    b = 2.0 * x * y * D + 2.0 * p1 * x + 2.0 * p2 * y
    d = radial + 2.0 * y * y * D + 6.0 * p1 * y + 2.0 * p2 * x
    # d(u, v)/d(Xc) = diag(f) d(xd,yd)/d(x,y) d(x,y)/dXc
    iz = 1.0 / z
    dxy = np.zeros((n, 2, 3))
    dxy[:, 0, 0], dxy[:, 0, 2] = iz, -x * iz
    dxy[:, 1, 1], dxy[:, 1, 2] = iz, -y * iz
    dd = np.stack([np.stack([a, b], 1), np.stack([b, d], 1)], 1)
    J_X = np.stack([fx, fy], 1)[:, :, None] * np.einsum("nij,njk->nik", dd, dxy)
    Rcn = Rc[obs.camera]
    Rbn = Rb[obs.frame]
    Y = np.einsum("nij,nj->ni", Rbn, obs.points_board) + sol.t_board[obs.frame]
    dX_drc = -Rcn @ _skew(Y) @ _rotation_jacobian(sol.rvec_cam, Rc)[obs.camera]
    dX_drb = Rcn @ (-Rbn @ _skew(obs.points_board)
                    @ _rotation_jacobian(sol.rvec_board, Rb)[obs.frame])
    J_c = np.concatenate([J_X @ dX_drc, J_X], axis=2)
    J_b = np.concatenate([J_X @ dX_drb, J_X @ Rcn], axis=2)
    return uv, {"intr": J_i, "cam": J_c, "board": J_b}


@dataclass(frozen=True, eq=False)
class AdjustmentResult:
    """The adjusted rig, its residuals and how the solver ended."""

    solution: RigSolution
    residuals_px: np.ndarray
    """(N, 2) float64: projected minus detected, px."""
    iterations: int
    converged: bool


def bundle_adjust(obs: Observations, initial: RigSolution, model: LensModel, *,
                  loss: str = "soft_l1", loss_scale_px: float = 1.0,
                  max_evaluations: int = 200, verbose: int = 0) -> AdjustmentResult:
    """Adjust every camera and board pose jointly to the detected corners.

    Parameters
    ----------
    obs : Observations
        The corners; every camera and board pose must appear in some row.
    initial : RigSolution
        Starting values; its camera 0 pose must be the identity (the world frame).
    model : LensModel
        Which intrinsics are free.
    loss, loss_scale_px : str, float
        ``least_squares``' robust loss and its scale (px): residuals well below the scale
        count quadratically, larger ones less.
    max_evaluations : int
        Most function evaluations of the solver.
    """
    C = initial.intrinsics.shape[0]
    F = initial.rvec_board.shape[0]
    free = model.free()
    n_i = int(free.sum())
    if np.any(initial.rvec_cam[0] != 0) or np.any(initial.t_cam[0] != 0):
        raise VisionError("camera 0 defines the world frame: its initial pose must be zero")
    off_pose = C * n_i
    off_board = off_pose + 6 * (C - 1)
    n_par = off_board + 6 * F

    def unpack(x: np.ndarray) -> RigSolution:
        intr = initial.intrinsics.copy()
        intr[:, free] = x[:off_pose].reshape(C, n_i)
        pose = np.vstack([np.zeros((1, 6)), x[off_pose:off_board].reshape(C - 1, 6)])
        board = x[off_board:].reshape(F, 6)
        return RigSolution(intr, pose[:, :3], pose[:, 3:], board[:, :3], board[:, 3:])

    x0 = np.concatenate([initial.intrinsics[:, free].ravel(),
                         np.hstack([initial.rvec_cam, initial.t_cam])[1:].ravel(),
                         np.hstack([initial.rvec_board, initial.t_board]).ravel()])

    def fun(x: np.ndarray) -> np.ndarray:
        return (project_observations(unpack(x), obs) - obs.pixels).ravel()

    # the Jacobian, sparse: rows 2n, 2n+1 depend on their camera's and their board's unknowns
    n = len(obs)
    rows2 = np.stack([2 * np.arange(n), 2 * np.arange(n) + 1], axis=1)  # (N, 2)
    cols_i = obs.camera[:, None] * n_i + np.arange(n_i)[None]  # (N, n_i)
    cols_c = off_pose + (np.maximum(obs.camera, 1) - 1)[:, None] * 6 + np.arange(6)[None]
    cols_b = off_board + obs.frame[:, None] * 6 + np.arange(6)[None]
    moving = obs.camera > 0

    def jac(x: np.ndarray) -> scipy.sparse.csr_matrix:
        _, J = _project(unpack(x), obs, jacobian=True)
        Ji = J["intr"][:, :, free]
        Jc = J["cam"][moving]
        parts = [
            (np.repeat(rows2[:, :, None], n_i, 2), np.repeat(cols_i[:, None, :], 2, 1), Ji),
            (np.repeat(rows2[moving][:, :, None], 6, 2),
             np.repeat(cols_c[moving][:, None, :], 2, 1), Jc),
            (np.repeat(rows2[:, :, None], 6, 2), np.repeat(cols_b[:, None, :], 2, 1),
             J["board"]),
        ]
        r = np.concatenate([p[0].ravel() for p in parts])
        c = np.concatenate([p[1].ravel() for p in parts])
        v = np.concatenate([p[2].ravel() for p in parts])
        return scipy.sparse.csr_matrix((v, (r, c)), shape=(2 * n, n_par))

    x, residuals, evaluations, converged = _levenberg_marquardt(
        fun, jac, x0, loss_scale_px=loss_scale_px, robust=(loss == "soft_l1"),
        max_evaluations=max_evaluations)
    return AdjustmentResult(solution=unpack(x), residuals_px=residuals.reshape(-1, 2),
                            iterations=evaluations, converged=converged)


def _soft_l1(r: np.ndarray, scale: float) -> tuple[float, np.ndarray]:
    """Robust cost and per-residual weights of SciPy's ``soft_l1`` loss, applied to each
    corner's 2D error: ``rho(z) = 2 (sqrt(1 + z) - 1) s^2`` for ``z = |e|^2 / s^2``."""
    e2 = r[0::2] ** 2 + r[1::2] ** 2
    z = e2 / scale ** 2
    cost = float(np.sum(2.0 * (np.sqrt(1.0 + z) - 1.0)) * scale ** 2)
    w = 1.0 / np.sqrt(1.0 + z)  # rho'(z): the IRLS weight
    return cost, np.repeat(w, 2)


def _levenberg_marquardt(fun: Any, jac: Any, x0: np.ndarray, *, loss_scale_px: float,
                         robust: bool, max_evaluations: int
                         ) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Levenberg-Marquardt on the normal equations, robust loss by reweighting.

    The normal matrix ``J^T W J`` has one row per unknown (a few hundred: 6 per board pose),
    so it is formed from the sparse Jacobian and factored densely (Cholesky) in
    milliseconds; the step is damped by ``lambda diag(J^T W J)`` (Marquardt's scaling).
    """
    x = x0.copy()
    r = fun(x)

    def cost_weights(res: np.ndarray) -> tuple[float, np.ndarray]:
        if robust:
            return _soft_l1(res, loss_scale_px)
        return 0.5 * float(res @ res), np.ones_like(res)

    cost, w = cost_weights(r)
    lam = 1e-3
    evaluations = 1
    converged = False
    while evaluations < max_evaluations:
        J = jac(x)
        JW = J.multiply(w[:, None]).tocsr() if robust else J
        A = (JW.T @ J).toarray()
        g = JW.T @ r
        diag = np.maximum(np.diag(A), 1e-12)
        improved = False
        while evaluations < max_evaluations:
            try:
                c, low = scipy.linalg.cho_factor(A + lam * np.diag(diag))
                dx = -scipy.linalg.cho_solve((c, low), g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            r_new = fun(x + dx)
            evaluations += 1
            new_cost, w_new = cost_weights(r_new)
            if np.isfinite(new_cost) and new_cost < cost:
                small = np.linalg.norm(dx) < 1e-12 * (np.linalg.norm(x) + 1e-12) or \
                    cost - new_cost < 1e-12 * cost
                x, r, w = x + dx, r_new, w_new
                cost = new_cost
                lam = max(lam / 3.0, 1e-12)
                improved = True
                if small:
                    converged = True
                break
            lam *= 4.0
            if lam > 1e12:
                break
        if not improved or converged:
            converged = converged or not improved
            break
    return x, r, evaluations, converged


__all__ = ["INTRINSIC_NAMES", "AdjustmentResult", "LensModel", "Observations", "RigSolution",
           "bundle_adjust", "project_observations", "rotation_matrices"]
