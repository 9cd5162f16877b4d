"""A calibration board: a ChArUco board or a plain checkerboard, as the user printed it.

The board's own frame is OpenCV's: its origin is the outer top-left corner of the top-left
square, x along the rows of squares (to the right on the printed sheet), y down the sheet,
z into the sheet (away from a viewer who reads it), in mm. Its *corners* are the inner
chessboard corners, numbered row by row from the top-left one (OpenCV's ChArUco corner ids):
corner ``j`` lies at ``((j % (nx - 1) + 1) s, (j // (nx - 1) + 1) s, 0)`` for ``nx`` squares
across and square side ``s``.

The description lives in the data room because both the synthetic world (which prints the
board into its frames) and the vision room (which finds it) need it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from core.errors import ConfigError

BoardKind = Literal["charuco", "checkerboard"]


def dictionary_names() -> tuple[str, ...]:
    """The ArUco dictionaries OpenCV knows, by their OpenCV names (``DICT_5X5_100``, ...)."""
    import cv2

    return tuple(sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_")
                        and isinstance(getattr(cv2.aruco, n), int)))


@dataclass(frozen=True)
class BoardSpec:
    """A planar calibration board.

    Attributes
    ----------
    kind : {"charuco", "checkerboard"}
        A ChArUco board (ArUco markers in the white squares: partial views are fine, every
        corner has an identity) or a plain checkerboard (the whole board must be seen).
    squares_x, squares_y : int
        Squares across and down (``--squares 7x5``: 7 across, 5 down); at least 3 each.
    square_mm : float
        Side of one square, mm, as printed (measure it: it sets the metric scale).
    marker_mm : float
        ChArUco only: side of one ArUco marker, mm (smaller than ``square_mm``).
    dictionary : str
        ChArUco only: the ArUco dictionary by its OpenCV name, e.g. ``DICT_5X5_100``.
    """

    kind: BoardKind = "charuco"
    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 8.0
    marker_mm: float = 6.0
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.kind not in ("charuco", "checkerboard"):
            raise ConfigError("--board", f"must be charuco or checkerboard, got {self.kind!r}")
        for name, v in (("squares_x", self.squares_x), ("squares_y", self.squares_y)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 3 <= v <= 64:
                raise ConfigError("--squares", f"needs 3..64 squares each way, got {name} = "
                                               f"{v!r}")
        if not (np.isfinite(self.square_mm) and 0.1 <= self.square_mm <= 1000.0):
            raise ConfigError("--square-mm", f"must lie in 0.1..1000 mm, got {self.square_mm}")
        if self.kind == "charuco":
            if not (np.isfinite(self.marker_mm) and 0.0 < self.marker_mm < self.square_mm):
                raise ConfigError("--marker-mm", f"must be positive and smaller than the "
                                                 f"square ({self.square_mm:g} mm), got "
                                                 f"{self.marker_mm}")
            known = dictionary_names()
            if self.dictionary not in known:
                raise ConfigError("--dictionary", f"{self.dictionary!r} is not an ArUco "
                                                  f"dictionary OpenCV knows; choose one of "
                                                  f"{', '.join(known)}")
            markers_needed = (self.squares_x * self.squares_y) // 2
            size = _dictionary_size(self.dictionary)
            if markers_needed > size:
                raise ConfigError("--dictionary", f"{self.dictionary} holds {size} markers; a "
                                                  f"{self.squares_x}x{self.squares_y} board "
                                                  f"needs {markers_needed}")

    @property
    def corner_count(self) -> int:
        """Number of inner corners, ``(squares_x - 1) * (squares_y - 1)``."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def corners_board(self) -> np.ndarray:
        """(N, 3) float64, mm, board frame: the inner corners by id (see the module doc)."""
        nx = self.squares_x - 1
        j = np.arange(self.corner_count)
        return np.stack([(j % nx + 1) * self.square_mm, (j // nx + 1) * self.square_mm,
                         np.zeros(j.size)], axis=1)

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the squared area, mm."""
        return self.squares_x * self.square_mm, self.squares_y * self.square_mm

    def opencv_board(self) -> Any:
        """The ``cv2.aruco.CharucoBoard`` (ChArUco only)."""
        import cv2

        if self.kind != "charuco":
            raise ValueError("a checkerboard has no ArUco board")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), float(self.square_mm),
                                      float(self.marker_mm), d)

    def texture(self, texels_per_square: int, margin_texels: int) -> np.ndarray:
        """The printed sheet as an (H, W) uint8 image, a white margin included.

        With ``p = texels_per_square / square_mm`` texels per mm, texel centre ``(i, j)``
        (column, row) shows the board point ``((i + 0.5) / p - m, (j + 0.5) / p - m)`` mm
        for the margin ``m = margin_texels / p``: board point ``(x, y)`` lies at texture
        coordinate ``(x + m) p - 0.5``.
        """
        import cv2

        k = int(texels_per_square)
        w, h = self.squares_x * k, self.squares_y * k
        if self.kind == "charuco":
            img = self.opencv_board().generateImage((w, h), marginSize=0, borderBits=1)
        else:
            ix = np.arange(w) // k
            iy = np.arange(h) // k
            img = np.where((ix[None, :] + iy[:, None]) % 2 == 0, 0, 255).astype(np.uint8)
        m = int(margin_texels)
        return cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255)

    def to_json(self) -> dict[str, Any]:
        """The board as written into ``rig.json``'s calibration report."""
        out: dict[str, Any] = {"kind": self.kind, "squares": [self.squares_x, self.squares_y],
                               "square_mm": float(self.square_mm)}
        if self.kind == "charuco":
            out["marker_mm"] = float(self.marker_mm)
            out["dictionary"] = self.dictionary
        return out


def _dictionary_size(name: str) -> int:
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    return int(d.bytesList.shape[0])


def parse_squares(text: str) -> tuple[int, int]:
    """``"7x5"`` as (7, 5).

    Raises
    ------
    ConfigError
        Not two whole numbers joined by ``x``.
    """
    parts = text.lower().split("x")
    try:
        if len(parts) != 2:
            raise ValueError(text)
        return int(parts[0]), int(parts[1])
    except ValueError:
        raise ConfigError("--squares", f"must be written as COLSxROWS, e.g. 7x5; got "
                                       f"{text!r}") from None


__all__ = ["BoardKind", "BoardSpec", "dictionary_names", "parse_squares"]
