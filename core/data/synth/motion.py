"""Ground-truth motion of the heart patch, from physics the tracker's model does not share.

The patch is the cap around the apex of a thick-walled sphere (inner radius ``a``, outer
radius ``b``) whose centre lies at ``c0 = (0, 0, -b)``, so the apex of the reference state is
the world origin and the outward normal there is +z (toward the cameras).

Motion of a material point with reference direction ``n`` (unit, from the centre):

1. **Radial inflation, quasi-static part**: the exact Lame solution of a thick-walled sphere
   under internal pressure ``p`` (outer surface free)::

       u_r(r) = p a^3 / (E (b^3 - a^3)) * ((1 - 2 nu) r + (1 + nu) b^3 / (2 r^2)),

   evaluated at ``r = b``. The geometry ``(a, b)`` is the reference state at ``p_ref`` (end
   diastole) and the solution is applied to the increment ``p - p_ref``: linearisation about
   the pre-stressed state keeps the strains at a few per cent, where linear elasticity holds.
2. **Dynamics**: the wall does not follow the pressure instantly. The effective pressure
   ``q`` obeys a damped oscillator ``q'' + 2 zeta w q' + w^2 q = w^2 (p - p_ref)``
   (second order; the tracker's Kelvin-Voigt model is a different form), integrated exactly
   (zero-order hold) on the 1 ms pressure grid.
3. **Twist** about the patch axis by ``psi = k_t q (n_x^2 + n_y^2)`` (zero at the apex,
   smooth), and a non-rigid **rocking shear**: rotation about a horizontal axis ``s`` through
   the centre by ``beta = k_s q_s (1 + g (n . s_perp))``, where ``q_s`` is a slower
   second-order response of the same pressure (the shear lags the inflation). Both are
   rotations about axes through the centre, so every point stays on the deformed sphere,
   which is what the renderer ray-casts.
4. **Respiration**: a rigid translation ``d(t)`` of the whole patch at ~0.25 Hz with a
   slightly non-sinusoidal shape.

So ``x = c0 + d(t) + (b + u_b(t)) Rz(psi) Rs(beta) n``. Markers are rigid disks glued to
material points: their centre follows ``x`` and their normal is the sphere normal there.
Marker sites are scattered by Mitchell's best-candidate algorithm (blue noise, a
Poisson-disk-like spacing) within a geodesic radius of the apex.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import cont2discrete, lfilter, lfilter_zi

from core.data.synth.config import HeartConfig
from core.data.synth.pressure import FINE_DT_S, PressureTrace
from core.errors import HeartTrackerError


def lame_radial_displacement(r_mm: np.ndarray | float, p_kpa: np.ndarray | float,
                             a_mm: float, b_mm: float, youngs_kpa: float,
                             nu: float) -> np.ndarray:
    """Radial displacement of a thick-walled sphere under internal pressure (Lame), mm.

    Parameters
    ----------
    r_mm : float or (N,) float64
        Radius where the displacement is wanted, ``a <= r <= b``, mm.
    p_kpa : float or (K,) float64
        Internal pressure (outer pressure zero), kPa; broadcast against ``r_mm``.
    a_mm, b_mm : float
        Inner and outer radius, mm.
    youngs_kpa : float
        Young's modulus, kPa.
    nu : float
        Poisson's ratio.
    """
    r = np.asarray(r_mm, np.float64)
    p = np.asarray(p_kpa, np.float64)
    c = p * a_mm**3 / (youngs_kpa * (b_mm**3 - a_mm**3))
    return c * ((1.0 - 2.0 * nu) * r + (1.0 + nu) * b_mm**3 / (2.0 * r**2))


def second_order_response(x: np.ndarray, freq_hz: float, zeta: float,
                          dt_s: float = FINE_DT_S) -> np.ndarray:
    """Response of ``q'' + 2 zeta w q' + w^2 q = w^2 x`` (unit static gain) to samples ``x``.

    Exact for ``x`` held constant over each step ``dt_s``; starts at rest in equilibrium with
    ``x[0]``. ``x`` : (N,) float64; returns (N,) float64 in the unit of ``x``.
    """
    w = 2.0 * np.pi * freq_hz
    num, den, _ = cont2discrete(([w * w], [1.0, 2.0 * zeta * w, w * w]), dt_s, method="zoh")
    b = np.atleast_1d(np.squeeze(num))
    zi = lfilter_zi(b, den) * x[0]
    return lfilter(b, den, x, zi=zi)[0]


def _rotate(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of ``v`` (..., 3) about unit ``axis`` (..., 3) by ``angle`` (...)."""
    c = np.cos(angle)[..., None]
    s = np.sin(angle)[..., None]
    kv = np.sum(axis * v, axis=-1, keepdims=True)
    return v * c + np.cross(axis, v) * s + axis * kv * (1.0 - c)


