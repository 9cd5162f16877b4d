"""The Fig. 7-style figure of the paper's simulation, drawn with OpenCV only.

See :mod:`core.experiments.paper_sim`. Two panels: the observed point's z-displacement over time
(true, measured, ARX and physics-based one-step predictions) and the two prediction errors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from core.errors import TrackingError

if TYPE_CHECKING:
    from core.experiments.paper_sim import PaperSimResult

__all__ = ["write_figure"]


_BLACK, _GREY, _DARK = (0, 0, 0), (165, 165, 165), (60, 60, 60)
_ARX_BGR, _PHYSICS_BGR = (0, 128, 245), (190, 90, 20)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _nice_ticks(lo: float, hi: float, n: int = 6) -> NDArray[np.float64]:
    """About ``n`` round tick values inside [lo, hi]."""
    raw = (hi - lo) / max(n, 1)
    mag = 10.0 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw)
    ticks = np.arange(np.ceil(lo / step - 1e-9) * step, hi + 1e-9 * (hi - lo), step)
    return np.round(ticks / step) * step


@dataclass(frozen=True)
class _Panel:
    """A plot area (pixels, y down) with its data limits."""

    x0: int
    y0: int
    x1: int
    y1: int
    xlim: tuple[float, float]
    ylim: tuple[float, float]

    def px(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """Pixel coordinates (N, 2) of data points."""
        u = self.x0 + (np.asarray(x) - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (
            self.x1 - self.x0)
        v = self.y1 - (np.asarray(y) - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * (
            self.y1 - self.y0)
        return np.column_stack([u, v])


def _text(img: NDArray[np.uint8], s: str, org: tuple[int, int], scale: float = 0.5,
          color: tuple[int, int, int] = _BLACK, thickness: int = 1, anchor: str = "lb") -> None:
    """Text with its anchor: l/c/r horizontally, b/m/t vertically."""
    (w, h), _ = cv2.getTextSize(s, _FONT, scale, thickness)
    x = org[0] - {"l": 0, "c": w // 2, "r": w}[anchor[0]]
    y = org[1] + {"b": 0, "m": h // 2, "t": h}[anchor[1]]
    cv2.putText(img, s, (int(x), int(y)), _FONT, scale, color, thickness, cv2.LINE_AA)


def _vertical_text(img: NDArray[np.uint8], s: str, centre: tuple[int, int],
                   scale: float = 0.55) -> None:
    (w, h), base = cv2.getTextSize(s, _FONT, scale, 1)
    tile = np.full((h + base + 4, w + 4, 3), 255, np.uint8)
    cv2.putText(tile, s, (2, h + 2), _FONT, scale, _BLACK, 1, cv2.LINE_AA)
    turned = cv2.rotate(tile, cv2.ROTATE_90_COUNTERCLOCKWISE)
    th, tw = turned.shape[:2]
    y, x = centre[1] - th // 2, centre[0] - tw // 2
    img[y : y + th, x : x + tw] = np.minimum(img[y : y + th, x : x + tw], turned)


def _axes(img: NDArray[np.uint8], p: _Panel, xlabel: str, ylabel: str, title: str) -> None:
    for tx in _nice_ticks(*p.xlim, 10):
        u = int(round(p.px(np.array([tx]), np.array([p.ylim[0]]))[0, 0]))
        cv2.line(img, (u, p.y0), (u, p.y1), (232, 232, 232), 1)
        cv2.line(img, (u, p.y1), (u, p.y1 + 5), _BLACK, 1)
        _text(img, f"{tx + 0.0:g}", (u, p.y1 + 9), 0.45, _DARK, anchor="ct")
    for ty in _nice_ticks(*p.ylim, 8):
        v = int(round(p.px(np.array([p.xlim[0]]), np.array([ty]))[0, 1]))
        cv2.line(img, (p.x0, v), (p.x1, v), (232, 232, 232), 1)
        cv2.line(img, (p.x0 - 5, v), (p.x0, v), _BLACK, 1)
        _text(img, f"{ty + 0.0:.3g}", (p.x0 - 9, v), 0.45, _DARK, anchor="rm")
    cv2.rectangle(img, (p.x0, p.y0), (p.x1, p.y1), _BLACK, 1)
    _text(img, xlabel, ((p.x0 + p.x1) // 2, p.y1 + 44), 0.55, anchor="cb")
    _vertical_text(img, ylabel, (p.x0 - 62, (p.y0 + p.y1) // 2))
    _text(img, title, (p.x0, p.y0 - 10), 0.55, thickness=1, anchor="lb")


def _line(img: NDArray[np.uint8], p: _Panel, x: NDArray[np.float64], y: NDArray[np.float64],
          color: tuple[int, int, int], thickness: int = 2) -> None:
    """A polyline through the finite points (NaN breaks it), clipped to the panel."""
    ok = np.isfinite(y)
    roi = img[p.y0 + 1 : p.y1, p.x0 + 1 : p.x1]  # a view: OpenCV clips to it
    pts = np.zeros((len(y), 2), np.int32)
    pts[ok] = np.round((p.px(x[ok], y[ok]) - [p.x0 + 1, p.y0 + 1]) * 16).astype(np.int32)
    breaks = np.flatnonzero(np.diff(ok.astype(int)) != 0) + 1
    for seg_ok, seg in zip(np.split(ok, breaks), np.split(pts, breaks), strict=True):
        if seg_ok[0] and len(seg) > 1:
            cv2.polylines(roi, [seg.reshape(-1, 1, 2)], False, color, thickness, cv2.LINE_AA,
                          shift=4)


def _dots(img: NDArray[np.uint8], p: _Panel, x: NDArray[np.float64], y: NDArray[np.float64],
          color: tuple[int, int, int]) -> None:
    for u, v in np.round(p.px(x, y) * 16).astype(np.int32):
        if p.x0 * 16 <= u <= p.x1 * 16 and p.y0 * 16 <= v <= p.y1 * 16:
            cv2.circle(img, (int(u), int(v)), 32, color, -1, cv2.LINE_AA, shift=4)


def _legend(img: NDArray[np.uint8], p: _Panel, entries: list[tuple[str, tuple[int, int, int],
            str]]) -> None:
    """Legend box in the panel's top right: (label, colour, "line" | "dot")."""
    width = 16 + 36 + max(cv2.getTextSize(s, _FONT, 0.5, 1)[0][0] for s, _, _ in entries)
    x0, y0 = p.x1 - width - 12, p.y0 + 12
    cv2.rectangle(img, (x0, y0), (p.x1 - 12, y0 + 12 + 22 * len(entries)), (255, 255, 255), -1)
    cv2.rectangle(img, (x0, y0), (p.x1 - 12, y0 + 12 + 22 * len(entries)), _GREY, 1)
    for i, (label, color, kind) in enumerate(entries):
        yc = y0 + 17 + 22 * i
        if kind == "dot":
            cv2.circle(img, (x0 + 26, yc), 3, color, -1, cv2.LINE_AA)
        else:
            cv2.line(img, (x0 + 10, yc), (x0 + 42, yc), color, 2, cv2.LINE_AA)
        _text(img, label, (x0 + 50, yc), 0.5, anchor="lm")


