"""The app's pieces for tracks inputs: which paths are tracks, the panel's tracks tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.viewer.paths import list_samples, resolve_sample, tracks_file
from app.viewer.tracks_scene import point_spacing_mm
from app.viewer.tracks_view import (
    point_occluded,
    tracks_landmarks_markdown,
    tracks_metrics_markdown,
)
from core.errors import RecordingError


@pytest.fixture
def samples(tmp_path: Path) -> Path:
    root = tmp_path / "samples"
    for name, files in {"rec": ["recording.json"], "pts": ["tracks.csv"],
                        "npz": ["tracks.npz"], "both": ["recording.json", "tracks.csv"],
                        "other": ["notes.csv"]}.items():
        (root / name).mkdir(parents=True)
        for f in files:
            (root / name / f).write_text("")
    return root


def test_which_paths_are_tracks(samples: Path) -> None:
    assert tracks_file(samples / "pts") == samples / "pts" / "tracks.csv"
    assert tracks_file(samples / "npz") == samples / "npz" / "tracks.npz"
    assert tracks_file(samples / "pts" / "tracks.csv") == samples / "pts" / "tracks.csv"
    assert tracks_file(samples / "x" / "motion.NPZ") == samples / "x" / "motion.NPZ"
    # a recording folder stays one, even with a tracks.csv beside its recording.json
    assert tracks_file(samples / "rec") is None and tracks_file(samples / "both") is None
    assert tracks_file(samples / "other") is None


def test_tracks_samples_are_listed_and_resolved(samples: Path) -> None:
    assert [p.name for p in list_samples(samples)] == ["both", "npz", "pts", "rec"]
    assert resolve_sample("pts", samples) == (samples / "pts").resolve()
    with pytest.raises(RecordingError, match="not one of the bundled samples"):
        resolve_sample("other", samples)


def test_point_occluded_reads_the_landmarks_column() -> None:
    w = np.zeros((10, 3), bool)
    w[4:7, 1] = True
    w[8] = True
    frames = np.array([3, 4, 5, 6, 7, 8, 12])
    assert point_occluded(frames, w, 1).tolist() == [0, 1, 1, 1, 0, 1, 0]
    assert point_occluded(frames, w, 0).tolist() == [0, 0, 0, 0, 0, 1, 0]
    assert not point_occluded(frames, w, 5).any()


def test_the_spacing_is_the_closest_pair() -> None:
    P = np.array([[0.0, 0, 0], [3, 4, 0], [10, 0, 0]])
    assert point_spacing_mm(P) == pytest.approx(5.0)


def test_the_tables_name_the_inputs_points() -> None:
    rows = [{"id": 0, "state": "tracked"}, {"id": 1, "state": "predicted"}]
    md = tracks_landmarks_markdown(rows, [10, 13])
    assert "| 0 | 10 | tracked |" in md and "| 1 | 13 | predicted |" in md
    stats = {"n": 0, "mean": None, "rms": None, "p95": None}
    m = {"withheld_measurements": 0,
         "bridging_error_mm": {**stats, "per_point_mean": {"10": None}},
         "bridging_hold_last_mm": stats,
         "one_step_prediction_error_mm": {
             "physics_based": {"n": 5, "mean": 0.25, "rms": 0.3, "p95": 0.5},
             "hold_last": {"n": 5, "mean": 0.8, "rms": 1.0, "p95": 1.5}}}
    md = tracks_metrics_markdown(m, 40, 1.5, None)
    assert "nothing withheld yet" in md and "| one-step prediction | 0.250 / 0.300 |" in md
    m["bridging_error_mm"] = {"n": 3, "mean": 0.1, "rms": 0.2, "p95": 0.3,
                              "per_point_mean": {"10": 0.1, "13": None}}
    m["bridging_hold_last_mm"] = {"n": 3, "mean": 2.0, "rms": 2.5, "p95": 3.0}
    md = tracks_metrics_markdown(m, 40, 1.5, 2.0)
    assert "| bridging: estimate | **0.100** / 0.200 |" in md
    assert "| bridging per point (mean) | point 10: 0.100 |" in md
    assert "| initialization | 2.0 s |" in md
