"""Simulated occlusions: which measurements are withheld on which frames.

Three kinds, as in the paper's Section 7.2.3 and beyond it:

- a total occlusion of a frame range: every measurement of those frames is withheld (the
  prediction is the estimate);
- a camera occlusion: one camera's images are blanked over a frame range (the tracker falls
  back to two views);
- a landmark occlusion: one landmark's measurements are withheld over a frame range.

Ranges are half-open ``[start, stop)`` frame intervals; the command line writes them as
``A:B``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from core.errors import TrackingError


@dataclass(frozen=True)
class FrameRange:
    """Frames ``start <= k < stop``."""

    start: int
    stop: int

    def __post_init__(self) -> None:
        if self.start < 0 or self.stop <= self.start:
            raise TrackingError(f"occlusion range {self.start}:{self.stop} is empty or negative;"
                                " write it as A:B with 0 <= A < B")

    def __contains__(self, k: object) -> bool:
        return isinstance(k, int) and self.start <= k < self.stop

    @classmethod
    def parse(cls, text: str) -> FrameRange:
        """Parse ``"A:B"`` (frames A to B-1)."""
        parts = text.split(":")
        if len(parts) != 2:
            raise TrackingError(f"occlusion {text!r}: write it as A:B, e.g. 10:90")
        try:
            a, b = int(parts[0]), int(parts[1])
        except ValueError:
            raise TrackingError(f"occlusion {text!r}: A and B must be integers (frames), "
                                "e.g. 10:90") from None
        return cls(a, b)

    def __str__(self) -> str:
        return f"{self.start}:{self.stop}"


@dataclass
class OcclusionSchedule:
    """All simulated occlusions of a run; mutable, the app adds and clears them live."""

    total: list[FrameRange] = field(default_factory=list)
    cameras: dict[int, list[FrameRange]] = field(default_factory=dict)
    landmarks: dict[int, list[FrameRange]] = field(default_factory=dict)

    def add_total(self, r: FrameRange) -> None:
        self.total.append(r)

    def add_camera(self, camera: int, r: FrameRange) -> None:
        self.cameras.setdefault(camera, []).append(r)

    def add_landmark(self, landmark_id: int, r: FrameRange) -> None:
        self.landmarks.setdefault(landmark_id, []).append(r)

    def clear(self) -> None:
        self.total.clear()
        self.cameras.clear()
        self.landmarks.clear()

    def is_total(self, k: int) -> bool:
        """Every measurement of frame ``k`` is withheld."""
        return any(k in r for r in self.total)

    def camera_blocked(self, camera: int, k: int) -> bool:
        return self.is_total(k) or any(k in r for r in self.cameras.get(camera, ()))

    def landmark_blocked(self, landmark_id: int, k: int) -> bool:
        return self.is_total(k) or any(k in r for r in self.landmarks.get(landmark_id, ()))

    def withheld_anything(self, k: int) -> bool:
        """Some measurement of frame ``k`` is withheld on purpose."""
        return (self.is_total(k)
                or any(k in r for rs in self.cameras.values() for r in rs)
                or any(k in r for rs in self.landmarks.values() for r in rs))

    def describe(self) -> str:
        parts = [f"all {r}" for r in self.total]
        parts += [f"camera {c} {r}" for c, rs in sorted(self.cameras.items()) for r in rs]
        parts += [f"landmark {j} {r}" for j, rs in sorted(self.landmarks.items()) for r in rs]
        return ", ".join(parts) if parts else "none"


@dataclass(frozen=True)
class PointOcclusion:
    """Some points' measurements withheld over a frame range: ``IDS@A:B``.

    ``3@600:700`` withholds point 3 on frames 600..699, ``0,2@100:180`` points 0 and 2 on
    frames 100..179. The ids are the input's point (landmark) ids; whether they exist is for
    the input to say (``PointTracks.require_points``).
    """

    point_ids: tuple[int, ...]
    frames: FrameRange

    def __post_init__(self) -> None:
        if not self.point_ids:
            raise TrackingError("a point occlusion needs at least one point id")
        if any(i < 0 for i in self.point_ids):
            raise TrackingError(f"point occlusion {self}: point ids are whole numbers >= 0")

    @classmethod
    def parse(cls, text: str) -> PointOcclusion:
        """Parse ``"IDS@A:B"``: comma-separated point ids, ``@``, a frame range ``A:B``."""
        example = "write it as IDS@A:B, e.g. 3@600:700 or 0,2@100:180"
        ids_text, at, range_text = text.strip().partition("@")
        if not at or not ids_text.strip() or not range_text.strip():
            raise TrackingError(f"point occlusion {text!r}: {example}")
        try:
            ids = tuple(int(p) for p in ids_text.split(","))
        except ValueError:
            raise TrackingError(f"point occlusion {text!r}: the point ids must be whole "
                                f"numbers; {example}") from None
        if len(set(ids)) != len(ids):
            raise TrackingError(f"point occlusion {text!r}: a point id appears twice")
        return cls(ids, FrameRange.parse(range_text.strip()))

    def add_to(self, schedule: OcclusionSchedule) -> None:
        """Add this occlusion to ``schedule``, one landmark occlusion per point."""
        for i in self.point_ids:
            schedule.add_landmark(i, self.frames)

    def __str__(self) -> str:
        return f"{','.join(map(str, self.point_ids))}@{self.frames}"
