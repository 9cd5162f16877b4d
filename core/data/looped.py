"""A recording played in a loop: for long-run tests of the tracker (stability, memory).

Frame ``k`` of the looped recording is frame ``k mod T`` of the original; the times go on
increasing and the pressure repeats. The motion jumps where the loop closes, which the
tracker sees as a sudden (small) disturbance once per loop.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from core.data.recording import GroundTruth, Recording, Signals


class LoopedRecording:
    """``repeats`` copies of ``recording`` back to back (same interface as Recording)."""

    def __init__(self, recording: Recording, repeats: int) -> None:
        if repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {repeats}")
        self.base = recording
        self.repeats = repeats
        T = recording.frame_count
        self.frame_count = T * repeats
        self.fps = recording.fps
        self.path = recording.path
        self.cameras = recording.cameras
        self.markers = recording.markers
        self.metadata: dict[str, Any] = recording.metadata
        sig = recording.signals
        period = T / recording.fps
        self.signals = Signals(
            frame=np.arange(self.frame_count, dtype=np.int64),
            time_s=np.concatenate([sig.time_s + r * period for r in range(repeats)]),
            pressure_kpa=np.tile(sig.pressure_kpa, repeats),
        )
        gt = recording.ground_truth
        self.ground_truth = None if gt is None else GroundTruth(
            np.tile(gt.positions, (repeats, 1, 1)),
            None if gt.visible is None else np.tile(gt.visible, (repeats, 1, 1)))

    @property
    def camera_count(self) -> int:
        return self.base.camera_count

    def image(self, camera: int, k: int) -> np.ndarray:
        return self.base.image(camera, k % self.base.frame_count)

    def images(self, k: int) -> list[np.ndarray]:
        return self.base.images(k % self.base.frame_count)

    def close(self) -> None:
        self.base.close()
