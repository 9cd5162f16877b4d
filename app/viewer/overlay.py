"""2D overlays on the camera images: points, labels and uncertainty ellipses per camera.

The app draws whatever a *frame annotator* returns for a frame (:class:`FrameAnnotations`):
per camera a sequence of :class:`OverlayLayer` (points in pixels, a style, optional labels
and 2x2 pixel covariances), plus optional 3D landmarks for the scene. Today the only
annotator is :class:`GroundTruthAnnotator` (the true markers projected into each camera);
a tracking session will plug in the same way (detections, projected predictions with their
covariance ellipses, landmark ids), without any change to the drawing code.

For a tracking session, :func:`landmark_layers` turns one camera's projected predictions
(with their 2x2 covariances, landmark ids and statuses) into colour-coded layers, and the
detections become one ``"cross"`` layer. ``annotate`` may be called more than once for the
same frame (a redraw after a toggle or a click), so a stateful source must step once per
frame and answer repeated calls from what it kept.

Ellipses are drawn at ``n_sigma`` standard deviations of the 2x2 covariance (eigen
decomposition; axes ``n_sigma * sqrt(eigenvalue)``). Points with a non-finite coordinate
are skipped (a lost landmark has no position). Line widths and text size grow with the
image width (reference 640 px), so overlays stay readable on large and small images.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import cv2
import numpy as np

from core.data import CameraCalibration, Recording

ColorBGR = tuple[int, int, int]
Style = Literal["circle", "cross", "dot", "square"]


@dataclass(frozen=True, eq=False)
class OverlayLayer:
    """One kind of thing drawn on one camera image.

    Attributes
    ----------
    points_px : (N, 2) float64, px
        Pixel positions (u right, v down; (0, 0) is the centre of the top-left pixel); rows
        with a non-finite value are not drawn.
    color_bgr : (3,) tuple of int
        Colour, OpenCV BGR order.
    style : {"circle", "cross", "dot", "square"}
        Marker drawn at each point (``"square"``: an outline of half side ``radius_px``,
        e.g. a search window).
    radius_px : float
        Marker radius at a 640 px wide image, px (scaled with the image width unless
        ``absolute``).
    labels : tuple of str
        Empty, or one text per point, drawn beside it.
    covariances_px2 : (N, 2, 2) float64, px^2, optional
        Uncertainty of each point; drawn as an ellipse at ``n_sigma``.
    n_sigma : float
        Ellipse size in standard deviations.
    absolute : bool
        ``radius_px`` is in image pixels (not scaled with the image width): for sizes that
        mean something in the image, such as a search window.
    """

    points_px: np.ndarray
    color_bgr: ColorBGR = (255, 255, 0)
    style: Style = "circle"
    radius_px: float = 7.0
    labels: tuple[str, ...] = ()
    covariances_px2: np.ndarray | None = None
    n_sigma: float = 3.0
    absolute: bool = False

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_px, dtype=np.float64).reshape(-1, 2)
        object.__setattr__(self, "points_px", pts)
        if self.labels and len(self.labels) != len(pts):
            raise ValueError(f"labels: {len(self.labels)} labels for {len(pts)} points")
        if self.covariances_px2 is not None:
            cov = np.asarray(self.covariances_px2, dtype=np.float64)
            if cov.shape != (len(pts), 2, 2):
                raise ValueError(f"covariances_px2 must have shape ({len(pts)}, 2, 2), "
                                 f"found {cov.shape}")
            object.__setattr__(self, "covariances_px2", cov)


@dataclass(frozen=True, eq=False)
class Landmarks3D:
    """Points to show in the 3D scene as small clickable spheres.

    Attributes
    ----------
    positions_mm : (M, 3) float64, mm
        World positions; non-finite rows are hidden.
    color_rgb : (3,) tuple of int
        Sphere colour, RGB.
    radius_mm : float
        Sphere radius, mm.
    labels : tuple of str
        Empty or one name per point (reported when a sphere is clicked).
    """

    positions_mm: np.ndarray
    color_rgb: tuple[int, int, int] = (255, 200, 40)
    radius_mm: float = 2.5
    labels: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class FrameAnnotations:
    """Everything drawn on top of one frame.

    Attributes
    ----------
    cameras : tuple of tuple of OverlayLayer
        Layers per camera, in camera order.
    landmarks : dict of str to Landmarks3D
        Named groups of 3D points for the scene (e.g. ``"truth"``).
    banners : dict of int to str
        A warning written across the top of a camera's image (e.g. that it is occluded),
        by camera index.
    """

    cameras: tuple[tuple[OverlayLayer, ...], ...]
    landmarks: dict[str, Landmarks3D] = field(default_factory=dict)
    banners: dict[int, str] = field(default_factory=dict)

    @staticmethod
    def empty(camera_count: int) -> FrameAnnotations:
        return FrameAnnotations(cameras=tuple(() for _ in range(camera_count)))

    def merged(self, other: FrameAnnotations) -> FrameAnnotations:
        """Both annotations together (layers of ``other`` drawn on top)."""
        if len(self.cameras) != len(other.cameras):
            raise ValueError("cannot merge annotations of different camera counts")
        banners = dict(self.banners)
        for c, text in other.banners.items():
            banners[c] = f"{banners[c]} | {text}" if c in banners else text
        return FrameAnnotations(
            cameras=tuple(a + b for a, b in zip(self.cameras, other.cameras, strict=True)),
            landmarks={**self.landmarks, **other.landmarks},
            banners=banners,
        )


STATUS_COLORS_BGR: dict[str, ColorBGR] = {
    "tracked": (0, 235, 255),     # yellow: measured this frame (stands out on green markers)
    "predicted": (0, 120, 255),   # orange: bridged by the model (no accepted measurement)
    "lost": (160, 160, 160),      # grey
}
"""Overlay colour of a landmark by tracking status, BGR."""


def landmark_layers(
    points_px: np.ndarray,
    covariances_px2: np.ndarray | None,
    ids: Sequence[int],
    statuses: Sequence[str],
    *,
    n_sigma: float = 3.0,
) -> tuple[OverlayLayer, ...]:
    """Colour-coded layers of landmarks in one camera, one layer per status.

    Parameters
    ----------
    points_px : (L, 2) float64, px
        Projected landmark positions (NaN where not projectable).
    covariances_px2 : (L, 2, 2) float64, px^2, optional
        Their projected covariances, drawn as ``n_sigma`` ellipses.
    ids : sequence of int
        Landmark ids (the labels).
    statuses : sequence of str
        Each landmark's status, a key of :data:`STATUS_COLORS_BGR`.
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if not len(ids) == len(statuses) == len(pts):
        raise ValueError(f"points_px, ids and statuses must have one row per landmark, got "
                         f"{len(pts)}, {len(ids)}, {len(statuses)}")
    unknown = set(statuses) - set(STATUS_COLORS_BGR)
    if unknown:
        raise ValueError(f"statuses: unknown {sorted(unknown)}; use {list(STATUS_COLORS_BGR)}")
    st = np.asarray(statuses)
    layers = []
    for status, color in STATUS_COLORS_BGR.items():
        m = st == status
        if m.any():
            cov = None if covariances_px2 is None else np.asarray(covariances_px2)[m]
            layers.append(OverlayLayer(pts[m], color, "circle", radius_px=6.0,
                                       labels=tuple(str(i) for i, k in zip(ids, m, strict=True)
                                                    if k),
                                       covariances_px2=cov, n_sigma=n_sigma))
    return tuple(layers)


