"""Fixtures of the app's tests: a small synthetic recording (green disks on red, 3 cameras).

The test modules are imported in importlib mode and cannot import each other, so the
helpers live here and reach the tests as fixtures.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.data import CameraCalibration, GroundTruth, MarkerSpec, RecordingWriter, Signals


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """``(R_cam_world, t)`` of an OpenCV camera at ``center`` looking at ``target``."""
    z = target - center
    z = z / np.linalg.norm(z)
    y = -(up - (up @ z) * z)
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.vstack([x, y, z])
    return R, -R @ center


def make_rig(width: int = 320, height: int = 240, distance_mm: float = 500.0
             ) -> list[CameraCalibration]:
    """Three cameras about ``distance_mm`` above the origin, looking at it (+Z is up)."""
    cams = []
    for i, az in enumerate((0.0, 120.0, 240.0)):
        a = np.radians(az)
        center = np.array([0.25 * distance_mm * np.cos(a), 0.25 * distance_mm * np.sin(a),
                           distance_mm])
        R, t = look_at(center, np.zeros(3), np.array([0.0, 1.0, 0.0]))
        f = 1.6 * width
        K = np.array([[f, 0, width / 2 - 0.5 + 3 * i], [0, f * 1.01, height / 2 - 0.5], [0, 0, 1]])
        dist = np.array([-0.08, 0.02, 0.0, 0.0]) if i == 1 else np.zeros(0)
        cams.append(CameraCalibration(f"cam{i}", width, height, K, dist, R, t,
                                      frames=f"cam{i}.mp4"))
    return cams


def marker_positions(frames: int, fps: float) -> np.ndarray:
    """(T, 9, 3) float64, mm: a 3x3 grid of markers, 25 mm apart, bulging along +Z."""
    g = np.array([(x, y, 0.0) for y in (-25.0, 0.0, 25.0) for x in (-25.0, 0.0, 25.0)])
    t = np.arange(frames) / fps
    bulge = 4.0 * np.sin(2 * np.pi * 1.2 * t)[:, None] * np.exp(-(g[:, 0] ** 2 + g[:, 1] ** 2)
                                                                 / 1500.0)[None, :]
    pos = np.repeat(g[None], frames, axis=0)
    pos[:, :, 2] += bulge
    return pos


def write_recording(folder: Path, frames: int = 20, fps: float = 30.0,
                    width: int = 320, height: int = 240) -> Path:
    """Write the synthetic recording into ``folder``; returns the folder."""
    from app.viewer.overlay import project_points

    cams = make_rig(width, height)
    pos = marker_positions(frames, fps)
    spec = MarkerSpec(diameter_mm=5.0)
    w = RecordingWriter(folder, fps=fps, cameras=cams, markers=spec)
    rng = np.random.default_rng(7)
    for k in range(frames):
        imgs = []
        for cam in cams:
            img = np.empty((height, width, 3), np.uint8)
            img[:] = (40, 40, 170)  # reddish (BGR)
            img = cv2.add(img, rng.integers(0, 12, img.shape, dtype=np.uint8))
            px = project_points(cam, pos[k])
            r = 0.5 * spec.diameter_mm * cam.K[0, 0] / 500.0
            for u, v in px:
                cv2.circle(img, (round(u * 16), round(v * 16)), round(r * 16), (60, 200, 60),
                           -1, cv2.LINE_AA, 4)
            cv2.putText(img, f"{cam.name} #{k}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (255, 255, 255), 1, cv2.LINE_AA)
            imgs.append(img)
        w.write_frame(imgs)
    t = np.arange(frames) / fps
    p = 8.0 + 4.0 * np.sin(2 * np.pi * 1.2 * t)
    p[3] = np.nan
    signals = Signals(np.arange(frames, dtype=np.int64), t, p)
    return w.close(signals, GroundTruth(pos))


@pytest.fixture(scope="session")
def small_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 20-frame, three-camera 320x240 recording with ground truth."""
    return write_recording(tmp_path_factory.mktemp("rec") / "small", frames=20)


@pytest.fixture
def rig() -> list[CameraCalibration]:
    """The synthetic rig: three 320x240 cameras ~500 mm above the origin (+Z up)."""
    return make_rig()


@pytest.fixture
def look_at_fn() -> Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """:func:`look_at`, for tests that build their own cameras."""
    return look_at


@pytest.fixture
def recording_factory(tmp_path: Path) -> Callable[..., Path]:
    """Write a synthetic recording: ``factory(name, frames=..., width=..., height=...)``."""
    def make(name: str = "rec", **kwargs: int) -> Path:
        return write_recording(tmp_path / name, **kwargs)
    return make


@pytest.fixture(scope="session")
def standard_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 100-frame recording of the synthetic world's "standard" scenario (seed 0)."""
    from core.data.synth import write_scenario

    return write_scenario(tmp_path_factory.mktemp("std") / "standard100", "standard", 0,
                          frame_count=100)
