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
import os
import zipfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from core.data.output import StagedOutput, entries_named_by
from core.data.recording import (
    DEFAULT_GROUND_TRUTH,
    DEFAULT_SIGNALS,
    RECORDING_JSON,
    MarkerSpec,
    RecordingWriter,
)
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
from core.errors import ConfigError, OutputError, RecordingError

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
    "irregular": ScenarioConfig(
        name="irregular", pressure=PressureConfig(rate_variability=0.15),
        heart=HeartConfig(respiration_mm=(1.5, 3.0, 2.0))),
}
"""The bundled scenarios by name.

- ``standard``: 3 cameras, 30 fps, 12 s, 26 markers, 72 bpm, no respiration.
- ``breathing``: standard plus a 0.25 Hz respiratory translation (1.5, 3, 2 mm peak to peak).
- ``hard``: strong highlights, an instrument sweeping over the field from 6.5 s to 10.5 s,
  two markers attached at 5.0 s and 5.8 s (28 in all), sensor noise 4.5 grey levels.
- ``stereo``: 2 cameras, calibration written as 3x4 P matrices (no distortion).
- ``fast``: 90 fps and 110 bpm.
- ``irregular``: beats as irregular as a living heart's (the RR interval's beat-to-beat
  standard deviation 15 % of its mean, against 3.5 % elsewhere) and ``breathing``'s
  respiration: the nearest thing here to in-vivo motion (``benchmarks/real_tracks.py
  --synthetic irregular``).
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


MAX_RENDERED_BYTES = 64 * 2**30
"""Largest synthetic recording, in rendered image bytes (frames x cameras x width x height x
3 colours): 64 GiB, about 24,000 frames (13 minutes at 30 fps) of three 640 x 480 cameras."""
MAX_TRUTH_BYTES = 4 * 2**30
"""Largest estimate of the ground-truth arrays held in memory while a recording is written."""
VIDEO_COMPRESSION = 20
"""Assumed ratio of rendered to encoded bytes when checking the free disk space. The mp4v
encoder compressed the noisiest bundled scenario (``hard``, 90 frames) 59-fold and
``breathing`` 116-fold; 20 leaves a margin."""


def estimate_bytes(cfg: ScenarioConfig, frame_count: int) -> dict[str, int]:
    """What writing ``frame_count`` frames of ``cfg`` will take, estimated before any work.

    Returns
    -------
    dict
        ``rendered``: image bytes the renderer produces (frames x cameras x width x height x
        3); ``memory``: the ground-truth arrays (per frame, per camera and marker a few
        hundred bytes, conservatively: measured with tracemalloc, ``hard`` needs about 12 kB
        per frame for 3 cameras and 28 markers, this says 19 kB); ``disk``: the recording's
        size on disk (``rendered / VIDEO_COMPRESSION``).
    """
    n = int(frame_count)
    cams, markers = cfg.rig.camera_count, cfg.heart.marker_count
    rendered = n * cams * cfg.rig.width * cfg.rig.height * 3
    memory = n * (200 * cams * markers + 64 * markers + 64)
    return {"rendered": rendered, "memory": memory, "disk": rendered // VIDEO_COMPRESSION}


def _check_run(cfg: ScenarioConfig, seed: object, frame_count: object) -> tuple[int, int]:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ConfigError("seed", f"must be an integer, got {seed!r}")
    if not 0 <= int(seed) < 2**64:
        raise ConfigError("seed", f"must be a non-negative integer below 2**64, got {seed}")
    if frame_count is None:
        n = cfg.frame_count
    elif isinstance(frame_count, bool) or not isinstance(frame_count, int | np.integer):
        raise ConfigError("frame_count", f"must be a positive integer, got {frame_count!r}")
    else:
        n = int(frame_count)
    if n < 1:
        raise ConfigError("frame_count", f"must be positive, got {frame_count}")
    need = estimate_bytes(cfg, n)
    most = min(MAX_RENDERED_BYTES * n // max(need["rendered"], 1),
               MAX_TRUTH_BYTES * n // max(need["memory"], 1))
    if n > most:
        raise ConfigError("frame_count", f"must be at most {most} for scenario {cfg.name!r}: "
                          f"{n} frames would render {need['rendered'] / 2**30:.1f} GiB of "
                          f"images and hold {need['memory'] / 2**30:.1f} GiB of ground truth; "
                          "write a shorter recording")
    return int(seed), n


def _old_entries(folder: Path) -> list[str]:
    """The top-level entries that the recording in ``folder`` names (to replace them)."""
    try:
        meta = json.loads((folder / RECORDING_JSON).read_text(encoding="utf-8"))
        names = [c["frames"] for c in meta["cameras"]]
        names += [meta[k] for k in ("signals", "ground_truth") if k in meta]
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return [RECORDING_JSON]
    names = [n for n in names if isinstance(n, str)]
    return [RECORDING_JSON, *(e for e in entries_named_by(names) if e != RECORDING_JSON)]


def write_scenario(out: Path | str, scenario: str | ScenarioConfig, seed: int, *,
                   overwrite: bool = False,
                   progress: Callable[[int, int], None] | None = None,
                   frame_count: int | None = None, pressure: bool = True) -> Path:
    """Write the synthetic recording of ``scenario`` with ``seed`` into folder ``out``.

    Everything is checked before the world is built (the seed, the frame count against
    :data:`MAX_RENDERED_BYTES` and :data:`MAX_TRUTH_BYTES`, the output folder, the free disk
    space); the recording is written into a staging folder beside ``out`` and moved into
    place at the end (:class:`core.data.output.StagedOutput`), so a failed run leaves
    nothing behind and an existing recording stays whole until the new one replaces it.
    With ``overwrite``, the files the old recording named are replaced or removed; other
    files in ``out`` stay.

    Parameters
    ----------
    out : Path or str
        Recording folder to create.
    scenario : str or ScenarioConfig
        A name in :data:`SCENARIOS` or a configuration.
    seed : int
        Seed of every random part, 0 <= seed < 2**64; the same seed gives the same bytes.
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
        Unknown scenario.
    core.errors.ConfigError
        A bad ``seed`` or ``frame_count`` (too many frames included; a ``ValueError`` too).
    core.errors.RecordingError
        A recording exists in ``out`` and ``overwrite`` is False.
    core.errors.OutputError
        ``out`` cannot be written (a file in the way, no permission, too little space).
    """
    cfg = resolve_scenario(scenario)
    seed, n = _check_run(cfg, seed, frame_count)
    out = Path(out)
    if (out / RECORDING_JSON).exists() and not overwrite:
        raise RecordingError(out / RECORDING_JSON, "a recording already exists here; choose "
                                                   "another folder or pass --overwrite")
    owned = _old_entries(out) if (out / RECORDING_JSON).is_file() else [RECORDING_JSON]
    staged = StagedOutput(out, option="output folder", owned=owned, overwrite=overwrite,
                          need_bytes=estimate_bytes(cfg, n)["disk"], files_only=False)
    staged.check()
    with staged:
        world = build_world(cfg, seed, n)
        new = entries_named_by([c.frames for c in world.cameras]
                               + [DEFAULT_SIGNALS, DEFAULT_GROUND_TRUTH])
        for name in new:
            if os.path.lexists(out / name) and name not in owned:
                raise OutputError(out / name, "is in the way of the new recording and is not "
                                              "part of an earlier one; move it away or choose "
                                              "another folder")
        signals = world.signals if pressure else dataclasses.replace(
            world.signals, pressure_kpa=np.full(n, np.nan))
        meta = {"synthetic": {"scenario": cfg.name, "seed": seed, "pressure": bool(pressure),
                              "config": json.loads(json.dumps(dataclasses.asdict(cfg)))}}
        writer = RecordingWriter(staged.path(), fps=cfg.fps, cameras=world.cameras,
                                 markers=MarkerSpec(diameter_mm=cfg.heart.marker_diameter_mm),
                                 video_quality=cfg.render.video_quality, extra_metadata=meta)
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)  # parallel over cameras instead; OpenCV's own pool would compete
        try:
            scene = SceneRenderer(world)
            _render_all(scene, writer, n, progress)
        finally:
            cv2.setNumThreads(threads)
        folder = writer.close(signals, world.ground_truth)
        _make_npz_deterministic(folder / DEFAULT_GROUND_TRUTH)
        staged.commit()
    return out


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


__all__ = ["MAX_RENDERED_BYTES", "MAX_TRUTH_BYTES", "SCENARIOS", "SceneRenderer", "estimate_bytes",
           "resolve_scenario", "write_scenario"]
