"""The app's worker thread: playback timing, frame rendering and queued tasks.

Everything that touches the loaded recording and the scene runs in this one thread: viser
callbacks only *ask* (seek, play, open a recording, export) and return at once. That keeps
heavy work (decoding, JPEG encoding, later a tracking step) off viser's threads and makes the
order of actions well defined without locks around the recording.

Timing: while playing, frame ``k + 1`` is due ``1 / (fps * speed)`` after frame ``k`` was
due. When rendering is slower than the frame period the player runs as fast as it can,
leaving ``MIN_GAP_S`` between frames for viser's thread, and does not try to catch up with a
burst afterwards. Given a ``ready`` test (whether the browsers can take the next frame, see
:mod:`app.viewer.pacing`), a due frame waits until it passes, and the frame then drawn is
the one due by then: frames the browsers could not have shown are not drawn, and playback
keeps the recording's time (only then: a late frame that did not wait is drawn as before).
A tracking session still sees every frame: it steps through those not drawn. The achieved
rate is measured (:attr:`PlaybackWorker.shown_fps`).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

SPEEDS: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)

SHOWN_WINDOW_S = 2.0
"""The window over which :attr:`PlaybackWorker.shown_fps` counts frames, s (frames drawn
before a pause would otherwise lower the rate of a slow playback)."""

READY_POLL_S = 0.002
"""How often a due frame checks again whether the browsers are ready, s."""

MIN_GAP_S = 0.005
"""Idle time left between two frames even when rendering is too slow for the rate asked,
s: it keeps viser's own thread (and the browsers' messages) served."""


@dataclass(frozen=True)
class PlaybackState:
    """A consistent snapshot of the player.

    Attributes
    ----------
    frame : int
        Last frame rendered (-1 before the first).
    playing : bool
        Whether frames advance on their own.
    speed : float
        Playback speed factor (1.0 = the recording's frame rate).
    loop : bool
        Whether playing wraps around at the end.
    frame_count : int
        Frames of the current recording.
    fps : float
        The recording's frame rate, frames per second.
    """

    frame: int
    playing: bool
    speed: float
    loop: bool
    frame_count: int
    fps: float


class PlaybackWorker:
    """A thread that plays frames and runs queued tasks, one at a time.

    Parameters
    ----------
    render : callable (int) -> None
        Draws frame ``k`` (called in the worker thread).
    on_error : callable (BaseException) -> None
        Told about an exception raised by ``render`` or a task (worker thread); playback
        pauses after a rendering error.
    on_state : callable (PlaybackState) -> None, optional
        Told whenever ``playing`` changes (worker thread).
    ready : callable (float) -> bool, optional
        While playing, a due frame waits until ``ready(frame period, s)`` is true; then the
        frame due by then is drawn, skipping those whose time has passed (worker thread;
        keep it quick).
    """

    def __init__(
        self,
        render: Callable[[int], None],
        on_error: Callable[[BaseException], None],
        on_state: Callable[[PlaybackState], None] | None = None,
        ready: Callable[[float], bool] | None = None,
    ) -> None:
        self._render = render
        self._ready = ready
        self._held = False  # the due frame waited for ``ready``
        self._on_error = on_error
        self._on_state = on_state
        self._cond = threading.Condition()
        self._tasks: collections.deque[Callable[[], None]] = collections.deque()
        self._seek: int | None = None
        self._frame = -1
        self._playing = False
        self._speed = 1.0
        self._rendering: int | None = None  # the frame being drawn now
        self._loop = True
        self._frame_count = 0
        self._fps = 30.0
        self._stop = False
        self._next_due = 0.0
        self._shown: collections.deque[float] = collections.deque(maxlen=1000)
        self._thread = threading.Thread(target=self._run, name="playback", daemon=True)

    # ------------------------------------------------------------------ control (any thread)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread (after the frame or task in progress)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)

    def state(self) -> PlaybackState:
        with self._cond:
            return PlaybackState(self._frame, self._playing, self._speed, self._loop,
                                 self._frame_count, self._fps)

    def set_recording(self, frame_count: int, fps: float) -> None:
        """Adopt a new recording's length and rate; pauses and forgets the current frame."""
        if frame_count < 1 or not fps > 0:
            raise ValueError(f"frame_count must be >= 1 and fps > 0, got {frame_count}, {fps}")
        with self._cond:
            self._frame_count = frame_count
            self._fps = float(fps)
            self._frame = -1
            self._seek = None
            self._rendering = None
        self._set_playing(False)

    def seek(self, k: int) -> None:
        """Show frame ``k`` (clipped to the recording); the newest request wins."""
        with self._cond:
            if self._frame_count:
                self._seek = min(max(int(k), 0), self._frame_count - 1)
                self._cond.notify_all()

    def step(self, delta: int) -> None:
        """Pause and move ``delta`` frames from the current one (wrapping when looping)."""
        self._set_playing(False)
        with self._cond:
            n = self._frame_count
            if not n:
                return
            # from the newest frame asked for: a pending seek, else the frame being drawn
            # (a click while it draws must not step from the frame before it again)
            base = (self._seek if self._seek is not None
                    else self._rendering if self._rendering is not None
                    else max(self._frame, 0))
            k = base + int(delta)
            k = k % n if self._loop else min(max(k, 0), n - 1)
            self._seek = k
            self._cond.notify_all()

    def play(self) -> None:
        self._set_playing(True)

    def pause(self) -> None:
        self._set_playing(False)

    def toggle(self) -> None:
        with self._cond:
            playing = self._playing
        self._set_playing(not playing)

    def set_speed(self, speed: float) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        with self._cond:
            self._speed = float(speed)
            self._cond.notify_all()

    def set_loop(self, loop: bool) -> None:
        with self._cond:
            self._loop = bool(loop)

    def submit(self, task: Callable[[], None]) -> None:
        """Run ``task`` in the worker thread, before the next frame."""
        with self._cond:
            self._tasks.append(task)
            self._cond.notify_all()

    @property
    def shown_fps(self) -> float:
        """Frames rendered per second over the last ``SHOWN_WINDOW_S``; 0 when idle."""
        now = time.monotonic()
        with self._cond:
            ts = [t for t in self._shown if t >= now - SHOWN_WINDOW_S]
        if len(ts) < 2 or now - ts[-1] > 1.0:
            return 0.0
        return (len(ts) - 1) / (ts[-1] - ts[0])

    # ------------------------------------------------------------------ worker thread

    def _set_playing(self, playing: bool) -> None:
        with self._cond:
            if self._playing == playing:
                return
            if playing and self._frame_count:
                # Restart from the beginning when asked to play at the end without looping.
                if not self._loop and self._frame >= self._frame_count - 1 \
                        and self._seek is None:
                    self._seek = 0
                self._next_due = time.monotonic()
                self._held = False
            self._playing = playing and self._frame_count > 0
            self._cond.notify_all()
            snapshot = PlaybackState(self._frame, self._playing, self._speed, self._loop,
                                     self._frame_count, self._fps)
        if self._on_state is not None:
            self._on_state(snapshot)

    def _next_action(self) -> Callable[[], None] | int | None:
        """Wait for the next thing to do: a task, a frame index, or None to stop."""
        with self._cond:
            while True:
                if self._stop:
                    return None
                if self._tasks:
                    return self._tasks.popleft()
                if self._seek is not None:
                    k, self._seek = self._seek, None
                    if self._playing:
                        self._next_due = time.monotonic() + 1.0 / (self._fps * self._speed)
                    self._rendering = k
                    return k
                if self._playing and self._frame_count:
                    now = time.monotonic()
                    if now >= self._next_due:
                        period = 1.0 / (self._fps * self._speed)
                        advance = 1
                        if self._ready is not None:
                            if not self._ready(period):
                                self._held = True
                                self._cond.wait(READY_POLL_S)
                                continue
                            if self._held:
                                # the frame due now; those whose time passed are not drawn
                                advance += int((now - self._next_due) / period)
                                self._held = False
                        k = self._frame + advance
                        if k >= self._frame_count:
                            if not self._loop:
                                if self._frame < self._frame_count - 1:
                                    k = self._frame_count - 1  # the last frame is shown
                                else:
                                    self._cond.release()
                                    try:
                                        self._set_playing(False)
                                    finally:
                                        self._cond.acquire()
                                    continue
                            else:
                                k = 0
                        self._next_due = max(self._next_due + advance * period,
                                             now + MIN_GAP_S)
                        self._rendering = k
                        return k
                    self._cond.wait(self._next_due - now)
                else:
                    self._cond.wait()

    def _run(self) -> None:
        while True:
            action = self._next_action()
            if action is None:
                return
            if isinstance(action, int):
                try:
                    self._render(action)
                except Exception as e:  # shown to the user; the thread must survive
                    with self._cond:
                        self._rendering = None
                    self._set_playing(False)
                    self._on_error(e)
                    continue
                with self._cond:
                    self._frame = action
                    self._rendering = None
                    self._shown.append(time.monotonic())
            else:
                try:
                    action()
                except Exception as e:
                    self._on_error(e)
