"""Compiled kernels of the marker detector (numba).

The windowed (tracking) mode measures ~80 small windows a frame. Written with numpy and
OpenCV calls, each step costs a fixed few microseconds per call whatever the pixel count, and
the steps added up to more than the pixels did. These kernels do that work on exactly the
same pixels and give the same numbers (the tests compare them with the OpenCV and numpy
operations they replace):

- :func:`reduce_windows` cuts the windows out of the images and reduces them by the
  detector's ``scale`` into one stacked image: block means rounded as
  ``cv2.resize(..., INTER_AREA)`` rounds them (through a table of the rounded means made
  with OpenCV itself), or every ``scale``-th pixel;
- the stacked image goes through ``cv2.cvtColor(..., COLOR_BGR2HSV)`` (one call);
- :func:`label_windows` tests the marker and highlight ranges (``cv2.inRange``'s closed
  bounds), labels the 8-connected marker blobs numbered as ``cv2.connectedComponents``
  numbers them on the stacked image, and sums per blob the pixel count, the first and second
  moments (exact integers, window coordinates), which window edges it touches and whether a
  highlight pixel is next to it;
- :func:`select_blobs` and :func:`blob_rows`: the size criterion, one blob per overlapping
  windows, the quality and the output rows;
- for blobs cut by a highlight or the image border (their contours and fill stay OpenCV's):
  :func:`partial_outlines`, :func:`fit_ellipses` (``cv2.fitEllipse``'s fit),
  :func:`fit_circles`, :func:`outline_shares` and :func:`fitted_outlines`;
- :func:`core.tracking.compilation.warm_up` compiles them all (with the tracking loop's
  other kernels) ahead of use.
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit

# the blob statistics, one row per label (row 0: the background)
ST_COUNT, ST_SX, ST_SY, ST_SXX, ST_SYY, ST_SXY = 0, 1, 2, 3, 4, 5
ST_WIN, ST_LEFT, ST_RIGHT, ST_TOP, ST_BOTTOM, ST_HL = 6, 7, 8, 9, 10, 11
N_STATS = 12

_OTHER, _MARKER, _HIGHLIGHT = 0, 1, 2
FLT_EPSILON = float(np.finfo(np.float32).eps)


def mean_table(s: int) -> np.ndarray:
    """(255 s^2 + 1,) uint8: the rounded mean of an ``s x s`` block of 8-bit pixels from the
    block's sum, exactly as ``cv2.resize(..., INTER_AREA)`` rounds it (half up for a factor
    of 2, half to even otherwise); made with OpenCV itself, one block per possible sum."""
    a = s * s
    total = np.arange(255 * a + 1)
    blocks = np.zeros((total.size, a), np.int64)
    full, rest = np.divmod(total, 255)
    for i in range(a):  # fill the block's pixels with 255s, then the remainder
        blocks[:, i] = np.where(i < full, 255, np.where(i == full, rest, 0))
    img = blocks.reshape(-1, s, s).transpose(1, 0, 2).reshape(s, -1).astype(np.uint8)
    out = cv2.resize(img, (total.size, 1), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(out.reshape(-1))


@njit(cache=True, nogil=True, error_model="numpy")
def _reduce_span(flat: np.ndarray, width: int, row: int, x0: int, n: int, s: int,
                 area_mode: bool, table: np.ndarray, acc: np.ndarray, dst: np.ndarray) -> None:
    """Reduced pixels ``x0 .. x0 + n - 1`` of reduced row ``row`` of an image (``flat``:
    its C-order bytes, ``width`` pixels wide) into ``dst`` (3 n bytes, BGR)."""
    if s == 1 or not area_mode:
        base = ((row * s + s // 2) * width + x0 * s + s // 2) * 3
        src = flat[base:base + 3 * s * n]
        for x in range(n):
            dst[3 * x] = src[3 * s * x]
            dst[3 * x + 1] = src[3 * s * x + 1]
            dst[3 * x + 2] = src[3 * s * x + 2]
        return
    span = 3 * n * s
    base = (row * s * width + x0 * s) * 3
    src = flat[base:base + span]
    for j in range(span):
        acc[j] = src[j]
    for i in range(1, s):
        src = flat[base + i * width * 3:base + i * width * 3 + span]
        for j in range(span):
            acc[j] += src[j]
    if s == 2:  # (the common factors written out: several times faster)
        for x in range(n):
            b = 6 * x
            dst[3 * x] = table[acc[b] + acc[b + 3]]
            dst[3 * x + 1] = table[acc[b + 1] + acc[b + 4]]
            dst[3 * x + 2] = table[acc[b + 2] + acc[b + 5]]
    elif s == 3:
        for x in range(n):
            b = 9 * x
            dst[3 * x] = table[acc[b] + acc[b + 3] + acc[b + 6]]
            dst[3 * x + 1] = table[acc[b + 1] + acc[b + 4] + acc[b + 7]]
            dst[3 * x + 2] = table[acc[b + 2] + acc[b + 5] + acc[b + 8]]
    else:
        for x in range(n):
            b = 3 * s * x
            t0, t1, t2 = acc[b], acc[b + 1], acc[b + 2]
            for i in range(1, s):
                t0 += acc[b + 3 * i]
                t1 += acc[b + 3 * i + 1]
                t2 += acc[b + 3 * i + 2]
            dst[3 * x], dst[3 * x + 1], dst[3 * x + 2] = table[t0], table[t1], table[t2]


@njit(cache=True, nogil=True, error_model="numpy")
def reduce_windows(images: tuple, cam_idx: np.ndarray, ox: np.ndarray, oy: np.ndarray,
                   sx: int, sy: int, pitch: int, s: int, area_mode: bool, table: np.ndarray
                   ) -> np.ndarray:
    """K windows of the reduced images, side by side: (sy, K * pitch, 3) uint8 BGR, the
    columns past ``sx`` in each period black.

    ``images``: C (H, W, 3) uint8 C-contiguous BGR images; ``cam_idx``, ``ox``, ``oy``: each
    window's camera and origin in the reduced image (the window lies inside it); ``table``:
    :func:`mean_table` of ``s`` (area mode).

    Each camera's image is read once, row after row, over the span of columns its windows
    need in that row (the windows of neighbouring markers overlap, and images fresh from
    a decoder or a camera are not in the cache: reading in order lets the processor fetch
    ahead), into a reduced crop from which the windows are copied.
    """
    n_win = cam_idx.shape[0]
    out = np.zeros((sy, n_win * pitch, 3), np.uint8)
    acc = np.empty(3 * s * (max(ox.max(), 0) + sx + 1), np.int32)
    for c in range(len(images)):
        img = images[c]
        width = img.shape[1]
        flat = img.reshape(-1)
        y0, y1, x0, x1 = 1 << 30, -1, 1 << 30, -1
        for w in range(n_win):
            if cam_idx[w] == c:
                y0, y1 = min(y0, oy[w]), max(y1, oy[w] + sy)
                x0, x1 = min(x0, ox[w]), max(x1, ox[w] + sx)
        if y1 < 0:
            continue
        # per reduced row, the columns some window of this camera covers
        lo = np.full(y1 - y0, 1 << 30, np.int64)
        hi = np.full(y1 - y0, -1, np.int64)
        for w in range(n_win):
            if cam_idx[w] == c:
                for r in range(oy[w] - y0, oy[w] - y0 + sy):
                    lo[r] = min(lo[r], ox[w])
                    hi[r] = max(hi[r], ox[w] + sx)
        crop = np.empty((y1 - y0, x1 - x0, 3), np.uint8)
        for r in range(y1 - y0):
            if hi[r] > lo[r]:
                _reduce_span(flat, width, y0 + r, lo[r], hi[r] - lo[r], s, area_mode, table,
                             acc, crop[r, lo[r] - x0:hi[r] - x0].reshape(-1))
        for w in range(n_win):
            if cam_idx[w] == c:
                out[:, w * pitch:w * pitch + sx] = crop[oy[w] - y0:oy[w] - y0 + sy,
                                                        ox[w] - x0:ox[w] - x0 + sx]
    return out


def range_bits(lo: np.ndarray, hi: np.ndarray, hl_lo: np.ndarray, hl_hi: np.ndarray
               ) -> np.ndarray:
    """(3, 256) uint8: per HSV channel and value, bit r set where the value lies in marker
    range r (closed bounds, as ``cv2.inRange``), bit 7 where it lies in the highlight range.
    A pixel is in a range where the range's bit is set in all three channels."""
    lo, hi = np.asarray(lo, np.int64).reshape(-1, 3), np.asarray(hi, np.int64).reshape(-1, 3)
    if lo.shape[0] > 7:
        raise ValueError("at most 7 marker HSV ranges")
    v = np.arange(256)[:, None]
    bits = np.zeros((3, 256), np.uint8)
    for ch in range(3):
        inside = (v >= lo[:, ch]) & (v <= hi[:, ch])  # (256, R)
        bits[ch] = (inside * (1 << np.arange(lo.shape[0]))).sum(axis=1)
        bits[ch] |= np.where((v[:, 0] >= hl_lo[ch]) & (v[:, 0] <= hl_hi[ch]), 128, 0
                             ).astype(np.uint8)
    return bits


