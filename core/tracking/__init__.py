"""core.tracking: the tracking session that composes the rooms to its left.

The only API the app and the command line drive: a :class:`TrackingSession` over one
recording runs the automatic initialization, then the physics-based loop frame by frame
(:class:`FrameResult` per frame, kept as :class:`FrameRecord` in the session's
:class:`RunHistory`); landmarks are added, dropped and replaced through it, simulated
occlusions are scheduled on its :class:`OcclusionSchedule` as :class:`FrameRange` s, and
:class:`TrackingConfig` holds every tunable. :func:`warm_up` compiles the loop's kernels
ahead of use.
"""

from core.tracking.compilation import warm_up
from core.tracking.config import TrackingConfig
from core.tracking.history import FrameRecord, RunHistory
from core.tracking.initialization import InitializationReport
from core.tracking.landmarks import LandmarkSource
from core.tracking.occlusion import FrameRange, OcclusionSchedule
from core.tracking.session import FrameResult, TrackingSession

__all__ = [
    "FrameRange",
    "FrameRecord",
    "FrameResult",
    "InitializationReport",
    "LandmarkSource",
    "OcclusionSchedule",
    "RunHistory",
    "TrackingConfig",
    "TrackingSession",
    "warm_up",
]
