"""Real-time scheduling for the live path's threads (Linux ``SCHED_FIFO``).

A control loop that a robot follows has to run when its frame arrives, not when the rest of
the machine lets it. On the 2-core machine of ``benchmarks/live.py`` a browser drawing the
app (software WebGL) takes both cores in bursts, and the frames that arrive during one wait
for it: with the app and one headless Chromium the 99th percentile of the latency from
capture to a client's receipt was 37-43 ms at normal priority, 11-19 ms with the process
under ``SCHED_FIFO`` as below (README, "Streaming to a robot").

:func:`realtime_threads` gives the threads started inside it the policy: on Linux a new
thread inherits its creator's scheduling policy, so the calling thread takes it for the
duration of the block and gets its own back at the end. The live runner starts the cameras'
threads, the grouper, the signal streams it starts (a replay's) and its own thread inside
it; the app's threads, the recorder, the OpenIGTLink server's backlog thread and a pressure
or ECG stream started before (``heart-tracker live`` checks a UDP or serial stream first)
do not take its priority (they can wait: a sample is matched to its frame by its time).

:func:`process_realtime` puts every other thread of the process under ``SCHED_FIFO`` too, at a
lower priority (``heart-tracker live``: 1): the live threads still take the cores first,
and no program at normal priority can take the core from a thread of the process that holds
the interpreter lock the live threads wait for (with only the live threads at real-time
priority, the p99 with the app and a browser was 15-50 ms in two runs; README).

:func:`normal_priority` takes a real-time thread back to normal priority for a block: the
runner's initialization, seconds of work that no frame waits on.

The policy needs the right to it (root, ``CAP_SYS_NICE``, or an ``rtprio`` limit such as
``@surgery - rtprio 20`` in ``/etc/security/limits.d/``); without it the threads run at
normal priority and :class:`Realtime` says why. ``SCHED_FIFO`` threads are bounded by the
kernel's real-time throttling (by default they get at most 95 % of each second), so a
runaway thread cannot take a core for good.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = ["MAX_PRIORITY", "Realtime", "normal_priority", "process_realtime",
           "realtime_threads", "thread_policy"]

MAX_PRIORITY = 99
"""The highest ``SCHED_FIFO`` priority on Linux (1 is the lowest)."""


@dataclass(frozen=True)
class Realtime:
    """What the live threads were given.

    Attributes
    ----------
    priority : int: the ``SCHED_FIFO`` priority asked for (0: none asked)
    granted : bool: the threads run under it
    reason : str: why not, for a person ("" when granted or not asked)
    """

    priority: int
    granted: bool
    reason: str = ""

    def describe(self) -> str:
        if self.priority == 0:
            return "normal priority (--rt-priority 0)"
        if self.granted:
            return f"real-time priority {self.priority} (SCHED_FIFO)"
        return (f"normal priority: real-time scheduling was not granted ({self.reason}); "
                "give the user an rtprio limit or CAP_SYS_NICE, or run with --rt-priority 0 "
                "to not ask")

    def as_json(self) -> dict[str, object]:
        return {"priority": self.priority, "granted": self.granted, "reason": self.reason}


def thread_policy(tid: int = 0) -> tuple[int, int]:
    """A thread's scheduling policy and priority (Linux: per thread; 0: the calling one)."""
    return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority


def _set_policy(tid: int, policy: tuple[int, int]) -> None:
    os.sched_setscheduler(tid, policy[0], os.sched_param(policy[1]))


@contextlib.contextmanager
def _calling_thread(policy: tuple[int, int]) -> Iterator[str]:
    """The calling thread under ``policy`` for the block, its own back at the end; yields
    "" where it was set, else why not (nothing changed then)."""
    before = thread_policy()
    try:
        _set_policy(0, policy)
    except OSError as e:
        yield e.strerror or str(e)
        return
    try:
        yield ""
    finally:
        _set_policy(0, before)


@contextlib.contextmanager
def normal_priority() -> Iterator[None]:
    """The calling thread at normal priority for the block where it runs under a real-time
    policy, its own policy back at the end: for seconds of work that no frame waits on (the
    live run's initialization), which at real-time priority would hold a core from every
    normal program for as long (on one core, the whole desktop)."""
    if not hasattr(os, "sched_setscheduler") or thread_policy()[0] == os.SCHED_OTHER:
        yield
        return
    with _calling_thread((os.SCHED_OTHER, 0)):
        yield


def _asked(priority: int) -> tuple[int, Realtime | None]:
    """The priority asked for, checked, and what to answer where nothing is to be done (0
    asked, or no ``SCHED_FIFO`` here); None where it is to be tried."""
    if not 0 <= int(priority) <= MAX_PRIORITY:
        raise ValueError(f"a real-time priority lies in 1..{MAX_PRIORITY} (0: none), got "
                         f"{priority}")
    priority = int(priority)
    if priority == 0:
        return 0, Realtime(0, False)
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        return priority, Realtime(priority, False, "this system has no SCHED_FIFO")
    return priority, None


@contextlib.contextmanager
def realtime_threads(priority: int) -> Iterator[Realtime]:
    """Threads started inside the block run under ``SCHED_FIFO`` at ``priority`` where the
    system grants it (module docstring); the calling thread's own policy is restored at the
    end. ``priority`` 0 asks for nothing.

    Raises
    ------
    ValueError
        A priority outside 0..:data:`MAX_PRIORITY`.
    """
    priority, nothing = _asked(priority)
    if nothing is not None:
        yield nothing
        return
    # the caller (the main thread: signals, the app's startup) goes back to its own after
    with _calling_thread((os.SCHED_FIFO, priority)) as refused:
        yield Realtime(priority, not refused, refused)


@contextlib.contextmanager
def process_realtime(priority: int) -> Iterator[Realtime]:
    """Every thread of this process, and every thread it starts inside the block, under
    ``SCHED_FIFO`` at ``priority`` where the system grants it (0: nothing changes); at the
    end each thread that was there before gets its own policy back.

    For the threads that are not the live path's (the app's server, the recorder) at a
    priority below theirs: the live path waits for the interpreter lock whenever one of
    these holds it, and at normal priority a browser drawing on the same cores could take
    the core from the holder right then, and the frame would wait as long as the browser
    drew. Under ``SCHED_FIFO`` nothing at normal priority takes its core from them.
    """
    priority, nothing = _asked(priority)
    if nothing is not None:
        yield nothing
        return
    fifo = (os.SCHED_FIFO, priority)
    with _calling_thread(fifo) as refused:
        if refused:
            yield Realtime(priority, False, refused)
            return
        me = threading.get_native_id()
        others: dict[int, tuple[int, int]] = {}
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            tids = []
        for tid in tids:
            if tid == me:
                continue
            try:
                before = thread_policy(tid)
                _set_policy(tid, fifo)
                others[tid] = before
            except OSError:  # a thread that ended meanwhile
                pass
        try:
            yield Realtime(priority, True)
        finally:
            for tid, before in others.items():
                try:
                    _set_policy(tid, before)
                except OSError:
                    pass
