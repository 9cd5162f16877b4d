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
    0.033 mm; without both 0.111 mm, without the harmonics 0.052 mm, the map 0.055 mm). Its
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
    # a training window under MIN_SCALE_WINDOW_FRAMES: each of the five identifications
    # (the fit's and one per protocol) replays it once, not five times
    res = rt.benchmark(phantom.window(0, 330), (0, 180), ["hold", "tracker"], poi_column=3,
                       bridge=(210, 250), poi_frames=(180, 230))
    table = res.poi_table()
    assert res.fitted["tracker"]["window"] == [0, 180]
    for proto in ("onestep", "tenstep", "bridge", "poi_aps"):
        tracker, hold = table["tracker"][proto], table["hold"][proto]
        assert tracker is not None and hold is not None
        assert tracker < 0.4 * hold, (proto, tracker, hold)


def _sliver_tracks(frames: int = 500) -> PointTracks:
    """Three points close together and one far off (a sliver of a hull, on which the model
    cannot be built), beating at 0.75 s +-15 % with a breath, 0.1 mm noise, 25 fps."""
    rng = np.random.default_rng(5)
    fps = 25.0
    t = np.arange(frames) / fps
    bounds = np.cumsum(np.r_[0.0, 0.75 * (1 + 0.15 * rng.uniform(-1, 1, 80))])
    k = np.searchsorted(bounds, t, side="right") - 1
    ph = (t - bounds[k]) / (bounds[k + 1] - bounds[k])
    beat = np.sin(np.pi * ph) ** 4 + 0.3 * np.sin(2 * np.pi * ph)
    resp = np.sin(2 * np.pi * t / 4.0)
    rest = np.array([[2.18, -2.4, 81.6], [15.57, 14.35, 81.5], [3.14, -9.75, 80.4],
                     [5.21, -10.05, 80.9]])
    dirs = rng.normal(0, 1, (4, 3)) + np.array([0, 0, 2.0])
    pos = (rest[None] + beat[:, None, None] * dirs[None]
           + resp[:, None, None] * np.array([0.2, -0.1, 1.5])[None, None]
           + 0.1 * rng.standard_normal((frames, 4, 3)))
    return PointTracks(pos, np.arange(4), t, fps)


@pytest.mark.slow
def test_a_sliver_of_points_gets_a_round_patch_and_a_measurement_scale() -> None:
    """On a sliver the hull's model fails; the round patch around the points serves, and
    every point is observed on it. On a long window the measurement covariance's scale is
    the candidate that predicted the window's second half best; on a short one, or with the
    noise given, none is chosen."""
    from core.errors import ModelError
    from core.model.state_space import HeartModel
    from core.tracking.tracks_session import (
        MEASUREMENT_SCALES,
        build_point_model,
        grown_hull,
        round_patch,
    )

    tracks = _sliver_tracks()
    refs = np.nanmean(tracks.positions[:300], axis=0)
    with pytest.raises(ModelError):
        HeartModel.build(grown_hull(refs), normal_hint=np.array([0, 0, -1.0]),
                         dt_s=0.04)
    patch = round_patch(refs)
    assert patch.shape == (12 + 4, 3)
    model, kind = build_point_model(refs, TrackingConfig(), 0.04, "sliver.csv")
    assert kind == "round"
    est, report, m = run_tracks(tracks, TrackingConfig(init_frames=(0, 300)),
                                point_occlusions=[PointOcclusion.parse("0@350:400")])
    assert report.identification["patch"] == "round"
    scale = report.identification["measurement_scale"]
    errors = scale["window_one_step_mm"]
    assert scale["chosen"] in MEASUREMENT_SCALES
    assert errors[str(scale["chosen"])] == min(errors.values())
    one = m["one_step_prediction_error_mm"]
    assert one["physics_based"]["mean"] < 0.85 * one["hold_last"]["mean"]
    assert m["bridging_error_mm"]["mean"] < 0.5 * m["bridging_hold_last_mm"]["mean"]
    _, short, _ = run_tracks(tracks.window(0, 200), TrackingConfig(init_frames=(0, 150)))
    assert "measurement_scale" not in short.identification
    _, given, _ = run_tracks(tracks.window(0, 310), TrackingConfig(
        init_frames=(0, 300), measurement_noise_mm2=0.01))
    assert "measurement_scale" not in given.identification
