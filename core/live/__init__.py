"""Live tracking: frames from cameras as they arrive, and what each tracked frame hands on.

The room to the right of ``experiments``: it drives a tracking session from live sources
(cameras, a replayed recording released at its frame rate) and hands every tracked frame
to sinks (the OpenIGTLink server, the app). :mod:`core.live.messages` is the contract
between the runner and its sinks.
"""

from core.live.messages import FrameSink, LiveFrame, LiveStatus

__all__ = ["FrameSink", "LiveFrame", "LiveStatus"]