class FrameAnnotator(Protocol):
    """Anything that annotates frame ``k`` of a recording (ground truth, a tracking session)."""

    def annotate(self, recording: Recording, k: int) -> FrameAnnotations: ...


def project_points(camera: CameraCalibration, points_world: np.ndarray) -> np.ndarray:
    """Project world points into ``camera`` with its full model (incl. distortion).

    Parameters
    ----------
    camera : CameraCalibration
        The camera.
    points_world : (N, 3) float64, mm
        World points; non-finite rows give NaN pixels.

    Returns
    -------
    (N, 2) float64, px
        Pixel positions; NaN for non-finite input or points behind the camera.
    """
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    out = np.full((len(pts), 2), np.nan)
    depth = pts @ np.asarray(camera.R, float)[2] + float(np.asarray(camera.t, float)[2])
    ok = np.all(np.isfinite(pts), axis=1) & (depth > 0)
    if not ok.any():
        return out
    rvec, _ = cv2.Rodrigues(np.asarray(camera.R, dtype=np.float64))
    dist = np.asarray(camera.dist, dtype=np.float64)
    proj, _ = cv2.projectPoints(pts[ok], rvec, np.asarray(camera.t, dtype=np.float64),
                                np.asarray(camera.K, dtype=np.float64),
                                dist if dist.size else None)
    out[ok] = proj.reshape(-1, 2)
    return out


