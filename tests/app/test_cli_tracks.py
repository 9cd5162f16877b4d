"""``heart-tracker track TRACKS.csv|.npz``: point tracks in, estimates.npz and metrics.json
out; every bad input one line, exit 2, nothing written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from core.data.estimates import read_estimates
from core.data.tracks import load_tracks, write_tracks_csv

PHANTOM = Path(__file__).resolve().parents[2] / "sample_data" / "phantom" / "tracks.csv"


@pytest.fixture(scope="module")
def short_tracks(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The phantom's first 300 frames, with a time_s column (25 fps) and ids 5..8."""
    from core.data.tracks import PointTracks

    t = load_tracks(PHANTOM, fps=25.0).window(0, 300)
    path = tmp_path_factory.mktemp("tracks") / "short.csv"
    write_tracks_csv(path, PointTracks(t.positions, np.array([5, 6, 7, 8]), t.time_s, t.fps))
    return path


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("heart-tracker: error:")]
    assert len(errors) == 1, lines
    return errors[0]


@pytest.mark.slow
def test_track_writes_estimates_with_the_points_ids_and_metrics(
        short_tracks: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["track", str(short_tracks), "--out", str(out), "--init-frames", "0:200",
                 "--occlude-points", "8@220:260", "--occlude", "280:290",
                 "--horizon", "4"]) == 0
    est = read_estimates(out / "estimates.npz")
    assert est.landmark_id.tolist() == [5, 6, 7, 8]
    assert est.ahead_prediction is not None and est.ahead_prediction.shape[1] == 4
    m = json.loads((out / "metrics.json").read_text())
    # point 8 on 40 frames and every point on 10
    assert m["withheld_measurements"] == 40 + 4 * 10
    assert m["bridging_error_mm"]["mean"] < 0.5 * m["bridging_hold_last_mm"]["mean"]
    assert set(m["bridging_error_mm"]["per_point_mean"]) == {"5", "6", "7", "8"}
    assert m["occlusions"] == ["280:290", "8@220:260"]


@pytest.mark.parametrize(("extra", "expect"), [
    (["--occlude-points", "3@220:240"], "names point(s) 3"),
    (["--occlude-points", "5@220:400"], "ends after the last frame"),
    (["--occlude-points", "5@220"], "A:B"),
    (["--occlude-points", "5"], "IDS@A:B"),
    (["--load", "pressure"], "no pressure"),
])
def test_bad_input_is_one_line_and_nothing_is_written(
        short_tracks: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        extra: list[str], expect: str) -> None:
    out = tmp_path / "out"
    assert main(["track", str(short_tracks), "--out", str(out), "--init-frames", "0:200",
                 *extra]) == 2
    assert expect in _one_error_line(capsys)
    assert not out.exists()


def test_without_fps_or_time_the_file_is_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["track", str(PHANTOM), "--out", str(out)]) == 2
    assert "--fps" in _one_error_line(capsys)
    assert not out.exists()


def test_a_point_measured_too_rarely_in_the_window_is_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    t = load_tracks(PHANTOM, fps=25.0)
    pos = np.array(t.positions)
    pos[10:150, 2] = np.nan  # point 2 missing on most of the window 0:200
    path = tmp_path / "gappy.npz"
    np.savez(path, positions=pos)
    out = tmp_path / "out"
    assert main(["track", str(path), "--out", str(out), "--fps", "25",
                 "--init-frames", "0:200"]) == 2
    line = _one_error_line(capsys)
    assert "gappy.npz" in line and "point 2" in line and "0:200" in line
    assert not out.exists()


def test_tracks_options_on_a_recording_folder_are_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "rec"
    rec.mkdir()
    assert main(["track", str(rec), "--out", str(tmp_path / "out"), "--fps", "25"]) == 2
    assert "tracks file" in _one_error_line(capsys)
