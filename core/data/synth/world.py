"""The synthetic world of one scenario and seed: truth over time, and the frames to render.

Every random part draws from its own stream spawned from the seed (pressure, markers,
motion, rig, texture, noise, pressure sensor, ECG), so changing one part's configuration does not
reshuffle the others.

Ground truth (``ground_truth.npz``):

- ``positions`` (T, M, 3): marker centres, NaN before a marker is attached;
- ``visible`` (T, C, M): attached, facing the camera (cosine above ``MIN_FACING_COS``), the
  whole rim inside the image, and at most ``hidden_fraction`` of the disk hidden by the
  instrument. Highlights do not count: a marker under a highlight is still there to find;
- extras: ``reference_positions`` (M, 3) and ``reference_normals`` (M, 3), the material
  points at the reference pressure (no respiration); ``pressure_true_kpa`` (T,);
  ``attach_time_s`` (M,); ``instrument_cover_fraction`` (T, C, M); ``time_s`` (T,);
  ``sphere_center_mm`` (T, 3) and ``sphere_radius_mm`` (T,) of the deformed surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.data.recording import CameraCalibration, GroundTruth, Signals
from core.data.synth.config import ScenarioConfig
from core.data.synth.instrument import covered_fraction, disk_samples, instrument_pose
from core.data.synth.motion import HeartMotion, marker_sites
from core.data.synth.pressure import (
    PressureTrace,
    measure_pressure,
    simulate_pressure,
    synthetic_ecg,
)
from core.data.synth.render import MIN_FACING_COS, FrameState
from core.data.synth.rig import make_rig, project

# appending a stream leaves the others' draws unchanged (spawned children depend on their index)
_STREAMS = ("pressure", "markers", "motion", "rig", "texture", "noise", "sensor", "look", "ecg")


@dataclass(frozen=True, eq=False)
class World:
    """Everything about one synthetic recording except its pixels."""

    cfg: ScenarioConfig
    cameras: tuple[CameraCalibration, ...]
    motion: HeartMotion
    time_s: np.ndarray
    signals: Signals
    ground_truth: GroundTruth
    marker_normals: np.ndarray
    marker_bgr: np.ndarray
    params: dict[str, np.ndarray]
    tips: np.ndarray
    axis: np.ndarray
    instrument_present: np.ndarray
    rngs: dict[str, np.random.Generator]
    pressure: PressureTrace
    """The true pressure on its fine grid, with the beats' onsets."""

    @property
    def frame_count(self) -> int:
        return len(self.time_s)

    def frame_state(self, k: int) -> FrameState:
        """The moving parts of frame ``k``."""
        p = self.params
        pos = self.ground_truth.positions[k]
        return FrameState(
            center=p["center"][k], radius=float(p["radius"][k]), twist=float(p["twist"][k]),
            rock=float(p["rock"][k]), ripple=float(p["ripple"][k]),
            marker_pos=np.nan_to_num(pos), marker_normal=self.marker_normals[k],
            marker_present=np.isfinite(pos[:, 0]),
            tip=self.tips[k] if self.instrument_present[k] else None, axis=self.axis)


