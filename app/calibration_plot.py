"""``calibrate --plot``: the reprojection residuals of every camera, drawn with OpenCV.

One row per camera: on the left the image frame with every used corner as a dot and its
residual as a line, magnified so that the 95th percentile is 20 px long (the factor is
printed); on the right the residuals as a scatter (100 px per px of error) with a circle at
the RMS. No plotting library is needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

_PANEL_H = 360
_SCATTER = 360
_TEXT = (20, 20, 20)


def residual_figure(names: Sequence[str], sizes: Sequence[tuple[int, int]],
                    residuals: Sequence[np.ndarray]) -> np.ndarray:
    """The figure as an (H, W, 3) uint8 BGR image.

    Parameters
    ----------
    names : camera names
    sizes : (width, height) per camera, px
    residuals : per camera (M, 4) float64: detected x, y and residual dx, dy, px
    """
    rows = []
    for name, (w, h), r in zip(names, sizes, residuals, strict=True):
        s = _PANEL_H / h
        panel = np.full((_PANEL_H + 40, int(w * s) + 20, 3), 255, np.uint8)
        cv2.rectangle(panel, (10, 30), (10 + int(w * s), 30 + _PANEL_H), (150, 150, 150), 1)
        norm = np.linalg.norm(r[:, 2:], axis=1)
        p95 = float(np.percentile(norm, 95)) if norm.size else 1.0
        gain = 20.0 / max(p95, 1e-6)
        for x, y, dx, dy in r:
            a = (int(10 + x * s), int(30 + y * s))
            b = (int(10 + x * s + dx * gain), int(30 + y * s + dy * gain))
            cv2.line(panel, a, b, (40, 40, 220), 1, cv2.LINE_AA)
            cv2.circle(panel, a, 1, (0, 0, 0), -1)
        rms = float(np.sqrt(np.mean(norm ** 2))) if norm.size else float("nan")
        cv2.putText(panel, f"{name}: RMS {rms:.3f} px, {len(r)} corners, residuals x{gain:.0f}",
                    (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1, cv2.LINE_AA)
        sc = np.full((_PANEL_H + 40, _SCATTER + 20, 3), 255, np.uint8)
        c = (10 + _SCATTER // 2, 30 + _PANEL_H // 2)
        px_per_px = 100.0
        cv2.line(sc, (c[0] - _SCATTER // 2, c[1]), (c[0] + _SCATTER // 2, c[1]),
                 (180, 180, 180), 1)
        cv2.line(sc, (c[0], c[1] - _PANEL_H // 2), (c[0], c[1] + _PANEL_H // 2),
                 (180, 180, 180), 1)
        for dx, dy in r[:, 2:]:
            cv2.circle(sc, (int(c[0] + dx * px_per_px), int(c[1] + dy * px_per_px)), 1,
                       (200, 90, 30), -1)
        if np.isfinite(rms):
            cv2.circle(sc, c, int(rms * px_per_px), (0, 140, 0), 1, cv2.LINE_AA)
        cv2.putText(sc, "dx, dy: 1 px = 100 px; circle: RMS", (10, 20),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1, cv2.LINE_AA)
        rows.append(np.hstack([panel, sc]))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255)
            for r in rows]
    return np.vstack(rows)


def write_residual_figure(path: Path, image: np.ndarray) -> None:
    """Write the figure as a PNG file at ``path`` (a staging path)."""
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"{path}: the PNG could not be encoded")
    path.write_bytes(data.tobytes())
