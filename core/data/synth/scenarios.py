"""The named scenarios and :func:`write_scenario`, which the command line calls.

``heart-tracker synth OUT --scenario NAME --seed N`` is ``write_scenario(OUT, NAME, N)``;
the same (scenario, seed, frame_count) gives bit-identical files.

Video: the cameras are written as mp4 (mp4v) through :class:`RecordingWriter`. OpenCV's
FFmpeg writer does not support ``VIDEOWRITER_PROP_QUALITY`` for mp4v (``set`` returns False),
so ``video_quality`` has no effect there; the encoder's own rate control applies. Its effect on
the markers was measured instead, on the bundled sample (every 12th frame, 2340 marker
images): HSV blob centroids in the decoded video differ from those in the uncompressed
frames by 0.14 px on average, with a mean offset below 0.002 px, so compression adds noise
but no bias (``tests/data/test_synth.py`` keeps the bias under 0.05 px).

``ground_truth.npz`` is rewritten after the writer closes, with fixed zip timestamps, because
``numpy.savez_compressed`` stamps each member with the current time; the arrays are unchanged.
"""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from core.data.recording import DEFAULT_GROUND_TRUTH, MarkerSpec, RecordingWriter
from core.data.synth.config import (
    HeartConfig,
    InstrumentConfig,
    PressureConfig,
    RenderConfig,
    RigConfig,
    ScenarioConfig,
)
from core.data.synth.render import CameraRenderer
from core.data.synth.texture import make_texture
from core.data.synth.world import World, build_world

SCENARIOS: dict[str, ScenarioConfig] = {
    "standard": ScenarioConfig(name="standard"),
    "breathing": ScenarioConfig(
        name="breathing", heart=HeartConfig(respiration_mm=(1.5, 3.0, 2.0))),
    "hard": ScenarioConfig(
        name="hard",
        heart=HeartConfig(marker_count=28, late_marker_attach_s=(5.0, 5.8)),
        render=RenderConfig(noise_sigma=4.5, specular_strength=330.0, shininess=32.0,
                            bump_strength=0.1),
        instrument=InstrumentConfig(enabled=True)),
    "stereo": ScenarioConfig(name="stereo", rig=RigConfig(camera_count=2, calibration="P")),
    "fast": ScenarioConfig(name="fast", fps=90.0,
                           pressure=PressureConfig(heart_rate_bpm=110.0)),
}
"""The bundled scenarios by name.

- ``standard``: 3 cameras, 30 fps, 12 s, 26 markers, 72 bpm, no respiration.
- ``breathing``: standard plus a 0.25 Hz respiratory translation (1.5, 3, 2 mm peak to peak).
- ``hard``: strong highlights, an instrument sweeping over the field from 6.5 s to 10.5 s,
  two markers attached at 5.0 s and 5.8 s (28 in all), sensor noise 4.5 grey levels.
- ``stereo``: 2 cameras, calibration written as 3x4 P matrices (no distortion).
- ``fast``: 90 fps and 110 bpm.
"""


def resolve_scenario(scenario: str | ScenarioConfig) -> ScenarioConfig:
    """The configuration of a scenario given by name or directly.

    Raises
    ------
    ValueError
        For an unknown name, listing the known ones.
    """
    if isinstance(scenario, ScenarioConfig):
        return scenario
    try:
        return SCENARIOS[scenario]
    except KeyError:
        raise ValueError(f"unknown scenario {scenario!r}; known scenarios: "
                         f"{', '.join(SCENARIOS)}") from None


class SceneRenderer:
    """Renders the frames of a :class:`World` for all cameras (precomputation at init)."""

    def __init__(self, world: World) -> None:
        cfg = world.cfg
        self.world = world
        texture = make_texture(world.rngs["texture"], texel_mm=cfg.render.texel_mm)
        self.cameras = [
            CameraRenderer(cam, world.motion, texture, cfg.render,
                           cfg.heart.marker_diameter_mm / 2.0, world.marker_bgr,
                           cfg.instrument.radius_mm)
            for cam in world.cameras]
        w = max(c.width for c in world.cameras)
        h = max(c.height for c in world.cameras)
        noise_rng = world.rngs["noise"]
        tile = np.rint(noise_rng.standard_normal((2 * h, 2 * w, 3), dtype=np.float32)
                       * np.float32(cfg.render.noise_sigma))
        self.noise_up = np.clip(tile, 0, 255).astype(np.uint8)
        self.noise_down = np.clip(-tile, 0, 255).astype(np.uint8)
        n = world.frame_count
        self.offsets = np.stack([noise_rng.integers(0, h, (n, len(self.cameras))),
                                 noise_rng.integers(0, w, (n, len(self.cameras)))], axis=2)

    def render_camera(self, k: int, c: int) -> np.ndarray:
        """Frame ``k`` of camera ``c``: (H, W, 3) uint8 BGR."""
        cam = self.cameras[c]
        oy, ox = (int(v) for v in self.offsets[k, c])
        h, w = cam.cam.height, cam.cam.width
        noise = (self.noise_up[oy:oy + h, ox:ox + w], self.noise_down[oy:oy + h, ox:ox + w])
        return cam.render(self.world.frame_state(k), noise)


