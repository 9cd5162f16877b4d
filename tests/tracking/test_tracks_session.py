"""Tracking 3D point tracks (core/tracking/tracks_session.py) on the bundled phantom."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.data.tracks import PointTracks, load_tracks
from core.errors import TrackingError
from core.tracking.config import TrackingConfig
from core.tracking.occlusion import FrameRange, PointOcclusion
from core.tracking.tracks_session import (
    PointTrackSession,
    normal_hint_from_points,
    run_tracks,
    tracks_noise_mm2,
)

PHANTOM = Path(__file__).resolve().parents[2] / "sample_data" / "phantom" / "tracks.csv"


@pytest.fixture(scope="module")
def phantom() -> PointTracks:
    return load_tracks(PHANTOM, fps=25.0)


def _renumbered(tracks: PointTracks, ids: list[int]) -> PointTracks:
    return PointTracks(tracks.positions, np.array(ids), tracks.time_s, tracks.fps,
                       tracks.source)


def test_the_normal_points_from_the_points_towards_the_origin() -> None:
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-5, 5, 10), rng.uniform(-5, 5, 10), np.full(10, 50.0)])
    assert np.allclose(normal_hint_from_points(P), [0, 0, -1])
    assert np.allclose(normal_hint_from_points(P * [1, 1, -1]), [0, 0, 1])


def test_the_measurement_noise_is_the_coordinates_white_part() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(400) / 25.0
    Y = np.sin(2 * np.pi * 1.2 * t)[:, None, None] * np.ones((1, 4, 3))
    Y = Y + 0.1 * rng.standard_normal(Y.shape)
    assert 0.007 < tracks_noise_mm2(Y) < 0.013  # 0.1 mm: 0.01 mm^2


@pytest.mark.slow
def test_point_3_is_bridged_from_its_neighbours(phantom: PointTracks) -> None:
    """Point 3 withheld on frames 600-699, points 0-2 measured: its estimate follows it far
    better than holding it, and clearly better than a same-time affine map from points 0-2
    to point 3 fitted on the training frames (the neighbours' share, core/tracking/spatial,
    and the phantom's aliased harmonics, core/estimation/quasi_periodic.distinct_harmonics:
    0.031 mm; without both 0.111 mm, without the harmonics 0.052 mm, the map 0.055 mm). Its
    one-step prediction beats the harmonic fit to the frame-rate limit (0.12 mm on point
    3)."""
    tracks = _renumbered(phantom, [10, 11, 12, 13])
    est, report, m = run_tracks(tracks, TrackingConfig(init_frames=(0, 600)),
                                point_occlusions=[PointOcclusion.parse("13@600:700")])
    assert est.landmark_id.tolist() == [10, 11, 12, 13]
    assert report.window == (0, 600)
    b = m["bridging_error_mm"]
    assert b["n"] == 100
    assert b["mean"] < 0.1 * m["bridging_hold_last_mm"]["mean"]
    Y = phantom.positions
    X = np.column_stack([Y[:600, :3].reshape(600, 9), np.ones(600)])
    W, *_ = np.linalg.lstsq(X, Y[:600, 3], rcond=None)
    mapped = np.column_stack([Y[600:700, :3].reshape(100, 9), np.ones(100)]) @ W
    map_mean = float(np.linalg.norm(mapped - Y[600:700, 3], axis=1).mean())
    assert 0.04 < map_mean < 0.07
    assert b["mean"] <= 0.7 * map_mean
    assert b["per_point_mean"]["13"] == b["mean"]
    one = m["one_step_prediction_error_mm"]
    assert one["physics_based"]["mean"] < 0.5 * one["hold_last"]["mean"]
    assert one["physics_based"]["per_point_mean"]["13"] < 0.09


def test_the_pressure_load_and_cameras_are_refused(phantom: PointTracks) -> None:
    with pytest.raises(TrackingError, match="no pressure"):
        PointTrackSession(phantom, TrackingConfig(load="pressure"))
    s = PointTrackSession(phantom)
    with pytest.raises(TrackingError, match="no images"):
        s.add_landmark_from_point(np.zeros(3))


@pytest.mark.slow
def test_occluding_points_live_rewinds_and_names_unknown_points(phantom: PointTracks) -> None:
    tracks = phantom.window(0, 300)
    s = PointTrackSession(tracks, TrackingConfig(init_frames=(0, 200)))
    s.start_initialization()
    s.run(until=260)
    with pytest.raises(Exception, match="point"):
        s.occlude_points(PointOcclusion.parse("9@220:240"))
    assert s.occlude_points(PointOcclusion.parse("3@220:240")) == 220
    assert s.frame == 219
    s.run()
    est = s.estimates()
    assert np.isnan(est.measurement[220:240, 3]).all()
    assert np.isfinite(est.measurement[220:240, :3]).all()
    with pytest.raises(TrackingError, match="no cameras"):
        s.occlude(FrameRange(250, 260), cameras=[0])


def _real_tracks_bench():  # the benchmark script, loaded as a module
    from tests.benchmark_kit import load_benchmark

    return load_benchmark("real_tracks")


@pytest.mark.slow
def test_the_tracker_runs_as_a_benchmark_predictor(phantom: PointTracks) -> None:
    """Identified on the training frames only, fed one frame at a time: on every protocol
    its point of interest's error is a fraction of holding's."""
    rt = _real_tracks_bench()
    assert "tracker" in rt.PREDICTORS
    res = rt.benchmark(phantom.window(0, 450), (0, 300), ["hold", "tracker"], poi_column=3,
                       bridge=(330, 370), poi_frames=(300, 350))
    table = res.poi_table()
    assert res.fitted["tracker"]["window"] == [0, 300]
    for proto in ("onestep", "tenstep", "bridge", "poi_aps"):
        tracker, hold = table["tracker"][proto], table["hold"][proto]
        assert tracker is not None and hold is not None
        assert tracker < 0.4 * hold, (proto, tracker, hold)
