"""What the live runner hands to its sinks for every tracked frame.

One :class:`LiveFrame` per frame the runner tracked (skipped frames have none), in frame
order; a status change comes as :meth:`FrameSink.publish_status` before the first frame it
applies to; the patch (the model's convex-hull surface at the current estimate) as
:meth:`FrameSink.publish_patch` about once a second. A sink must return at once from every
call (it never blocks tracking): a slow consumer drops its own backlog, never frames of the
runner.

All positions are in the world frame of the rig (the first camera's, for a calibrated rig),
in mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

LiveStatus = Literal["initializing", "tracking", "occluded", "predicting only", "stopped"]
"""What the tracker is doing: ``initializing`` (identifying the model on the first beats; no
estimates yet), ``tracking`` (at least one landmark measured this frame), ``occluded``
(cameras deliver but no landmark was measured: the model bridges), ``predicting only``
(every camera stopped delivering: the estimate is the model's prediction, its covariance
grows), ``stopped`` (the run ended)."""


@dataclass(frozen=True, eq=False)
class LiveFrame:
    """One tracked frame, as the robot needs it.

    Attributes
    ----------
    frame : int
        The frame index since the start of the live run (a recording's frame index for a
        replay).
    capture_time_s : float
        Wall-clock time (``time.time()``, s since the epoch) at which the frame group was
        captured (the earliest camera's stamp).
    landmark_ids : (L,) int64
        The landmarks' stable ids, ascending.
    positions_mm : (L, 3) float64, mm, world frame
        The filtered estimate of each landmark at this frame.
    sigma3_mm : (L,) float64, mm
        Three times the largest standard deviation of each estimate (the 3-sigma size of its
        covariance ellipsoid).
    valid : (L,) bool
        True where the landmark was measured (and accepted) this frame; False where the
        estimate is the model's prediction only.
    ahead_mm : (L, 3) float64, mm, or None
        The prediction ``horizon_frames`` ahead, or None without a horizon.
    horizon_frames : int
        How far ahead ``ahead_mm`` lies (0 without a horizon).
    status : LiveStatus
        The tracker's status at this frame.
    cameras_live : tuple of bool
        Per camera, whether it delivered this frame.
    """

    frame: int
    capture_time_s: float
    landmark_ids: np.ndarray
    positions_mm: np.ndarray
    sigma3_mm: np.ndarray
    valid: np.ndarray
    ahead_mm: np.ndarray | None
    horizon_frames: int
    status: LiveStatus
    cameras_live: tuple[bool, ...]


class FrameSink(Protocol):
    """A consumer of the live runner's output (the OpenIGTLink server, the app).

    Every method returns at once; a sink that cannot keep up drops its own backlog."""

    def publish(self, frame: LiveFrame) -> None:
        """One tracked frame."""

    def publish_status(self, status: LiveStatus, detail: str = "") -> None:
        """The status changed (``detail``: a sentence for a person, e.g. which camera
        stopped)."""

    def publish_patch(self, vertices_mm: np.ndarray, faces: np.ndarray) -> None:
        """The patch surface: ``vertices_mm`` (V, 3) float64 mm world frame, ``faces``
        (F, 3) int64 vertex indices."""

    def close(self) -> None:
        """The run ended: release sockets and threads."""
