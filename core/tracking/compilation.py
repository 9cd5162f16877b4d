"""Compiling the tracking loop's kernels ahead of use.

The loop runs compiled (numba) kernels of two rooms: the marker detector's
(:mod:`core.vision.kernels`), the projection, reconstruction and per-view gate
(:mod:`core.vision.geometry_kernels`), and the per-landmark Mahalanobis gate of
:mod:`core.estimation.gating`. Each compiles on its first call for the argument types it
gets; the first run on a machine takes about half a minute for all of them. This room is
where they all meet, so the warm-up lives here: it calls each once with the types the
tracker passes (the estimation room's kernel through its public gate).
"""

from __future__ import annotations

import numpy as np

from core.estimation import mahalanobis_gate
from core.vision import geometry_kernels as G
from core.vision import kernels as K

__all__ = ["warm_up"]


def warm_up(n_cameras: int = 3) -> None:
    """Compile (or load from numba's cache) every kernel of the tracking loop.

    The detector's, the loop's geometry and its gates, for a rig of ``n_cameras`` cameras,
    with the argument types the tracker passes. The first run on a machine compiles for
    about half a minute; a program that wants to answer at once (the app) calls this in the
    background.

    Parameters
    ----------
    n_cameras : int
        Cameras of the rig (the kernels' tuples of images are typed by their length).
    """
    img = np.zeros((6, 6, 3), np.uint8)
    img.setflags(write=False)  # recordings hand out read-only frames
    images = tuple(img for _ in range(n_cameras))
    zero = np.zeros(1, np.int64)
    buf = K.reduce_windows(images, zero, zero, zero, 2, 2, 3, 2, True, K.mean_table(2))
    bits = K.range_bits(np.array([[35, 80, 60]]), np.array([[85, 255, 255]]),
                        np.array([0, 0, 180]), np.array([179, 79, 255]))
    lab, hl, st = K.label_windows(buf, 1, 2, 3, bits)
    lim = np.ones((n_cameras, 5))
    dims = np.full(n_cameras, 3, np.int64)
    labels, geom = K.select_blobs(st, zero, zero, zero, 2, 2, dims, dims, lim, 0.5)
    K.blob_rows(geom, np.ones(0), np.zeros(0, bool), np.ones(0, bool), zero[:0], zero[:0],
                zero, lim, 2, 0.5, 0.05)
    filled = np.zeros((2, 3), np.int32)
    pts = np.zeros((1, 2), np.int32)
    area, x, y, a, b, whole, hidden_any, keep, starts, fit = K.partial_outlines(
        filled, hl, pts, zero, 1, zero, zero, zero, 3, zero, zero, dims, dims, 0.5)
    ell = np.full((1, 5), np.nan)
    K.fitted_outlines(keep, starts, ell, fit, filled, zero, 3, 2, np.ones(1), 0.5)
    K.fit_circles(np.zeros((3, 2)), np.array([0, 3]), zero)
    K.fit_ellipses(np.zeros((3, 2)), np.array([0, 3]), zero)
    R = np.broadcast_to(np.eye(3), (n_cameras, 3, 3)).copy()
    t = np.zeros((n_cameras, 3))
    t[:, 2] = 100.0
    lens = G.lens_table(np.broadcast_to(np.eye(3), (n_cameras, 3, 3)).copy(),
                        np.zeros((n_cameras, 14)),
                        np.broadcast_to(np.eye(3), (n_cameras, 3, 3)).copy())
    for flags in ((False, False, False, False), (True, False, False, False)):
        X = np.zeros((1, 3))
        px, J = G.project_all(R, t, lens, *flags, X, True)
        G.project_all(R, t, lens, *flags, X, False)
        uv = np.zeros((n_cameras, 1, 2))
        w = np.ones((n_cameras, 1))
        G.gauss_newton(R, t, lens, *flags, uv, w, X, 1, 0.0, px, J, 0.3)
        G.gauss_newton(R, t, lens, *flags, uv, w, X, 1, 0.0, np.zeros((0, 0, 2)),
                       np.zeros((0, 0, 2, 3)), 0.3)
    S = G.projected_covs(J, np.eye(3)[None].copy())
    G.gate_view(S[0], px[0], np.zeros((1, 2)), np.zeros(1, bool), 0.1, 10.0)
    # the gate's compiled Mahalanobis kernel, through its public entry
    mahalanobis_gate(np.zeros((1, 3)), np.zeros((1, 3)), np.eye(3)[None].copy(),
                     np.eye(3))
    G.window_extents(px, S, np.ones((n_cameras, 1)))
