"""The tracking session on a recording without pressure: the latent load
(core/tracking/latent_session.py, the latent branch of core/tracking/loop.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from core.data import Recording, load_recording
from core.data.estimates import read_estimates
from core.data.synth import write_scenario
from core.data.synth.config import ScenarioConfig
from core.errors import TrackingError
from core.experiments.tracking_run import evaluate
from core.tracking.config import TrackingConfig
from core.tracking.occlusion import FrameRange
from core.tracking.session import TrackingSession

pytestmark = pytest.mark.slow

OCCLUDED = FrameRange(110, 170)


@pytest.fixture(scope="module")
def no_pressure_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six seconds of the standard scenario (72 bpm, 30 fps), written without pressure."""
    return write_scenario(tmp_path_factory.mktemp("nopressure") / "rec",
                          ScenarioConfig(name="short", duration_s=6.0), seed=3,
                          pressure=False)


def _tracked(rec: Recording) -> TrackingSession:
    s = TrackingSession(rec)
    s.occlusions.add_total(OCCLUDED)
    s.start_initialization()
    s.run()
    return s


@pytest.fixture(scope="module")
def with_ecg(no_pressure_dir: Path) -> tuple[Recording, TrackingSession]:
    rec = load_recording(no_pressure_dir)
    yield rec, _tracked(rec)
    rec.close()


@pytest.fixture(scope="module")
def without_ecg(no_pressure_dir: Path) -> tuple[Recording, TrackingSession]:
    """The same recording with its ECG column taken away: the rate is tracked."""
    rec = load_recording(no_pressure_dir)
    rec.signals = dataclasses.replace(rec.signals, ecg_mv=None)
    yield rec, _tracked(rec)
    rec.close()


def test_a_recording_without_pressure_initializes_and_tracks(
        with_ecg: tuple[Recording, TrackingSession]) -> None:
    rec, s = with_ecg
    assert not rec.signals.has_pressure
    assert s.load == "latent" and s.latent is not None
    a, b = s.report.window  # type: ignore[union-attr]
    # three beats of 26 frames found in the motion (no pressure to count them in)
    assert a == 0 and 70 <= b <= 85
    assert 24.0 < s.latent.identification.period_frames < 28.0
    assert "latent_load" in s.report.identification  # type: ignore[union-attr]
    m = evaluate(s.estimates(), rec.ground_truth)
    assert m["estimate_error_unoccluded_mm"]["mean"] < 0.06
    assert s.frame == rec.frame_count - 1


def _bridging_and_hold(rec: Recording, s: TrackingSession) -> tuple[float, float]:
    est = s.estimates()
    m = evaluate(est, rec.ground_truth)
    # holding each landmark's last measurement before the occlusion, against the same truth
    truth = np.asarray(rec.ground_truth.positions)  # (T, markers, 3)
    frames = np.arange(OCCLUDED.start, OCCLUDED.stop)
    last = est.measurement[OCCLUDED.start - 1]
    ok = np.isfinite(last[:, 0])
    # the marker each landmark follows: the nearest true marker at the last measured frame
    d = np.linalg.norm(truth[OCCLUDED.start - 1][None] - last[ok][:, None], axis=2)
    near = np.argmin(d, axis=1)
    held = np.linalg.norm(truth[frames][:, near] - last[ok][None], axis=2)
    return m["occlusion_bridging_error_mm"]["mean"], float(held.mean())


def test_an_occlusion_is_bridged_far_better_than_holding(
        with_ecg: tuple[Recording, TrackingSession],
        without_ecg: tuple[Recording, TrackingSession]) -> None:
    for rec, s in (with_ecg, without_ecg):
        bridged, held = _bridging_and_hold(rec, s)
        assert held > 0.8  # the heart moves: holding is far off
        assert bridged < 0.35 * held, (bridged, held)


def test_asking_for_the_pressure_on_a_recording_without_it_fails_in_one_line(
        no_pressure_dir: Path) -> None:
    rec = load_recording(no_pressure_dir)
    try:
        with pytest.raises(TrackingError) as e:
            TrackingSession(rec, TrackingConfig(load="pressure"))
    finally:
        rec.close()
    msg = str(e.value)
    assert "\n" not in msg and "pressure" in msg and "--load latent" in msg


def _fundamental_phase(s: TrackingSession) -> float:
    lat, kf = s.latent, s.kf
    assert lat is not None and kf is not None
    ls = lat.system.load_slice_internal
    return float(np.angle(lat.system.load.phasors(kf.x_internal[ls], 0)[0]))


