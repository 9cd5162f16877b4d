"""Playback paced by the browsers: when no page keeps up, a frame waits for one to take in
the last.

A page that draws fewer frames a second than the server sends applies only the newest of
those that queued up, so the others were drawn, encoded and sent for nothing, on CPU that a
software-rendered browser on the same machine needs. After each frame the pacer sends the
frame out and asks each connected page (one question at a time per page) for a round trip
behind it: a read of the page's local storage, which draws nothing, answered when the page
applies the messages that came before.

The round trips' times tell whether a page keeps up. A page answers when it next applies
messages, and it applies them once each time it draws: a page that draws more often than
frames come answers on average within half a frame period, one that draws less often answers
half of its own, longer, frame time later. While the fastest page's median round trip (of
the last ``SAMPLES``) is above ``HOLD_ABOVE`` frame periods, playback holds each due frame
until that page has answered, then draws the one due by then (the worker skips the others);
it stops holding when the median falls below ``RELEASE_BELOW`` periods. A page that keeps up
is never waited for: waiting would put the drawing of each frame behind a round trip, and a
fast page would see fewer frames. A page that does not answer within ``max_lag_s`` (a
stalled connection, a page still loading) stops holding playback back.
"""

from __future__ import annotations

import collections
import statistics
import threading
import time
from collections.abc import Iterable
from typing import Protocol

ACK_KEY = "heart-tracker-frame-ack"
"""The local-storage key read for the round trip (never written: the answer is None)."""

ANSWER_TIMEOUT_S = 10.0
"""How long a round trip's thread waits for its answer, s."""

SAMPLES = 9
"""Round trips per page whose median decides whether it keeps up."""

HOLD_ABOVE = 0.75
"""Playback holds frames while the fastest page's median round trip exceeds this many
frame periods..."""

RELEASE_BELOW = 0.5
"""...and stops holding when it falls below this many."""


class _Server(Protocol):
    def get_clients(self) -> dict[int, object]: ...

    def flush(self) -> None: ...


class BrowserPacer:
    """Round trips to each connected browser after the frames, and whether to hold the next.

    Parameters
    ----------
    server : viser.ViserServer
        Whose clients to pace by.
    max_lag_s : float
        After this long without an answer, a browser no longer holds playback back, s.
    """

    def __init__(self, server: _Server, max_lag_s: float = 0.5) -> None:
        if not max_lag_s > 0:
            raise ValueError(f"max_lag_s must be positive, got {max_lag_s}")
        self._server = server
        self.max_lag_s = float(max_lag_s)
        self._asked: dict[int, float] = {}  # client id -> when its open round trip was asked
        self._rtts: dict[int, collections.deque[float]] = {}
        self._holding = False
        self._lock = threading.Lock()

    def frame_sent(self) -> None:
        """Send the frame drawn out now, and ask each page without an open round trip for
        one behind it."""
        clients = list(self._server.get_clients().items())
        if not clients:
            return
        self._server.flush()
        now = time.monotonic()
        for cid, client in clients:
            with self._lock:
                if cid in self._asked:
                    continue
                self._asked[cid] = now
            threading.Thread(target=self._round_trip, args=(cid, client), daemon=True,
                             name="frame-ack").start()

    def holding(self, period_s: float) -> bool:
        """Whether no page keeps up with frames ``period_s`` apart (see the module)."""
        return self._holding_for(self._server.get_clients().keys(), period_s)

    def ready(self, period_s: float) -> bool:
        """Whether playback may draw its next frame (frames ``period_s`` apart): no page is
        connected, some page keeps up, or some page has answered its round trip or been
        silent for over ``max_lag_s``."""
        ids = self._server.get_clients().keys()
        if not ids or not self._holding_for(ids, period_s):
            return True
        now = time.monotonic()
        with self._lock:
            return any(cid not in self._asked or now - self._asked[cid] > self.max_lag_s
                       for cid in ids)

    def _holding_for(self, ids: Iterable[int], period_s: float) -> bool:
        with self._lock:
            medians = [statistics.median(d) for cid in ids
                       if len(d := self._rtts.get(cid, ())) >= SAMPLES // 2 + 1]
            if not medians:
                self._holding = False
            elif self._holding:
                self._holding = min(medians) >= RELEASE_BELOW * period_s
            else:
                self._holding = min(medians) > HOLD_ABOVE * period_s
            return self._holding

    def outstanding(self) -> int:
        """Round trips not answered yet."""
        with self._lock:
            return len(self._asked)

    def _round_trip(self, cid: int, client: object) -> None:
        answered = False
        try:
            client.local_storage.get_item(  # type: ignore[attr-defined]
                ACK_KEY, timeout=ANSWER_TIMEOUT_S)
            answered = True
        except RuntimeError:
            # the page answered with an error, or it left (then it is forgotten below)
            answered = True
        except Exception:  # no answer in time
            pass
        finally:
            gone = cid not in self._server.get_clients()
            with self._lock:
                t0 = self._asked.pop(cid, None)
                if gone:
                    self._rtts.pop(cid, None)
                elif answered and t0 is not None:
                    self._rtts.setdefault(cid, collections.deque(maxlen=SAMPLES)).append(
                        time.monotonic() - t0)