@njit(cache=True, nogil=True, error_model="numpy")
def label_windows(hsv: np.ndarray, n_win: int, sx: int, pitch: int, bits: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Label the marker blobs of K windows laid side by side.

    Parameters
    ----------
    hsv : (sy, K * pitch, 3) uint8: the stacked windows in OpenCV's HSV (H 0..179)
    n_win, sx, pitch : the number of windows, their width and the stacking period (> sx)
    bits : :func:`range_bits` of the marker ranges (a pixel in any of them is marker) and
        of the highlight range (counted only on pixels that are not marker)

    Returns
    -------
    lab : (sy, K * pitch) int32: the labels of the stacked windows (0: background)
    hl : (sy, K * pitch) uint8: 255 on highlight pixels that are not marker pixels
    stats : (n_labels, N_STATS) int64: per label (row 0 unused) the ``ST_*`` fields, sums
        in window coordinates, ``ST_WIN`` the window, the edge and highlight flags 0/1
    """
    sy = hsv.shape[0]
    total = hsv.shape[1]
    lab = np.zeros((sy, total), np.int32)
    hl = np.zeros((sy, total), np.uint8)
    cls = np.zeros((sy, total), np.uint8)
    for y in range(sy):  # (the columns past sx in a period stay background)
        src = hsv[y].reshape(-1)
        row_cls = cls[y]
        row_hl = hl[y]
        for w in range(n_win):
            for x in range(w * pitch, w * pitch + sx):
                m = bits[0, src[3 * x]] & bits[1, src[3 * x + 1]] & bits[2, src[3 * x + 2]]
                if m & 127:
                    row_cls[x] = _MARKER
                elif m >= 128:
                    row_cls[x] = _HIGHLIGHT
                    row_hl[x] = 255
    # runs of marker pixels (window coordinates), joined across rows by union-find
    # (allocated once for the most runs there can be: arrays grown inside the loop make
    # numba's code about ten times slower)
    cap = n_win * sy * ((sx + 1) // 2)
    r_y = np.empty(cap, np.int64)
    r_x0 = np.empty(cap, np.int64)
    r_x1 = np.empty(cap, np.int64)
    r_w = np.empty(cap, np.int64)
    parent = np.empty(cap, np.int64)
    n_runs = 0
    for w in range(n_win):
        col0 = w * pitch
        prev_lo = prev_hi = n_runs
        for y in range(sy):
            row = cls[y, col0:col0 + sx]
            cur_lo = n_runs
            x = 0
            while x < sx:
                if row[x] != _MARKER:
                    x += 1
                    continue
                x0 = x
                while x < sx and row[x] == _MARKER:
                    x += 1
                r_y[n_runs], r_x0[n_runs], r_x1[n_runs], r_w[n_runs] = y, x0, x - 1, w
                parent[n_runs] = n_runs
                n_runs += 1
            # 8-connected: runs of neighbouring rows touch when they overlap or meet diagonally
            i, j = prev_lo, cur_lo
            while i < prev_hi and j < n_runs:
                if r_x1[i] + 1 < r_x0[j]:
                    i += 1
                elif r_x1[j] + 1 < r_x0[i]:
                    j += 1
                else:
                    a, b = _root(parent, i), _root(parent, j)
                    if a != b:
                        parent[max(a, b)] = min(a, b)
                    if r_x1[i] < r_x1[j]:
                        i += 1
                    else:
                        j += 1
            prev_lo, prev_hi = cur_lo, n_runs
    # one label per root, numbered as cv2.connectedComponents (8-connected) numbers them: it
    # scans 2x2 blocks in raster order and numbers the blobs in the order their first block
    # is met
    root_of = np.empty(n_runs, np.int64)
    slot = np.full(n_runs, -1, np.int64)
    n_blobs = 0
    for r in range(n_runs):
        a = _root(parent, r)
        root_of[r] = a
        if slot[a] < 0:
            slot[a] = n_blobs
            n_blobs += 1
    stats = np.zeros((n_blobs + 1, N_STATS), np.int64)
    first = np.full(n_blobs, np.iinfo(np.int64).max, np.int64)
    for r in range(n_runs):
        k = slot[root_of[r]]
        y, x0, x1, w = r_y[r], r_x0[r], r_x1[r], r_w[r]
        n = x1 - x0 + 1
        sum_x = (x0 + x1) * n // 2
        q = k + 1
        stats[q, ST_COUNT] += n
        stats[q, ST_SX] += sum_x
        stats[q, ST_SY] += n * y
        stats[q, ST_SXX] += _squares_to(x1) - _squares_to(x0 - 1)
        stats[q, ST_SYY] += n * y * y
        stats[q, ST_SXY] += sum_x * y
        stats[q, ST_WIN] = w
        if x0 == 0:
            stats[q, ST_LEFT] = 1
        if x1 == sx - 1:
            stats[q, ST_RIGHT] = 1
        if y == 0:
            stats[q, ST_TOP] = 1
        if y == sy - 1:
            stats[q, ST_BOTTOM] = 1
        if stats[q, ST_HL] == 0:  # a highlight pixel next to the run?
            c0, c1 = max(w * pitch + x0 - 1, 0), min(w * pitch + x1 + 2, total)
            for yy in range(max(y - 1, 0), min(y + 2, sy)):
                for xx in range(c0, c1):
                    if cls[yy, xx] == _HIGHLIGHT:
                        stats[q, ST_HL] = 1
        blk = (y // 2) * total + (w * pitch + x0) // 2
        if blk < first[k]:
            first[k] = blk
    order = np.argsort(first)
    new = np.empty(n_blobs, np.int64)
    out = np.zeros((n_blobs + 1, N_STATS), np.int64)
    for i in range(n_blobs):
        new[order[i]] = i + 1
        out[i + 1] = stats[order[i] + 1]
    for r in range(n_runs):
        v = new[slot[root_of[r]]]
        y, c0 = r_y[r], r_w[r] * pitch
        for x in range(c0 + r_x0[r], c0 + r_x1[r] + 1):
            lab[y, x] = v
    return lab, hl, out


@njit(cache=True, nogil=True, error_model="numpy")
def _root(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True, nogil=True, error_model="numpy")
def _squares_to(k: int) -> int:
    """0^2 + 1^2 + ... + k^2 (0 for k < 1)."""
    return k * (k + 1) * (2 * k + 1) // 6 if k > 0 else 0


@njit(cache=True, nogil=True, error_model="numpy")
def _solve(M: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """x with M x = b for a small square M (Gaussian elimination, partial pivoting), and
    det M (x is meaningless where it is 0)."""
    m = M.shape[0]
    A = M.copy()
    x = b.copy()
    det = 1.0
    for col in range(m):
        p = col
        for r in range(col + 1, m):
            if abs(A[r, col]) > abs(A[p, col]):
                p = r
        if p != col:
            for c in range(m):
                A[col, c], A[p, c] = A[p, c], A[col, c]
            x[col], x[p] = x[p], x[col]
            det = -det
        det *= A[col, col]
        if A[col, col] == 0.0:
            return x, 0.0
        for r in range(col + 1, m):
            f = A[r, col] / A[col, col]
            for c in range(col, m):
                A[r, c] -= f * A[col, c]
            x[r] -= f * x[col]
    for r in range(m - 1, -1, -1):
        for c in range(r + 1, m):
            x[r] -= A[r, c] * x[c]
        x[r] /= A[r, r]
    return x, det


@njit(cache=True, nogil=True, error_model="numpy")
def _solve3(M: np.ndarray, b: np.ndarray) -> tuple[bool, np.ndarray]:
    """x with M x = b for a 3x3 M; False where M is singular by the test
    ``|det M| <= 1e-12 trace(M)^3``."""
    x, det = _solve(M, b)
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    return abs(det) > 1e-12 * tr**3, x


@njit(cache=True, nogil=True, error_model="numpy")
def fit_circles(pts: np.ndarray, starts: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Least-squares circles through point sets: (M, 3) centre x, y and radius of the sets
    ``pts[starts[k]:starts[k + 1]]`` for k in ``which``; NaN where a set is degenerate.

    Algebraic (Kasa) start, then Gauss-Newton on the geometric point-to-circle distances
    (at most 8 steps, until a step is below 1e-6 px).
    """
    out = np.full((which.shape[0], 3), np.nan)
    M = np.empty((3, 3))
    g = np.empty(3)
    for i in range(which.shape[0]):
        p = pts[starts[which[i]]:starts[which[i] + 1]]
        n = p.shape[0]
        # circle x^2 + y^2 + D x + E y + F = 0: (A^T A) [D E F] = -A^T z with A = [x y 1]
        M[:] = 0.0
        g[:] = 0.0
        for j in range(n):
            x, y = p[j, 0], p[j, 1]
            z = x * x + y * y
            M[0, 0] += x * x
            M[0, 1] += x * y
            M[0, 2] += x
            M[1, 1] += y * y
            M[1, 2] += y
            g[0] -= x * z
            g[1] -= y * z
            g[2] -= z
        M[2, 2] = n
        M[1, 0], M[2, 0], M[2, 1] = M[0, 1], M[0, 2], M[1, 2]
        ok, sol = _solve3(M, g)
        if not ok:
            continue
        cx, cy = -0.5 * sol[0], -0.5 * sol[1]
        r2 = cx * cx + cy * cy - sol[2]
        if not r2 > 0:
            continue
        r = np.sqrt(r2)
        for _ in range(8):
            M[:] = 0.0
            g[:] = 0.0
            for j in range(n):
                dx, dy = p[j, 0] - cx, p[j, 1] - cy
                dist = max(np.sqrt(dx * dx + dy * dy), 1e-12)
                ux, uy = dx / dist, dy / dist  # J = -[ux, uy, 1], residual dist - r
                res = dist - r
                M[0, 0] += ux * ux
                M[0, 1] += ux * uy
                M[0, 2] += ux
                M[1, 1] += uy * uy
                M[1, 2] += uy
                g[0] += ux * res
                g[1] += uy * res
                g[2] += res
            M[2, 2] = n
            M[1, 0], M[2, 0], M[2, 1] = M[0, 1], M[0, 2], M[1, 2]
            ok, step = _solve3(M, g)
            if not ok:
                break
            cx, cy, r = cx + step[0], cy + step[1], r + step[2]
            if max(abs(step[0]), abs(step[1]), abs(step[2])) < 1e-6:
                break
        if ok:
            out[i, 0], out[i, 1], out[i, 2] = cx, cy, r
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def outline_shares(pts: np.ndarray, blob: np.ndarray, ell: np.ndarray) -> np.ndarray:
    """The share of each fitted outline that its blob's visible boundary points cover: the
    angle of every point around its ellipse (or circle) in bins of about 1.5 px of outline,
    and the share of bins hit.

    ``pts`` (N, 2) with their blob index ``blob`` (N,); ``ell`` (K, 5) rows ``ex, ey, d1,
    d2, angle_deg`` (diameters). Returns (K,) shares (0 for a blob without points or with a
    non-finite ellipse).
    """
    K = ell.shape[0]
    n_bins = np.zeros(K, np.int64)
    offset = np.zeros(K + 1, np.int64)
    for k in range(K):
        span = ell[k, 2] + ell[k, 3]
        if not np.isfinite(span):
            span = 0.0
        n_bins[k] = max(12, int(0.5 * np.pi * span / 1.5))
        offset[k + 1] = offset[k] + n_bins[k]
    seen = np.zeros(offset[K], np.bool_)
    for i in range(pts.shape[0]):
        k = blob[i]
        th = np.deg2rad(ell[k, 4])
        rx, ry = pts[i, 0] - ell[k, 0], pts[i, 1] - ell[k, 1]
        u = (rx * np.cos(th) + ry * np.sin(th)) / (0.5 * ell[k, 2])
        v = (-rx * np.sin(th) + ry * np.cos(th)) / (0.5 * ell[k, 3])
        a = np.arctan2(v, u)
        if not np.isfinite(a):
            continue
        nb = n_bins[k]
        b = int(np.floor((a + np.pi) / (2 * np.pi) * nb)) % nb
        seen[offset[k] + b] = True
    out = np.zeros(K)
    for k in range(K):
        hit = 0
        for b in range(offset[k], offset[k + 1]):
            hit += seen[b]
        out[k] = hit / n_bins[k]
    return out


# columns of the per-camera size limits that select_blobs and blob_rows take
LIM_NOMINAL, LIM_AREA_MIN, LIM_AREA_MAX, LIM_RADIUS_MAX, LIM_ROUNDNESS = 0, 1, 2, 3, 4


@njit(cache=True, nogil=True, error_model="numpy")
def semi_axes(cxx: float, cyy: float, cxy: float) -> tuple[float, float]:
    """Semi-axes (major, minor) of a uniform ellipse with these central second moments, px;
    the variance of the pixel grid (1/12 px^2 per axis) is removed first."""
    tr = 0.5 * (cxx + cyy)
    d = np.sqrt(max(0.25 * (cxx - cyy) ** 2 + cxy * cxy, 0.0))
    return (2.0 * np.sqrt(max(tr + d - 1.0 / 12.0, 0.0)),
            2.0 * np.sqrt(max(tr - d - 1.0 / 12.0, 0.0)))


@njit(cache=True, nogil=True, error_model="numpy")
def select_blobs(st: np.ndarray, cam_idx: np.ndarray, ox: np.ndarray, oy: np.ndarray,
                 sx: int, sy: int, widths: np.ndarray, heights: np.ndarray, lim: np.ndarray,
                 min_fill: float) -> tuple[np.ndarray, np.ndarray]:
    """The blobs of :func:`label_windows` worth measuring, each once.

    A blob passes the size gate on its visible area (``min_fill`` of the smallest marker up
    to the largest), must not touch its window's edge unless that edge is the image's, and
    a blob seen through several overlapping windows (same camera, area and summed image
    coordinates) is kept in its first window only.

    Returns
    -------
    labels : (M,) int64, ascending
    geom : (M, 6) float64: centre x, y (reduced image), area, semi-axes a, b, and 1.0 where
        the outline may be partly hidden (it touches the image edge or a highlight)
    """
    n_lab = st.shape[0]
    keys = np.empty(n_lab, np.int64)
    labels = np.empty(n_lab, np.int64)
    n = 0
    for k in range(1, n_lab):
        w = st[k, ST_WIN]
        c = cam_idx[w]
        cnt = st[k, ST_COUNT]
        if not (cnt >= lim[c, LIM_AREA_MIN] * min_fill and cnt <= lim[c, LIM_AREA_MAX]):
            continue
        wx, wy = ox[w], oy[w]
        if ((st[k, ST_LEFT] != 0 and wx != 0) or (st[k, ST_TOP] != 0 and wy != 0)
                or (st[k, ST_RIGHT] != 0 and wx + sx != widths[c])
                or (st[k, ST_BOTTOM] != 0 and wy + sy != heights[c])):
            continue
        key = (c << 14) + cnt
        key = (key << 24) + st[k, ST_SX] + wx * cnt
        keys[n] = (key << 24) + st[k, ST_SY] + wy * cnt
        labels[n] = k
        n += 1
    order = np.argsort(keys[:n], kind="mergesort")  # stable: the first of equal keys first
    keep = np.ones(n, np.bool_)
    for i in range(1, n):
        if keys[order[i]] == keys[order[i - 1]]:
            keep[order[i]] = False
    m = 0
    for i in range(n):
        m += keep[i]
    out = np.empty(m, np.int64)
    geom = np.empty((m, 6))
    j = 0
    for i in range(n):
        if not keep[i]:
            continue
        k = labels[i]
        w = st[k, ST_WIN]
        c = cam_idx[w]
        cnt = float(st[k, ST_COUNT])
        mx, my = st[k, ST_SX] / cnt, st[k, ST_SY] / cnt
        a, b = semi_axes(st[k, ST_SXX] / cnt - mx * mx, st[k, ST_SYY] / cnt - my * my,
                         st[k, ST_SXY] / cnt - mx * my)
        on_edge = ((st[k, ST_LEFT] != 0 and ox[w] == 0) or (st[k, ST_TOP] != 0 and oy[w] == 0)
                   or (st[k, ST_RIGHT] != 0 and ox[w] + sx == widths[c])
                   or (st[k, ST_BOTTOM] != 0 and oy[w] + sy == heights[c]))
        out[j] = k
        geom[j, 0], geom[j, 1], geom[j, 2] = mx + ox[w], my + oy[w], cnt
        geom[j, 3], geom[j, 4] = a, b
        geom[j, 5] = 1.0 if (on_edge or st[k, ST_HL] != 0) else 0.0
        j += 1
    return out, geom


@njit(cache=True, nogil=True, error_model="numpy")
def blob_rows(geom: np.ndarray, share: np.ndarray, partial: np.ndarray, ok: np.ndarray,
              cams: np.ndarray, wins: np.ndarray, window_ids: np.ndarray, lim: np.ndarray,
              s: int, min_fill: float, min_quality: float) -> tuple[np.ndarray, np.ndarray]:
    """The size criterion and the quality of measured blobs, and their output rows.

    ``geom`` (M, 5+): centre x, y (reduced image), visible area, semi-axes a, b; ``share``
    the share of the outline seen; ``partial`` whether the outline was partly hidden (the
    ellipse's area then stands for the marker's); ``ok`` whether the measurement worked.

    Returns the rows (M, 8): x, y (px, full image), area (px^2), a, b (px), quality,
    partial (0/1), search window (its index among the caller's windows, -1 in whole-image
    mode); and (M,) bool: which rows pass.
    """
    m = geom.shape[0]
    rows = np.empty((m, 8))
    passed = np.empty(m, np.bool_)
    for i in range(m):
        x, y, area, a, b = geom[i, 0], geom[i, 1], geom[i, 2], geom[i, 3], geom[i, 4]
        c = cams[i]
        nominal = lim[c, LIM_NOMINAL]
        ell = np.pi * a * b
        good = ok[i]
        full_area = ell if partial[i] else area
        good = good and lim[c, LIM_AREA_MIN] <= full_area <= lim[c, LIM_AREA_MAX]
        round_ = b / a if a > 0 else 0.0
        fill = area / ell if ell > 0 else 0.0
        if partial[i]:
            q_fill = min(fill, 1.0)
            good = good and fill >= min_fill
        else:
            q_fill = min(fill, 1.0 / fill if fill > 0 else 1.0)
        good = good and round_ >= lim[c, LIM_ROUNDNESS]
        q = min(area / nominal, nominal / area) * round_ * q_fill * share[i]
        good = good and q >= min_quality
        rows[i, 0], rows[i, 1] = (x + 0.5) * s - 0.5, (y + 0.5) * s - 0.5
        rows[i, 2], rows[i, 3], rows[i, 4] = area * s * s, a * s, b * s
        rows[i, 5], rows[i, 6] = q, 1.0 if partial[i] else 0.0
        rows[i, 7] = window_ids[wins[i]]
        passed[i] = good
    return rows, passed


@njit(cache=True, nogil=True, error_model="numpy")
def partial_outlines(filled: np.ndarray, hl: np.ndarray, pts: np.ndarray, blob: np.ndarray,
                     K: int, wins: np.ndarray, cams: np.ndarray, sub: np.ndarray, pitch: int,
                     ox: np.ndarray, oy: np.ndarray, widths: np.ndarray, heights: np.ndarray,
                     min_boundary_seen: float) -> tuple[np.ndarray, ...]:
    """The outlines of K blobs that may be partly hidden, on their stacked windows.

    Parameters
    ----------
    filled : (sy, T) int32: 1 + k on the pixels of blob k with its holes filled, else 0
    hl : (sy, T) uint8: highlight pixels (non-zero)
    pts : (P, 2) int: (x, y) stacked coordinates of the blobs' outer contours, grouped by
        blob in ascending order (``blob`` (P,) says whose)
    wins, cams, sub : (K,) each blob's window, camera and place among the stacked windows
    ox, oy : the windows' origins in the reduced images; widths, heights: the reduced images'

    Returns
    -------
    area (K,) filled pixel count; x, y, a, b (K,): centre (reduced image) and semi-axes of the
    blobs wholly seen (a highlight only beside them; moments of the filled blob), with
    ``whole`` (K,) bool; ``hidden_any`` (K,) bool: part of the outline borders a highlight or
    the image edge; the outline points that border the tissue, (Q, 2) float64 window
    coordinates with ``starts`` (K + 1,) per blob; ``fit`` (K,) bool: enough of them for an
    ellipse fit.
    """
    sy, T = filled.shape
    area = np.zeros(K)
    sums = np.zeros((K, 5))
    for yy in range(sy):
        for xx in range(T):
            k = filled[yy, xx] - 1
            if k >= 0:
                area[k] += 1
                sums[k, 0] += xx
                sums[k, 1] += yy
                sums[k, 2] += xx * xx
                sums[k, 3] += yy * yy
                sums[k, 4] += xx * yy
    P = pts.shape[0]
    hidden = np.zeros(P, np.bool_)
    n_pts = np.zeros(K, np.int64)
    n_hidden = np.zeros(K, np.int64)
    for i in range(P):
        k = blob[i]
        px, py = pts[i, 0], pts[i, 1]
        gx, gy = px - sub[k] * pitch + ox[wins[k]], py + oy[wins[k]]
        c = cams[k]
        h = gx == 0 or gx == widths[c] - 1 or gy == 0 or gy == heights[c] - 1
        if not h:  # a highlight pixel outside the filled blob next to this point
            for ny in range(max(py - 1, 0), min(py + 2, sy)):
                for nx in range(max(px - 1, 0), min(px + 2, T)):
                    if hl[ny, nx] != 0 and filled[ny, nx] == 0:
                        h = True
        hidden[i] = h
        n_pts[k] += 1
        n_hidden[k] += h
    x, y, a, b = np.zeros(K), np.zeros(K), np.zeros(K), np.zeros(K)
    whole = np.zeros(K, np.bool_)
    hidden_any = np.zeros(K, np.bool_)
    fit = np.zeros(K, np.bool_)
    starts = np.zeros(K + 1, np.int64)
    for k in range(K):
        n_keep = n_pts[k] - n_hidden[k]
        starts[k + 1] = starts[k] + n_keep
        if n_pts[k] == 0:
            continue
        if n_hidden[k] == 0:
            m = max(area[k], 1.0)
            mx, my = sums[k, 0] / m, sums[k, 1] / m
            a[k], b[k] = semi_axes(sums[k, 2] / m - mx * mx, sums[k, 3] / m - my * my,
                                   sums[k, 4] / m - mx * my)
            x[k] = mx - sub[k] * pitch + ox[wins[k]]
            y[k] = my + oy[wins[k]]
            whole[k] = True
        else:
            hidden_any[k] = True
            fit[k] = n_keep >= 6 and n_keep >= min_boundary_seen * 0.5 * n_pts[k]
    keep = np.empty((starts[K], 2))
    j = 0
    for i in range(P):
        if not hidden[i]:
            k = blob[i]
            keep[j, 0], keep[j, 1] = pts[i, 0] - sub[k] * pitch, pts[i, 1]
            j += 1
    return area, x, y, a, b, whole, hidden_any, keep, starts, fit


@njit(cache=True, nogil=True, error_model="numpy")
def fitted_outlines(keep: np.ndarray, starts: np.ndarray, ell: np.ndarray, fit: np.ndarray,
                    filled: np.ndarray, sub: np.ndarray, pitch: int, sx: int,
                    r_max: np.ndarray, min_boundary_seen: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check and finish the ellipse fits of partly hidden blobs (see :func:`partial_outlines`
    for ``keep``, ``starts``, ``filled``, ``sub``).

    ``ell`` (K, 5): the fitted ellipses (centre x, y in window coordinates, diameters, angle
    in degrees; NaN where none) with ``fit`` (K,) where there is one. An ellipse fitted to
    less than 70 % of its outline is ill-determined: a circle is fitted instead. A fit
    passes where at least ``min_boundary_seen`` of its outline is seen, its centre lies on
    the blob (true for a marker seen more than half) and its major semi-axis is at most
    1.5 ``r_max`` (K,).

    Returns ``ell`` (circles replacing short-arc ellipses), the share of each outline seen,
    the semi-axes (K, 2) (boundary pixel centres lie half a pixel inside the outline) and
    which fits pass.
    """
    K = ell.shape[0]
    ell = ell.copy()
    fit = fit.copy()
    for k in range(K):
        if fit[k] and not (np.isfinite(ell[k, 0]) and np.isfinite(ell[k, 1])
                           and ell[k, 2] > 0 and ell[k, 3] > 0):
            fit[k] = False
    blob = np.empty(starts[K], np.int64)
    for k in range(K):
        blob[starts[k]:starts[k + 1]] = k
    sel = np.zeros(starts[K], np.bool_)
    for k in range(K):
        sel[starts[k]:starts[k + 1]] = fit[k]
    share = outline_shares(keep[sel], blob[sel], ell)
    n_arc = 0
    for k in range(K):
        n_arc += fit[k] and share[k] < 0.7
    if n_arc:
        ks = np.empty(n_arc, np.int64)
        j = 0
        for k in range(K):
            if fit[k] and share[k] < 0.7:
                ks[j] = k
                j += 1
        circ = fit_circles(keep, starts, ks)
        sel[:] = False
        for i in range(n_arc):
            k = ks[i]
            if np.isfinite(circ[i, 0]) and np.isfinite(circ[i, 1]) and circ[i, 2] > 0:
                ell[k, 0], ell[k, 1] = circ[i, 0], circ[i, 1]
                ell[k, 2] = ell[k, 3] = 2 * circ[i, 2]
                ell[k, 4] = 0.0
                sel[starts[k]:starts[k + 1]] = True
            else:
                fit[k] = False
        arc_share = outline_shares(keep[sel], blob[sel], ell)
        for i in range(n_arc):
            if fit[ks[i]]:
                share[ks[i]] = arc_share[ks[i]]
    axes = np.zeros((K, 2))
    rows, cols = filled.shape
    for k in range(K):
        if not fit[k] or not share[k] >= min_boundary_seen:
            fit[k] = False
            continue
        cxi, cyi = int(np.rint(ell[k, 0])), int(np.rint(ell[k, 1]))
        if not (0 <= cxi < sx and 0 <= cyi < rows) or filled[cyi, sub[k] * pitch + cxi] != k + 1:
            fit[k] = False
            continue
        axes[k, 0] = 0.5 * max(ell[k, 2], ell[k, 3]) + 0.5
        axes[k, 1] = 0.5 * min(ell[k, 2], ell[k, 3]) + 0.5
        fit[k] = axes[k, 0] <= r_max[k] * 1.5
    return ell, share, axes, fit


@njit(cache=True, nogil=True, error_model="numpy")
def _lstsq(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares solution of A x = b (A (n, m), n >= m, full rank) by the normal
    equations; NaN where they are singular."""
    x, det = _solve(A.T @ A, A.T @ b)
    return x if det != 0.0 else np.full(A.shape[1], np.nan)


@njit(cache=True, nogil=True, error_model="numpy")
def fit_ellipses(pts: np.ndarray, starts: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Ellipses through point sets, as ``cv2.fitEllipse`` fits them: (M, 5) centre x, y,
    the two diameters (OpenCV's width, height) and the angle in degrees, for the sets
    ``pts[starts[k]:starts[k + 1]]`` (at least 6 points) for k in ``which``; NaN where a
    set is degenerate.

    OpenCV's least-squares conic fit (general conic without the constant term on centred,
    scaled points, the centre from its gradient, then the axes refitted about that centre),
    in double precision throughout (OpenCV rounds its result to float). Where OpenCV would
    jitter the points of a degenerate set at random and fit again, the fit fails (NaN).
    """
    out = np.full((which.shape[0], 5), np.nan)
    for i in range(which.shape[0]):
        p = pts[starts[which[i]]:starts[which[i] + 1]]
        n = p.shape[0]
        if n < 6:
            continue
        cx, cy = 0.0, 0.0
        for j in range(n):
            cx += p[j, 0]
            cy += p[j, 1]
        cx /= n
        cy /= n
        s = 0.0
        for j in range(n):
            s += abs(p[j, 0] - cx) + abs(p[j, 1] - cy)
        scale = 100.0 / max(s, FLT_EPSILON)  # OpenCV's conditioning
        A = np.empty((n, 5))
        b = np.full(n, 10000.0)
        for j in range(n):
            x, y = (p[j, 0] - cx) * scale, (p[j, 1] - cy) * scale
            A[j, 0], A[j, 1], A[j, 2], A[j, 3], A[j, 4] = -x * x, -y * y, -x * y, x, y
        # a degenerate set (singular values further apart than float precision): OpenCV
        # jitters its points at random and fits again; here the fit fails
        ev = np.linalg.eigvalsh(A.T @ A)
        if not (ev[0] > 0 and np.sqrt(ev[4] / ev[0]) * FLT_EPSILON < 1.0):
            continue
        g = _lstsq(A, b)
        if not np.isfinite(g[0]):
            continue
        # the centre: the gradient of the conic vanishes there
        det = 4 * g[0] * g[1] - g[2] * g[2]
        if det == 0.0:
            continue
        r0 = (2 * g[1] * g[3] - g[2] * g[4]) / det
        r1 = (2 * g[0] * g[4] - g[2] * g[3]) / det
        A3 = np.empty((n, 3))
        for j in range(n):
            x, y = (p[j, 0] - cx) * scale - r0, (p[j, 1] - cy) * scale - r1
            A3[j, 0], A3[j, 1], A3[j, 2] = x * x, y * y, x * y
        h = _lstsq(A3, np.ones(n))
        if not np.isfinite(h[0]):
            continue
        if abs(h[2]) > 1e-8:
            ang = -0.5 * np.arctan2(h[2], h[1] - h[0])
            t = h[2] / np.sin(-2.0 * ang)
        else:  # axis-aligned: the first diameter along x
            ang = 0.0
            t = h[1] - h[0]
        d0 = abs(h[0] + h[1] - t)
        if d0 > 1e-8:
            d0 = np.sqrt(2.0 / d0)
        d1 = abs(h[0] + h[1] + t)
        if d1 > 1e-8:
            d1 = np.sqrt(2.0 / d1)
        w, hh = 2 * d0, 2 * d1
        deg = ang * 180 / np.pi
        if w > hh:
            w, hh = hh, w
            deg = 90 + deg
        if deg < -180:
            deg += 360
        if deg > 360:
            deg -= 360
        out[i, 0], out[i, 1] = r0 / scale + cx, r1 / scale + cy
        out[i, 2], out[i, 3], out[i, 4] = w / scale, hh / scale, deg
    return out
