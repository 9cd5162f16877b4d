"""The Fig. 7-style figure of the paper's simulation (written by the command line's paper-sim)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from app.paper_sim_figure import write_figure
from core.errors import TrackingError
from core.experiments.paper_sim import PaperSimConfig, PaperSimResult, run_paper_simulation


@pytest.fixture(scope="module")
def result() -> PaperSimResult:
    return run_paper_simulation(PaperSimConfig(duration_s=10.0), seed=0)


def test_figure_is_a_png_of_the_stated_size(result: PaperSimResult, tmp_path: Path) -> None:
    path = tmp_path / "fig7.png"
    write_figure(result, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imread(str(path))
    assert img.shape == (800, 1200, 3)
    # something is drawn in both curve colours (ARX orange, physics blue)
    assert np.any(np.all(img == (190, 90, 20), axis=2))
    assert np.any(np.all(img == (0, 128, 245), axis=2))
    write_figure(result, tmp_path / "small.png", size=(800, 600))
    assert cv2.imread(str(tmp_path / "small.png")).shape == (600, 800, 3)
    with pytest.raises(TrackingError, match="at least 640 x 480"):
        write_figure(result, tmp_path / "tiny.png", size=(300, 200))


def test_figure_into_a_missing_folder_says_so(result: PaperSimResult, tmp_path: Path) -> None:
    with pytest.raises(TrackingError, match="cannot write the figure"):
        write_figure(result, tmp_path / "no" / "such" / "fig7.png")
