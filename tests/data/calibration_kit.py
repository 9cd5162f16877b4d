"""A small synthetic calibration set for the tests: 3 cameras of 320x240 (the standard rig's
9 degree field of view at half the resolution), a 5x4 ChArUco board, PNG frames."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from core.data.board import BoardSpec
from core.data.synth.calibration import CalibrationScenarioConfig, write_calibration_scenario
from core.data.synth.config import RigConfig

SMALL_BOARD = BoardSpec(kind="charuco", squares_x=5, squares_y=4, square_mm=10.0,
                        marker_mm=7.5, dictionary="DICT_4X4_50")
SMALL_RIG = RigConfig(width=320, height=240, focal_px=2100.0)
SMALL = CalibrationScenarioConfig(name="small", rig=SMALL_RIG, board=SMALL_BOARD,
                                  frame_count=20, volume_mm=(40.0, 40.0, 10.0),
                                  blur_sigma_px=(0.3, 0.6), noise_sigma=1.5, frames="png")
SEED = 3


def write_small(out: Path, *, frames: int = 20, **changes: object) -> Path:
    """Write the small set (``changes`` replace fields of :data:`SMALL`) into ``out``."""
    cfg = dataclasses.replace(SMALL, **changes) if changes else SMALL
    return write_calibration_scenario(out, cfg, SEED, frame_count=frames)


def board_args(board: BoardSpec = SMALL_BOARD) -> list[str]:
    """The calibrate options that describe ``board``."""
    out = ["--board", board.kind, "--squares", f"{board.squares_x}x{board.squares_y}",
           "--square-mm", str(board.square_mm)]
    if board.kind == "charuco":
        out += ["--marker-mm", str(board.marker_mm), "--dictionary", board.dictionary]
    return out


def shared_small(tmp_path_factory: object) -> Path:
    """The 20-frame small set, rendered once per test session (a read-only fixture)."""
    base = Path(tmp_path_factory.getbasetemp())  # type: ignore[attr-defined]
    out = base / "calibration_small_set"
    if not (out / "true_rig.json").exists():
        write_small(out)
    return out
