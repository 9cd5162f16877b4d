"""Procedural epicardium texture, fixed to the material (it moves with the surface).

The texture is parameterised by the stereographic coordinates of the reference sphere,
``s = 2 b (n_x, n_y) / (1 + n_z)`` (mm), which are smooth and conformal over the whole
visible cap. The albedo (B, G, R, uint8) is fine (0.1 mm texels); a coarser map (0.5 mm
texels) holds a ripple vector that perturbs the normals (surface ripples that make the
highlights move and break up) and the gloss (how wet the surface is, which scales the
specular highlight; the markers are as wet as the tissue around them). Colours are reds
and, in fat patches, yellows with OpenCV hue below 25, well outside the green marker range
(35..85).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, eq=False)
class TissueTexture:
    """The material-fixed appearance.

    Attributes
    ----------
    albedo : (N, N, 3) uint8
        B, G, R albedo; texel (i, j) covers stereographic coordinates
        ``(-half_mm + (j + 0.5) texel_mm, -half_mm + (i + 0.5) texel_mm)``.
    bump : (Nb, Nb, 4) float32
        Ripple vector (unit RMS, world-aligned) and gloss (0..1), on the same extent with
        ``bump_texel_mm``.
    texel_mm, bump_texel_mm, half_mm : float
        Texel sizes and half the side of the covered square, mm.
    """

    albedo: np.ndarray
    bump: np.ndarray
    texel_mm: float
    bump_texel_mm: float
    half_mm: float

    def texel_coords(self, s_mm: np.ndarray, bump: bool = False) -> np.ndarray:
        """Texel coordinates (..., 2) float32 (for ``cv2.remap``) of stereographic ``s_mm``."""
        step = self.bump_texel_mm if bump else self.texel_mm
        return ((s_mm + self.half_mm) / step - 0.5).astype(np.float32)


def _smooth_noise(rng: np.random.Generator, size: int, sigma_px: float, out: int) -> np.ndarray:
    """Gaussian-filtered white noise of ``size``^2, unit RMS, resized to ``out``^2."""
    z: np.ndarray = rng.standard_normal((size, size)).astype(np.float32)
    z = cv2.GaussianBlur(z, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    z = z * np.float32(1.0 / (float(np.sqrt(np.mean(z * z))) + 1e-12))
    if size != out:
        z = cv2.resize(z, (out, out), interpolation=cv2.INTER_CUBIC)
    return z


def _vessels(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    """Anti-aliased mask (n, n) float32 in 0..1 of branching random-walk vessels."""
    canvas = np.zeros((n, n), np.uint8)
    for _ in range(count):
        p = rng.uniform(0.0, n, 2)
        heading = rng.uniform(0.0, 2.0 * np.pi)
        width = int(rng.integers(2, 8))
        pts = [p.copy()]
        for _step in range(int(rng.integers(30, 90))):
            heading += rng.normal(0.0, 0.18)
            p = p + 12.0 * np.array([np.cos(heading), np.sin(heading)])
            pts.append(p.copy())
        poly = (np.array(pts) * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(canvas, [poly], False, 255, width, cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(canvas, (0, 0), 1.2).astype(np.float32) / 255.0


def make_texture(rng: np.random.Generator, *, texel_mm: float = 0.1,
                 half_mm: float = 80.0) -> TissueTexture:
    """Make the tissue texture from ``rng`` (deterministic for a given generator state)."""
    n = int(round(2 * half_mm / texel_mm))
    mottle = _smooth_noise(rng, n // 8, 3.0, n)  # ~2.4 mm blobs
    grain = _smooth_noise(rng, n // 2, 1.5, n)  # ~0.3 mm grain
    fib: np.ndarray = rng.standard_normal((n // 2, n // 2)).astype(np.float32)
    fib = cv2.GaussianBlur(fib, (0, 0), sigmaX=9.0, sigmaY=0.8)
    angle = float(rng.uniform(0.0, 180.0))
    rot = cv2.getRotationMatrix2D((n / 4, n / 4), angle, 1.0)
    fib = cv2.warpAffine(fib, rot, (n // 2, n // 2), borderMode=cv2.BORDER_REFLECT)
    fib = fib * np.float32(1.0 / (float(np.sqrt(np.mean(fib * fib))) + 1e-12))
    fib = cv2.resize(fib, (n, n), interpolation=cv2.INTER_LINEAR)
    vessels = _vessels(rng, n, count=26)
    fat_field = _smooth_noise(rng, n // 16, 3.0, n)
    fat = np.clip((fat_field - 1.1) * 1.6, 0.0, 0.85)
    fat = np.maximum(fat, 0.5 * cv2.GaussianBlur(vessels, (0, 0), 12.0) * (fat_field > 0.2))

    base = np.array([52.0, 56.0, 150.0], np.float32)
    col = (base[None, None, :] + mottle[..., None] * np.array([7.0, 7.0, 20.0], np.float32)
           + grain[..., None] * np.array([3.0, 3.0, 8.0], np.float32)
           + fib[..., None] * np.array([2.5, 2.5, 7.0], np.float32))
    vessel_col = np.array([40.0, 34.0, 98.0], np.float32)
    col = col * (1.0 - 0.7 * vessels[..., None]) + 0.7 * vessels[..., None] * vessel_col
    fat_col = (np.array([92.0, 160.0, 205.0], np.float32)
               + grain[..., None] * np.array([5.0, 6.0, 6.0], np.float32))
    col = col * (1.0 - fat[..., None]) + fat[..., None] * fat_col
    wet = _smooth_noise(rng, n // 4, 2.5, n)
    gloss = np.clip(0.6 + 0.3 * wet - 0.35 * fat, 0.08, 1.0)
    albedo = np.clip(col + 0.5, 0, 255).astype(np.uint8)

    bump_texel = 0.5
    nb = int(round(2 * half_mm / bump_texel))
    ripple = [_smooth_noise(rng, nb, 3.5, nb) for _ in range(3)]
    gloss_b = cv2.resize(gloss.astype(np.float32), (nb, nb), interpolation=cv2.INTER_AREA)
    bump = np.stack([*ripple, gloss_b], axis=2)
    return TissueTexture(albedo=albedo, bump=bump.astype(np.float32),
                         texel_mm=texel_mm, bump_texel_mm=bump_texel, half_mm=half_mm)
