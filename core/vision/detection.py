"""Colour-marker detection: HSV segmentation, the size criterion and subpixel centres.

Pipeline (the paper's Section 2: colour segmentation, the size criterion of a landmark, the
blob approximated by a circle whose centre is the measurement):

1. ``cv2.inRange`` on the HSV image with the recording's :class:`core.data.MarkerSpec` range
   (a hue range with ``h_min > h_max`` wraps around 180, for red markers).
2. Whole-image mode finds the blobs' bounding boxes with one ``cv2.findContours`` pass and
   then measures every plausible blob in a small window around it, with exactly the code of
   the windowed (tracking) mode. Both modes therefore give identical results for a marker
   that lies wholly inside its window; a blob touching a window's edge (but not the image's)
   is dropped by the windowed mode, since it is not wholly seen (choose the window radius at
   least the prediction uncertainty plus the largest marker radius). All windows of all
   cameras are measured in one stacked image (one colour conversion, one labelling, per-blob
   moments), reduced, labelled and measured by the compiled kernels of
   :mod:`core.vision.kernels`, which is what makes the windowed mode fast.
3. Size criterion, derived from the calibration, never from a pixel constant: a marker of
   diameter ``D`` mm at depth ``Z`` mm has radius ``f D / (2 Z)`` px (``f = sqrt(fx fy)``).
   ``Z`` ranges over the working distance +- ``depth_tolerance_mm``, where the working
   distance is the depth of the rig's common point of view (or of a given working point) in
   that camera; the tilt of the marker against the viewing ray (up to ``max_tilt_deg``)
   shrinks the area by ``cos(tilt)`` and the roundness (minor/major axis) to ``cos(tilt)``.
4. Centre: the centroid of the binary blob (first moments); the axes from the second moments
   (corrected for the pixel grid, ``a = 2 sqrt(lambda - 1/12)``). For a disk sampled on
   the pixel grid the binary centroid is unbiased; with sensor noise its error is about
   0.1 px RMS (checked in the tests against rendered anti-aliased disks). Large markers are
   measured on an image block-averaged by the integer ``scale`` that keeps their radius at
   least ``target_radius_px`` (windows are aligned to the blocks, so both modes see the same
   reduced pixels); centres are mapped back with ``x = (x' + 1/2) scale - 1/2``.
5. Quality in 0..1: the product of the area ratio to a frontal marker at the working distance
   (``min(A/A0, A0/A)``), the roundness (minor/major axis), the fill (blob area over the area
   of its moment ellipse, folded to ``<= 1``) and the share of the boundary that was seen.

Partly hidden markers (the choice for highlights, and the same for markers cut by the image
border): a specular highlight is white, outside the HSV range, so it removes pixels from the
blob. A highlight wholly inside the marker leaves a hole: the hole is filled and the centroid
of the filled blob is used (exact). A highlight (or the image border) that cuts the marker's
outline makes the centroid shift towards the uncovered side; for such a blob an ellipse is
fitted (``cv2.fitEllipse``'s least squares, compiled) to the *outer boundary points that
border the tissue only*: boundary pixels next to a highlight pixel (bright,
``V >= highlight_v_min``, and less saturated than a marker, ``S < hsv_min[S]``) or on the
image border are left out. The blob
is rejected when less than ``min_boundary_seen`` of its outline or less than ``min_fill`` of
the fitted ellipse's area is seen, and its quality is multiplied by the share of the outline
seen. An ellipse fitted to a short arc is ill-determined, so below 70 % of the outline a
circle is fitted instead (geometric least squares); the fitted centre must lie on the
visible part of the blob (true for a marker seen more than half).

Adding white light to a colour keeps its hue and lowers its saturation. Pixels of a marker
under a partial highlight therefore keep the marker's hue: a bright pixel
(``V >= highlight_v_min``) with the marker hue and ``S >= highlight_recover_s_min`` counts as
marker. Only the white core of a highlight (no hue left) is lost, and it is handled as above.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from core.data.recording import MarkerSpec
from core.errors import VisionError
from core.vision.camera import Camera
from core.vision.kernels import (
    LIM_RADIUS_MAX,
    ST_WIN,
    blob_rows,
    fit_ellipses,
    fitted_outlines,
    label_windows,
    mean_table,
    partial_outlines,
    range_bits,
    reduce_windows,
    select_blobs,
)
from core.vision.rig import Rig


@dataclass(frozen=True)
class DetectorConfig:
    """Tunables of the marker detector.

    Attributes
    ----------
    depth_tolerance_mm : float
        Half depth of the working volume around the working distance, mm.
    max_tilt_deg : float
        Largest angle between a marker's normal and the viewing ray, degrees.
    area_margin : float
        Allowance factor on the area range for blur, anti-aliasing and compression (>= 1).
    min_boundary_seen : float
        Least share of a partly hidden marker's outline that must border the tissue.
    min_fill : float
        Least share of the fitted ellipse's area a partly hidden marker must show.
    min_quality : float
        Blobs of lower quality are not reported.
    highlight_v_min : int
        A pixel with ``V >= highlight_v_min`` (OpenCV HSV) that is less saturated than the
        marker range is a specular highlight.
    highlight_recover_s_min : int
        A bright pixel (``V >= highlight_v_min``) with the marker hue and at least this
        saturation is a marker pixel under a highlight.
    target_radius_px : float
        Processing resolution: images are block-averaged by the largest integer factor that
        keeps a frontal marker at the working distance at least this large (radius, px of the
        reduced image). A larger value is slower and more precise: on the bundled sample
        (markers of ~21 px radius) 6 gives a reduction by 3 and a reconstruction RMS of
        ~0.03 mm, 8 a reduction by 2, ~0.02 mm and about 1.5 times the detection time.
    reduction : {"area", "subsample"}
        How the image is reduced: block averages ("area", less sensor noise) or every
        ``scale``-th pixel ("subsample", a little faster, a little noisier).
    """

    depth_tolerance_mm: float = 40.0
    max_tilt_deg: float = 70.0
    area_margin: float = 1.5
    min_boundary_seen: float = 0.5
    min_fill: float = 0.5
    min_quality: float = 0.05
    highlight_v_min: int = 180
    highlight_recover_s_min: int = 25
    target_radius_px: float = 6.0
    reduction: Literal["area", "subsample"] = "area"


@dataclass(frozen=True, eq=False)
class Detections:
    """The markers found in one image.

    Attributes
    ----------
    centers_px : (N, 2) float64, px, measured (distorted) image, (x, y) = (column, row)
    area_px : (N,) float64, px^2: visible blob area (holes filled).
    axes_px : (N, 2) float64, px: semi-axes (major, minor) of the blob's ellipse.
    quality : (N,) float64 in 0..1
    partial : (N,) bool: outline partly hidden (highlight or image border), ellipse fit used.
    window : (N,) int64: the search window that found it, -1 in whole-image mode.
    """

    centers_px: np.ndarray
    area_px: np.ndarray
    axes_px: np.ndarray
    quality: np.ndarray
    partial: np.ndarray
    window: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __len__(self) -> int:
        return int(self.centers_px.shape[0])

    @staticmethod
    def empty() -> Detections:
        return Detections(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0),
                          np.zeros(0, bool), np.zeros(0, np.int64))


@dataclass(frozen=True)
class _SizeLimits:
    area_nominal: float  # frontal marker at the working distance, px^2
    area_min: float      # smallest full marker, px^2
    area_max: float      # largest marker, px^2
    radius_max: float    # px
    min_roundness: float


class MarkerDetector:
    """Detect colour markers in the images of a rig.

    Parameters
    ----------
    rig : Rig or sequence of Camera
    markers : MarkerSpec
        Colour range and diameter of the markers.
    config : DetectorConfig
    working_point : (3,) float64, mm, world frame, or None
        The centre of the working volume; the rig's common point of view when None.
    """

    def __init__(self, rig: Rig | Sequence[Camera], markers: MarkerSpec | None = None,
                 config: DetectorConfig | None = None, *,
                 working_point: np.ndarray | None = None) -> None:
        self.rig = rig if isinstance(rig, Rig) else Rig(list(rig))
        self.cameras = self.rig.cameras
        self.markers = markers or MarkerSpec()
        self.config = config or DetectorConfig()
        wp = self.rig.working_point() if working_point is None else np.asarray(
            working_point, np.float64).reshape(3)
        self.working_point = wp
        lo, hi = np.array(self.markers.hsv_min), np.array(self.markers.hsv_max)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo[1:] > hi[1:]):
            raise VisionError(f"marker HSV range {lo.tolist()}..{hi.tolist()} is empty")
        self._ranges = ([(lo, hi)] if lo[0] <= hi[0] else
                        [(lo, np.array([179, hi[1], hi[2]])), (np.array([0, lo[1], lo[2]]), hi)])
        c = self.config
        if c.highlight_recover_s_min < lo[1]:
            bright = [(np.array([r_lo[0], c.highlight_recover_s_min, c.highlight_v_min]),
                       np.array([r_hi[0], 255, 255])) for r_lo, r_hi in self._ranges]
            self._ranges = self._ranges + bright
        self._hl_range = (np.array([0, 0, c.highlight_v_min]),
                          np.array([179, max(int(lo[1]) - 1, 0), 255]))
        # the same ranges as the compiled kernel takes them
        self._bits = range_bits(np.array([r[0] for r in self._ranges]),
                                np.array([r[1] for r in self._ranges]), *self._hl_range)
        depths = [float(cam.depth(wp[None])[0]) for cam in self.cameras]
        for cam, z in zip(self.cameras, depths, strict=True):
            if z <= 0:
                raise VisionError(f"camera {cam.name!r}: the working point lies behind the "
                                  "camera")
        radii = [0.5 * self.markers.diameter_mm * cam.focal_px / z
                 for cam, z in zip(self.cameras, depths, strict=True)]
        self.scale = max(1, int(np.floor(min(radii) / self.config.target_radius_px)))
        self._mean_table = mean_table(self.scale)
        self.limits = tuple(self._limits(cam) for cam in self.cameras)
        # the same, one row per camera, as the compiled kernels take them (LIM_* columns)
        self._lim_table = np.array([[lim.area_nominal, lim.area_min, lim.area_max,
                                     lim.radius_max, lim.min_roundness]
                                    for lim in self.limits])

    # ------------------------------------------------------------------ size criterion
    def _limits(self, cam: Camera) -> _SizeLimits:
        c = self.config
        z = float(cam.depth(self.working_point[None])[0])
        if z <= 0:
            raise VisionError(f"camera {cam.name!r}: the working point lies behind the camera")
        z_near = max(z - c.depth_tolerance_mm, 0.25 * z)
        z_far = z + c.depth_tolerance_mm
        half = 0.5 * self.markers.diameter_mm * cam.focal_px / self.scale  # reduced px
        cos_t = float(np.cos(np.deg2rad(c.max_tilt_deg)))
        r_max = half / z_near
        return _SizeLimits(
            area_nominal=float(np.pi * (half / z) ** 2),
            area_min=float(np.pi * (half / z_far) ** 2 * cos_t / c.area_margin),
            area_max=float(np.pi * r_max**2 * c.area_margin),
            radius_max=float(r_max * np.sqrt(c.area_margin)),
            min_roundness=cos_t / np.sqrt(c.area_margin),
        )

    def expected_radius_px(self, camera: int) -> float:
        """Radius of a frontal marker at the working distance in camera ``camera``, px."""
        return float(np.sqrt(self.limits[camera].area_nominal / np.pi)) * self.scale

    def marker_radius_px(self, camera: int, depth_mm: np.ndarray) -> np.ndarray:
        """Radius of a frontal marker at these depths in camera ``camera``, px (a tilted
        marker looks smaller, never larger)."""
        f = self.cameras[camera].focal_px
        return 0.5 * self.markers.diameter_mm * f / np.asarray(depth_mm, np.float64)

    def _subsample(self, img: np.ndarray) -> np.ndarray:
        """Every ``scale``-th pixel: enough to find the blobs, which are then measured on
        properly block-averaged windows."""
        s = self.scale
        if s == 1:
            return img
        h, w = img.shape[0] // s, img.shape[1] // s
        return np.ascontiguousarray(img[s // 2:h * s:s, s // 2:w * s:s])

    # ------------------------------------------------------------------ public API
    def detect(self, images: Sequence[np.ndarray]) -> list[Detections]:
        """Whole-image mode: every marker in one image per camera.

        Parameters
        ----------
        images : sequence of C (H, W, 3) uint8 BGR images, in camera order

        Returns
        -------
        list of C Detections
        """
        self._check_images(images)
        cams, origins, sizes = [], [], []
        for c, img in enumerate(images):
            lim = self.limits[c]
            mask = self._in_range(cv2.cvtColor(self._subsample(img), cv2.COLOR_BGR2HSV))
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            if not contours:
                continue
            boxes = np.array([cv2.boundingRect(cnt) for cnt in contours], np.int64)
            span = 2.0 * lim.radius_max + 2.0
            keep = (boxes[:, 2] <= span) & (boxes[:, 3] <= span)
            keep &= boxes[:, 2] * boxes[:, 3] >= lim.area_min * self.config.min_fill
            boxes = boxes[keep]
            centres = boxes[:, :2] + boxes[:, 2:] // 2
            half = int(np.ceil(lim.radius_max)) + 3
            cams.append(np.full(len(boxes), c))
            origins.append(centres - half)
            sizes.append(2 * half + 1)
        if not cams:
            return [Detections.empty() for _ in images]
        size = max(sizes)
        cam_idx = np.concatenate(cams)
        return self._measure(images, cam_idx, np.concatenate(origins), size,
                             np.full(cam_idx.size, -1, np.int64))

    def detect_windows(self, images: Sequence[np.ndarray], centers_px: Sequence[np.ndarray],
                       radius_px: float) -> list[Detections]:
        """Windowed (tracking) mode: markers in square windows around predicted positions.

        Parameters
        ----------
        images : sequence of C (H, W, 3) uint8 BGR images
        centers_px : sequence of C (K_c, 2) float64, px: predicted positions per camera
        radius_px : float
            Half side of each window, px (a window is ``2 round(radius) + 1`` pixels wide).

        Returns
        -------
        list of C Detections; ``window`` says which of the camera's windows found each
        (a marker inside several overlapping windows is reported once).
        """
        self._check_images(images)
        if len(centers_px) != len(images):
            raise VisionError(f"centers_px: expected {len(images)} arrays, got {len(centers_px)}")
        if not radius_px >= 1:
            raise VisionError(f"radius_px must be at least 1, got {radius_px}")
        s = self.scale
        half = int(np.ceil(radius_px / s))
        cams, origins, ids = [], [], []
        for c, ctr in enumerate(centers_px):
            ctr = np.asarray(ctr, np.float64).reshape(-1, 2)
            ok = np.flatnonzero(np.all(np.isfinite(ctr), axis=1))
            cams.append(np.full(ok.size, c))
            origins.append(np.round((ctr[ok] + 0.5) / s - 0.5).astype(np.int64) - half)
            ids.append(ok)
        cam_idx = np.concatenate(cams)
        if cam_idx.size == 0:
            return [Detections.empty() for _ in images]
        return self._measure(images, cam_idx, np.concatenate(origins), 2 * half + 1,
                             np.concatenate(ids))

    # ------------------------------------------------------------------ internals
    def _check_images(self, images: Sequence[np.ndarray]) -> None:
        if len(images) != len(self.cameras):
            raise VisionError(f"expected {len(self.cameras)} images (one per camera), "
                              f"got {len(images)}")
        for cam, img in zip(self.cameras, images, strict=True):
            if not isinstance(img, np.ndarray):
                raise VisionError(f"camera {cam.name!r}: the image is not a numpy array")
            if img.dtype != np.uint8:
                raise VisionError(f"camera {cam.name!r}: image dtype must be uint8, got "
                                  f"{img.dtype}")
            if img.ndim != 3 or img.shape[2] != 3:
                raise VisionError(f"camera {cam.name!r}: image must be (H, W, 3) BGR, got "
                                  f"shape {img.shape}")
            if img.shape[:2] != (cam.height, cam.width):
                raise VisionError(f"camera {cam.name!r}: image is {img.shape[1]}x{img.shape[0]}"
                                  f" px, the calibration says {cam.width}x{cam.height}")

    def _in_range(self, hsv: np.ndarray) -> np.ndarray:
        lo, hi = self._ranges[0]
        mask: np.ndarray = cv2.inRange(hsv, lo, hi)
        for lo, hi in self._ranges[1:]:
            mask = cv2.bitwise_or(mask, cv2.inRange(hsv, lo, hi))
        return mask

    def _measure(self, images: Sequence[np.ndarray], cam_idx: np.ndarray, origins: np.ndarray,
                 size: int, window_ids: np.ndarray) -> list[Detections]:
        """Measure every blob of K square windows, stacked into one image.

        ``origins`` and ``size`` are in pixels of the reduced images (see ``scale``).
        """
        cfg = self.config
        s = self.scale
        heights = np.array([img.shape[0] // s for img in images])
        widths = np.array([img.shape[1] // s for img in images])
        sx = min(size, int(widths.min()))
        sy = min(size, int(heights.min()))
        ox = np.minimum(np.maximum(origins[:, 0], 0), widths[cam_idx] - sx)
        oy = np.minimum(np.maximum(origins[:, 1], 0), heights[cam_idx] - sy)
        # windows side by side in one wide image, one empty column between neighbours (the
        # stacking the partly hidden blobs' contour work below needs); the compiled kernel
        # reduces, classifies and labels them (see core.vision.kernels)
        pitch = sx + 1
        if max(int(widths.max()), int(heights.max())) * sx * sy >= 1 << 24:
            raise VisionError(f"search windows of {sx}x{sy} px are too large; use a smaller "
                              "window radius")
        buf = reduce_windows(tuple(np.ascontiguousarray(img) for img in images),
                             cam_idx.astype(np.int64), ox.astype(np.int64),
                             oy.astype(np.int64), sx, sy, pitch, s, cfg.reduction == "area",
                             self._mean_table)
        hsv = cv2.cvtColor(buf.reshape(1, -1, 3), cv2.COLOR_BGR2HSV).reshape(buf.shape)
        lab, hl, st = label_windows(hsv, cam_idx.shape[0], sx, pitch, self._bits)
        n_lab = st.shape[0]
        if n_lab <= 1:
            return [Detections.empty() for _ in images]
        labels, geom = select_blobs(st, cam_idx, ox, oy, sx, sy, widths, heights, self._lim_table,
                                    cfg.min_fill)
        if labels.size == 0:
            return [Detections.empty() for _ in images]
        lw = st[labels, ST_WIN]
        lc = cam_idx[lw]
        seen_share = np.ones(labels.size)
        partial = np.zeros(labels.size, bool)
        ok = np.ones(labels.size, bool)
        part = np.flatnonzero(geom[:, 5])
        if part.size:
            px, py, parea, pa, pb, pshare, ppart, pok = self._partials(
                lab, hl, labels[part], lw[part], lc[part], pitch, sx, ox, oy, widths, heights)
            geom[part, :5] = np.column_stack([px, py, parea, pa, pb])
            seen_share[part], partial[part] = pshare, ppart
            ok[part] &= pok
        rows, passed = blob_rows(geom, seen_share, partial, ok, lc, lw, window_ids,
                                 self._lim_table, s, cfg.min_fill, cfg.min_quality)
        return [_pack(rows[passed & (lc == c)]) for c in range(len(images))]

    def _partials(self, lab: np.ndarray, hl: np.ndarray, labels: np.ndarray,
                  wins: np.ndarray, cams: np.ndarray, pitch: int, sx: int, ox: np.ndarray,
                  oy: np.ndarray, widths: np.ndarray, heights: np.ndarray
                  ) -> tuple[np.ndarray, ...]:
        """Centres of K blobs whose outline may be partly hidden (highlight or image border),
        all at once on the stacked windows (see the module docstring for the method).

        Returns (K,) arrays x, y (reduced image), area, semi-axes a, b, the share of the
        outline seen, whether the outline was partly hidden (ellipse or circle fit) and
        whether the blob passes.
        """
        cfg = self.config
        K = labels.size
        # only the windows that hold such a blob, side by side as before (the work below is
        # per pixel: a frame with one cut marker should not pay for all the windows)
        sy, n_win = lab.shape[0], lab.shape[1] // pitch
        used = np.flatnonzero(np.bincount(wins, minlength=n_win))
        pos = np.zeros(n_win, np.int64)
        pos[used] = np.arange(used.size)
        sub = pos[wins]
        lab = lab.reshape(sy, n_win, pitch)[:, used].reshape(sy, used.size * pitch)
        hl = hl.reshape(sy, n_win, pitch)[:, used].reshape(sy, used.size * pitch)
        x, y, area = np.zeros(K), np.zeros(K), np.zeros(K)
        a, b = np.zeros(K), np.zeros(K)
        share, hidden_any, ok = np.ones(K), np.zeros(K, bool), np.zeros(K, bool)
        lut = np.zeros(int(lab.max()) + 1, np.int32)
        lut[labels] = np.arange(1, K + 1, dtype=np.int32)
        own = lut[lab]  # (sy, total): 1 + index of the partial blob a pixel belongs to
        # one outer contour per blob (distinct components never touch), holes filled
        contours, _ = cv2.findContours((own > 0).astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)
        filled = np.zeros(own.shape, np.int32)
        best: dict[int, np.ndarray] = {}
        for cnt in contours:
            k = int(own[cnt[0, 0, 1], cnt[0, 0, 0]]) - 1
            if k not in best or cnt.shape[0] > best[k].shape[0]:
                best[k] = cnt
        order = sorted(best)
        if not order:
            return x, y, area, a, b, share, hidden_any, ok
        for k in order:
            cv2.drawContours(filled, [best[k]], -1, k + 1, thickness=-1)
        pts = np.concatenate([best[k].reshape(-1, 2) for k in order])
        blob = np.repeat(np.array(order), [best[k].shape[0] for k in order])
        area, x, y, a, b, whole, hidden_any, keep, starts, fit = partial_outlines(
            filled, hl, pts, blob, K, wins, cams, sub, pitch, ox, oy, widths, heights,
            cfg.min_boundary_seen)
        ok = whole.copy()
        if not fit.any():
            return x, y, area, a, b, share, hidden_any, ok
        # partly hidden: an ellipse through the outline points that border the tissue
        ell = np.full((K, 5), np.nan)  # ex, ey, d1, d2, angle
        ks = np.flatnonzero(fit)
        ell[ks] = fit_ellipses(keep, starts, ks)  # cv2.fitEllipse's fit, compiled
        ell, sh, axes, fit = fitted_outlines(keep, starts, ell, fit, filled, sub, pitch, sx,
                                             self._lim_table[cams, LIM_RADIUS_MAX],
                                             cfg.min_boundary_seen)
        x[fit] = ell[fit, 0] + ox[wins[fit]]
        y[fit] = ell[fit, 1] + oy[wins[fit]]
        a[fit], b[fit], share[fit] = axes[fit, 0], axes[fit, 1], sh[fit]
        ok |= fit
        return x, y, area, a, b, share, hidden_any, ok


def _pack(a: np.ndarray) -> Detections:
    if a.shape[0] == 0:
        return Detections.empty()
    f = a.T.copy()  # one copy: each field a contiguous row of it
    return Detections(centers_px=np.ascontiguousarray(f[:2].T), area_px=f[2],
                      axes_px=f[3:5].T, quality=f[5], partial=f[6] > 0,
                      window=f[7].astype(np.int64))
