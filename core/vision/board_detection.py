"""Finding a calibration board's corners in one image, to a fraction of a pixel.

ChArUco boards go through OpenCV's ``cv2.aruco.CharucoDetector`` (the markers are found and
decoded, the chessboard corners between them interpolated through the markers' homography
and refined); a plain checkerboard through ``cv2.findChessboardCornersSB`` (the sector-based
detector, which locates corners more precisely than the classic one). Both are then refined
once more with ``cv2.cornerSubPix`` on a window of about a quarter of a square, so that the
precision does not hang on the detector's defaults.

A view is kept only with at least :data:`MIN_CORNERS` corners that do not all lie on one
line (a pose, and the intrinsics, need a spread of corners).

A checkerboard with an odd number of squares both ways looks the same after a half turn, so
its corner numbering can differ between two cameras' views of the same board; the rig
calibration settles the numbering per view (:mod:`core.vision.rig_calibration`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from core.data.board import BoardSpec

MIN_CORNERS = 6
"""Fewest corners of one view that are used."""


@dataclass(frozen=True, eq=False)
class BoardView:
    """The board's corners found in one image.

    Attributes
    ----------
    ids : (M,) int64
        Corner ids (rows of :attr:`BoardSpec.corners_board`), ascending.
    pixels : (M, 2) float64, px
        Their image positions (x right, y down; (0, 0) is the centre of the top-left pixel).
    """

    ids: np.ndarray
    pixels: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.size)


class BoardDetector:
    """Finds ``board`` in images; one instance per thread (OpenCV's detector is stateful)."""

    def __init__(self, board: BoardSpec) -> None:
        self.board = board
        self._charuco: Any = None
        if board.kind == "charuco":
            params = cv2.aruco.CharucoParameters()
            params.minMarkers = 1  # a corner interpolated next to at least one found marker
            det_params = cv2.aruco.DetectorParameters()
            det_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            self._charuco = cv2.aruco.CharucoDetector(board.opencv_board(), params, det_params)

    def detect(self, image: np.ndarray) -> BoardView | None:
        """The board's corners in ``image``, or None where too few are found.

        Parameters
        ----------
        image : (H, W, 3) uint8 BGR or (H, W) uint8 grey
        """
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self.board.kind == "charuco":
            corners, ids, _, _ = self._charuco.detectBoard(gray)
            if ids is None or len(ids) < MIN_CORNERS:
                return None
            ids = ids.reshape(-1).astype(np.int64)
            px = corners.reshape(-1, 2).astype(np.float64)
        else:
            size = (self.board.squares_x - 1, self.board.squares_y - 1)
            flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY
            ok, corners = cv2.findChessboardCornersSB(gray, size, flags=flags)
            if not ok:
                return None
            px = corners.reshape(-1, 2).astype(np.float64)
            ids = np.arange(px.shape[0], dtype=np.int64)
        order = np.argsort(ids)
        ids, px = ids[order], px[order]
        px = _refine(gray, ids, px, self.board)
        keep = np.all(np.isfinite(px), axis=1)
        ids, px = ids[keep], px[keep]
        if ids.size < MIN_CORNERS or _collinear(self.board.corners_board[ids, :2]):
            return None
        return BoardView(ids=ids, pixels=px)


def _refine(gray: np.ndarray, ids: np.ndarray, px: np.ndarray, board: BoardSpec) -> np.ndarray:
    """``cornerSubPix`` with a half-window of a quarter of the local square size (3..12 px)."""
    obj = board.corners_board[ids, :2]
    # local scale: pixels per mm from the farthest-apart pair, times the square side
    d_obj = np.linalg.norm(obj[:, None] - obj[None], axis=2)
    d_px = np.linalg.norm(px[:, None] - px[None], axis=2)
    i, j = np.unravel_index(np.argmax(d_obj), d_obj.shape)
    square_px = d_px[i, j] / max(d_obj[i, j], 1e-9) * board.square_mm
    half = int(np.clip(square_px / 4.0, 3, 12))
    h, w = gray.shape
    inside = ((px[:, 0] > half + 1) & (px[:, 0] < w - half - 2)
              & (px[:, 1] > half + 1) & (px[:, 1] < h - half - 2))
    out = px.copy()
    out[~inside] = np.nan  # a window cut by the image border biases the corner
    if np.any(inside):
        pts = np.ascontiguousarray(px[inside], np.float32).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        cv2.cornerSubPix(gray, pts, (half, half), (-1, -1), crit)
        refined = pts.reshape(-1, 2).astype(np.float64)
        moved = np.linalg.norm(refined - px[inside], axis=1)
        refined[moved > 0.5 * half] = np.nan  # slid onto another corner: drop it
        out[inside] = refined
    return out


def _collinear(points: np.ndarray) -> bool:
    """True when the board points (N, 2), mm, of a view lie on one line (one row of corners:
    no pose follows from them)."""
    c = points - points.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s.size < 2 or s[1] < 1e-6 * max(s[0], 1e-12))


__all__ = ["MIN_CORNERS", "BoardDetector", "BoardView"]