def test_the_ecg_locks_the_rate_and_the_phase(
        with_ecg: tuple[Recording, TrackingSession]) -> None:
    rec, s = with_ecg
    lat = s.latent
    assert lat is not None and lat.has_ecg and lat.ecg_rate_hz is not None
    k = s.frame
    tracker = s._loop.load_tracker
    assert tracker is not None
    # the heart rate is the ECG's last RR interval
    assert np.isclose(tracker.rates_hz[0], lat.ecg_rate_hz[k])
    assert 1.0 < tracker.rates_hz[0] < 1.4  # 72 bpm, beats varying
    # the heartbeat's phase sits where the window placed the R-peak
    assert lat.ecg_phase_rad is not None
    want = lat.ecg_phase_rad[k] + lat.ecg_offset_rad
    err = np.angle(np.exp(1j * (_fundamental_phase(s) - want)))
    assert abs(err) < 0.35


def test_rewind_restores_the_tracked_rate(
        without_ecg: tuple[Recording, TrackingSession]) -> None:
    rec, s = without_ecg
    assert s.latent is not None and not s.latent.has_ecg
    tracker = s._loop.load_tracker
    assert tracker is not None
    end_rate = tracker.rates_hz.copy()
    end_x = s.kf.x.copy()  # type: ignore[union-attr]
    k = s.first_tracked_frame + 35
    s.rewind(k + 1)  # the state after frame k again
    rate_k = s._loop.load_tracker.rates_hz.copy()  # type: ignore[union-attr]
    assert s.frame == k
    assert not np.allclose(rate_k, end_rate, rtol=1e-6, atol=0)  # the rate moved since
    s.run()
    # tracked again from the restored rate: the same end, bit for bit
    assert np.array_equal(s._loop.load_tracker.rates_hz, end_rate)  # type: ignore[union-attr]
    assert np.array_equal(s.kf.x, end_x)  # type: ignore[union-attr]


def test_track_on_a_recording_without_pressure_writes_estimates(
        no_pressure_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["track", str(no_pressure_dir), "--out", str(out), "--horizon", "5",
                 "--occlude", "110:170"]) == 0
    est = read_estimates(out / "estimates.npz")
    assert est.ahead_prediction is not None and est.ahead_prediction.shape[1] == 5
    tracked = est.phase == 1
    assert np.isfinite(est.estimate[tracked]).all()
    assert (out / "metrics.json").exists()
    # the pressure refused: one line, exit 2, nothing written
    capsys.readouterr()
    assert main(["track", str(no_pressure_dir), "--out", str(tmp_path / "p"),
                 "--load", "pressure"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert len(err) == 1 and "pressure" in err[0] and "--load latent" in err[0]
    assert not (tmp_path / "p").exists()


def test_the_search_windows_follow_the_predictions_own_errors(
        without_ecg: tuple[Recording, TrackingSession]) -> None:
    """The latent load's prediction is wider than its errors: the running ratio of the
    squared distances to their expectation settles below 1, and the windows take that
    share of the predicted variance: smaller windows, the same markers found in them."""
    from core.tracking.frame_step import measure_frame
    from core.tracking.loop import SPREAD_FLOOR, calibrated_spread

    rec, s = without_ecg
    ratio = s._loop.spread_ratio
    assert 0.0 < ratio < 0.6
    scale = calibrated_spread(ratio)
    assert scale == max(ratio, SPREAD_FLOOR)
    ctx, kf = s._context, s.kf
    assert ctx is not None and kf is not None
    k = s.frame
    r = s.history.last()
    assert r is not None and r.frame == k and not r.occluded
    got = [measure_frame(rec.images(k), ctx.rig, ctx.detector, ctx.corr_config,
                         r.prediction, r.prediction_cov, kf.R, [False] * ctx.rig.size,
                         ctx.measure_config, spread) for spread in (1.0, scale)]
    wide, narrow = (g.views[0].window_radius_px for g in got)
    assert narrow < 0.9 * wide
    found = [np.isfinite(g.measurement[:, 0]) for g in got]
    assert found[1].sum() >= found[0].sum() - 1 and found[1].mean() > 0.9


def test_the_spread_ratio_is_a_running_mean_of_the_accepted_distances() -> None:
    from core.tracking.loop import SPREAD_FLOOR, SPREAD_MEMORY, calibrated_spread, spread_ratio

    d2 = np.array([3.0, 6.0, 0.0, np.nan, 100.0])
    ok = np.array([True, True, True, True, False])  # the rejected one does not count
    r = spread_ratio(np.nan, d2, ok)
    assert r == pytest.approx(1.0)  # the first frame: its own mean of d^2 / 3
    r2 = spread_ratio(r, np.full(4, 0.3), np.ones(4, bool))
    assert r2 == pytest.approx((1 - SPREAD_MEMORY) * 1.0 + SPREAD_MEMORY * 0.1)
    assert spread_ratio(r2, d2[:2], ok[:2]) == r2  # fewer than three: unchanged
    assert calibrated_spread(np.nan) == 1.0  # nothing measured yet: the full prediction
    assert calibrated_spread(4.0) == 1.0  # a too narrow prediction keeps its own windows
    assert calibrated_spread(1e-4) == SPREAD_FLOOR
