"""Real-time scheduling of the live threads (core.live.realtime): threads started inside
the block run under SCHED_FIFO, the caller gets its own policy back, and a system that does
not grant it leaves everything at normal priority and says why."""

from __future__ import annotations

import dataclasses
import errno
import os
import threading
from pathlib import Path

import pytest

from core.data import load_recording
from core.data.live_recording import LiveRecording
from core.data.live_signals import ReplaySignal
from core.data.live_sources import ReplaySource
from core.data.recording import RecordingWriter
from core.live.realtime import (
    Realtime,
    normal_priority,
    process_realtime,
    realtime_threads,
    thread_policy,
)
from core.live.runner import LiveRunner, RunnerConfig
from core.tracking import TrackingConfig
from tests.live.test_runner import Sink, _quick_runner, _run_to_end

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "standard"


def _fifo_granted() -> bool:
    """Whether this system lets a thread take SCHED_FIFO (tried in a thread of its own)."""
    got: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            got.append(True)
        except OSError:
            got.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return got[0]


needs_fifo = pytest.mark.skipif(not hasattr(os, "SCHED_FIFO") or not _fifo_granted(),
                                reason="this system does not grant SCHED_FIFO")


def _policy_in_new_thread() -> tuple[int, int]:
    got: list[tuple[int, int]] = []
    t = threading.Thread(target=lambda: got.append(thread_policy()))
    t.start()
    t.join()
    return got[0]


@needs_fifo
def test_threads_started_inside_run_under_fifo_and_the_caller_gets_its_policy_back() -> None:
    before = thread_policy()
    with realtime_threads(12) as rt:
        assert rt == Realtime(12, True)
        inside = _policy_in_new_thread()
    assert inside == (os.SCHED_FIFO, 12)
    assert thread_policy() == before
    assert _policy_in_new_thread() == before  # threads started after: as before
    assert "real-time priority 12" in rt.describe()


@needs_fifo
def test_the_whole_process_lower_and_the_live_threads_above_it_then_as_before() -> None:
    """heart-tracker live: the process's threads (the app's) at 1, those the runner starts
    at its priority; at the end every thread that was there before has its policy back."""
    ready, done = threading.Event(), threading.Event()
    before_thread: list[int] = []

    def app_thread() -> None:  # started before, idle: as the app's server
        before_thread.append(threading.get_native_id())
        ready.set()
        done.wait(10.0)

    t = threading.Thread(target=app_thread)
    t.start()
    ready.wait(5.0)
    tid = before_thread[0]
    caller = thread_policy()
    other = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
    try:
        with process_realtime(1) as rt:
            assert rt == Realtime(1, True)
            assert thread_policy() == (os.SCHED_FIFO, 1)
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO
            assert os.sched_getparam(tid).sched_priority == 1
            assert _policy_in_new_thread() == (os.SCHED_FIFO, 1)  # started inside: too
            with realtime_threads(10):
                assert _policy_in_new_thread() == (os.SCHED_FIFO, 10)
            assert thread_policy() == (os.SCHED_FIFO, 1)  # the caller back at 1
        assert thread_policy() == caller
        assert (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority) == other
        assert _policy_in_new_thread() == caller
    finally:
        done.set()
        t.join()


