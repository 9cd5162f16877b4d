"""Synthetic calibration videos: a calibration board moved through the rig's working volume.

``heart-tracker synth OUT --scenario calibration --seed N`` writes one video (or image
folder) per camera of the **same rig as the** ``standard`` **scenario with the same seed**
(the rig is drawn from the same random stream), so a rig calibrated from these videos can
track that recording; beside them ``true_rig.json`` (the true cameras, in the synthetic
world's frame) and ``board.json`` (the board and its true pose in every frame).

Rendering is exact in geometry: every output pixel is split into 2x2 samples, each sample's
pixel position is undistorted once per camera (the rig's OpenCV distortion inverted to
1e-9 px, :func:`core.data.synth.rig.undistort_normalized`), and per frame the samples' rays
are carried onto the board plane by the plane's homography and read from the printed sheet
(``cv2.aruco.CharucoBoard.generateImage`` for a ChArUco board) by bilinear interpolation; the
samples are averaged (a box filter: the pixel's area), then the frame is blurred by a
Gaussian of a random width (defocus), lit by a random gain and offset, and given sensor
noise. So a board corner in a frame lies where ``cv2.projectPoints`` on the true calibration
puts it, up to the blur's symmetric spread and the noise.

The board's poses: its centre uniform in a box (``volume_mm``) around the rig's focus (the
point nearest to every optical axis), facing up toward the cameras, turned about the
vertical by a uniform angle and tilted about a random horizontal axis by up to
``max_tilt_deg`` (the tilt's square is uniform, so tilts near the limit are as common as a
real hand makes them). Views where the board leaves the image, or is seen too obliquely for
the detector, are part of the data as they are in a lab.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from core.data.board import BoardSpec
from core.data.calibration import CameraCalibration
from core.data.output import StagedOutput, write_json
from core.data.rig import rig_json
from core.data.synth.config import RigConfig
from core.data.synth.rig import make_rig, undistort_normalized
from core.data.synth.world import _STREAMS
from core.errors import ConfigError, OutputError

TRUE_RIG = "true_rig.json"
BOARD_JSON = "board.json"
_SUPERSAMPLE = 2
_TEXELS_PER_SQUARE = 256  # of the printed sheet (0.03 mm for 8 mm squares; a pixel ~0.12 mm)


@dataclass(frozen=True)
class CalibrationScenarioConfig:
    """A synthetic calibration session: the rig, the board and how the board moves."""

    name: str = "calibration"
    """Scenario name."""
    rig: RigConfig = field(default_factory=RigConfig)
    """The cameras (the default is the ``standard`` scenario's rig)."""
    board: BoardSpec = field(default_factory=BoardSpec)
    """The board (default: ChArUco 7x5 squares of 8 mm, 6 mm markers, DICT_5X5_100)."""
    frame_count: int = 120
    """Frames per camera."""
    fps: float = 30.0
    """Frame rate of the videos, frames/s."""
    volume_mm: tuple[float, float, float] = (50.0, 50.0, 12.0)
    """Extent of the box around the rig's focus in which the board's centre moves, mm
    (world x, y, z): a little more than the 30 x 30 x 10 mm working volume, so that the
    board's corners reach the images' corners (with 30 x 30 x 10 mm two image corners of
    each camera stayed empty, and ``calibrate`` warned so)."""
    max_tilt_deg: float = 35.0
    """Largest tilt of the board away from facing straight up, degrees."""
    blur_sigma_px: tuple[float, float] = (0.3, 1.0)
    """Range of the per-frame Gaussian blur (defocus), px."""
    noise_sigma: float = 2.0
    """Sensor noise, grey levels (0..255)."""
    frames: Literal["mp4", "png"] = "mp4"
    """One mp4 video per camera, or one folder of PNG images per camera."""

    def __post_init__(self) -> None:
        if not 1 <= self.frame_count <= 10_000:
            raise ConfigError("frame_count", f"must lie in 1..10000, got {self.frame_count}")
        if not 0.0 <= self.max_tilt_deg <= 70.0:
            raise ConfigError("max_tilt_deg", f"must lie in 0..70, got {self.max_tilt_deg}")
        if self.frames not in ("mp4", "png"):
            raise ConfigError("frames", f"must be mp4 or png, got {self.frames!r}")


CALIBRATION_SCENARIOS: dict[str, CalibrationScenarioConfig] = {
    "calibration": CalibrationScenarioConfig(),
}
"""Calibration sessions by name; ``calibration``: the ``standard`` rig, 120 frames of a
7x5 ChArUco board (8 mm squares), mp4."""


def rig_for_seed(cfg: RigConfig, seed: int) -> list[CameraCalibration]:
    """The rig that :func:`core.data.synth.world.build_world` draws for ``seed``."""
    streams = np.random.SeedSequence(seed).spawn(len(_STREAMS))
    return make_rig(cfg, np.random.default_rng(streams[_STREAMS.index("rig")]))


def _board_rng(seed: int) -> np.random.Generator:
    # a child past the world's streams: independent of all of them
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(len(_STREAMS) + 1)[-1])


