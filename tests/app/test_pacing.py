"""Playback paced by the browsers: the pacer's round trips, and the worker drawing the frame
due once the browsers are ready."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from app.server import App
from app.viewer.pacing import SAMPLES, BrowserPacer
from app.viewer.playback import PlaybackState, PlaybackWorker


class FakeStorage:
    """A page's local storage whose reads are answered after ``delay_s``, or when the test
    releases them (``delay_s`` None)."""

    def __init__(self, delay_s: float | None = None) -> None:
        self.delay_s = delay_s
        self.asked = 0
        self.answers = threading.Semaphore(0)
        self.fail: str | None = None

    def get_item(self, key: str, timeout: float | None = None) -> str | None:
        self.asked += 1
        if self.fail is not None:
            raise RuntimeError(self.fail)
        if self.delay_s is not None:
            time.sleep(self.delay_s)
        elif not self.answers.acquire(timeout=timeout):
            raise TimeoutError("no answer")
        return None


class FakeClient:
    def __init__(self, delay_s: float | None = None) -> None:
        self.local_storage = FakeStorage(delay_s)


class FakeServer:
    def __init__(self, *delays: float | None) -> None:
        self.clients = {i: FakeClient(d) for i, d in enumerate(delays)}
        self.flushes = 0

    def get_clients(self) -> dict[int, FakeClient]:
        return dict(self.clients)

    def flush(self) -> None:
        self.flushes += 1


def wait_for(pred, timeout_s: float = 5.0) -> None:  # type: ignore[no-untyped-def]
    t_end = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < t_end, "did not get there"
        time.sleep(0.002)


def play_frames(pacer: BrowserPacer, n: int) -> None:
    """Send ``n`` frames, each once every page has answered the last round trip."""
    for _ in range(n):
        pacer.frame_sent()
        wait_for(lambda: pacer.outstanding() == 0)


PERIOD = 0.04  # s, the frame period the tests play at


def test_a_page_that_keeps_up_is_never_waited_for() -> None:
    server = FakeServer(0.005)  # answers within an eighth of a period
    pacer = BrowserPacer(server, max_lag_s=5.0)  # type: ignore[arg-type]
    play_frames(pacer, SAMPLES)
    assert server.flushes == SAMPLES  # each frame went out ahead of its round trip
    assert not pacer.holding(PERIOD)
    server.clients[0].local_storage.delay_s = None  # the next question stays open
    pacer.frame_sent()
    wait_for(lambda: server.clients[0].local_storage.asked == SAMPLES + 1)
    assert pacer.outstanding() == 1 and pacer.ready(PERIOD)
    server.clients[0].local_storage.answers.release()


def test_a_page_that_falls_behind_holds_playback_until_it_answers() -> None:
    server = FakeServer(0.06)  # one and a half periods
    pacer = BrowserPacer(server, max_lag_s=5.0)  # type: ignore[arg-type]
    play_frames(pacer, SAMPLES // 2)
    assert not pacer.holding(PERIOD)  # too few round trips to judge yet
    play_frames(pacer, 1)
    assert pacer.holding(PERIOD)
    storage = server.clients[0].local_storage
    storage.delay_s = None
    pacer.frame_sent()
    wait_for(lambda: storage.asked == SAMPLES // 2 + 2)
    assert not pacer.ready(PERIOD)
    # one question at a time, however many frames go out
    pacer.frame_sent()
    assert storage.asked == SAMPLES // 2 + 2 and pacer.outstanding() == 1
    storage.answers.release()
    wait_for(lambda: pacer.ready(PERIOD))
    # at a quarter of the speed the same page keeps up
    assert not pacer.holding(4 * PERIOD)


def test_holding_stops_once_the_page_catches_up() -> None:
    server = FakeServer(0.06)
    pacer = BrowserPacer(server, max_lag_s=5.0)  # type: ignore[arg-type]
    play_frames(pacer, SAMPLES)
    assert pacer.holding(PERIOD)
    server.clients[0].local_storage.delay_s = 0.025  # between the thresholds: still held
    play_frames(pacer, SAMPLES)
    assert pacer.holding(PERIOD)
    server.clients[0].local_storage.delay_s = 0.002
    play_frames(pacer, SAMPLES)
    assert not pacer.holding(PERIOD)


def test_the_fastest_page_paces_playback() -> None:
    server = FakeServer(0.06, 0.002)
    pacer = BrowserPacer(server, max_lag_s=5.0)  # type: ignore[arg-type]
    play_frames(pacer, SAMPLES)
    assert not pacer.holding(PERIOD)  # one page keeps up: nobody is waited for
    server.clients[1].local_storage.delay_s = 0.05
    play_frames(pacer, SAMPLES)
    assert pacer.holding(PERIOD)
    # both behind: the first to answer lets the next frame go
    for c in server.clients.values():
        c.local_storage.delay_s = None
    pacer.frame_sent()
    wait_for(lambda: pacer.outstanding() == 2)
    assert not pacer.ready(PERIOD)
    server.clients[1].local_storage.answers.release()
    wait_for(lambda: pacer.ready(PERIOD))
    assert pacer.outstanding() == 1
    server.clients[0].local_storage.answers.release()


def test_a_silent_page_stops_holding_playback_after_max_lag() -> None:
    server = FakeServer(0.06)
    pacer = BrowserPacer(server, max_lag_s=0.05)  # type: ignore[arg-type]
    play_frames(pacer, SAMPLES)
    storage = server.clients[0].local_storage
    storage.delay_s = None
    pacer.frame_sent()
    wait_for(lambda: pacer.outstanding() == 1)
    assert not pacer.ready(PERIOD)
    time.sleep(0.08)
    assert pacer.ready(PERIOD)
    storage.answers.release()


def test_a_page_that_leaves_is_forgotten_and_one_that_cannot_read_has_answered() -> None:
    server = FakeServer(0.06)
    pacer = BrowserPacer(server, max_lag_s=5.0)  # type: ignore[arg-type]
    play_frames(pacer, SAMPLES)
    storage = server.clients[0].local_storage
    storage.fail = "Failed to read localStorage: blocked"  # the page answered, with an error
    play_frames(pacer, 1)
    assert pacer.holding(PERIOD)
    storage.fail = "localStorage request failed: the client disconnected"
    del server.clients[0]
    pacer.frame_sent()
    assert pacer.ready(PERIOD) and not pacer.holding(PERIOD)


def test_without_pages_nothing_is_asked_and_playback_is_never_held() -> None:
    server = FakeServer()
    pacer = BrowserPacer(server)  # type: ignore[arg-type]
    pacer.frame_sent()
    assert server.flushes == 0 and pacer.ready(PERIOD)


def test_a_bad_lag_is_refused() -> None:
    with pytest.raises(ValueError, match="max_lag_s"):
        BrowserPacer(FakeServer(), max_lag_s=0.0)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- the worker


class Gate:
    """A ``ready`` test the test opens and closes; counts how often it was asked."""

    def __init__(self) -> None:
        self.open = True
        self.asked = 0

    def __call__(self, period_s: float) -> bool:
        self.asked += 1
        return self.open


@contextlib.contextmanager
def playing_from(first: int, frames: list[int], ready: Callable[[float], bool], *,
                 frame_count: int, fps: float, loop: bool = True, render_s: float = 0.0,
                 on_state: Callable[[PlaybackState], None] | None = None
                 ) -> Iterator[PlaybackWorker]:
    """A worker shown frame ``first``, appending the frames it draws (in ``render_s`` each)
    to ``frames``."""
    def render(k: int) -> None:
        frames.append(k)
        time.sleep(render_s)

    w = PlaybackWorker(render, lambda e: None, on_state, ready=ready)
    w.set_recording(frame_count=frame_count, fps=fps)
    w.set_loop(loop)
    w.start()
    try:
        w.seek(first)
        wait_for(lambda: frames == [first])
        yield w
    finally:
        w.stop()


def test_while_the_browsers_lag_the_frame_drawn_is_the_one_due_by_then() -> None:
    frames: list[int] = []
    gate = Gate()
    with playing_from(0, frames, gate, frame_count=1000, fps=100.0) as w:
        gate.open = False
        w.play()
        wait_for(lambda: gate.asked > 20)
        time.sleep(0.2)  # 20 frame periods pass with the browsers not ready
        assert frames == [0]
        gate.open = True
        wait_for(lambda: len(frames) >= 2)
        w.pause()
        # the frame due now, about 20 on, not frame 1: playback kept the recording's time
        assert frames[1] >= 15, frames[:5]
        assert frames == sorted(frames)


def test_with_the_browsers_ready_every_frame_is_drawn_in_order() -> None:
    frames: list[int] = []
    states: list[bool] = []
    # each frame takes twice its period to draw: late, but it never waited for the
    # browsers, so none is skipped
    with playing_from(0, frames, lambda period_s: True, frame_count=30, fps=200.0,
                      loop=False, render_s=0.01,
                      on_state=lambda s: states.append(s.playing)) as w:
        w.play()
        wait_for(lambda: states[-1:] == [False] and len(frames) > 1)
        assert frames == list(range(30))


def test_frames_skipped_at_the_end_still_show_the_last_frame_before_stopping() -> None:
    frames: list[int] = []
    gate = Gate()
    states: list[bool] = []
    with playing_from(5, frames, gate, frame_count=10, fps=100.0, loop=False,
                      on_state=lambda s: states.append(s.playing)) as w:
        gate.open = False
        w.play()
        time.sleep(0.15)  # frames 6..9 and beyond fall due
        gate.open = True
        wait_for(lambda: states[-1:] == [False] and len(frames) > 1)
        assert frames == [5, 9]


# ---------------------------------------------------------------------- the app


def test_the_app_holds_frames_for_a_page_that_falls_behind(small_recording: Path,
                                                           tmp_path: Path) -> None:
    a = App(small_recording, port=0, export_dir=tmp_path)
    a.start()
    try:
        wait_for(lambda: a.current_frame == 0)
        page = FakeServer(0.1)  # a page that answers 1.5 frame periods late at 0.5x
        pacer = BrowserPacer(page, max_lag_s=30.0)  # type: ignore[arg-type]
        play_frames(pacer, SAMPLES)
        page.clients[0].local_storage.delay_s = None  # now it answers when told
        a.pacer = pacer
        a.worker.set_speed(0.5)  # a frame every 67 ms of the 30 fps recording
        a.worker.set_loop(False)
        a.worker.play()
        wait_for(lambda: a.current_frame == 1)
        storage = page.clients[0].local_storage
        wait_for(lambda: storage.asked == SAMPLES + 1)
        time.sleep(0.4)  # six frames fall due; the page has not answered
        assert a.current_frame == 1
        storage.answers.release()
        wait_for(lambda: a.current_frame != 1)
        a.worker.pause()
        # the frame drawn is the one due by then (about 7; the last, 19, on a machine that
        # slept late), not the next one
        assert a.current_frame >= 5, a.current_frame
    finally:
        a.stop()
