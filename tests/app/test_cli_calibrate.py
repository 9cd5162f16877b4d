"""``heart-tracker calibrate`` end to end on a small rendered set, and its refusals: one
line naming the file and the problem, exit status 2, nothing written."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main
from core.data.rig import load_rig
from tests.data.calibration_kit import board_args, shared_small, write_small


@pytest.fixture(scope="module")
def small_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return shared_small(tmp_path_factory)


def _videos(folder: Path) -> list[str]:
    return [str(folder / f"cam{i}") for i in range(3)]


def test_calibrate_writes_rig_json_and_plot(small_set: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out, plot = tmp_path / "rig.json", tmp_path / "res.png"
    rc = main(["calibrate", *_videos(small_set), *board_args(), "--out", str(out),
               "--plot", str(plot), "--names", "left,top,right"])
    text = capsys.readouterr().out
    assert rc == 0
    rig = load_rig(out)
    assert rig.names == ("left", "top", "right")
    assert np.allclose(rig.cameras[0].R, np.eye(3)) and np.allclose(rig.cameras[0].t, 0)
    assert "left" in (rig.world_frame or "")
    report = rig.calibration
    assert report is not None and len(report["cameras"]) == 3
    for cam in report["cameras"]:
        assert 0 < cam["reprojection_rms_px"] < 0.5 and cam["frames_used"] >= 15
    assert report["triangulation"]["rms_mm"] < 0.1
    assert "reprojection RMS" in text and "triangulated board corners" in text
    img = cv2.imread(str(plot))
    assert img is not None and img.shape[0] > 3 * 300
    # a second run refuses to overwrite the rig
    assert main(["calibrate", *_videos(small_set), *board_args(), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def _fails(args: list[str], capsys: pytest.CaptureFixture[str], out: Path) -> str:
    rc = main(["calibrate", *args, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert not out.exists() and not any(out.parent.glob(".heart-tracker-partial-*"))
    errors = [e for e in err if e.startswith("heart-tracker: error:")]
    assert len(errors) == 1
    return errors[0]


def test_unknown_dictionary(small_set: Path, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    args = [*_videos(small_set), *board_args()]
    args[args.index("--dictionary") + 1] = "DICT_4X4_7"
    line = _fails(args, capsys, tmp_path / "rig.json")
    assert "--dictionary 'DICT_4X4_7' is not an ArUco dictionary" in line


def test_videos_of_different_lengths(small_set: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    shutil.copytree(small_set / "cam1", tmp_path / "cam1")
    (tmp_path / "cam1" / "000019.png").unlink()
    videos = _videos(small_set)
    videos[1] = str(tmp_path / "cam1")
    line = _fails([*videos, *board_args()], capsys, tmp_path / "rig.json")
    assert "cam1: has 19 frames but" in line and "same instants" in line


def test_image_sizes_that_differ(small_set: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    shutil.copytree(small_set / "cam2", tmp_path / "cam2")
    cv2.imwrite(str(tmp_path / "cam2" / "000005.png"), np.zeros((240, 300, 3), np.uint8))
    videos = _videos(small_set)
    videos[2] = str(tmp_path / "cam2")
    line = _fails([*videos, *board_args()], capsys, tmp_path / "rig.json")
    assert "000005.png: frame 5 is 300x240" in line


def test_board_never_detected(small_set: Path, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(20):
        cv2.imwrite(str(blank / f"{k:06d}.png"), np.full((240, 320, 3), 128, np.uint8))
    videos = _videos(small_set)
    videos[0] = str(blank)
    line = _fails([*videos, *board_args()], capsys, tmp_path / "rig.json")
    assert f"{blank}: the board was never detected" in line


def test_too_few_usable_frames(small_set: Path, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    videos = []
    for i in range(3):
        d = tmp_path / f"cam{i}"
        d.mkdir()
        for k in range(5):
            shutil.copy(small_set / f"cam{i}" / f"{k:06d}.png", d)
        videos.append(str(d))
    line = _fails([*videos, *board_args()], capsys, tmp_path / "rig.json")
    assert "cam0: the board was found in only" in line and "at least 8" in line


@pytest.mark.slow
def test_board_poses_all_parallel(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    flat = write_small(tmp_path / "flat", frames=12, max_tilt_deg=0.0,
                       volume_mm=(30.0, 30.0, 0.0))
    line = _fails([*_videos(flat), *board_args(), "--min-frames", "4"], capsys,
                  tmp_path / "rig.json")
    assert "nearly parallel" in line and str(flat / "cam") in line


def test_wrong_board_size_is_a_usage_error(small_set: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    line = _fails([*_videos(small_set), *board_args(), "--squares", "7,5"], capsys,
                  tmp_path / "rig.json")
    assert "--squares must be written as COLSxROWS" in line


@pytest.mark.slow
def test_synth_calibration_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "calib"
    assert main(["synth", str(out), "--scenario", "calibration", "--frames", "2"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["board.json", "cam0.mp4", "cam1.mp4",
                                                     "cam2.mp4", "true_rig.json"]
    cap = cv2.VideoCapture(str(out / "cam0.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 2
    cap.release()
