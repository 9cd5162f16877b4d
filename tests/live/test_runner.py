"""The live runner on a replay of the sample: initialization on the first beats, camera
faults (one camera, every camera), what the sinks get, and the recorded run tracked offline
to the same estimates."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.data import load_recording
from core.data.live_recording import LiveRecording
from core.data.live_signals import ReplaySignal
from core.data.live_sources import CameraDrop, CameraThreads, ReplaySource
from core.data.recording import RecordingWriter
from core.live import LiveFrame
from core.live.runner import LiveRunner, RunnerConfig, frame_to_track
from core.tracking import TrackingConfig, TrackingSession

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "standard"
FRAMES = 120
# camera 1 off for frames 90..98, every camera for frames 105..110 (30 fps)
DROPS = (CameraDrop(1, 3.0, 3.3), CameraDrop(None, 3.5, 3.7))
CAM1_OFF = range(90, 99)
ALL_OFF = range(105, 111)
CONFIG = TrackingConfig(identify_parameters=False, carrier_motion=False, horizon=5)


class Sink:
    """Every call, in order."""

    def __init__(self) -> None:
        self.log: list[tuple[str, Any]] = []
        self.frames: list[LiveFrame] = []
        self.patches = 0
        self.closed = False

    def publish(self, frame: LiveFrame) -> None:
        self.frames.append(frame)
        self.log.append(("frame", frame.frame))

    def publish_status(self, status: str, detail: str = "") -> None:
        self.log.append(("status", (status, detail)))

    def publish_patch(self, vertices_mm: np.ndarray, faces: np.ndarray) -> None:
        assert vertices_mm.ndim == 2 and vertices_mm.shape[1] == 3
        assert faces.max() < vertices_mm.shape[0]
        self.patches += 1

    def close(self) -> None:
        self.closed = True


class FailingSink(Sink):
    def publish(self, frame: LiveFrame) -> None:
        raise RuntimeError("a broken client")


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    rec = load_recording(SAMPLE)
    folder = tmp_path_factory.mktemp("live") / "recorded"
    rig = [dataclasses.replace(c, frames=f"camera{i}.avi") for i, c in enumerate(rec.cameras)]
    writer = RecordingWriter(folder, fps=rec.fps, cameras=rig, markers=rec.markers,
                             fourcc="HFYU")
    live = LiveRecording(rec.cameras, rec.fps, FRAMES, markers=rec.markers)
    source = ReplaySource(rec, speed=4.0, drops=DROPS, stop=FRAMES)
    sink, failing = Sink(), FailingSink()
    notices: list[str] = []
    runner = LiveRunner(live, source, ReplaySignal(rec), [failing, sink], tracking=CONFIG,
                        config=RunnerConfig(max_queue=None), recorder=writer,
                        on_notice=notices.append)
    runner.start()
    assert runner.wait(240.0)
    runner.finish()
    rec.close()
    assert runner.error is None, runner.error
    return {"runner": runner, "sink": sink, "folder": folder, "notices": notices,
            "failing": failing}


@pytest.mark.slow
def test_initializes_on_the_first_beats_then_tracks_every_frame(run) -> None:
    runner, sink = run["runner"], run["sink"]
    a, b = runner.init_window
    assert 0 <= a < b < FRAMES
    assert [f.frame for f in sink.frames] == list(range(b, FRAMES))  # caught up, none skipped
    assert runner.stats.frames_skipped == 0 and runner.stats.frames_tracked == FRAMES - b
    assert sink.log[0] == ("status", ("initializing",
                                      "waiting for 2 heartbeats to initialize on"))
    assert sink.log[-1][0] == "status" and sink.log[-1][1][0] == "stopped"
    assert sink.closed and sink.patches >= 1
    est = runner.estimates()
    for f in sink.frames:
        row = est.estimate[f.frame][np.isin(est.landmark_id, f.landmark_ids)]
        np.testing.assert_array_equal(f.positions_mm, row)
        np.testing.assert_array_equal(f.valid, np.isfinite(
            est.measurement[f.frame][np.isin(est.landmark_id, f.landmark_ids)][:, 0]))
        assert f.horizon_frames == 5 and f.ahead_mm is not None
        assert f.ahead_mm.shape == f.positions_mm.shape
        assert np.all(f.sigma3_mm > 0)


@pytest.mark.slow
def test_a_broken_sink_does_not_stop_tracking(run) -> None:
    assert any("sink FailingSink failed (a broken client)" in n for n in run["notices"])
    assert len(run["sink"].frames) == run["runner"].stats.frames_tracked


@pytest.mark.slow
def test_one_camera_stopped_tracking_goes_on_with_two(run) -> None:
    frames = {f.frame: f for f in run["sink"].frames}
    for k in CAM1_OFF:
        f = frames[k]
        assert f.cameras_live == (True, False, True)
        assert f.status == "tracking" and f.valid.mean() > 0.5
    i = run["sink"].log.index(("frame", CAM1_OFF.start))
    assert run["sink"].log[i - 1] == ("status", (
        "tracking", "camera 1 (cam1) stopped delivering; tracking with cameras 0, 2"))
    back = [frames[k] for k in range(CAM1_OFF.stop, ALL_OFF.start)]
    assert all(f.cameras_live == (True, True, True) for f in back[1:])


@pytest.mark.slow
def test_every_camera_stopped_predicts_with_growing_covariance(run) -> None:
    frames = {f.frame: f for f in run["sink"].frames}
    log = run["sink"].log
    i = log.index(("frame", ALL_OFF.start))
    assert log[i - 1][1][0] == "predicting only"
    sig = []
    for k in ALL_OFF:
        f = frames[k]
        assert f.status == "predicting only" and f.cameras_live == (False,) * 3
        assert not f.valid.any()
        sig.append(f.sigma3_mm)
    sig = np.array(sig)
    assert np.all(np.diff(sig, axis=0) > 0)  # every landmark's uncertainty grows
    # never a stale position: the prediction moves with the heart
    pos = np.array([frames[k].positions_mm for k in ALL_OFF])
    assert np.all(np.linalg.norm(np.diff(pos, axis=0), axis=2).max(axis=1) > 1e-3)
    after = frames[ALL_OFF.stop]
    assert after.status == "tracking" and after.valid.mean() > 0.5
    assert after.cameras_live == (True, True, True)
    assert log[log.index(("frame", ALL_OFF.stop)) - 1] == ("status", ("tracking", ""))


@pytest.mark.slow
def test_recorded_run_tracks_offline_to_the_same_estimates(run) -> None:
    runner = run["runner"]
    rec = load_recording(run["folder"])
    try:
        assert rec.frame_count == FRAMES
        assert rec.metadata["live"]["init_frames"] == list(runner.init_window)
        session = TrackingSession(rec, dataclasses.replace(CONFIG,
                                                           init_frames=runner.init_window))
        session.start_initialization()
        session.run()
        offline = session.estimates()
    finally:
        rec.close()
    live = runner.estimates()
    np.testing.assert_array_equal(live.landmark_id, offline.landmark_id)
    np.testing.assert_allclose(live.estimate, offline.estimate, rtol=0, atol=1e-9)
    np.testing.assert_allclose(live.ahead_prediction, offline.ahead_prediction, rtol=0,
                               atol=1e-9)
    np.testing.assert_allclose(live.estimate_cov, offline.estimate_cov, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.isfinite(live.measurement),
                                  np.isfinite(offline.measurement))


@pytest.mark.parametrize("k, newest, max_queue, backlog, expected", [
    (10, 10, 3, 0, 10),     # nothing waits behind
    (10, 12, 3, 0, 10),     # three wait: within the queue
    (10, 13, 3, 0, 13),     # four wait: skip to the newest
    (10, 40, None, 0, 10),  # never skip
    (10, 40, 3, 30, 10),    # catching up the initialization's backlog
    (10, 45, 3, 30, 45),    # fell further behind than the backlog
])
def test_skips_to_the_newest_when_behind(k: int, newest: int, max_queue: int | None,
                                         backlog: int, expected: int) -> None:
    assert frame_to_track(k, newest, max_queue, backlog=backlog) == expected


class BurstSource(CameraThreads):
    """The sample's frames: the first ``steady`` at 120 fps, then (once the runner has
    tracked them all) the next ``burst`` at once, as a rig does after a stall. Its frames
    carry their index, so grouping them waits on no clock (as a replay's)."""

    group_wait_s = math.inf

    def __init__(self, rec: Any, steady: int, burst: int) -> None:
        super().__init__(rec.camera_count, rec.fps * 4)
        self.rec, self.steady, self.burst = rec, steady, burst
        self.runner: LiveRunner | None = None
        self._next = [0] * rec.camera_count

    def _read(self, camera: int) -> tuple[np.ndarray, int | None] | None:
        k = self._next[camera]
        if k >= self.steady + self.burst:
            return None
        self._next[camera] = k + 1
        if k < self.steady:
            self._stop.wait(1.0 / self.fps)
        elif k == self.steady:  # wait until every steady frame is tracked
            while not self._stop.is_set():
                s = None if self.runner is None else self.runner.session
                if s is not None and s.frame >= self.steady - 1:
                    break
                self._stop.wait(0.01)
        return self.rec.image(camera, k), k


def _quick_runner(live: LiveRecording, source: CameraThreads, rec: Any, sink: Sink,
                  config: RunnerConfig) -> LiveRunner:
    """A runner on the sample's pressure, initialized on frames 0-29 with the prior
    parameters (what is under test is the runner, not the identification)."""
    return LiveRunner(live, source, ReplaySignal(rec), [sink],
                      tracking=TrackingConfig(identify_parameters=False, carrier_motion=False,
                                              init_frames=(0, 30)),
                      config=config)


def _run_to_end(runner: LiveRunner, rec: Any) -> None:
    """Run until the source ends, then close the recording; the run must not have failed."""
    try:
        runner.start()
        assert runner.wait(240.0)
        runner.finish()
    finally:
        rec.close()
    assert runner.error is None, runner.error


@pytest.mark.slow
def test_falling_behind_skips_to_the_newest_frame() -> None:
    rec = load_recording(SAMPLE)
    steady, burst = 50, 30
    source = BurstSource(rec, steady, burst)
    live = LiveRecording(rec.cameras, rec.fps, steady + burst, markers=rec.markers)
    sink = Sink()
    runner = _quick_runner(live, source, rec, sink, RunnerConfig(max_queue=3))
    source.runner = runner
    _run_to_end(runner, rec)
    published = [f.frame for f in sink.frames]
    assert published[0] == 30 and published[-1] == steady + burst - 1
    assert list(range(30, steady)) == published[:steady - 30]  # steady: every frame
    skipped = sorted(set(range(steady, steady + burst)) - set(published))
    assert runner.stats.frames_skipped == len(skipped) > 0
    assert runner.stats.frames_tracked == len(published)
    est = runner.estimates()
    assert est.occluded[skipped].all() and not est.occluded[published].any()
    assert np.isfinite(est.estimate[skipped]).all()  # predicted, never left empty
    # after a skip the newest frame is tracked: never more than max_queue frames behind it
    gaps = np.diff(published)
    assert gaps.max() > 3


@pytest.mark.slow
def test_a_backlog_not_caught_up_in_time_is_skipped() -> None:
    """With no time to catch up the initialization's backlog (``catch_up_s=0``), tracking
    skips from the window's end to the newest frame: the frames between are predicted and
    counted as skipped, none of them published."""
    rec = load_recording(SAMPLE)
    source = ReplaySource(rec, speed=8.0, stop=90)
    live = LiveRecording(rec.cameras, rec.fps, 90, markers=rec.markers)
    sink = Sink()
    runner = _quick_runner(live, source, rec, sink, RunnerConfig(max_queue=3, catch_up_s=0.0))
    _run_to_end(runner, rec)
    published = [f.frame for f in sink.frames]
    assert published and published[0] > 30 + 3
    assert runner.stats.frames_skipped >= published[0] - 30
    est = runner.estimates()
    assert est.occluded[30:published[0]].all()



def test_an_ecg_gives_the_live_latent_load_its_beat_phase(tmp_path: Path) -> None:
    """Without pressure, with an ECG arriving frame by frame (a synthetic recording's lead):
    the frames tracked take their beat phase from the R-peaks found as the lead arrives
    (``refresh_ecg``, as the runner calls it every ECG_REFRESH_FRAMES frames): the phases
    of the whole lead, R-peaks at least ECG_DELAY_S old, as offline. Left at the
    initialization's R-peaks, the phases run on from the last RR interval and part from the
    lead's. The runner puts every frame's sample into the live recording."""
    from core.data.live_groups import FrameGroup
    from core.data.live_signals import SignalSource
    from core.data.synth import write_scenario
    from core.live.runner import ECG_REFRESH_FRAMES
    from core.tracking.latent_session import causal_ecg_phase, ecg_peak_times
    from tests.tracking.conftest import SHORT

    rec = load_recording(write_scenario(tmp_path / "rec", SHORT, seed=3))
    n, a = rec.frame_count, 75
    cfg = TrackingConfig(identify_parameters=False, carrier_motion=False, load="latent",
                         init_frames=(0, a))
    sessions = []
    for refresh in (True, False):
        live = LiveRecording(rec.cameras, rec.fps, n, markers=rec.markers, ecg=True)
        for k in range(n):
            live.append(FrameGroup(k, float(k), tuple(rec.images(k))), math.nan,
                        float(rec.signals.ecg_mv[k]))
            if k == a:
                s = TrackingSession(live, cfg, history_frames=None)
                s.start_initialization()
            if k > a:
                if refresh and k % ECG_REFRESH_FRAMES == 0:
                    assert s.refresh_ecg(live.signals_until(live.arrived))
                s.step()
        sessions.append(s)
    phase, rate = causal_ecg_phase(rec.signals.time_s, ecg_peak_times(rec.signals))
    tracked = np.arange(a + ECG_REFRESH_FRAMES + 1, n)
    assert np.isfinite(phase[tracked]).all()
    fresh, frozen = (s.latent for s in sessions)
    assert fresh is not None and frozen is not None and fresh.has_ecg

    def off(lat: Any) -> np.ndarray:  # wrapped: the loop aligns the phase modulo 2 pi
        return np.abs(np.angle(np.exp(1j * (lat.ecg_phase_rad[tracked] - phase[tracked]))))

    at = tracked % ECG_REFRESH_FRAMES == 0  # refreshed with the frame just arrived
    np.testing.assert_allclose(fresh.ecg_phase_rad[tracked[at]], phase[tracked[at]],
                               atol=1e-9)
    np.testing.assert_allclose(fresh.ecg_rate_hz[tracked[at]], rate[tracked[at]])
    assert off(fresh).max() < 0.4  # between refreshes: from the last RR interval (0.30)
    assert off(frozen).max() > 2 * off(fresh).max()
    assert np.median(off(frozen)) > 5 * max(np.median(off(fresh)), 1e-3)

    # the runner: each frame's ECG sample into the live recording, the stream's describe
    live = LiveRecording(rec.cameras, rec.fps, n, markers=rec.markers, ecg=True)
    ecg = ReplaySignal(rec, "ECG")
    assert ecg.has_signal and ecg.describe() == "the recording's ECG"
    assert not SignalSource("ECG").has_signal and SignalSource("ECG").describe() == "no ECG"
    runner = LiveRunner(live, ReplaySource(rec, speed=4.0), SignalSource(), [Sink()],
                        tracking=cfg, config=RunnerConfig(max_queue=None), ecg=ecg)
    _run_to_end(runner, rec)
    np.testing.assert_array_equal(live.signals.ecg_mv, np.round(rec.signals.ecg_mv, 6))
    assert runner.session is not None and runner.session.latent is not None
    assert runner.session.latent.has_ecg
    with pytest.raises(ValueError, match="ecg=True"):
        LiveRunner(LiveRecording(rec.cameras, rec.fps, n), ReplaySource(rec),
                   SignalSource(), ecg=ecg)