def test_the_whole_process_not_granted_or_not_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    before = thread_policy()
    with process_realtime(0) as rt:
        assert thread_policy() == before
    assert rt == Realtime(0, False)
    with pytest.raises(ValueError, match="1..99"), process_realtime(100):
        pass

    def refuse(*args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with process_realtime(1) as rt:
        assert thread_policy() == before
    assert not rt.granted and rt.reason == "Operation not permitted"


def test_priority_zero_asks_for_nothing() -> None:
    before = thread_policy()
    with realtime_threads(0) as rt:
        assert _policy_in_new_thread() == before
    assert rt == Realtime(0, False) and "normal priority" in rt.describe()


@pytest.mark.parametrize("priority", [-1, 100])
def test_a_priority_out_of_range_is_refused(priority: int) -> None:
    with pytest.raises(ValueError, match="1..99"), realtime_threads(priority):
        pass


def test_not_granted_leaves_normal_priority_and_says_why(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    before = thread_policy()
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with realtime_threads(10) as rt:
        assert _policy_in_new_thread() == before
    assert not rt.granted and rt.reason == "Operation not permitted"
    assert "not granted (Operation not permitted)" in rt.describe()
    assert "rtprio" in rt.describe() and "--rt-priority 0" in rt.describe()
    assert rt.as_json() == {"priority": 10, "granted": False,
                            "reason": "Operation not permitted"}


@needs_fifo
def test_the_runner_s_live_threads_run_at_its_priority_the_recorder_s_not(
        tmp_path: Path) -> None:
    rec = load_recording(SAMPLE)
    try:
        live = LiveRecording(rec.cameras, rec.fps, 60, markers=rec.markers)
        rig = [dataclasses.replace(c, frames=f"camera{i}.avi")
               for i, c in enumerate(rec.cameras)]
        writer = RecordingWriter(tmp_path / "rec", fps=rec.fps, cameras=rig,
                                 markers=rec.markers, fourcc="HFYU")
        runner = LiveRunner(live, ReplaySource(rec, stop=60), ReplaySignal(rec),
                            tracking=TrackingConfig(identify_parameters=False,
                                                    carrier_motion=False),
                            config=RunnerConfig(rt_priority=7), recorder=writer)
        caller = thread_policy()
        runner.start()
        try:
            assert runner.realtime == Realtime(7, True)
            threads = {t.name: t for t in threading.enumerate()}
            # (the runner's own thread initializes at normal priority first: the test below)
            live_threads = ["live-grouper", "live-camera-0", "live-camera-1", "live-camera-2"]
            for name in live_threads:
                tid = threads[name].native_id
                assert tid is not None
                assert os.sched_getscheduler(tid) == os.SCHED_FIFO, name
                assert os.sched_getparam(tid).sched_priority == 7, name
            recorder = threads["live-recorder"].native_id
            assert recorder is not None and os.sched_getscheduler(recorder) == caller[0]
            assert thread_policy() == caller
        finally:
            runner.stop()
            runner.finish()
    finally:
        rec.close()


@needs_fifo
def test_normal_priority_for_a_block_of_a_real_time_thread() -> None:
    got: list[tuple[int, int]] = []

    def work() -> None:
        got.append(thread_policy())
        with normal_priority():
            got.append(thread_policy())
        got.append(thread_policy())

    with realtime_threads(6):
        t = threading.Thread(target=work)
        t.start()
    t.join()
    assert got == [(os.SCHED_FIFO, 6), (os.SCHED_OTHER, 0), (os.SCHED_FIFO, 6)]
    before = thread_policy()
    with normal_priority():  # a thread at normal priority: nothing changes
        assert thread_policy() == before


@needs_fifo
def test_the_runner_initializes_at_normal_priority_and_tracks_at_its_own(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The initialization (seconds of identification) would hold a core from every normal
    program at real-time priority; no frame waits on it, so it runs at normal priority."""
    seen: dict[str, tuple[int, int]] = {}
    initialize, track = LiveRunner._initialize, LiveRunner._track

    def spy_initialize(self: LiveRunner) -> bool:
        seen["initialize"] = thread_policy()
        return initialize(self)

    def spy_track(self: LiveRunner) -> None:
        seen["track"] = thread_policy()
        track(self)

    monkeypatch.setattr(LiveRunner, "_initialize", spy_initialize)
    monkeypatch.setattr(LiveRunner, "_track", spy_track)
    rec = load_recording(SAMPLE)
    live = LiveRecording(rec.cameras, rec.fps, 120, markers=rec.markers)
    runner = _quick_runner(live, ReplaySource(rec, speed=4.0, stop=120), rec, Sink(),
                           RunnerConfig(rt_priority=8))
    _run_to_end(runner, rec)
    assert seen == {"initialize": (os.SCHED_OTHER, 0), "track": (os.SCHED_FIFO, 8)}
