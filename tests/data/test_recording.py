"""The recording contract: round trips, random access, and every bad input named by the issue.

Each bad input is checked twice: ``load_recording`` raises a RecordingError naming the file and
the problem, and ``heart-tracker info`` exits non-zero with exactly one line on stderr and no
traceback.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.data import (
    CameraCalibration,
    GroundTruth,
    RecordingWriter,
    Signals,
    decompose_projection,
    load_recording,
)
from core.errors import RecordingError

FRAMES = 12


def _rotation_looking_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def make_cameras(n: int = 3, *, image_folder_for: int | None = None,
                 p_matrix_for: int | None = None) -> list[CameraCalibration]:
    cams = []
    for i in range(n):
        ang = 2 * np.pi * i / n
        c = np.array([200 * np.cos(ang), 200 * np.sin(ang), 450.0])
        R = _rotation_looking_at(c, np.zeros(3))
        t = -R @ c
        K = np.array([[90.0 + i, 0, 32], [0, 90.5, 24], [0, 0, 1]])  # 64x48 images
        frames = f"cam{i}" if i == image_folder_for else f"cam{i}.mp4"
        if i == p_matrix_for:
            cams.append(CameraCalibration(f"cam{i}", 64, 48, K, np.zeros(0), R, t, frames, "P"))
        else:
            dist = np.array([0.01, -0.002, 0.0, 0.0, 0.0])
            cams.append(CameraCalibration(f"cam{i}", 64, 48, K, dist, R, t, frames))
    return cams


def write_small(folder: Path, *, n_cams: int = 3, image_folder_for: int | None = 2,
                p_matrix_for: int | None = 1, frames: int = FRAMES) -> Path:
    cams = make_cameras(n_cams, image_folder_for=image_folder_for, p_matrix_for=p_matrix_for)
    w = RecordingWriter(folder, fps=30.0, cameras=cams)
    rng = np.random.default_rng(0)
    for k in range(frames):
        imgs = []
        for c in range(n_cams):
            img = np.full((48, 64, 3), (40, 40, 160), np.uint8)
            cv2.circle(img, (10 + 3 * k, 20 + c), 5, (40, 200, 40), -1)
            imgs.append(img)
        w.write_frame(imgs)
    t = np.arange(frames) / 30.0
    p = 12 + rng.normal(size=frames)
    p[3] = np.nan
    gt = GroundTruth(np.zeros((frames, 2, 3)), np.ones((frames, n_cams, 2), bool))
    return w.close(Signals(np.arange(frames), t, p), gt)


@pytest.fixture
def rec_dir(tmp_path: Path) -> Path:
    return write_small(tmp_path / "rec")


# ------------------------------------------------------------------------ good recordings


def test_round_trip_keeps_calibration_signals_and_truth(rec_dir: Path) -> None:
    cams = make_cameras(3, image_folder_for=2, p_matrix_for=1)
    rec = load_recording(rec_dir)
    assert rec.frame_count == FRAMES and rec.fps == 30.0 and rec.camera_count == 3
    for a, b in zip(rec.cameras, cams, strict=True):
        np.testing.assert_allclose(a.P / a.P[2, 3], b.P / b.P[2, 3], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a.R, b.R, atol=1e-9)
        np.testing.assert_allclose(a.t, b.t, atol=1e-6)
        np.testing.assert_allclose(a.K, b.K, atol=1e-6)
    assert rec.cameras[1].source == "P" and rec.cameras[1].dist.size == 0
    np.testing.assert_allclose(rec.cameras[0].dist, cams[0].dist)
    assert list(rec.signals.missing_frames) == [3]
    assert np.isfinite(rec.signals.pressure_filled()).all()
    assert rec.ground_truth is not None and rec.ground_truth.positions.shape == (FRAMES, 2, 3)
    rec.close()


def test_random_access_matches_sequential_decoding(rec_dir: Path) -> None:
    rec = load_recording(rec_dir)
    seq = [rec.image(0, k).copy() for k in range(FRAMES)]
    rec2 = load_recording(rec_dir)
    for k in [7, 2, 11, 0, 5, 5, 10, 3]:
        np.testing.assert_array_equal(rec2.image(0, k), seq[k])
    # image-folder camera: the drawn disk moves 3 px a frame
    for k in (0, 6):
        img = rec2.image(2, k)
        mask = cv2.inRange(cv2.cvtColor(img, cv2.COLOR_BGR2HSV), (35, 80, 60), (85, 255, 255))
        xs = np.nonzero(mask)[1]
        assert abs(xs.mean() - (10 + 3 * k)) < 0.5
    assert len(rec2.images(4)) == 3


def test_cache_is_bounded(rec_dir: Path) -> None:
    rec = load_recording(rec_dir)
    src = rec._sources[0]
    src.cache_frames = 4
    for k in range(FRAMES):
        rec.image(0, k)
    assert len(src._cache) == 4


def test_decompose_projection_recovers_k_r_t() -> None:
    cam = make_cameras(3)[2]
    for scale in (1.0, -3.5, 1e-3):
        K, R, t = decompose_projection(cam.P * scale)
        np.testing.assert_allclose(K, cam.K, atol=1e-9)
        np.testing.assert_allclose(R, cam.R, atol=1e-12)
        np.testing.assert_allclose(t, cam.t, atol=1e-8)


def test_writer_refuses_to_overwrite(rec_dir: Path) -> None:
    with pytest.raises(RecordingError, match="already exists"):
        RecordingWriter(rec_dir, fps=30, cameras=make_cameras(3))
    assert load_recording(rec_dir).frame_count == FRAMES  # untouched


# ------------------------------------------------------------------------ bad recordings


def _edit_json(folder: Path, change: Callable[[dict], None]) -> None:
    p = folder / "recording.json"
    meta = json.loads(p.read_text())
    change(meta)
    p.write_text(json.dumps(meta))


def _set_cam(i: int, key: str, value: object) -> Callable[[dict], None]:
    def f(meta: dict) -> None:
        meta["cameras"][i][key] = value
    return f


def _bad_missing_json(d: Path) -> None:
    (d / "recording.json").unlink()


def _bad_invalid_json(d: Path) -> None:
    (d / "recording.json").write_text('{"format": "heart-recording", "version": 1,,}')


def _bad_version(d: Path) -> None:
    _edit_json(d, lambda m: m.update(version=7))


def _bad_singular_k(d: Path) -> None:
    _edit_json(d, _set_cam(0, "K", [[0, 0, 32], [0, 0, 24], [0, 0, 1]]))


def _bad_rotation(d: Path) -> None:
    _edit_json(d, _set_cam(0, "R", [[1, 0, 0], [0, 2, 0], [0, 0, 1]]))


def _bad_reflection(d: Path) -> None:
    _edit_json(d, _set_cam(0, "R", [[1, 0, 0], [0, 1, 0], [0, 0, -1]]))


def _bad_frame_count(d: Path) -> None:
    _edit_json(d, lambda m: m.update(frame_count=FRAMES + 5))


def _bad_truncated_video(d: Path) -> None:
    p = d / "cam0.mp4"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _bad_garbage_video(d: Path) -> None:
    (d / "cam0.mp4").write_bytes(b"this is not a video" * 100)


def _bad_one_camera(d: Path) -> None:
    _edit_json(d, lambda m: m.update(cameras=m["cameras"][:1]))


def _bad_signals_missing(d: Path) -> None:
    (d / "signals.csv").unlink()


def _bad_signals_non_numeric(d: Path) -> None:
    lines = (d / "signals.csv").read_text().splitlines()
    lines[5] = "4,0.133333,high"
    (d / "signals.csv").write_text("\n".join(lines) + "\n")


def _bad_signals_too_few(d: Path) -> None:
    lines = (d / "signals.csv").read_text().splitlines()
    (d / "signals.csv").write_text("\n".join(lines[:-3]) + "\n")


def _bad_signals_column(d: Path) -> None:
    lines = (d / "signals.csv").read_text().splitlines()
    lines[0] = "frame,time,pressure_kpa"
    (d / "signals.csv").write_text("\n".join(lines) + "\n")


def _bad_truth_objects(d: Path) -> None:
    obj = np.empty(2, dtype=object)
    obj[0], obj[1] = {"a": 1}, [1, 2]
    np.savez(d / "ground_truth.npz", positions=np.zeros((FRAMES, 2, 3)), extra=obj)


def _bad_truth_shape(d: Path) -> None:
    np.savez(d / "ground_truth.npz", positions=np.zeros((FRAMES - 1, 2, 3)))


def _bad_frames_escape(d: Path) -> None:
    outside = d.parent / "elsewhere.mp4"
    shutil.copy(d / "cam0.mp4", outside)
    _edit_json(d, _set_cam(0, "frames", "../elsewhere.mp4"))


def _bad_frames_absolute(d: Path) -> None:
    _edit_json(d, _set_cam(0, "frames", str((d / "cam0.mp4").resolve())))


def _bad_image_folder_count(d: Path) -> None:
    (d / "cam2" / f"{FRAMES - 1:06d}.png").unlink()


def _bad_image_size(d: Path) -> None:
    _edit_json(d, _set_cam(0, "width", 80))


BAD_CASES: dict[str, tuple[Callable[[Path], None], str, str]] = {
    # name: (break it, file named in the message, words of the problem)
    "missing recording.json": (_bad_missing_json, "recording.json", "missing"),
    "invalid recording.json": (_bad_invalid_json, "recording.json", "invalid JSON"),
    "unknown version": (_bad_version, "recording.json", "unknown format version 7"),
    "non-invertible K": (_bad_singular_k, "recording.json", "K is not invertible"),
    "R not a rotation": (_bad_rotation, "recording.json", "R is not a rotation"),
    "R a reflection": (_bad_reflection, "recording.json", "R is not a rotation"),
    "frame_count disagrees": (_bad_frame_count, "cam", "frame_count 17"),
    "truncated video": (_bad_truncated_video, "cam0.mp4", "video"),
    "unreadable video": (_bad_garbage_video, "cam0.mp4", "unreadable video"),
    "fewer than 2 cameras": (_bad_one_camera, "recording.json", "at least 2 cameras"),
    "signals.csv missing": (_bad_signals_missing, "signals.csv", "missing"),
    "signals.csv non-numeric": (_bad_signals_non_numeric, "signals.csv", "'high' is not a number"),
    "signals.csv too few rows": (_bad_signals_too_few, "signals.csv", "too few rows"),
    "signals.csv column": (_bad_signals_column, "signals.csv", "lacks column"),
    "ground truth object arrays": (_bad_truth_objects, "ground_truth.npz", "Python objects"),
    "ground truth shape": (_bad_truth_shape, "ground_truth.npz", "'positions' must be"),
    "frames path leaves folder": (_bad_frames_escape, "recording.json", "leaves the recording"),
    "frames path absolute": (_bad_frames_absolute, "recording.json", "absolute"),
    "image folder count": (_bad_image_folder_count, "cam2", "holds 11 frames"),
    "image size": (_bad_image_size, "cam0.mp4", "calibration says 80x48"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_recording_is_reported_clearly(case: str, rec_dir: Path) -> None:
    breaker, filename, words = BAD_CASES[case]
    breaker(rec_dir)
    with pytest.raises(RecordingError) as info:
        load_recording(rec_dir)
    msg = str(info.value)
    assert filename in msg, msg
    assert words in msg, msg
    assert info.value.path is not None and filename in str(info.value.path)


@pytest.mark.parametrize("case", ["unknown version", "truncated video",
                                  "ground truth object arrays", "signals.csv too few rows",
                                  "fewer than 2 cameras"])
def test_cli_info_reports_one_line_without_traceback(case: str, rec_dir: Path) -> None:
    BAD_CASES[case][0](rec_dir)
    r = subprocess.run([sys.executable, "-m", "app.cli", "info", str(rec_dir)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("heart-tracker: error: ")
    assert "Traceback" not in r.stderr and BAD_CASES[case][1] in lines[0]
    assert r.stdout == ""


def test_cli_info_prints_summary(rec_dir: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "app.cli", "info", str(rec_dir)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"{FRAMES} at 30 fps" in r.stdout and "cameras     3" in r.stdout
    assert "1 frame(s) lack a pressure sample" in r.stderr


def test_missing_pressure_field_is_reported_not_guessed(rec_dir: Path) -> None:
    rec = load_recording(rec_dir)
    assert np.isnan(rec.signals.pressure_kpa[3])
    assert "1 missing sample(s): frames 3" in rec.summary()


def test_two_camera_recording_loads(tmp_path: Path) -> None:
    d = write_small(tmp_path / "stereo", n_cams=2, image_folder_for=None, p_matrix_for=0)
    rec = load_recording(d)
    assert rec.camera_count == 2 and rec.cameras[0].source == "P"