def write_figure(result: PaperSimResult, path: Any, *, size: tuple[int, int] = (1200, 800)) -> None:
    """Write a Fig. 7-style PNG: z over time (true, measured, ARX, physics) and the errors.

    Top: the observed point's z-displacement over the whole run; bottom: the one-step
    prediction errors of ARX and of the physics-based filter (the measurement error, sigma
    0.09 mm, would fill the panel and is left out there).

    Parameters
    ----------
    result : PaperSimResult
    path : str or Path
        The PNG file to write (its folder must exist).
    size : (width, height) int, pixels
        At least (640, 480).

    Raises
    ------
    TrackingError
        Too small a size, or the file cannot be written.
    """
    width, height = int(size[0]), int(size[1])
    if width < 640 or height < 480:
        raise TrackingError(f"figure size must be at least 640 x 480 pixels, got {size}")
    img = np.full((height, width, 3), 255, np.uint8)
    t, k0 = result.time_s, result.config.burn_in_steps
    z = {key: getattr(result, key + "_mm")[:, 2]
         for key in ("truth", "measured", "arx", "physics")}
    e = result.errors
    _text(img, f"Paper Fig. 7 / Table 1 (simulation): one-step prediction of the z-displacement "
               f"of landmark {result.observed_index}, seed {result.seed}",
          (width // 2, 30), 0.62, thickness=1, anchor="cb")
    left, right = 100, width - 30
    top_h = int((height - 150) * 0.58)
    zlo, zhi = float(np.nanmin(z["measured"])), float(np.nanmax(z["measured"]))
    span = zhi - zlo
    top = _Panel(left, 70, right, 70 + top_h, (float(t[0]), float(t[-1])),
                 (zlo - 0.06 * span, zhi + 0.42 * span))  # headroom for the legend
    _axes(img, top, "time [s]", "z-displacement [mm]", "(a) observed and predicted motion")
    _dots(img, top, t, z["measured"], _GREY)
    _line(img, top, t, z["truth"], _BLACK, 4)
    _line(img, top, t, z["arx"], _ARX_BGR, 1)
    _line(img, top, t, z["physics"], _PHYSICS_BGR, 1)
    _legend(img, top, [
        ("true", _BLACK, "line"),
        (f"measured (z error {e['measurements'].mean_abs_z_mm:.4f} mm)", _GREY, "dot"),
        (f"ARX({result.config.arx_order}) one step ({e['arx'].mean_abs_z_mm:.4f} mm)",
         _ARX_BGR, "line"),
        (f"physics-based one step ({e['physics'].mean_abs_z_mm:.4f} mm)", _PHYSICS_BGR, "line"),
    ])
    err_arx, err_phys = z["arx"] - z["truth"], z["physics"] - z["truth"]
    lim = 1.15 * float(np.nanmax(np.abs(np.concatenate([err_arx[k0:], err_phys[k0:]]))))
    y0 = 70 + top_h + 90
    bottom = _Panel(left, y0, right, height - 60, top.xlim, (-lim, 1.6 * lim))
    _axes(img, bottom, "time [s]", "prediction error [mm]",
          "(b) one-step prediction error z_pred - z_true (first "
          f"{result.config.burn_in_s:g} s shaded: burn-in, not scored)")
    u_burn = int(round(bottom.px(np.array([t[k0]]), np.array([0.0]))[0, 0]))
    shade = img[bottom.y0 + 1 : bottom.y1, bottom.x0 + 1 : u_burn]
    shade[:] = (0.85 * shade + 0.15 * 180).astype(np.uint8)
    _line(img, bottom, t, np.zeros_like(t), _DARK, 1)
    _line(img, bottom, t, err_arx, _ARX_BGR, 1)
    _line(img, bottom, t, err_phys, _PHYSICS_BGR, 2)
    _legend(img, bottom, [
        (f"ARX({result.config.arx_order}): mean |error| {e['arx'].mean_abs_z_mm:.4f} mm",
         _ARX_BGR, "line"),
        (f"physics-based: mean |error| {e['physics'].mean_abs_z_mm:.4f} mm", _PHYSICS_BGR,
         "line"),
    ])
    if not cv2.imwrite(str(path), img):
        raise TrackingError(f"{path}: cannot write the figure (does the folder exist? is the "
                            "name a .png?)")
