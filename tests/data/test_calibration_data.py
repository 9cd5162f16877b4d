"""The calibration board, the synthetic calibration videos and the frames of a rig's
calibration videos (in step, one size per camera)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.data.board import BoardSpec, parse_squares
from core.data.calibration_frames import CalibrationFrames
from core.data.rig import load_rig
from core.data.synth.calibration import rig_for_seed
from core.data.synth.config import RigConfig, ScenarioConfig
from core.data.synth.world import build_world
from core.errors import ConfigError, RecordingError
from tests.data.calibration_kit import SEED, SMALL_BOARD, SMALL_RIG, write_small


def test_board_corners_are_numbered_row_by_row_from_the_top_left() -> None:
    b = BoardSpec(squares_x=7, squares_y=5, square_mm=8.0)
    c = b.corners_board
    assert c.shape == (24, 3)
    assert np.allclose(c[0], [8, 8, 0]) and np.allclose(c[5], [48, 8, 0])
    assert np.allclose(c[6], [8, 16, 0]) and np.allclose(c[23], [48, 32, 0])
    # the same numbering as OpenCV's ChArUco board
    assert np.allclose(b.opencv_board().getChessboardCorners(), c)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"dictionary": "DICT_9X9_1"}, "--dictionary 'DICT_9X9_1' is not an ArUco dictionary"),
    ({"marker_mm": 9.0}, "--marker-mm must be positive and smaller than the square"),
    ({"squares_x": 2}, "--squares needs 3..64"),
    ({"square_mm": 0.0}, "--square-mm must lie in"),
    ({"squares_x": 15, "squares_y": 15, "dictionary": "DICT_4X4_50"}, "holds 50 markers"),
])
def test_bad_boards_are_refused_by_option(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        BoardSpec(**kwargs)


def test_squares_are_written_cols_x_rows() -> None:
    assert parse_squares("7x5") == (7, 5)
    with pytest.raises(ConfigError, match="COLSxROWS"):
        parse_squares("7,5")


def test_the_calibration_rig_is_the_standard_scenarios_rig() -> None:
    world = build_world(ScenarioConfig(name="standard"), 7, 2)
    for a, b in zip(world.cameras, rig_for_seed(RigConfig(), 7), strict=True):
        assert a.name == b.name
        assert np.array_equal(a.K, b.K) and np.array_equal(a.R, b.R)
        assert np.array_equal(a.t, b.t) and np.array_equal(a.dist, b.dist)


@pytest.fixture(scope="module")
def small4(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small(tmp_path_factory.mktemp("calib") / "set", frames=4)


def test_synthetic_set_holds_videos_true_rig_and_board(small4: Path) -> None:
    assert sorted(p.name for p in small4.iterdir()) == ["board.json", "cam0", "cam1", "cam2",
                                                        "true_rig.json"]
    rig = load_rig(small4 / "true_rig.json")
    for got, want in zip(rig.cameras, rig_for_seed(SMALL_RIG, SEED), strict=True):
        assert got.name == want.name
        assert np.allclose(got.K, want.K) and np.allclose(got.dist, want.dist)
        assert np.allclose(got.R, want.R) and np.allclose(got.t, want.t)
    meta = json.loads((small4 / "board.json").read_text())
    assert meta["frame_count"] == 4 and np.array(meta["R_world_board"]).shape == (4, 3, 3)
    assert meta["board"]["squares"] == [SMALL_BOARD.squares_x, SMALL_BOARD.squares_y]
    img = cv2.imread(str(small4 / "cam1" / "000002.png"))
    assert img.shape == (SMALL_RIG.height, SMALL_RIG.width, 3)
    assert img.std() > 20  # a board, not a blank frame


def test_synthetic_set_is_reproducible_and_refuses_to_overwrite(small4: Path,
                                                                 tmp_path: Path) -> None:
    again = write_small(tmp_path / "again", frames=4)
    for f in ("cam0/000003.png", "true_rig.json"):
        assert (again / f).read_bytes() == (small4 / f).read_bytes()
    with pytest.raises(Exception, match="exist"):
        write_small(again, frames=4)


def test_frames_of_different_lengths_are_refused(small4: Path, tmp_path: Path) -> None:
    short = tmp_path / "cam2"
    shutil.copytree(small4 / "cam2", short)
    (short / "000003.png").unlink()
    with pytest.raises(RecordingError, match=r"cam2: has 3 frames but .*cam0 has 4"):
        CalibrationFrames([small4 / "cam0", small4 / "cam1", short])


def test_a_frame_of_another_size_is_named(small4: Path, tmp_path: Path) -> None:
    odd = tmp_path / "cam1"
    shutil.copytree(small4 / "cam1", odd)
    cv2.imwrite(str(odd / "000002.png"), np.zeros((100, 120, 3), np.uint8))
    frames = CalibrationFrames([small4 / "cam0", odd])
    frames.image(1, 0)
    with pytest.raises(RecordingError, match=r"000002\.png: frame 2 is 120x100 but the "
                                             r"camera's first frame is 320x240"):
        frames.image(1, 2)
    frames.close()


def test_cameras_are_named_by_their_files_or_by_names(small4: Path) -> None:
    assert CalibrationFrames([small4 / "cam0", small4 / "cam1"]).names == ["cam0", "cam1"]
    with pytest.raises(RecordingError, match="used twice"):
        CalibrationFrames([small4 / "cam0", small4 / "cam1"], names=["a", "a"])