def rig_focus(cameras: Sequence[CameraCalibration]) -> np.ndarray:
    """(3,) float64, mm, world: the point nearest (least squares) to every optical axis."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in cameras:
        d = cam.R[2]
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ cam.center_world
    return np.linalg.solve(A, b)


def board_poses(cfg: CalibrationScenarioConfig, focus: np.ndarray,
                rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The board's pose in each frame: ``X_world = R[k] @ X_board + t[k]``.

    Returns
    -------
    R_world_board : (n, 3, 3) float64
    t_world_board : (n, 3) float64, mm
    """
    w, h = cfg.board.size_mm
    centre_board = np.array([w / 2.0, h / 2.0, 0.0])
    facing_up = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # columns
    R = np.zeros((n, 3, 3))
    t = np.zeros((n, 3))
    half = np.asarray(cfg.volume_mm) / 2.0
    for k in range(n):
        yaw = rng.uniform(-np.pi, np.pi)
        tilt = np.deg2rad(cfg.max_tilt_deg) * np.sqrt(rng.uniform())
        az = rng.uniform(-np.pi, np.pi)
        Rz = cv2.Rodrigues(np.array([0.0, 0.0, yaw]))[0]
        Rt = cv2.Rodrigues(tilt * np.array([np.cos(az), np.sin(az), 0.0]))[0]
        R[k] = Rt @ Rz @ facing_up
        centre = focus + rng.uniform(-half, half)
        t[k] = centre - R[k] @ centre_board
    return R, t


