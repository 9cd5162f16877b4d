"""Rendering one camera's view of the synthetic heart by ray-casting through each pixel.

Every pixel's viewing ray is the exact inverse of the written calibration (distortion
included, see :mod:`core.data.synth.rig`), so no remapping step can disagree with the
calibration. What is computed where:

- Smooth fields (where the ray meets the deformed sphere, the material point there, the
  shading, the signed distance to the sphere's silhouette and to the instrument) are
  ray-cast on a grid every ``coarse_step_px`` pixels and interpolated bilinearly; their
  interpolation error is far below a texel. The texture is then sampled per pixel at the
  interpolated material coordinates, so its detail is full resolution.
- Marker disks are ray-cast per pixel, exactly: each ray in a window around the marker is
  intersected with the disk's plane (the true 5 mm disk, tangent to the deformed surface at
  the marker's material point, seen in perspective). The pixel's coverage is the
  signed distance to the rim in pixels (distance in mm divided by its local image gradient),
  clipped to 0..1: a box-filter approximation that is symmetric about the rim, so blob
  centroids are unbiased. The sphere's silhouette and the instrument's edges are
  anti-aliased the same way.
- The projected centre of a disk is not the centroid of its perspective image. For these
  5 mm disks at about 500 mm, seen 40 to 65 degrees off their normal, the exact image
  centroid (area centroid of the projected rim, distortion included) lies 0.04 to 0.06 px
  from the projected centre on the standard rig; the coverage centroid of the rendered disk
  matches the exact image centroid to about 0.01 px (both checked in the tests).
- Highlights: Blinn-Phong from two lamps on a normal perturbed by material-fixed ripples that
  grow with the beat, scaled by the gloss texture; they add equal amounts to B, G and R
  (white), so they desaturate what they cover, markers included, below the marker HSV range.
- Sensor noise is a window, at a per-frame random offset, of one precomputed Gaussian tile
  (rounded to whole grey levels).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.data.recording import CameraCalibration
from core.data.synth.config import RenderConfig
from core.data.synth.instrument import ray_axis_closest
from core.data.synth.motion import HeartMotion
from core.data.synth.rig import pixel_rays, project
from core.data.synth.texture import TissueTexture

LAMPS_MM = np.array([[40.0, -60.0, 700.0], [-260.0, 220.0, 460.0]])
"""World positions of the overhead lamp and the fill lamp, mm."""
LAMP_WEIGHTS = (0.75, 0.25)
BACKGROUND_GREY = 30.0
"""Grey level of the drapes behind the heart."""
INSTRUMENT_BGR = np.array([150.0, 148.0, 144.0], np.float32)
MIN_FACING_COS = 0.15
"""A marker is drawn (and may be visible) only when it faces the camera at least this much."""


@dataclass(frozen=True, eq=False)
class FrameState:
    """What moves in one frame.

    Attributes
    ----------
    center : (3,) float64
        Centre of the deformed sphere, mm, world frame.
    radius : float
        Radius of the deformed outer surface, mm.
    twist, rock : float
        Twist and rocking-shear magnitudes, rad (see :class:`HeartMotion`).
    ripple : float
        Normal perturbation of the surface ripples, rad.
    marker_pos, marker_normal : (M, 3) float64
        Marker centres (mm) and unit normals, world frame.
    marker_present : (M,) bool
        Whether each marker is attached yet.
    tip : (3,) float64 or None
        Instrument tip, mm (None: no instrument in this frame).
    axis : (3,) float64
        Instrument axis direction (unit).
    """

    center: np.ndarray
    radius: float
    twist: float
    rock: float
    ripple: float
    marker_pos: np.ndarray
    marker_normal: np.ndarray
    marker_present: np.ndarray
    tip: np.ndarray | None
    axis: np.ndarray


class CameraRenderer:
    """Renders one camera; everything that does not change per frame is prepared here.

    Parameters
    ----------
    cam : CameraCalibration
        The camera, exactly as written to the recording.
    motion : HeartMotion
        The heart's deformation (for the material point under each pixel).
    texture : TissueTexture
        The tissue's appearance.
    cfg : RenderConfig
        Lighting and noise.
    marker_radius_mm : float
        Radius of the marker disks, mm.
    marker_bgr : (M, 3) float
        Albedo of each marker, B, G, R in 0..255.
    instrument_radius_mm : float
        Shaft radius, mm.
    """

    def __init__(self, cam: CameraCalibration, motion: HeartMotion, texture: TissueTexture,
                 cfg: RenderConfig, marker_radius_mm: float, marker_bgr: np.ndarray,
                 instrument_radius_mm: float) -> None:
        self.cam = cam
        self.motion = motion
        self.texture = texture
        self.cfg = cfg
        self.marker_radius = marker_radius_mm
        self.marker_u8 = np.clip(np.asarray(marker_bgr) + 0.5, 0, 255).astype(np.uint8)
        self.instrument_radius = instrument_radius_mm
        self.origin = cam.center_world.astype(np.float64)
        w, h = cam.width, cam.height
        self.focal = float(0.5 * (cam.K[0, 0] + cam.K[1, 1]))
        # marker windows: a disk seen face-on from the nearest plausible distance, plus margin
        near = max(float(np.linalg.norm(self.origin)) - 40.0, 50.0)
        self.win = int(np.ceil(2.0 * marker_radius_mm * self.focal / near)) + 6
        pad = self.win
        self.pad = pad
        ys, xs = np.mgrid[-pad:h + pad, -pad:w + pad].astype(np.float64)
        rays = pixel_rays(cam, np.stack([xs.ravel(), ys.ravel()], axis=1))
        self.rays_pad = np.ascontiguousarray(
            rays.T.reshape(3, h + 2 * pad, w + 2 * pad), np.float32)
        # coarse grid: sample (i, j) sits at pixel (step*i + (step-1)/2 - step, ...), so that
        # cv2.resize by exactly `step` puts it back on the pixel grid, offset by `step`
        step = cfg.coarse_step_px
        self.step = step
        nx = -(-w // step) + 2
        ny = -(-h // step) + 2
        cys, cxs = np.mgrid[0:ny, 0:nx].astype(np.float64)
        cx = cxs.ravel() * step + (step - 1) / 2.0 - step
        cy = cys.ravel() * step + (step - 1) / 2.0 - step
        self.coarse_shape = (ny, nx)
        self.rays_coarse = pixel_rays(cam, np.stack([cx, cy], axis=1)).astype(np.float32)
        self.cd = tuple(np.ascontiguousarray(self.rays_coarse[:, i]) for i in range(3))
        fy, fx = np.mgrid[0:h, 0:w].astype(np.float32)
        self.vignette = self._vignette(fx, fy)
        self.vignette_coarse = self._vignette(cx.astype(np.float32), cy.astype(np.float32))
        self.back_vig = (np.float32(BACKGROUND_GREY) * self.vignette).astype(np.float32)

    def _vignette(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        cam, cfg = self.cam, self.cfg
        w, h = cam.width, cam.height
        r2 = ((x - cam.K[0, 2]) ** 2 + (y - cam.K[1, 2]) ** 2) / (0.25 * (w * w + h * h))
        return (cfg.exposure * (1.0 - cfg.vignetting * r2)).astype(np.float32)

    def _upsample(self, coarse: np.ndarray) -> np.ndarray:
        """Bilinear upsampling of a coarse (ny, nx, k) field to the (H, W, k) pixel grid."""
        ny, nx = self.coarse_shape
        s = self.step
        up = cv2.resize(coarse, (nx * s, ny * s), interpolation=cv2.INTER_LINEAR)
        return up[s:s + self.cam.height, s:s + self.cam.width]

    # ------------------------------------------------------------------ smooth fields

    def _surface_fields(self, st: FrameState) -> tuple[np.ndarray, np.ndarray]:
        """Coarse texel coordinates (ny, nx, 2) and [diffuse, specular, silhouette px] (ny, nx, 3).

        Diffuse and specular include the vignetting, the specular is less the background's
        vignetted grey; the silhouette is the signed distance (pixels, positive inside) to the
        sphere's outline.
        """
        dx, dy, dz = self.cd
        f32 = np.float32
        ox, oy, oz = (f32(v) for v in self.origin)
        cx, cy, cz = (f32(v) for v in st.center)
        rad = f32(st.radius)
        wx, wy, wz = ox - cx, oy - cy, oz - cz
        bq = dx * wx + dy * wy + dz * wz
        w2 = wx * wx + wy * wy + wz * wz
        perp2 = np.maximum(w2 - bq * bq, 0.0)
        sil_px = (rad - np.sqrt(perp2)) * f32(self.focal) / np.maximum(-bq, 1.0)
        tq = -bq - np.sqrt(np.maximum(rad * rad - perp2, 0.0))
        hx, hy, hz = ox + tq * dx, oy + tq * dy, oz + tq * dz  # hit (or closest) point
        mx, my, mz = hx - cx, hy - cy, hz - cz
        inv = 1.0 / np.sqrt(mx * mx + my * my + mz * mz)
        mx, my, mz = mx * inv, my * inv, mz * inv

        nx, ny, nz = self.motion.reference_directions_xyz(mx, my, mz, st.twist, st.rock)
        k = f32(2.0 * self.motion.b_mm) / np.maximum(1.0 + nz, 0.05)
        s_mm = np.stack([k * nx, k * ny], axis=1)
        tex = self.texture
        shape = self.coarse_shape
        uv = tex.texel_coords(s_mm).reshape(*shape, 2)
        buv = tex.texel_coords(s_mm, bump=True).reshape(*shape, 2)
        bump = cv2.remap(tex.bump, buv, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        bx, by, bz, gloss = (bump[..., i].ravel() for i in range(4))
        bn = bx * mx + by * my + bz * mz
        rip = f32(st.ripple)
        px, py, pz = mx + rip * (bx - bn * mx), my + rip * (by - bn * my), mz + rip * (bz - bn * mz)
        inv = 1.0 / np.sqrt(px * px + py * py + pz * pz)
        px, py, pz = px * inv, py * inv, pz * inv

        diffuse = np.zeros_like(dx)
        spec = np.zeros_like(dx)
        for lamp, weight in zip(LAMPS_MM, LAMP_WEIGHTS, strict=True):
            lx, ly, lz = f32(lamp[0]) - hx, f32(lamp[1]) - hy, f32(lamp[2]) - hz
            inv = 1.0 / np.sqrt(lx * lx + ly * ly + lz * lz)
            lx, ly, lz = lx * inv, ly * inv, lz * inv
            diffuse += f32(weight) * np.maximum(px * lx + py * ly + pz * lz, 0.0)
            gx, gy, gz = lx - dx, ly - dy, lz - dz  # half vector (view = -d)
            inv = 1.0 / np.sqrt(gx * gx + gy * gy + gz * gz)
            nh = np.maximum((px * gx + py * gy + pz * gz) * inv, 0.0)
            spec += f32(weight) * nh ** f32(self.cfg.shininess)
        amb = f32(self.cfg.ambient)
        vig = self.vignette_coarse
        diffuse = (amb + (1.0 - amb) * diffuse) * vig
        spec *= f32(self.cfg.specular_strength / max(LAMP_WEIGHTS)) * vig * gloss
        spec -= f32(BACKGROUND_GREY) * vig  # the background's share is added back outside
        fields = np.stack([diffuse, spec, sil_px], axis=1).reshape(*shape, 3)
        return uv, fields

    def _instrument_fields(self, st: FrameState) -> np.ndarray:
        """Coarse [edge distance px, shaded grey level] (ny, nx, 2) of the instrument."""
        assert st.tip is not None
        d = self.rays_coarse
        s, v, on_cyl = ray_axis_closest(self.origin, d, st.tip, st.axis)
        dist = np.linalg.norm(v, axis=1)
        rad = np.float32(self.instrument_radius)
        edge_px = (rad - dist) * self.focal / np.maximum(s, 1.0)
        e = st.axis.astype(np.float32)
        toward = -(d - np.where(on_cyl, d @ e, 0.0)[:, None] * e)
        toward /= np.linalg.norm(toward, axis=1, keepdims=True)
        depth = np.sqrt(np.maximum(rad * rad - dist * dist, 0.0))
        nrm = (v + depth[:, None] * toward) / rad
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-9
        hit = self.origin.astype(np.float32) + s[:, None] * d
        lamp = LAMPS_MM[0].astype(np.float32)
        ldir = lamp - hit
        ldir /= np.linalg.norm(ldir, axis=1, keepdims=True)
        half = ldir - d
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        shade = 0.3 + 0.7 * np.maximum(np.sum(nrm * ldir, axis=1), 0.0)
        glint = 140.0 * np.maximum(np.sum(nrm * half, axis=1), 0.0) ** 24
        grey = shade * INSTRUMENT_BGR.mean() + glint
        return np.stack([edge_px, grey], axis=1).reshape(*self.coarse_shape, 2).astype(
            np.float32)

    # ------------------------------------------------------------------ markers

    def marker_coverage(self, st: FrameState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-pixel coverage of every drawable marker in windows around it.

        Returns
        -------
        index : (K,) int64, the markers drawn
        corner : (K, 2) int64, window top-left (x, y) in image pixels
        coverage : (K, S, S) float32 in 0..1
        """
        p = st.marker_pos
        nrm = st.marker_normal
        to_cam = self.origin[None, :] - p
        facing = np.einsum("mk,mk->m", nrm, to_cam) / np.linalg.norm(to_cam, axis=1)
        idx = np.flatnonzero(st.marker_present & (facing > MIN_FACING_COS))
        s = self.win
        empty = (idx[:0], np.zeros((0, 2), np.int64), np.zeros((0, s, s), np.float32))
        if idx.size == 0:
            return empty
        uv = project(self.cam, p[idx])
        corner = np.round(uv).astype(np.int64) - s // 2
        w, h = self.cam.width, self.cam.height
        inside = ((corner[:, 0] > -s) & (corner[:, 0] < w) & (corner[:, 1] > -s)
                  & (corner[:, 1] < h))
        idx, corner = idx[inside], corner[inside]
        if idx.size == 0:
            return empty
        ys = corner[:, 1] + self.pad
        xs = corner[:, 0] + self.pad
        d = [np.stack([plane[y:y + s, x:x + s] for y, x in zip(ys, xs, strict=True)])
             for plane in self.rays_pad]  # 3 x (K, S, S)
        wv = (self.origin[None, :] - p[idx]).astype(np.float32)  # camera minus centre
        n = nrm[idx].astype(np.float32)
        col = [(wv[:, i])[:, None, None] for i in range(3)]
        nc = [(n[:, i])[:, None, None] for i in range(3)]
        nd = d[0] * nc[0] + d[1] * nc[1] + d[2] * nc[2]
        nw = nc[0] * col[0] + nc[1] * col[1] + nc[2] * col[2]
        front = nd < -1e-6
        t = -nw / np.where(front, nd, -1e-6)
        # in-plane offset of the ray's hit from the disk centre, mm
        ex, ey, ez = col[0] + t * d[0], col[1] + t * d[1], col[2] + t * d[2]
        r = np.sqrt(ex * ex + ey * ey + ez * ez)
        gy, gx = np.gradient(r, axis=(1, 2))
        g = np.sqrt(gx * gx + gy * gy) + np.float32(1e-9)
        cov = np.clip(0.5 - (r - np.float32(self.marker_radius)) / g, 0.0, 1.0)
        cov[~front] = 0.0
        return idx, corner, cov.astype(np.float32)

    def _draw_markers(self, albedo: np.ndarray, st: FrameState) -> None:
        idx, corner, cov = self.marker_coverage(st)
        h, w = albedo.shape[:2]
        s = self.win
        for k in range(len(idx)):
            x0, y0 = int(corner[k, 0]), int(corner[k, 1])
            ax0, ay0 = max(x0, 0), max(y0, 0)
            ax1, ay1 = min(x0 + s, w), min(y0 + s, h)
            c = np.ascontiguousarray(cov[k, ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0])
            sl = albedo[ay0:ay1, ax0:ax1]
            paint = np.empty_like(sl)
            paint[...] = self.marker_u8[idx[k]]
            # reads the current albedo, so a neighbour drawn before in an overlapping window
            # is kept
            sl[...] = cv2.blendLinear(sl, paint, 1.0 - c, c)

    # ------------------------------------------------------------------ the frame

    def render(self, st: FrameState, noise: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """The camera's image of state ``st``: (H, W, 3) uint8, BGR.

        ``noise`` : two (H, W, 3) uint8, the positive and negative parts of the sensor noise
        (grey levels), added and subtracted with saturation.
        """
        uv_c, fields_c = self._surface_fields(st)
        uv = self._upsample(uv_c)
        kd, ks, sil = (self._upsample(np.ascontiguousarray(fields_c[..., i])) for i in range(3))
        albedo = cv2.remap(self.texture.albedo, uv, None, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REFLECT)
        self._draw_markers(albedo, st)
        alpha = np.clip(sil + 0.5, 0.0, 1.0)
        # out = albedo * alpha kd + alpha ks + (1 - alpha) vignette background; the
        # background grey enters the coarse ks (ks - grey vignette) and `back_vig`
        k_d = cv2.cvtColor(cv2.multiply(kd, alpha), cv2.COLOR_GRAY2BGR)
        extra = cv2.cvtColor(cv2.add(cv2.multiply(ks, alpha), self.back_vig),
                             cv2.COLOR_GRAY2BGR)
        img = cv2.add(cv2.multiply(albedo, k_d, dtype=cv2.CV_32F), extra)
        if st.tip is not None:
            self._draw_instrument(img, st)
        out8 = cv2.convertScaleAbs(img)  # every term is >= 0; rounds and saturates
        noise_up, noise_down = noise
        return cv2.subtract(cv2.add(out8, noise_up), noise_down)

    def _draw_instrument(self, img: np.ndarray, st: FrameState) -> None:
        inst = self._upsample(self._instrument_fields(st))
        ca = np.clip(inst[..., 0] + 0.5, 0.0, 1.0)
        rows = np.flatnonzero(ca.max(axis=1) > 0.0)
        if rows.size == 0:
            return
        r0, r1 = rows[0], rows[-1] + 1
        c = ca[r0:r1, :, None]
        grey = (inst[r0:r1, :, 1] * self.vignette[r0:r1])[..., None]
        tint = INSTRUMENT_BGR / INSTRUMENT_BGR.mean()
        img[r0:r1] = img[r0:r1] * (1.0 - c) + grey * tint * c