class HeartMotion:
    """The deformation of the patch over time (see the module docstring for the physics).

    Parameters
    ----------
    cfg : HeartConfig
        The patch and its motion.
    pressure : PressureTrace
        The true pressure on the fine grid.
    rng : numpy.random.Generator
        Source of the respiratory phase.
    """

    def __init__(self, cfg: HeartConfig, pressure: PressureTrace,
                 rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.b_mm = cfg.outer_radius_mm
        self.a_mm = cfg.outer_radius_mm - cfg.wall_thickness_mm
        if not 0.0 < self.a_mm < self.b_mm:
            raise ValueError("wall_thickness_mm must lie between 0 and outer_radius_mm")
        self.center0 = np.array([0.0, 0.0, -self.b_mm])
        self._t = pressure.time_s
        dp = pressure.pressure_kpa - cfg.reference_pressure_kpa
        self._q = second_order_response(dp, cfg.natural_frequency_hz, cfg.damping_ratio)
        self._qs = second_order_response(dp, cfg.shear_frequency_hz, cfg.shear_damping_ratio)
        ang = np.deg2rad(cfg.shear_axis_deg)
        self.shear_axis = np.array([np.cos(ang), np.sin(ang), 0.0])
        self.shear_perp = np.array([-np.sin(ang), np.cos(ang), 0.0])
        self.resp_phase = float(rng.uniform(0.0, 2.0 * np.pi))
        ph = np.linspace(0.0, 2.0 * np.pi, 721)
        shape = self._resp_shape(ph)
        self._resp_norm = float(shape.max() - shape.min())

    @staticmethod
    def _resp_shape(phase: np.ndarray) -> np.ndarray:
        return np.sin(phase) + 0.22 * np.sin(2.0 * phase + 0.7)

    def params(self, t_s: np.ndarray) -> dict[str, np.ndarray]:
        """Motion parameters at times ``t_s`` (K,), s.

        Returns a dict of ``center`` (K, 3) mm, ``radius`` (K,) mm, ``twist`` (K,) rad,
        ``rock`` (K,) rad and ``q`` (K,) kPa (the effective radial pressure increment).
        """
        t = np.asarray(t_s, np.float64)
        q = np.interp(t, self._t, self._q)
        qs = np.interp(t, self._t, self._qs)
        cfg = self.cfg
        u = lame_radial_displacement(self.b_mm, q, self.a_mm, self.b_mm,
                                     cfg.youngs_modulus_kpa, cfg.poisson_ratio)
        resp = self._resp_shape(2.0 * np.pi * cfg.respiration_hz * t + self.resp_phase)
        drift = (resp / self._resp_norm)[:, None] * np.asarray(cfg.respiration_mm)[None, :]
        return {
            "center": self.center0[None, :] + drift,
            "radius": self.b_mm + u,
            "twist": cfg.twist_per_kpa * q,
            "rock": cfg.shear_per_kpa * qs,
            "q": q,
        }

    def _angles(self, n: np.ndarray, twist: np.ndarray,
                rock: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        psi = twist * (n[..., 0] ** 2 + n[..., 1] ** 2)
        beta = rock * (1.0 + self.cfg.shear_gradient * (n @ self.shear_perp))
        return psi, beta

    def directions(self, n: np.ndarray, twist: np.ndarray, rock: np.ndarray) -> np.ndarray:
        """Deformed unit directions (..., 3) of reference directions ``n`` (..., 3).

        ``twist`` and ``rock`` (rad) broadcast against ``n[..., 0]``.
        """
        psi, beta = self._angles(n, twist, rock)
        v = _rotate(n, np.broadcast_to(self.shear_axis, n.shape), beta)
        return _rotate(v, np.broadcast_to(np.array([0.0, 0.0, 1.0]), n.shape), psi)

    def reference_directions(self, m: np.ndarray, twist: float, rock: float,
                             iterations: int = 3) -> np.ndarray:
        """Invert :meth:`directions`: reference directions (N, 3) of deformed ``m`` (N, 3).

        A fixed-point iteration; the rotation angles vary slowly over the sphere (a few
        hundredths of a radian per unit of ``n``), so each iteration gains about two decimal
        digits.
        """
        nx, ny, nz = self.reference_directions_xyz(m[:, 0], m[:, 1], m[:, 2], twist, rock,
                                                   iterations)
        return np.stack([nx, ny, nz], axis=1)

    def reference_directions_xyz(self, mx: np.ndarray, my: np.ndarray, mz: np.ndarray,
                                 twist: float, rock: float, iterations: int = 2
                                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`reference_directions` on separate components (N,) each (the fast path)."""
        sx, sy = (float(v) for v in self.shear_axis[:2])
        qx, qy = (float(v) for v in self.shear_perp[:2])
        g = self.cfg.shear_gradient
        nx, ny, nz = mx, my, mz
        for _ in range(iterations):
            psi = twist * (nx * nx + ny * ny)
            beta = rock * (1.0 + g * (nx * qx + ny * qy))
            c, s = np.cos(psi), np.sin(psi)
            ax = c * mx + s * my  # rotate m by -psi about z
            ay = c * my - s * mx
            cb, sb = np.cos(beta), -np.sin(beta)  # then by -beta about the shear axis
            kv = (sx * ax + sy * ay) * (1.0 - cb)
            nx = ax * cb + sy * mz * sb + sx * kv
            ny = ay * cb - sx * mz * sb + sy * kv
            nz = mz * cb + (sx * ay - sy * ax) * sb
        return nx, ny, nz

    def positions(self, n: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World positions and outward normals of material points over time.

        Parameters
        ----------
        n : (M, 3) float64
            Reference unit directions of the material points (from the sphere centre).
        t_s : (T,) float64
            Times, s.

        Returns
        -------
        positions : (T, M, 3) float64, mm, world frame
        normals : (T, M, 3) float64, unit
        """
        p = self.params(t_s)
        m = self.directions(n[None, :, :], p["twist"][:, None], p["rock"][:, None])
        x = p["center"][:, None, :] + p["radius"][:, None, None] * m
        return x, m


def marker_sites(cfg: HeartConfig, rng: np.random.Generator,
                 candidates: int = 30) -> np.ndarray:
    """Reference unit directions (M, 3) of the markers, blue-noise scattered over the cap.

    Mitchell's best-candidate algorithm with a hard minimum spacing: each new site is the
    one of ``candidates`` uniform random proposals farthest from the sites placed so far, and
    a batch whose best proposal is closer than ``marker_min_spacing_mm`` is drawn again.

    Raises
    ------
    HeartTrackerError
        When the cap is too small to keep ``marker_min_spacing_mm`` between the markers.
    """
    b = cfg.outer_radius_mm
    cos_max = np.cos(cfg.marker_region_mm / b)
    spacing = cfg.marker_min_spacing_mm / b  # chord on the unit sphere, nearly the arc
    sites = np.empty((0, 3))
    for _ in range(cfg.marker_count):
        for _attempt in range(400):
            # uniform on the spherical cap: cos(theta) uniform in [cos_max, 1]
            ct = rng.uniform(cos_max, 1.0, candidates)
            ph = rng.uniform(0.0, 2.0 * np.pi, candidates)
            st = np.sqrt(1.0 - ct**2)
            cand = np.stack([st * np.cos(ph), st * np.sin(ph), ct], axis=1)
            if len(sites) == 0:
                sites = cand[:1]
                break
            d = np.linalg.norm(cand[:, None, :] - sites[None, :, :], axis=2).min(axis=1)
            best = int(np.argmax(d))
            if d[best] >= spacing:
                sites = np.vstack([sites, cand[best]])
                break
        else:
            raise HeartTrackerError(
                f"{cfg.marker_count} markers do not fit {cfg.marker_region_mm} mm around the "
                f"apex with {cfg.marker_min_spacing_mm} mm spacing (placed {len(sites)}); use "
                "fewer markers, a smaller spacing or a larger marker_region_mm")
    return sites