class BoardRenderer:
    """Renders the board through one camera (the undistorted sample rays precomputed)."""

    def __init__(self, cam: CameraCalibration, board: BoardSpec) -> None:
        self.cam = cam
        self.px_per_mm = _TEXELS_PER_SQUARE / board.square_mm
        margin = _TEXELS_PER_SQUARE // 2  # half a square of white around the board
        self.margin_mm = margin / self.px_per_mm
        self.texture = board.texture(_TEXELS_PER_SQUARE, margin).astype(np.float32)
        s = _SUPERSAMPLE
        offs = (np.arange(s) + 0.5) / s - 0.5
        xs = (np.arange(cam.width)[:, None] + offs[None, :]).reshape(-1)
        ys = (np.arange(cam.height)[:, None] + offs[None, :]).reshape(-1)
        gx, gy = np.meshgrid(xs, ys)
        px = np.stack([gx.ravel(), gy.ravel()], axis=1)
        if cam.dist.size and np.any(cam.dist != 0):
            und = undistort_normalized(px, cam.K, cam.dist)
        else:
            und = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, None).reshape(-1, 2)
        self.rays = np.stack([und[:, 0], und[:, 1], np.ones(len(und))])  # (3, N)

    def render(self, R_world_board: np.ndarray, t_world_board: np.ndarray, *, gain: float,
               offset: float, blur_sigma_px: float, noise: np.ndarray) -> np.ndarray:
        """One (H, W, 3) uint8 BGR frame; ``noise`` (H, W) float32, grey levels."""
        cam = self.cam
        R_cb = cam.R @ R_world_board
        t_cb = cam.R @ t_world_board + cam.t
        H = np.column_stack([R_cb[:, 0], R_cb[:, 1], t_cb])  # board (x, y, 1) -> ray
        uvw = np.linalg.inv(H) @ self.rays
        valid = uvw[2] > 0  # rays that meet the board plane in front of the camera
        w = np.where(valid, uvw[2], 1.0)
        scale = self.px_per_mm
        mx = ((uvw[0] / w + self.margin_mm) * scale - 0.5).astype(np.float32)
        my = ((uvw[1] / w + self.margin_mm) * scale - 0.5).astype(np.float32)
        mx[~valid] = -1e6
        s = _SUPERSAMPLE
        shape = (cam.height * s, cam.width * s)
        background = 110.0
        samples = cv2.remap(self.texture, mx.reshape(shape), my.reshape(shape),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=background)
        img = cv2.resize(samples, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        if blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
        img = img * gain + offset + noise
        grey = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def write_calibration_scenario(out: Path | str, scenario: str | CalibrationScenarioConfig,
                               seed: int, *, overwrite: bool = False,
                               progress: Callable[[int, int], None] | None = None,
                               frame_count: int | None = None) -> Path:
    """Write the calibration videos of ``scenario`` with ``seed`` into folder ``out``.

    Parameters
    ----------
    out : Path or str
        Output folder; gets ``cam0.mp4`` ... (or ``cam0/`` ... with PNG frames),
        ``true_rig.json`` and ``board.json``.
    scenario : str or CalibrationScenarioConfig
        A name in :data:`CALIBRATION_SCENARIOS` or a configuration.
    seed : int
        0 <= seed < 2**64; the rig is the ``standard`` scenario's rig of the same seed.
    overwrite : bool
        Replace the files of an earlier run in ``out``.
    progress : callable (done, total), optional
    frame_count : int, optional
        Overrides the scenario's frame count.

    Raises
    ------
    core.errors.ConfigError
        A bad seed or frame count.
    core.errors.OutputError
        ``out`` holds an earlier run (without ``overwrite``) or cannot be written.
    """
    cfg = CALIBRATION_SCENARIOS[scenario] if isinstance(scenario, str) else scenario
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not \
            0 <= int(seed) < 2**64:
        raise ConfigError("seed", f"must be an integer in 0..2**64-1, got {seed!r}")
    if frame_count is not None:
        cfg = dataclasses.replace(cfg, frame_count=int(frame_count))
    n = cfg.frame_count
    cams = rig_for_seed(cfg.rig, int(seed))
    suffix = ".mp4" if cfg.frames == "mp4" else ""
    cams = [dataclasses.replace(c, frames=f"{c.name}{suffix}") for c in cams]
    owned = [c.frames for c in cams] + [TRUE_RIG, BOARD_JSON]
    out = Path(out)
    need = n * len(cams) * cfg.rig.width * cfg.rig.height // (20 if suffix else 2)
    staged = StagedOutput(out, option="output folder", owned=owned, overwrite=overwrite,
                          need_bytes=need, files_only=False)
    staged.check()
    rng = _board_rng(int(seed))
    R_wb, t_wb = board_poses(cfg, rig_focus(cams), rng, n)
    gains = rng.uniform(0.75, 0.95, n)
    offsets = rng.uniform(5.0, 25.0, n)
    blurs = rng.uniform(*cfg.blur_sigma_px, (n, len(cams)))
    with staged:
        renderers = [BoardRenderer(c, cfg.board) for c in cams]
        sinks: list[Any] = []
        for c in cams:
            target = staged.path(c.frames)
            if suffix:
                w = cv2.VideoWriter(str(target), cv2.VideoWriter_fourcc(*"mp4v"), cfg.fps,
                                    (c.width, c.height))
                if not w.isOpened():
                    raise OutputError(out / c.frames, "OpenCV cannot open a video writer")
                sinks.append(w)
            else:
                target.mkdir()
                sinks.append(target)
        try:
            for k in range(n):
                for i, (r, sink) in enumerate(zip(renderers, sinks, strict=True)):
                    noise = rng.standard_normal((r.cam.height, r.cam.width)).astype(
                        np.float32) * np.float32(cfg.noise_sigma)
                    img = r.render(R_wb[k], t_wb[k], gain=float(gains[k]),
                                   offset=float(offsets[k]), blur_sigma_px=float(blurs[k, i]),
                                   noise=noise)
                    if isinstance(sink, Path):
                        cv2.imwrite(str(sink / f"{k:06d}.png"), img)
                    else:
                        sink.write(img)
                if progress is not None:
                    progress(k + 1, n)
        finally:
            for sink in sinks:
                if not isinstance(sink, Path):
                    sink.release()
        truth = {"method": "synthetic ground truth", "scenario": cfg.name, "seed": int(seed)}
        write_json(staged.path(TRUE_RIG), rig_json(
            cams, calibration=truth, world_frame="the synthetic world's frame (the standard "
                                                 "scenario's of the same seed), mm"))
        write_json(staged.path(BOARD_JSON), {
            "board": cfg.board.to_json(), "frame_count": n, "fps": cfg.fps,
            "videos": [c.frames for c in cams],
            "R_world_board": R_wb, "t_world_board_mm": t_wb,
            "config": json.loads(json.dumps(dataclasses.asdict(cfg)))})
        staged.commit()
    return out


__all__ = ["BOARD_JSON", "CALIBRATION_SCENARIOS", "TRUE_RIG", "BoardRenderer",
           "CalibrationScenarioConfig", "board_poses", "rig_focus",
           "rig_for_seed", "write_calibration_scenario"]
