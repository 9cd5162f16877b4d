"""End-to-end tests of the tracking session on a short synthetic recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.data import Recording
from core.data.estimates import read_estimates, write_estimates
from core.data.evaluation import evaluate, match_landmarks
from core.errors import TrackingError
from core.tracking.config import TrackingConfig
from core.tracking.occlusion import FrameRange
from core.tracking.session import TrackingSession

CONFIG = TrackingConfig()
OCCLUSION = FrameRange(115, 145)


@pytest.fixture(scope="module")
def tracked(short_recording_dir: Path) -> tuple[TrackingSession, dict]:
    from core.data import load_recording

    rec = load_recording(short_recording_dir)
    s = TrackingSession(rec, CONFIG)
    s.occlusions.add_total(OCCLUSION)
    s.start_initialization()
    s.run()
    assert rec.ground_truth is not None
    return s, evaluate(s.estimates(), rec.ground_truth)


def test_initialization_finds_the_markers(tracked: tuple[TrackingSession, dict]) -> None:
    s, _ = tracked
    rep = s.report
    assert rep is not None
    gt = s.recording.ground_truth
    assert gt is not None
    a, b = rep.window
    present = np.isfinite(gt.positions[a:b]).all(axis=(0, 2))
    # every marker that exists through the window becomes a landmark, at its mean position
    assert rep.track_ids.size == int(present.sum())
    truth_means = gt.positions[a:b][:, present].mean(axis=0)
    d = np.linalg.norm(rep.references_mm[:, None] - truth_means[None], axis=2).min(axis=1)
    assert d.max() < 0.05
    summary = rep.summary()
    assert summary["params"]["E_kpa"] > 0 and summary["pixel_sigma_px"] > 0
    assert 0 < rep.measurement_cov_mm2[0, 0] < 0.01


def test_tracking_follows_the_truth_and_bridges_the_occlusion(
        tracked: tuple[TrackingSession, dict]) -> None:
    _, m = tracked
    assert m["false_landmarks"] == 0
    assert m["estimate_error_unoccluded_mm"]["mean"] < 0.06
    assert m["reconstruction_error_mm"]["rms"] < 0.06
    assert m["occluded_frames"] == OCCLUSION.stop - OCCLUSION.start
    assert m["occlusion_bridging_error_mm"]["mean"] < 0.3
    assert 0.9 <= m["consistency_3sigma"] <= 1.0


def test_occluded_frames_are_prediction_only(tracked: tuple[TrackingSession, dict]) -> None:
    s, _ = tracked
    est = s.estimates()
    occ = np.arange(OCCLUSION.start, OCCLUSION.stop)
    assert est.occluded[occ].all() and not est.occluded[OCCLUSION.stop]
    assert np.isnan(est.measurement[occ]).all()
    # without measurements the estimate is the prediction, and its uncertainty grows
    np.testing.assert_allclose(est.estimate[occ], est.prediction[occ], atol=1e-9)
    var = np.trace(est.estimate_cov[:, 0], axis1=1, axis2=2)
    assert var[OCCLUSION.stop - 1] > 2 * var[OCCLUSION.start - 1]


def test_marker_attached_later_joins_automatically(
        tracked: tuple[TrackingSession, dict]) -> None:
    s, m = tracked
    auto = [lm for lm in s.landmarks.all() if lm.source == "automatic"]
    assert len(auto) == 1
    assert m["marker_recall"] == 1.0
    gt = s.recording.ground_truth
    assert gt is not None
    late = int(np.flatnonzero(np.isnan(gt.positions[0, :, 0]))[0])
    match = match_landmarks(s.estimates(), gt)
    assert late in match.marker_of_landmark.tolist()


def test_output_matches_the_contract(tracked: tuple[TrackingSession, dict],
                                     tmp_path: Path) -> None:
    s, _ = tracked
    est = s.estimates()
    T = s.recording.frame_count
    back = read_estimates(write_estimates(tmp_path / "estimates.npz", est))
    assert back.estimate.shape == (T, est.landmark_id.size, 3)
    assert back.phase.dtype == np.int8 and set(np.unique(back.phase)) == {0, 1}
    assert np.array_equal(back.landmark_id, np.unique(back.landmark_id))
    # a landmark's estimate is NaN before it exists
    auto = [lm for lm in s.landmarks.all() if lm.source == "automatic"][0]
    col = int(np.flatnonzero(back.landmark_id == auto.id)[0])
    assert np.isnan(back.estimate[: auto.joined_frame - 1, col]).all()


def _fresh(rec: Recording, steps: int) -> TrackingSession:
    s = TrackingSession(rec, CONFIG)
    s.start_initialization()
    for _ in range(steps):
        s.step()
    return s


def test_drop_and_add_a_landmark_by_clicking(short_recording: Recording) -> None:
    s = _fresh(short_recording, 3)
    lm = 5
    cam = s.rig.cameras[0]
    pixel = cam.project(s.last_result.record.estimate[lm][None])[0]  # type: ignore[union-attr]
    with pytest.raises(TrackingError, match="already"):
        s.add_landmark_from_pixel(0, pixel)
    s.drop_landmark(lm)
    assert lm not in s.landmark_ids()
    new = s.add_landmark_from_pixel(0, pixel + 2.0)
    assert new > lm and new not in (lm,) and new in s.landmark_ids()
    with pytest.raises(TrackingError, match="no landmark"):
        s.drop_landmark(lm)  # a dropped id is gone for good
    res = s.step()
    j = int(np.flatnonzero(res.record.landmark_id == new)[0])
    assert np.isfinite(res.record.measurement[j]).all()


def test_a_click_on_no_marker_changes_nothing(short_recording: Recording) -> None:
    s = _fresh(short_recording, 1)
    before = s.landmark_ids().copy()
    with pytest.raises(TrackingError, match="no marker near pixel"):
        s.add_landmark_from_pixel(0, (5.0, 5.0))  # the dark corner, far from the patch
    with pytest.raises(TrackingError, match="outside"):
        s.add_landmark_from_pixel(1, (-4.0, 10.0))
    with pytest.raises(TrackingError, match="no marker within"):
        s.add_landmark_from_point(np.array([0.0, 0.0, 40.0]))
    np.testing.assert_array_equal(s.landmark_ids(), before)


def test_a_blacked_out_camera_falls_back_to_two_views(short_recording: Recording) -> None:
    s = _fresh(short_recording, 0)
    k0 = s.frame + 1
    s.occlusions.add_camera(2, FrameRange(k0, k0 + 10))
    gt = short_recording.ground_truth
    assert gt is not None
    for _ in range(10):
        res = s.step()
        measured = np.isfinite(res.record.measurement[:, 0])
        assert measured.mean() > 0.8
        assert np.all(res.n_views[measured] == 2)
        assert res.outcome is not None and res.outcome.views[2].blocked
    est = s.estimates()
    m = evaluate(est, gt)
    assert m["estimate_error_mm"]["mean"] < 0.1
    res = s.step()
    assert np.any(res.n_views == 3)


def test_state_machine_and_settings_errors(short_recording: Recording) -> None:
    s = TrackingSession(short_recording, CONFIG)
    with pytest.raises(TrackingError, match="initialization first"):
        s.step()
    with pytest.raises(TrackingError, match="initialization first"):
        s.add_landmark_from_pixel(0, (100.0, 100.0))
    with pytest.raises(TrackingError, match="horizon"):
        s.set_horizon(-1)
    with pytest.raises(TrackingError, match="process noise"):
        s.set_noise(process_kpa2=-1.0)
    with pytest.raises(TrackingError, match="start it first"):  # the noise is identified
        s.set_noise(process_kpa2=0.5)
    with pytest.raises(TrackingError, match="initialization first"):
        s.occlude(FrameRange(10, 20))


def test_coloured_model_error_is_learnt_while_tracking(
        tracked: tuple[TrackingSession, dict]) -> None:
    s, _ = tracked
    res = s.residuals
    assert res is not None
    # fits after each second of tracking (30 frames here): the last one lies within the run
    assert res.fitted_frame is not None and res.fitted_frame > s.report.window[1]
    assert np.array_equal(res.ids, s.landmarks.ids)
    assert np.all(np.isfinite(res.mean)) and np.all(np.isfinite(res.cov))
    if res.model is not None:
        assert 0.3 <= res.model.decay < 1.0
        assert np.all(np.linalg.eigvalsh(res.cov) >= 0)
    assert "residual_offsets" in s.report.identification


def test_coloured_model_error_can_be_switched_off(short_recording: Recording) -> None:
    s = TrackingSession(short_recording, TrackingConfig(residual_states=False))
    s.start_initialization()
    s.run(until=s.frame + 40)
    assert s.residuals is None
    assert np.all(np.isfinite(s.last_result.record.estimate))


def test_rewind_tracks_frames_again_with_an_occlusion(short_recording: Recording) -> None:
    """Going back to a tracked frame and occluding it gives exactly the run that had the
    occlusion from the start; without a change, the same run again."""
    s = TrackingSession(short_recording, CONFIG)
    s.start_initialization()
    f0 = s.first_tracked_frame
    end = f0 + 70  # past two snapshots
    s.run(until=end)
    plain = s.estimates().estimate.copy()
    s.rewind(f0 + 45)
    assert s.frame == f0 + 44 and s.history.last().frame == f0 + 44
    s.run(until=end)
    np.testing.assert_allclose(s.estimates().estimate, plain, rtol=0, atol=1e-9,
                               equal_nan=True)
    occl = FrameRange(f0 + 40, f0 + 60)
    with pytest.raises(TrackingError, match="initialization window"):
        s.occlude(FrameRange(f0 - 10, f0))
    with pytest.raises(TrackingError, match="camera 7 does not exist"):
        s.occlude(occl, cameras=(7,))
    assert s.frame == end and s.occlusions.describe() == "none"  # nothing changed
    assert s.occlude(occl) == occl.start  # tracked already: the next step tracks it again
    assert s.frame == occl.start - 1
    s.run(until=end)
    again = s.estimates()
    fresh = TrackingSession(short_recording, CONFIG)
    fresh.occlusions.add_total(occl)
    fresh.start_initialization()
    fresh.run(until=end)
    np.testing.assert_allclose(again.estimate, fresh.estimates().estimate, rtol=0, atol=1e-9,
                               equal_nan=True)
    assert again.occluded[occl.start:occl.stop].all()
    # a landmark dropped after the frame gone back to is back; its id is never reused
    lid = int(s.landmark_ids()[0])
    s.drop_landmark(lid)
    n_next = s.landmarks.next_id
    s.rewind(end - 5)
    assert lid in s.landmark_ids() and s.landmarks.next_id == n_next
    with pytest.raises(TrackingError, match="initialization"):
        s.rewind(f0 - 1)
    with pytest.raises(TrackingError, match="processed up to"):
        s.rewind(s.frame + 5)
    assert s.occlude(FrameRange(s.frame + 1, s.frame + 5)) is None  # ahead: no going back


def test_noise_lives_in_the_filter_and_survives_a_rewind(short_recording: Recording) -> None:
    """The measurement noise is scaled, never replaced; the noise of now stays over a
    rewind; a value out of bounds changes nothing."""
    s = TrackingSession(short_recording, CONFIG)
    s.start_initialization()
    f0 = s.first_tracked_frame
    s.run(until=f0 + 40)
    assert s.report is not None and s.kf is not None
    R0 = s.report.measurement_cov_mm2
    np.testing.assert_array_equal(s.measurement_cov_mm2, R0)
    assert np.ptp(np.diag(R0)) > 0.05 * np.mean(np.diag(R0))  # anisotropic as identified
    q0 = s.state_noise_mm2
    s.set_noise(process_kpa2=0.5)
    np.testing.assert_array_equal(s.measurement_cov_mm2, R0)  # R untouched
    assert s.state_noise_mm2 == q0 and s.kf.process_cov[0, 0] == 0.5
    s.set_noise(measurement_scale=3.0)
    np.testing.assert_allclose(s.measurement_cov_mm2, 3.0 * R0, rtol=1e-15)
    assert s.measurement_scale == pytest.approx(3.0)
    assert s.process_noise_kpa2 == 0.5
    s.rewind(f0 + 10)  # the restored filter takes the noise of now
    np.testing.assert_allclose(s.measurement_cov_mm2, 3.0 * R0, rtol=1e-15)
    assert s.process_noise_kpa2 == 0.5 and s.state_noise_mm2 == q0
    Q = s.kf.Q.copy()
    for kw in ({"measurement_scale": 1e-300}, {"measurement_scale": 1e300},
               {"process_kpa2": 1e300}, {"process_kpa2": 1e-300}, {"state_mm2": float("nan")},
               {"state_mm2": -1.0}):
        with pytest.raises(TrackingError, match="previous value stays"):
            s.set_noise(**kw)
    np.testing.assert_allclose(s.measurement_cov_mm2, 3.0 * R0, rtol=1e-15)
    np.testing.assert_array_equal(s.kf.Q, Q)
    for bad in (61, -1, 2.5):
        with pytest.raises(TrackingError, match="horizon"):
            s.set_horizon(bad)
    s.set_horizon(4)
    res = s.step()
    assert res.record.ahead is not None and res.record.ahead.shape[0] == 4
    assert np.all(np.isfinite(res.record.estimate))


def test_occlude_next_withholds_the_frames_ahead_only(short_recording: Recording) -> None:
    """A live run's occlusion: from the frame the next step tracks, never tracked frames
    again; a count below one and a session at its last frame are refused."""
    s = _fresh(short_recording, 3)
    k = s.frame
    with pytest.raises(TrackingError, match="at least one frame"):
        s.occlude_next(0)
    frames = s.occlude_next(4, cameras=[1])
    assert (frames.start, frames.stop) == (k + 1, k + 5) and s.frame == k  # nothing redone
    assert s.occlusions.camera_blocked(1, k + 1) and not s.occlusions.camera_blocked(0, k + 1)
    assert not s.occlusions.camera_blocked(1, k + 5)
    s.occlude_next(10 ** 6)  # clipped to the recording's end
    assert s.occlusions.describe()
    while s.frame + 1 < s.frame_count:
        s.step()
    with pytest.raises(TrackingError, match="no next frames"):
        s.occlude_next(1)


def test_a_click_on_an_earlier_frames_image_adds_that_marker(
        short_recording: Recording, monkeypatch: pytest.MonkeyPatch) -> None:
    """A live run tracks on while an image is shown and clicked: the marker is found on the
    frame clicked and followed from there back and on to the current frame."""
    from core.tracking import session as session_module

    s = _fresh(short_recording, 12)
    lm, cam = 5, s.rig.cameras[0]
    shown = s.frame - 6
    rec = s.history.at(shown)
    assert rec is not None
    pixel = cam.project(rec.estimate[int(np.flatnonzero(rec.landmark_id == lm)[0])][None])[0]
    picked: list[int] = []
    series: list[list[int]] = []
    at_pixel, measurements = session_module.marker_at_pixel, session_module.recent_measurements

    def spy_pick(*args: object) -> np.ndarray:
        picked.append(int(args[-1]))  # type: ignore[call-overload]
        return at_pixel(*args)  # type: ignore[arg-type]

    def spy_follow(*args: object) -> list[tuple[int, np.ndarray]]:
        out = measurements(*args)  # type: ignore[arg-type]
        series.append([f for f, _ in out])
        return out

    monkeypatch.setattr(session_module, "marker_at_pixel", spy_pick)
    monkeypatch.setattr(session_module, "recent_measurements", spy_follow)
    s.drop_landmark(lm)
    with pytest.raises(TrackingError, match="not a tracked frame"):
        s.add_landmark_from_pixel(0, pixel, frame=s.frame + 1)
    with pytest.raises(TrackingError, match="not a tracked frame"):
        s.add_landmark_from_pixel(0, pixel, frame=s.first_tracked_frame - 1)
    new = s.add_landmark_from_pixel(0, pixel, frame=shown)
    assert picked == [shown]
    # measured on the frame clicked, the frames before it and every frame tracked since
    assert set(range(shown - 3, s.frame + 1)) <= set(series[0])
    assert s.messages[-1] == f"landmark {new} joined (user) at frame {s.frame}, clicked on " \
                             f"frame {shown}"
    res = s.step()
    j = int(np.flatnonzero(res.record.landmark_id == new)[0])
    assert np.isfinite(res.record.measurement[j]).all()
    # the same marker as the dropped landmark: its reference is the old one's
    np.testing.assert_allclose(s.history.references[new], s.history.references[lm], atol=0.3)
