"""Compiled geometry of the tracking loop (numba): the projection of world points into
every camera with its Jacobian, and the Gauss-Newton reconstruction built on it.

The tracking loop projects a few dozen points into all cameras three times a frame (the
predictions, and each Gauss-Newton step of the reconstruction); written with numpy, each
projection was ~40 array operations whose fixed cost far exceeded the arithmetic. The model
is OpenCV's (radial with the rational terms, tangential, thin prism, tilted sensor), the same
formulas as :func:`core.vision.camera._distort`, term for term; the tests compare the two.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# columns of the lens table: fx fy skew cx cy, k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4, and the
# 9 entries of the tilt matrix (identity without tilt)
N_LENS = 5 + 12 + 9


def lens_table(K: np.ndarray, dist: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """(C, N_LENS) float64 from the cameras' K (C, 3, 3), distortion (C, 14) and tilt
    matrices (C, 3, 3)."""
    C = K.shape[0]
    out = np.empty((C, N_LENS))
    out[:, 0], out[:, 1], out[:, 2] = K[:, 0, 0], K[:, 1, 1], K[:, 0, 1]
    out[:, 3], out[:, 4] = K[:, 0, 2], K[:, 1, 2]
    out[:, 5:17] = dist[:, :12]
    out[:, 17:] = tilt.reshape(C, 9)
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def project_all(R: np.ndarray, t: np.ndarray, lens: np.ndarray, distorted: bool,
                rational: bool, prism: bool, tilted: bool, X: np.ndarray, jacobian: bool
                ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (C, N, 2) of world points X (N, 3) in C cameras (R (C, 3, 3), t (C, 3)), and
    with ``jacobian`` their derivatives d pixel / d X (C, N, 2, 3) (else a (0, 0, 2, 3)
    array). ``distorted``, ``rational``, ``prism`` and ``tilted`` skip the coefficient
    groups that are zero in every camera, as the numpy code does."""
    C, N = R.shape[0], X.shape[0]
    px = np.empty((C, N, 2))
    J = np.empty((C, N, 2, 3)) if jacobian else np.empty((0, 0, 2, 3))
    for c in range(C):
        L = lens[c]
        fx, fy, skew, cx, cy = L[0], L[1], L[2], L[3], L[4]
        k1, k2, p1, p2, k3, k4, k5, k6 = L[5], L[6], L[7], L[8], L[9], L[10], L[11], L[12]
        s1, s2, s3, s4 = L[13], L[14], L[15], L[16]
        t00, t01, t02, t10, t11, t12, t20, t21, t22 = (L[17], L[18], L[19], L[20], L[21],
                                                       L[22], L[23], L[24], L[25])
        for n in range(N):
            x0, x1, x2 = X[n, 0], X[n, 1], X[n, 2]
            pcx = R[c, 0, 0] * x0 + R[c, 0, 1] * x1 + R[c, 0, 2] * x2 + t[c, 0]
            pcy = R[c, 1, 0] * x0 + R[c, 1, 1] * x1 + R[c, 1, 2] * x2 + t[c, 1]
            pcz = R[c, 2, 0] * x0 + R[c, 2, 1] * x1 + R[c, 2, 2] * x2 + t[c, 2]
            inv_z = 1.0 / pcz
            xn, yn = pcx * inv_z, pcy * inv_z
            a = d = 1.0
            b = cc = 0.0
            if distorted:
                r2 = xn * xn + yn * yn
                xy = xn * yn
                num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
                den = 1.0
                if rational:
                    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
                    radial = num / den
                else:
                    radial = num
                xd = xn * radial + 2 * p1 * xy + p2 * (r2 + 2 * xn * xn)
                yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xy
                if prism:
                    xd = xd + r2 * (s1 + s2 * r2)
                    yd = yd + r2 * (s3 + s4 * r2)
                if jacobian:
                    d_radial = k1 + r2 * (2 * k2 + 3 * k3 * r2)
                    if rational:
                        d_radial = (d_radial - radial * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / den
                    a = radial + 2 * xn * xn * d_radial + 2 * p1 * yn + 6 * p2 * xn
                    b = 2 * xy * d_radial + 2 * p1 * xn + 2 * p2 * yn
                    cc = b
                    d = radial + 2 * yn * yn * d_radial + 6 * p1 * yn + 2 * p2 * xn
                    if prism:
                        d_sx = 2 * (s1 + 2 * s2 * r2)
                        d_sy = 2 * (s3 + 2 * s4 * r2)
                        a, b, cc, d = a + xn * d_sx, b + yn * d_sx, cc + xn * d_sy, d + yn * d_sy
                if tilted:
                    w = t20 * xd + t21 * yd + t22
                    xt = (t00 * xd + t01 * yd + t02) / w
                    yt = (t10 * xd + t11 * yd + t12) / w
                    if jacobian:
                        g00, g01 = (t00 - xt * t20) / w, (t01 - xt * t21) / w
                        g10, g11 = (t10 - yt * t20) / w, (t11 - yt * t21) / w
                        a, b, cc, d = (g00 * a + g01 * cc, g00 * b + g01 * d,
                                       g10 * a + g11 * cc, g10 * b + g11 * d)
                    xd, yd = xt, yt
            else:
                xd, yd = xn, yn
            px[c, n, 0] = fx * xd + skew * yd + cx
            px[c, n, 1] = fy * yd + cy
            if jacobian:
                j00, j01 = fx * a + skew * cc, fx * b + skew * d
                j10, j11 = fy * cc, fy * d
                # d(xn, yn)/dX: rows (R_0 - xn R_2) / z and (R_1 - yn R_2) / z
                for i in range(3):
                    A = (R[c, 0, i] - xn * R[c, 2, i]) * inv_z
                    B = (R[c, 1, i] - yn * R[c, 2, i]) * inv_z
                    J[c, n, 0, i] = j00 * A + j01 * B
                    J[c, n, 1, i] = j10 * A + j11 * B
    return px, J


@njit(cache=True, nogil=True, error_model="numpy")
def _inverse3(A: np.ndarray, out: np.ndarray) -> float:
    """The inverse of a 3x3 matrix into ``out`` (adjugate over determinant); returns the
    determinant (``out`` is meaningless where it is 0)."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    if det == 0.0:
        return det
    inv = 1.0 / det
    out[0, 0], out[1, 0], out[2, 0] = c00 * inv, c01 * inv, c02 * inv
    out[0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) * inv
    out[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) * inv
    out[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) * inv
    out[0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) * inv
    out[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) * inv
    out[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) * inv
    return det


@njit(cache=True, nogil=True, error_model="numpy")
def gauss_newton(R: np.ndarray, t: np.ndarray, lens: np.ndarray, distorted: bool,
                 rational: bool, prism: bool, tilted: bool, uv: np.ndarray, w: np.ndarray,
                 X0: np.ndarray, iterations: int, tol_mm: float, proj0: np.ndarray,
                 J0: np.ndarray, sigma_px: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least-squares reconstruction of N points from their pixels in C cameras.

    Parameters
    ----------
    uv : (C, N, 2) measured pixels (any value where unused)
    w : (C, N) weights: 0 where a camera does not see the point, else the inverse of its
        pixel variance factor
    X0 : (N, 3) start points; a row with a NaN is not reconstructed
    iterations : most Gauss-Newton steps (0: only the evaluation at ``X0``)
    tol_mm : stop once no point moves by more than this (0: always ``iterations``); the
        residuals of that last step are then updated to first order
    proj0, J0 : the projection of ``X0`` and its Jacobian (C, N, 2) and (C, N, 2, 3) when the
        caller has them, else arrays of size 0
    sigma_px : the pixel noise, for the covariances

    Returns
    -------
    points (N, 3) (NaN where not reconstructed), residuals (N, C) px (NaN where unused),
    rms (N,) px, covariances (N, 3, 3) mm^2 (NaN where singular), in_front (N,) bool
    """
    C, N = uv.shape[0], uv.shape[1]
    valid = np.ones(N, np.bool_)
    X = np.empty((N, 3))
    for n in range(N):
        for i in range(3):
            X[n, i] = X0[n, i]
            if not np.isfinite(X0[n, i]):
                valid[n] = False
        if not valid[n]:
            X[n] = 0.0
    JtJ = np.zeros((N, 3, 3))
    g = np.zeros((N, 3))
    e = np.zeros((C, N, 2))
    inv = np.empty((3, 3))
    step = np.zeros((N, 3))
    have_given = proj0.shape[0] > 0
    for it in range(iterations + 1):
        if have_given:
            proj, J = proj0, J0
            have_given = False
        else:
            proj, J = project_all(R, t, lens, distorted, rational, prism, tilted, X, True)
        JtJ[:] = 0.0
        g[:] = 0.0
        for c in range(C):
            for n in range(N):
                if w[c, n] == 0.0:
                    e[c, n, 0] = e[c, n, 1] = 0.0
                    continue
                e0, e1 = uv[c, n, 0] - proj[c, n, 0], uv[c, n, 1] - proj[c, n, 1]
                e[c, n, 0], e[c, n, 1] = e0, e1
                wc = w[c, n]
                for i in range(3):
                    a0, a1 = J[c, n, 0, i] * wc, J[c, n, 1, i] * wc
                    g[n, i] += a0 * e0 + a1 * e1
                    for j in range(3):
                        JtJ[n, i, j] += a0 * J[c, n, 0, j] + a1 * J[c, n, 1, j]
        if it == iterations:
            break
        any_good = False
        biggest = 0.0
        for n in range(N):
            step[n] = 0.0
            if not valid[n]:
                continue
            det = _inverse3(JtJ[n], inv)
            if not abs(det) > 1e-300:
                continue
            any_good = True
            for i in range(3):
                step[n, i] = inv[i, 0] * g[n, 0] + inv[i, 1] * g[n, 1] + inv[i, 2] * g[n, 2]
                X[n, i] += step[n, i]
                biggest = max(biggest, abs(step[n, i]))
        if not any_good:
            break
        if tol_mm > 0 and biggest <= tol_mm:
            # converged: the residuals at the final point to first order (the step is far
            # below the noise), the normal matrix of the last evaluation
            for c in range(C):
                for n in range(N):
                    if w[c, n] == 0.0:
                        continue
                    for a in range(2):
                        e[c, n, a] -= (J[c, n, a, 0] * step[n, 0] + J[c, n, a, 1] * step[n, 1]
                                       + J[c, n, a, 2] * step[n, 2])
            break
    pts = np.full((N, 3), np.nan)
    res = np.full((N, C), np.nan)
    rms = np.full(N, np.nan)
    cov = np.full((N, 3, 3), np.nan)
    in_front = np.zeros(N, np.bool_)
    for n in range(N):
        if not valid[n]:
            continue
        total, nv = 0.0, 0
        front = True
        for c in range(C):
            if w[c, n] == 0.0:
                continue
            r = np.sqrt(e[c, n, 0] ** 2 + e[c, n, 1] ** 2)
            res[n, c] = r
            total += r * r
            nv += 1
            depth = R[c, 2, 0] * X[n, 0] + R[c, 2, 1] * X[n, 1] + R[c, 2, 2] * X[n, 2] + t[c, 2]
            front = front and depth > 0
        rms[n] = np.sqrt(total / max(nv, 1))
        in_front[n] = front
        pts[n] = X[n]
        det = _inverse3(JtJ[n], inv)
        if abs(det) > 1e-300:
            for i in range(3):
                for j in range(3):
                    cov[n, i, j] = sigma_px**2 * inv[i, j]
    return pts, res, rms, cov, in_front


@njit(cache=True, nogil=True, error_model="numpy")
def projected_covs(J: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``J P J^T`` for every camera and landmark: (C, L, 2, 2) from J (C, L, 2, 3) and the
    landmarks' covariances P (L, 3, 3)."""
    C, L = J.shape[0], J.shape[1]
    S = np.empty((C, L, 2, 2))
    for c in range(C):
        for n in range(L):
            for a in range(2):
                # row a of J P, then times J^T
                j0, j1, j2 = J[c, n, a, 0], J[c, n, a, 1], J[c, n, a, 2]
                r0 = j0 * P[n, 0, 0] + j1 * P[n, 1, 0] + j2 * P[n, 2, 0]
                r1 = j0 * P[n, 0, 1] + j1 * P[n, 1, 1] + j2 * P[n, 2, 1]
                r2 = j0 * P[n, 0, 2] + j1 * P[n, 1, 2] + j2 * P[n, 2, 2]
                for b in range(2):
                    S[c, n, a, b] = r0 * J[c, n, b, 0] + r1 * J[c, n, b, 1] + r2 * J[c, n, b, 2]
    return S


@njit(cache=True, nogil=True, error_model="numpy")
def gate_view(S: np.ndarray, mu: np.ndarray, pix: np.ndarray, behind: np.ndarray,
              noise_var: float, gate: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """The squared Mahalanobis distances (L, n) of n detected pixels to L projected
    predictions in one view (projected covariances S (L, 2, 2) plus ``noise_var`` on the
    diagonal; inf for a landmark behind the camera), and whether the gate ``d2 <= gate``
    pairs landmarks and pixels one to one (each landmark and each pixel in at most one
    gate): then ``match`` (L,) holds each landmark's pixel (-1: none); else the caller
    settles the shared gates (``match`` is then meaningless)."""
    L, n = mu.shape[0], pix.shape[0]
    d2 = np.empty((L, n))
    match = np.full(L, -1, np.int64)
    owner = np.full(n, -1, np.int64)
    unique = True
    for i in range(L):
        a, b, d = S[i, 0, 0] + noise_var, S[i, 0, 1], S[i, 1, 1] + noise_var
        det = a * d - b * S[i, 1, 0]
        for j in range(n):
            if behind[i]:
                d2[i, j] = np.inf
                continue
            dx, dy = pix[j, 0] - mu[i, 0], pix[j, 1] - mu[i, 1]
            v = (d * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
            d2[i, j] = v
            if v <= gate:
                if match[i] >= 0 or owner[j] >= 0:
                    unique = False
                match[i] = j
                owner[j] = i
    return d2, match, unique


@njit(cache=True, nogil=True, error_model="numpy")
def window_extents(mu: np.ndarray, S: np.ndarray, depth: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the search windows of one frame need, per camera: the projections ``mu``
    (C, L, 2) with NaN where a landmark lies behind the camera (``depth`` (C, L) <= 0), the
    largest standard deviation (px) of the projected covariances ``S`` (C, L, 2, 2) (the
    square root of the largest eigenvalue, in closed form), and the smallest positive
    depth (inf where none)."""
    C, L = mu.shape[0], mu.shape[1]
    shown = mu.copy()
    sig_max = np.zeros(C)
    z_min = np.full(C, np.inf)
    for c in range(C):
        for n in range(L):
            a, b, d = S[c, n, 0, 0], S[c, n, 0, 1], S[c, n, 1, 1]
            lam = 0.5 * (a + d) + np.sqrt(max(0.25 * (a - d) ** 2 + b * b, 0.0))
            sig_max[c] = max(sig_max[c], np.sqrt(max(lam, 0.0)))
            z = depth[c, n]
            if z > 0:
                z_min[c] = min(z_min[c], z)
            else:
                shown[c, n, 0] = shown[c, n, 1] = np.nan
    return shown, sig_max, z_min
