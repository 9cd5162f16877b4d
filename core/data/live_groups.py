"""The cameras' frames grouped by time into frame groups (one group per frame of the run).

:class:`FrameGrouper` takes every :class:`~core.data.live_sources.SourceFrame` (from the
cameras' threads) and emits one :class:`FrameGroup` per time slot, in slot order, from its
own thread:

- a frame's slot is its source index (a replay's frame) or, for cameras, its capture time
  on the grid of the frame rate: ``round((t - t0) * fps)``, ``t0`` the first frame's stamp;
- a group is emitted as soon as every camera has delivered its slot, or moved past it
  (delivered a later one), or is silent (nothing for ``wait_s``): a camera that stopped does
  not hold the others up;
- a slot for which nothing arrives at all (every camera stopped) is emitted empty
  ``wait_s`` after its due time, so that the tracker keeps going on predictions;
- a frame for a slot already emitted (later than ``wait_s``) is counted in ``late`` and
  dropped; a second frame of one camera in one slot replaces the first (``doubled``).

Each camera delivers its frames in order, so the content of a group never depends on thread
timing unless a camera is silent for longer than ``wait_s``.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.data.live_sources import SourceFrame


@dataclass(frozen=True, eq=False)
class FrameGroup:
    """One frame of the run: each camera's image of one time slot.

    Attributes
    ----------
    frame : int
        The slot: the frame index since the start of the run (a replay's recording frame).
    capture_time_s : float, s since the epoch
        The earliest camera's stamp; the slot's due time where no camera delivered.
    images : tuple of ((H, W, 3) uint8 BGR or None)
        Per camera, its image, or None where it delivered none.
    """

    frame: int
    capture_time_s: float
    images: tuple[np.ndarray | None, ...]

    @property
    def cameras_live(self) -> tuple[bool, ...]:
        """Per camera, whether it delivered this frame."""
        return tuple(im is not None for im in self.images)


_END = object()


class FrameGrouper:
    """Frames in, frame groups out (see the module docstring).

    Parameters
    ----------
    camera_count : int
    rate_hz : float
        Slots per second (a replay's frame rate times its speed).
    on_group : callable (FrameGroup) -> None
        Called from the grouper's thread for every group, in slot order.
    wait_s : float
        How long a silent camera is waited for, s (default: 1.5 frame periods, at least
        20 ms).
    """

    def __init__(self, camera_count: int, rate_hz: float,
                 on_group: Callable[[FrameGroup], None], *, wait_s: float | None = None
                 ) -> None:
        self.camera_count = int(camera_count)
        self.rate_hz = float(rate_hz)
        self.on_group = on_group
        self.wait_s = float(wait_s) if wait_s is not None else max(1.5 / rate_hz, 0.02)
        self.late = 0
        self.doubled = 0
        self.emitted = 0
        self._q: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._t0 = math.nan
        self._next = 0
        self._open: dict[int, list[np.ndarray | None]] = {}
        self._stamp: dict[int, float] = {}
        self._last_seen = [math.nan] * self.camera_count
        self._last_slot = [-1] * self.camera_count
        self._started_s = math.nan
        self._ended = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.done = threading.Event()

    # ------------------------------------------------------------------ any thread

    def deliver(self, frame: SourceFrame) -> None:
        """One camera's frame (thread-safe; returns at once)."""
        self._q.put(frame)

    def end(self) -> None:
        """The source ended: emit what is open, then stop (no empty groups after it)."""
        self._q.put(_END)

    def start(self) -> None:
        self._started_s = time.time()
        self._thread = threading.Thread(target=self._run, name="live-grouper", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    # ------------------------------------------------------------------ the thread

    def _run(self) -> None:
        try:
            poll = min(self.wait_s / 2, 0.01)
            while not self._stop.is_set():
                try:
                    item: object = self._q.get(timeout=poll)
                except queue.Empty:
                    item = None
                while item is not None:
                    if item is _END:
                        self._flush()
                        return
                    assert isinstance(item, SourceFrame)
                    self.add(item, time.time())
                    try:
                        item = self._q.get_nowait()
                    except queue.Empty:
                        item = None
                self.emit_ready(time.time())
        finally:
            self.done.set()

    def _slot(self, f: SourceFrame) -> int:
        if math.isnan(self._t0):
            first = f.index if f.index is not None else 0
            self._t0 = f.capture_time_s - first / self.rate_hz
            if f.index is not None:
                self._next = f.index
        if f.index is not None:
            return int(f.index)
        return int(round((f.capture_time_s - self._t0) * self.rate_hz))

    def add(self, f: SourceFrame, now: float) -> None:
        """Put one frame into its slot (the grouper's thread; public for tests)."""
        s = self._slot(f)
        c = f.camera
        self._last_seen[c] = now
        if s < self._next:
            self.late += 1
            return
        self._last_slot[c] = max(self._last_slot[c], s)
        imgs = self._open.setdefault(s, [None] * self.camera_count)
        if imgs[c] is not None:
            self.doubled += 1
        imgs[c] = f.image
        self._stamp[s] = min(self._stamp.get(s, math.inf), f.capture_time_s)

    def _silent(self, c: int, now: float) -> bool:
        seen = self._last_seen[c]
        ref = self._started_s if math.isnan(seen) else seen
        return not (now - ref <= self.wait_s)

    def emit_ready(self, now: float) -> None:
        """Emit every group that is ready at ``now`` (public for tests)."""
        if math.isnan(self._t0):
            return
        while True:
            s = self._next
            imgs = self._open.get(s)
            ready = all((imgs is not None and imgs[c] is not None) or self._last_slot[c] > s
                        or self._silent(c, now) for c in range(self.camera_count))
            due = self._t0 + s / self.rate_hz
            if imgs is None and not any(self._last_slot[c] > s
                                        for c in range(self.camera_count)):
                # nothing for this slot: empty only once it is overdue
                ready = now > due + self.wait_s
            if not ready:
                return
            self._emit(s, due)

    def _emit(self, s: int, due: float) -> None:
        imgs = self._open.pop(s, None) or [None] * self.camera_count
        stamp = self._stamp.pop(s, due)
        self._next = s + 1
        self.emitted += 1
        self.on_group(FrameGroup(s, stamp, tuple(imgs)))

    def _flush(self) -> None:
        while self._open:
            s = self._next
            self._emit(s, self._t0 + s / self.rate_hz)
