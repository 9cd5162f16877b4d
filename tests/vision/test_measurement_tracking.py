import numpy as np
import pytest

from core.data import (
    CameraCalibration,
    GroundTruth,
    MarkerSpec,
    RecordingWriter,
    Signals,
    load_recording,
)
from core.errors import VisionError
from core.vision import MeasurementTracker, MeasurementTrackerConfig, track_recording
from tests.vision.synthetic import make_rig, marker_field, render


def _motion(X0: np.ndarray, k: int) -> np.ndarray:
    return X0 + np.array([0.3 * np.sin(k / 4), 0.0, 2.0 * np.sin(k / 5)])


def test_tracks_survive_dropped_detections() -> None:
    rig = make_rig()
    X0 = marker_field(12, seed=3)
    tr = MeasurementTracker(rig)
    rng = np.random.default_rng(0)
    lost = 4
    for k in range(30):
        X = _motion(X0, k)
        dets = [c.project(X) + rng.normal(0, 0.1, (12, 2)) for c in rig.cameras]
        if 10 <= k < 14:  # marker `lost` disappears from two views (a reflection)
            dets[0] = np.delete(dets[0], lost, axis=0)
            dets[1] = np.delete(dets[1], lost, axis=0)
        seen = tr.update(k, dets)
        assert len(seen) == (11 if 10 <= k < 14 else 12)
    assert len(tr.tracks) == 12
    for t in tr.tracks:
        assert t.first_frame == 0 and t.last_frame == 29
        m = np.linalg.norm(X0 - t.positions[0], axis=1).argmin()
        truth = np.array([_motion(X0, k)[m] for k in range(30)])
        ok = np.all(np.isfinite(t.positions), axis=1)
        assert np.abs(t.positions[ok] - truth[ok]).max() < 0.2
        if m == lost:
            assert np.array_equal(np.flatnonzero(~ok), np.arange(10, 14))
        else:
            assert ok.all()
    assert sorted(t.id for t in tr.tracks) == list(range(12))


def test_track_ends_after_max_missed_and_new_marker_gets_new_id() -> None:
    rig = make_rig()
    X0 = marker_field(6, seed=4)
    tr = MeasurementTracker(rig, MeasurementTrackerConfig(max_missed=3))
    for k in range(12):
        X = _motion(X0, k)
        keep = np.arange(6) if k < 4 else np.arange(5)  # marker 5 goes for good
        if k >= 8:
            X = np.vstack([X, X0[:1] + [0.0, 12.0, 0.0]])  # a new marker appears
            keep = np.append(keep, 6)
        tr.update(k, [c.project(X[keep]) for c in rig.cameras])
    gone = [t for t in tr.tracks if t.last_frame == 3]
    assert len(gone) == 1 and not gone[0].active
    new = [t for t in tr.tracks if t.first_frame == 8]
    assert len(new) == 1 and new[0].id == 6
    with pytest.raises(VisionError, match="does not follow"):
        tr.update(5, [np.zeros((0, 2))] * 3)


def test_track_recording_over_written_frames(tmp_path) -> None:
    rig = make_rig()
    cals = [CameraCalibration(c.name, c.width, c.height, c.K, c.dist[:5], c.R, c.t,
                              frames=f"{c.name}") for c in rig.cameras]
    X0 = marker_field(8, seed=5)
    w = RecordingWriter(tmp_path / "rec", fps=30.0, cameras=cals, markers=MarkerSpec())
    n = 4
    for k in range(n):
        w.write_frame([render(c, _motion(X0, k), ss=4) for c in rig.cameras])
    sig = Signals(np.arange(n), np.arange(n) / 30.0, np.full(n, 12.0))
    gt = GroundTruth(np.array([_motion(X0, k) for k in range(n)]))
    w.close(sig, gt)
    rec = load_recording(tmp_path / "rec")
    tracker = track_recording(rec)
    assert len(tracker.tracks) == 8
    assert all(len(t.frames) == n for t in tracker.tracks)
    err = [np.linalg.norm(t.positions - gt.positions[:, np.linalg.norm(
        X0 - t.positions[0], axis=1).argmin()], axis=1).max() for t in tracker.tracks]
    assert max(err) < 0.1


def test_marker_seen_in_two_views_only_gets_a_track_after_confirmation() -> None:
    rig = make_rig()
    X0 = marker_field(8, seed=6)
    cfg = MeasurementTrackerConfig(confirm_frames=4)
    tr = MeasurementTracker(rig, cfg)
    only_two = 2  # this marker is never seen by camera 2 (a lasting highlight there)
    for k in range(10):
        X = _motion(X0, k)
        dets = [c.project(X) for c in rig.cameras]
        dets[2] = np.delete(dets[2], only_two, axis=0)
        seen = tr.update(k, dets)
        assert len(seen) == (7 if k < cfg.confirm_frames - 1 else 8)
    assert len(tr.tracks) == 8
    t = min(tr.tracks, key=lambda t: np.linalg.norm(t.positions[-1] - _motion(X0, 9)[only_two]))
    assert t.first_frame == 0 and set(t.n_views) == {2}
    assert np.linalg.norm(t.positions[-1] - _motion(X0, 9)[only_two]) < 1e-6
    # without tentative tracks it is never followed
    plain = MeasurementTracker(rig, MeasurementTrackerConfig(two_view_tracks=False))
    for k in range(10):
        X = _motion(X0, k)
        dets = [c.project(X) for c in rig.cameras]
        dets[2] = np.delete(dets[2], only_two, axis=0)
        plain.update(k, dets)
    assert len(plain.tracks) == 7


def test_a_chance_two_view_point_makes_no_track() -> None:
    rig = make_rig()
    X0 = marker_field(8, seed=7)
    tr = MeasurementTracker(rig, MeasurementTrackerConfig(confirm_frames=4))
    rng = np.random.default_rng(8)
    for k in range(8):
        X = _motion(X0, k)
        dets = [c.project(X) for c in rig.cameras]
        # clutter: a different random point in each view every frame
        dets = [np.vstack([d, [rng.uniform(0, 640), rng.uniform(0, 480)]]) for d in dets]
        tr.update(k, dets)
    assert len(tr.tracks) == 8
