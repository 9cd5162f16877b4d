"""Compiled per-pixel kernels of the marker detector (numba).

The windowed (tracking) mode measures ~80 small windows a frame. Written with numpy and
OpenCV calls, each step costs a fixed few microseconds per call whatever the pixel count, and
the steps added up to more than the pixels did. Two compiled passes now do that work on
exactly the same pixels (the tests compare them with the OpenCV operations they replace):

- :func:`reduce_windows` cuts the windows out of the images and reduces them by the
  detector's ``scale`` into one stacked image: block means rounded as
  ``cv2.resize(..., INTER_AREA)`` rounds them (through a table of the rounded means made
  with OpenCV itself), or every ``scale``-th pixel;
- the stacked image goes through ``cv2.cvtColor(..., COLOR_BGR2HSV)`` (one call);
- :func:`label_windows` tests the marker and highlight ranges (``cv2.inRange``'s closed
  bounds), labels the 8-connected marker blobs numbered as ``cv2.connectedComponents``
  numbers them on the stacked image, and sums per blob the pixel count, the first and second
  moments (exact integers, window coordinates), which window edges it touches and whether a
  highlight pixel is next to it.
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


@njit(cache=True, nogil=True)
def reduce_windows(images: tuple, cam_idx: np.ndarray, ox: np.ndarray, oy: np.ndarray,
                   sx: int, sy: int, pitch: int, s: int, area_mode: bool, table: np.ndarray
                   ) -> np.ndarray:
    """K windows of the reduced images, side by side: (sy, K * pitch, 3) uint8 BGR, the
    columns past ``sx`` in each period black.

    ``images``: C (H, W, 3) uint8 C-contiguous BGR images; ``cam_idx``, ``ox``, ``oy``: each
    window's camera and origin in the reduced image (the window lies inside it); ``table``:
    :func:`mean_table` of ``s`` (area mode).
    """
    n_win = cam_idx.shape[0]
    out = np.zeros((sy, n_win * pitch, 3), np.uint8)
    span = 3 * sx * s
    acc = np.empty(span, np.int32)
    for w in range(n_win):
        img = images[cam_idx[w]]
        width = img.shape[1]
        flat = img.reshape(-1)
        col0 = w * pitch
        for y in range(sy):
            row = (oy[w] + y) * s
            if s == 1 or not area_mode:
                base = ((row + s // 2) * width + ox[w] * s + s // 2) * 3
                src = flat[base:base + 3 * s * sx]
                dst = out[y, col0:col0 + sx].reshape(-1)
                for x in range(sx):
                    dst[3 * x] = src[3 * s * x]
                    dst[3 * x + 1] = src[3 * s * x + 1]
                    dst[3 * x + 2] = src[3 * s * x + 2]
                continue
            base = (row * width + ox[w] * s) * 3
            src = flat[base:base + span]
            for j in range(span):
                acc[j] = src[j]
            for i in range(1, s):
                src = flat[base + i * width * 3:base + i * width * 3 + span]
                for j in range(span):
                    acc[j] += src[j]
            dst = out[y, col0:col0 + sx].reshape(-1)
            if s == 2:  # (the common factors written out: several times faster)
                for x in range(sx):
                    b = 6 * x
                    dst[3 * x] = table[acc[b] + acc[b + 3]]
                    dst[3 * x + 1] = table[acc[b + 1] + acc[b + 4]]
                    dst[3 * x + 2] = table[acc[b + 2] + acc[b + 5]]
            elif s == 3:
                for x in range(sx):
                    b = 9 * x
                    dst[3 * x] = table[acc[b] + acc[b + 3] + acc[b + 6]]
                    dst[3 * x + 1] = table[acc[b + 1] + acc[b + 4] + acc[b + 7]]
                    dst[3 * x + 2] = table[acc[b + 2] + acc[b + 5] + acc[b + 8]]
            else:
                for x in range(sx):
                    b = 3 * s * x
                    t0, t1, t2 = acc[b], acc[b + 1], acc[b + 2]
                    for i in range(1, s):
                        t0 += acc[b + 3 * i]
                        t1 += acc[b + 3 * i + 1]
                        t2 += acc[b + 3 * i + 2]
                    dst[3 * x], dst[3 * x + 1], dst[3 * x + 2] = table[t0], table[t1], table[t2]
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


@njit(cache=True, nogil=True)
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
    for y in range(sy):
        src = hsv[y].reshape(-1)
        row_cls = cls[y]
        row_hl = hl[y]
        for x in range(total):
            m = bits[0, src[3 * x]] & bits[1, src[3 * x + 1]] & bits[2, src[3 * x + 2]]
            marker = (m & 127) != 0
            light = (m >= 128) and not marker
            row_cls[x] = _MARKER if marker else (_HIGHLIGHT if light else _OTHER)
            row_hl[x] = 255 if light else 0
    for w in range(n_win):  # nothing is marker past sx in a period
        for y in range(sy):
            for x in range(w * pitch + sx, (w + 1) * pitch):
                cls[y, x] = _OTHER
                hl[y, x] = 0
    # highlight pixels per row, cumulated: hl_before[y, x] = how many lie left of column x
    hl_before = np.zeros((sy, total + 1), np.int32)
    for y in range(sy):
        run = 0
        for x in range(total):
            hl_before[y, x] = run
            if cls[y, x] == _HIGHLIGHT:
                run += 1
        hl_before[y, total] = run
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
        st = stats[k + 1]
        st[ST_COUNT] += n
        st[ST_SX] += sum_x
        st[ST_SY] += n * y
        st[ST_SXX] += _squares_to(x1) - _squares_to(x0 - 1)
        st[ST_SYY] += n * y * y
        st[ST_SXY] += sum_x * y
        st[ST_WIN] = w
        if x0 == 0:
            st[ST_LEFT] = 1
        if x1 == sx - 1:
            st[ST_RIGHT] = 1
        if y == 0:
            st[ST_TOP] = 1
        if y == sy - 1:
            st[ST_BOTTOM] = 1
        c0, c1 = max(w * pitch + x0 - 1, 0), w * pitch + x1 + 2  # columns c0 .. c1 - 1
        for yy in range(max(y - 1, 0), min(y + 2, sy)):
            if hl_before[yy, c1] > hl_before[yy, c0]:
                st[ST_HL] = 1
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
        lab[r_y[r], r_w[r] * pitch + r_x0[r]:r_w[r] * pitch + r_x1[r] + 1] = new[
            slot[root_of[r]]]
    return lab, hl, out


@njit(cache=True, nogil=True)
def _root(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True, nogil=True)
def _squares_to(k: int) -> int:
    """0^2 + 1^2 + ... + k^2 (0 for k < 1)."""
    return k * (k + 1) * (2 * k + 1) // 6 if k > 0 else 0