def build_world(cfg: ScenarioConfig, seed: int, frame_count: int) -> World:
    """Simulate the truth of scenario ``cfg`` with ``seed`` over ``frame_count`` frames."""
    seqs = np.random.SeedSequence(seed).spawn(len(_STREAMS))
    rngs = {name: np.random.default_rng(s) for name, s in zip(_STREAMS, seqs, strict=True)}
    heart = cfg.heart
    t = np.arange(frame_count) / cfg.fps
    trace = simulate_pressure(cfg.pressure, frame_count / cfg.fps, rngs["pressure"])
    p_true = trace.at(t)
    p_meas = measure_pressure(p_true, cfg.pressure, rngs["sensor"])
    ecg = synthetic_ecg(trace, t, cfg.pressure, rngs["ecg"])
    signals = Signals(frame=np.arange(frame_count, dtype=np.int64), time_s=t,
                      pressure_kpa=p_meas, ecg_mv=ecg)

    sites = marker_sites(heart, rngs["markers"])
    m = len(sites)
    attach = np.zeros(m)
    late = list(heart.late_marker_attach_s)
    if len(late) > m:
        raise ValueError("late_marker_attach_s lists more markers than marker_count")
    if late:
        chosen = rngs["markers"].choice(m, size=len(late), replace=False)
        attach[chosen] = late
    motion = HeartMotion(heart, trace, rngs["motion"])
    pos, nrm = motion.positions(sites, t)
    pos[t[:, None] < attach[None, :]] = np.nan
    ref_pos = motion.center0[None, :] + motion.b_mm * sites
    params = motion.params(t)
    q = params["q"]
    span = float(np.ptp(q)) if q.size > 1 and np.ptp(q) > 0 else 1.0
    params["ripple"] = cfg.render.bump_strength * (
        1.0 + cfg.render.bump_beat_gain * (q - q.min()) / span)

    cameras = tuple(make_rig(cfg.rig, rngs["rig"]))
    tips, axis, present = instrument_pose(cfg.instrument, t)
    visible, cover = _visibility(cameras, pos, nrm, heart.marker_diameter_mm / 2.0, tips, axis,
                                 present, cfg)
    look = rngs["look"]
    marker_bgr = np.stack([look.uniform(38, 58, m), look.uniform(178, 205, m),
                           look.uniform(30, 48, m)], axis=1)
    gt = GroundTruth(positions=pos, visible=visible, extras={
        "reference_positions": ref_pos,
        "reference_normals": sites.copy(),
        "pressure_true_kpa": p_true,
        "attach_time_s": attach,
        "instrument_cover_fraction": cover.astype(np.float32),
        "time_s": t,
        "sphere_center_mm": params["center"],
        "sphere_radius_mm": params["radius"],
    })
    return World(cfg=cfg, cameras=cameras, motion=motion, time_s=t, signals=signals,
                 ground_truth=gt, marker_normals=nrm, marker_bgr=marker_bgr, params=params,
                 tips=tips, axis=axis, instrument_present=present, rngs=rngs, pressure=trace)


def _visibility(cameras: tuple[CameraCalibration, ...], pos: np.ndarray, nrm: np.ndarray,
                radius_mm: float, tips: np.ndarray, axis: np.ndarray, present: np.ndarray,
                cfg: ScenarioConfig) -> tuple[np.ndarray, np.ndarray]:
    """``visible`` (T, C, M) bool and the instrument's cover fraction (T, C, M)."""
    n_t, n_m = pos.shape[:2]
    exists = np.isfinite(pos[..., 0])
    p0 = np.nan_to_num(pos)
    ang = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
    ref = np.where(np.abs(nrm[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]),
                   np.array([0.0, 1.0, 0.0]))
    e1 = np.cross(nrm, ref)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(nrm, e1)
    rim = (p0[..., None, :] + radius_mm * (np.cos(ang)[:, None] * e1[..., None, :]
                                           + np.sin(ang)[:, None] * e2[..., None, :]))
    visible = np.zeros((n_t, len(cameras), n_m), bool)
    cover = np.zeros((n_t, len(cameras), n_m))
    samples = disk_samples(p0, nrm, radius_mm) if present.any() else None
    for c, cam in enumerate(cameras):
        origin = cam.center_world
        to_cam = origin - p0
        facing = np.einsum("tmk,tmk->tm", nrm, to_cam) / np.linalg.norm(to_cam, axis=-1)
        uv = project(cam, rim.reshape(-1, 3)).reshape(n_t, n_m, len(ang), 2)
        inside = ((uv[..., 0] >= -0.5) & (uv[..., 0] <= cam.width - 0.5)
                  & (uv[..., 1] >= -0.5) & (uv[..., 1] <= cam.height - 0.5)).all(axis=-1)
        if samples is not None:
            for k in np.flatnonzero(present):
                cover[k, c] = covered_fraction(origin, samples[k], tips[k], axis,
                                               cfg.instrument.radius_mm)
        visible[:, c] = (exists & (facing > MIN_FACING_COS) & inside
                         & (cover[:, c] <= cfg.instrument.hidden_fraction))
    return visible, cover
