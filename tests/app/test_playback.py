from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import pytest

from app.viewer.playback import PlaybackState, PlaybackWorker


class Recorder:
    """Collects what the worker does, for the tests to wait on."""

    def __init__(self, fail_at: int | None = None) -> None:
        self.frames: list[int] = []
        self.threads: set[str] = set()
        self.errors: list[BaseException] = []
        self.states: list[PlaybackState] = []
        self.fail_at = fail_at
        self.cond = threading.Condition()

    def render(self, k: int) -> None:
        if k == self.fail_at:
            raise RuntimeError(f"cannot draw frame {k}")
        with self.cond:
            self.frames.append(k)
            self.threads.add(threading.current_thread().name)
            self.cond.notify_all()

    def on_error(self, e: BaseException) -> None:
        with self.cond:
            self.errors.append(e)
            self.cond.notify_all()

    def on_state(self, s: PlaybackState) -> None:
        with self.cond:
            self.states.append(s)
            self.cond.notify_all()

    def wait(self, pred: Callable[[], bool], timeout_s: float = 10.0) -> None:
        with self.cond:
            assert self.cond.wait_for(pred, timeout_s), "the worker did not get there"


@pytest.fixture
def rec() -> Recorder:
    return Recorder()


@pytest.fixture
def worker(rec: Recorder) -> Iterator[PlaybackWorker]:
    w = PlaybackWorker(rec.render, rec.on_error, rec.on_state)
    w.set_recording(frame_count=10, fps=500.0)
    w.start()
    yield w
    w.stop()


def test_seek_renders_that_frame_in_the_worker_thread(worker: PlaybackWorker,
                                                      rec: Recorder) -> None:
    worker.seek(4)
    rec.wait(lambda: rec.frames == [4])
    assert rec.threads == {"playback"}
    worker.seek(99)  # clipped to the last frame
    rec.wait(lambda: rec.frames[-1] == 9)
    assert worker.state().frame == 9


def test_playing_shows_every_frame_in_order_and_loops(worker: PlaybackWorker,
                                                     rec: Recorder) -> None:
    worker.seek(0)
    rec.wait(lambda: rec.frames == [0])
    worker.play()
    rec.wait(lambda: len(rec.frames) >= 25)
    worker.pause()
    seq = rec.frames[:25]
    assert seq == [k % 10 for k in range(25)]
    assert rec.states[-1].playing is False


def test_without_loop_playing_stops_at_the_end(worker: PlaybackWorker, rec: Recorder) -> None:
    worker.set_loop(False)
    worker.seek(6)
    rec.wait(lambda: rec.frames == [6])
    worker.play()
    rec.wait(lambda: bool(rec.states) and not rec.states[-1].playing
             and rec.states[-1].frame == 9)
    assert rec.frames == [6, 7, 8, 9]
    assert not worker.state().playing
    worker.play()  # at the end: starts over
    rec.wait(lambda: rec.frames[-1] == 9 and 0 in rec.frames)
    assert rec.frames[4:] == list(range(10))


def test_step_pauses_and_moves(worker: PlaybackWorker, rec: Recorder) -> None:
    worker.seek(0)
    rec.wait(lambda: rec.frames == [0])
    worker.step(-1)  # looping: wraps to the last frame
    rec.wait(lambda: rec.frames[-1] == 9)
    worker.set_loop(False)
    worker.step(+1)  # not looping: stays at the end
    worker.step(-3)
    rec.wait(lambda: rec.frames[-1] == 6)
    assert not worker.state().playing


def test_steps_while_a_frame_draws_each_count() -> None:
    """A click on Forward while the worker draws frame k steps to k+1, not to k again."""
    drawing = threading.Event()
    release = threading.Event()
    frames: list[int] = []

    def render(k: int) -> None:
        frames.append(k)
        if k == 1:
            drawing.set()
            assert release.wait(10.0)

    w = PlaybackWorker(render, lambda e: None)
    w.set_recording(frame_count=10, fps=30.0)
    w.start()
    try:
        w.seek(0)
        w.step(+1)
        assert drawing.wait(10.0)  # frame 1 is being drawn
        w.step(+1)
        w.step(+1)
        release.set()
        t_end = time.monotonic() + 10.0
        while w.state().frame != 3 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert w.state().frame == 3
        assert frames[-1] == 3 and 1 in frames
    finally:
        w.stop()


def test_a_failing_frame_pauses_and_reports(rec: Recorder) -> None:
    rec.fail_at = 3
    w = PlaybackWorker(rec.render, rec.on_error, rec.on_state)
    w.set_recording(10, 500.0)
    w.start()
    try:
        w.seek(0)
        w.play()
        rec.wait(lambda: bool(rec.errors))
        assert "frame 3" in str(rec.errors[0])
        rec.wait(lambda: not w.state().playing)
        assert rec.frames == [0, 1, 2]
        w.seek(5)  # the thread survived
        rec.wait(lambda: rec.frames[-1] == 5)
    finally:
        w.stop()


def test_tasks_run_in_order_in_the_worker(worker: PlaybackWorker, rec: Recorder) -> None:
    done: list[tuple[int, str]] = []
    for i in range(3):
        worker.submit(lambda i=i: done.append((i, threading.current_thread().name)))
    worker.submit(lambda: 1 / 0)
    rec.wait(lambda: bool(rec.errors))
    assert done == [(0, "playback"), (1, "playback"), (2, "playback")]
    assert isinstance(rec.errors[0], ZeroDivisionError)


def test_playback_follows_the_frame_rate() -> None:
    """At 50 fps, 10 frames take at least 9 frame periods (never faster than asked)."""
    rec = Recorder()
    w = PlaybackWorker(rec.render, rec.on_error, rec.on_state)
    w.set_recording(10, 50.0)
    w.set_loop(False)
    w.start()
    try:
        w.seek(0)
        rec.wait(lambda: rec.frames == [0])
        t0 = time.monotonic()
        w.play()
        rec.wait(lambda: bool(rec.states) and not rec.states[-1].playing)
        assert time.monotonic() - t0 >= 9 / 50.0 - 1e-3
    finally:
        w.stop()


def test_bad_arguments_are_refused(worker: PlaybackWorker) -> None:
    with pytest.raises(ValueError, match="speed"):
        worker.set_speed(0.0)
    with pytest.raises(ValueError, match="frame_count"):
        worker.set_recording(0, 30.0)