def _ellipse_axes(cov: np.ndarray, n_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Half axes (px) and angles (degrees) of the n-sigma ellipses of 2x2 covariances.

    Parameters
    ----------
    cov : (N, 2, 2) float64, px^2
    n_sigma : float

    Returns
    -------
    axes : (N, 2) float64, px: the major, then the minor half axis (NaN where ``cov`` is not
        finite)
    angle : (N,) float64, degrees: of the major axis
    """
    c = np.asarray(cov, np.float64).reshape(-1, 2, 2)
    ok = np.all(np.isfinite(c), axis=(1, 2))
    c = np.where(ok[:, None, None], c, 0.0)
    w, v = np.linalg.eigh(0.5 * (c + np.swapaxes(c, 1, 2)))
    w = np.clip(w, 0.0, None)
    angle = np.degrees(np.arctan2(v[:, 1, 1], v[:, 0, 1]))
    axes = n_sigma * np.sqrt(w[:, ::-1])
    axes[~ok] = np.nan
    return axes, angle


_SHIFT = 4  # sub-pixel bits for cv2 drawing
_ONE = 1 << _SHIFT


def draw_overlay(image_bgr: np.ndarray, layers: Sequence[OverlayLayer]) -> np.ndarray:
    """Draw ``layers`` on a copy of ``image_bgr``.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8
        Camera image, BGR; not modified.
    layers : sequence of OverlayLayer
        Drawn in order.

    Returns
    -------
    (H, W, 3) uint8
        The annotated image (the input itself when there is nothing to draw).
    """
    if not layers:
        return image_bgr
    out = np.array(image_bgr, copy=True)
    gain = max(out.shape[1] / 640.0, 0.5)
    thick = max(1, round(1.5 * gain))
    font_scale = max(0.45 * gain, 0.35)
    for layer in layers:
        r = layer.radius_px * (1.0 if layer.absolute else gain)
        color = tuple(int(c) for c in layer.color_bgr)
        pts = layer.points_px
        finite = np.all(np.isfinite(pts), axis=1)
        if layer.covariances_px2 is not None:
            all_axes, all_angles = _ellipse_axes(layer.covariances_px2, layer.n_sigma)
        for i in np.flatnonzero(finite):
            u, v = float(pts[i, 0]), float(pts[i, 1])
            c = (round(u * _ONE), round(v * _ONE))
            if layer.style == "circle":
                cv2.circle(out, c, round(r * _ONE), color, thick, cv2.LINE_AA, _SHIFT)
            elif layer.style == "dot":
                cv2.circle(out, c, round(max(r * 0.4, 1.5) * _ONE), color, -1, cv2.LINE_AA,
                           _SHIFT)
            elif layer.style == "square":
                d = round(r * _ONE)
                cv2.rectangle(out, (c[0] - d, c[1] - d), (c[0] + d, c[1] + d), color,
                              max(1, thick - 1), cv2.LINE_AA, _SHIFT)
            else:
                d = round(r * _ONE)
                cv2.line(out, (c[0] - d, c[1]), (c[0] + d, c[1]), color, thick, cv2.LINE_AA,
                         _SHIFT)
                cv2.line(out, (c[0], c[1] - d), (c[0], c[1] + d), color, thick, cv2.LINE_AA,
                         _SHIFT)
            if layer.covariances_px2 is not None:
                axes = all_axes[i]
                if np.all(np.isfinite(axes)):
                    cv2.ellipse(out, c, (round(axes[0] * _ONE), round(axes[1] * _ONE)),
                                float(all_angles[i]), 0, 360, color, thick, cv2.LINE_AA,
                                _SHIFT)
            if layer.labels:
                org = (round(u + r + 2 * gain), round(v - r * 0.5))
                cv2.putText(out, layer.labels[i], org, cv2.FONT_HERSHEY_SIMPLEX, font_scale,
                            (0, 0, 0), thick + 2, cv2.LINE_AA)
                cv2.putText(out, layer.labels[i], org, cv2.FONT_HERSHEY_SIMPLEX, font_scale,
                            color, thick, cv2.LINE_AA)
    return out


BANNER_BGR: ColorBGR = (40, 30, 200)
"""Background of a warning banner, BGR (red)."""


def draw_banner(image_bgr: np.ndarray, text: str, *, color_bgr: ColorBGR = BANNER_BGR
                ) -> np.ndarray:
    """Write ``text`` in white on a coloured band across the top of a copy of the image.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8
        Image, BGR; not modified.
    text : str
        The warning; shrunk to fit the width.

    Returns
    -------
    (H, W, 3) uint8
        The image with the banner.
    """
    out = np.array(image_bgr, copy=True)
    h, w = out.shape[:2]
    gain = max(w / 640.0, 0.5)
    scale = 0.75 * gain
    thick = max(1, round(2 * gain))
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    if tw > 0.94 * w:
        scale *= 0.94 * w / tw
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    band = min(h, round(th * 2.2))
    out[:band] = (0.25 * out[:band] + 0.75 * np.array(color_bgr)).astype(np.uint8)
    cv2.putText(out, text, (round((w - tw) / 2), round((band + th) / 2)),
                cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)
    return out


def draw_annotations(image_bgr: np.ndarray, annotations: FrameAnnotations, camera: int
                     ) -> np.ndarray:
    """One camera's layers and (on top) its banner, drawn on a copy of ``image_bgr``."""
    out = draw_overlay(image_bgr, annotations.cameras[camera])
    text = annotations.banners.get(camera)
    return draw_banner(out, text) if text else out


@dataclass(frozen=True)
class GroundTruthAnnotator:
    """The recording's true marker positions: projected circles per camera, spheres in 3D.

    Markers the ground truth marks as not visible in a camera are drawn in grey.

    Attributes
    ----------
    color_bgr : (3,) tuple of int
        Circle colour of visible markers, BGR.
    hidden_bgr : (3,) tuple of int
        Circle colour of markers not visible in that camera, BGR.
    labels : bool
        Write each marker's index beside it.
    """

    color_bgr: ColorBGR = (255, 255, 0)
    hidden_bgr: ColorBGR = (150, 150, 150)
    labels: bool = True

    def annotate(self, recording: Recording, k: int) -> FrameAnnotations:
        gt = recording.ground_truth
        if gt is None:
            return FrameAnnotations.empty(recording.camera_count)
        pos = gt.positions[k]
        names = tuple(f"m{i}" for i in range(len(pos)))
        per_cam: list[tuple[OverlayLayer, ...]] = []
        for c, cam in enumerate(recording.cameras):
            px = project_points(cam, pos)
            vis = np.ones(len(pos), bool) if gt.visible is None else gt.visible[k, c]
            layers = []
            for mask, color in ((vis, self.color_bgr), (~vis, self.hidden_bgr)):
                if mask.any():
                    layers.append(OverlayLayer(
                        px[mask], color, "circle", radius_px=9.0,
                        labels=tuple(n for n, m in zip(names, mask, strict=True) if m)
                        if self.labels else (),
                    ))
            per_cam.append(tuple(layers))
        radius = 0.3 * recording.markers.diameter_mm  # smaller than the tracked estimates
        return FrameAnnotations(
            cameras=tuple(per_cam),
            landmarks={"truth": Landmarks3D(pos, (0, 215, 255), radius, names)},  # cyan
        )