def write_scenario(out: Path | str, scenario: str | ScenarioConfig, seed: int, *,
                   overwrite: bool = False,
                   progress: Callable[[int, int], None] | None = None,
                   frame_count: int | None = None, pressure: bool = True) -> Path:
    """Write the synthetic recording of ``scenario`` with ``seed`` into folder ``out``.

    Parameters
    ----------
    out : Path or str
        Recording folder to create.
    scenario : str or ScenarioConfig
        A name in :data:`SCENARIOS` or a configuration.
    seed : int
        Seed of every random part; the same seed gives the same bytes.
    overwrite : bool
        Replace an existing recording in ``out``.
    progress : callable (done, total), optional
        Called after every frame.
    frame_count : int, optional
        Number of frames, overriding the scenario's duration (short test recordings).
    pressure : bool
        Write the measured pressure column; False writes a recording without pressure (the
        ECG column and the true pressure in the ground truth stay).

    Returns
    -------
    Path
        The recording folder.

    Raises
    ------
    ValueError
        Unknown scenario, a non-positive ``frame_count`` or a negative ``seed``.
    core.errors.RecordingError
        A recording exists in ``out`` and ``overwrite`` is False.
    """
    cfg = resolve_scenario(scenario)
    n = cfg.frame_count if frame_count is None else int(frame_count)
    if n < 1:
        raise ValueError(f"frame_count must be positive, got {frame_count}")
    if int(seed) < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    world = build_world(cfg, int(seed), n)
    signals = world.signals if pressure else dataclasses.replace(
        world.signals, pressure_kpa=np.full(n, np.nan))
    meta = {"synthetic": {"scenario": cfg.name, "seed": int(seed), "pressure": bool(pressure),
                          "config": json.loads(json.dumps(dataclasses.asdict(cfg)))}}
    writer = RecordingWriter(out, fps=cfg.fps, cameras=world.cameras,
                             markers=MarkerSpec(diameter_mm=cfg.heart.marker_diameter_mm),
                             overwrite=overwrite, video_quality=cfg.render.video_quality,
                             extra_metadata=meta)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # parallel over cameras instead; OpenCV's own pool would compete
    try:
        scene = SceneRenderer(world)
        _render_all(scene, writer, n, progress)
    finally:
        cv2.setNumThreads(threads)
    folder = writer.close(signals, world.ground_truth)
    _make_npz_deterministic(folder / DEFAULT_GROUND_TRUTH)
    return folder


def _render_all(scene: SceneRenderer, writer: RecordingWriter, n: int,
                progress: Callable[[int, int], None] | None) -> None:
    n_cam = len(scene.cameras)
    # the cameras render in parallel, one frame ahead of the encoder (the results do not
    # depend on the scheduling: every frame's noise offsets are drawn beforehand)
    with ThreadPoolExecutor(max_workers=n_cam) as pool:
        pending = [pool.submit(scene.render_camera, 0, c) for c in range(n_cam)]
        for k in range(n):
            images = [f.result() for f in pending]
            if k + 1 < n:
                pending = [pool.submit(scene.render_camera, k + 1, c) for c in range(n_cam)]
            writer.write_frame(images)
            if progress is not None:
                progress(k + 1, n)


def _make_npz_deterministic(path: Path) -> None:
    """Rewrite an .npz with fixed member timestamps (same arrays, same order, deflated)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, arr in arrays.items():
            data = io.BytesIO()
            np.lib.format.write_array(data, np.asarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, data.getvalue())
    path.write_bytes(buf.getvalue())


__all__ = ["SCENARIOS", "SceneRenderer", "resolve_scenario", "write_scenario"]
