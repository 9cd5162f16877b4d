"""A growing recording: the frames and signals of a live run, as they arrive.

:class:`LiveRecording` is a :class:`~core.data.recording.Recording` whose frames arrive
while it is read: a tracking session reads it exactly as it reads a recording folder
(``image(camera, k)``, ``signals``, ``frame_count``), so the live runner reuses the session
instead of copying it.

- ``frame_count`` is the run's capacity (the longest run it can hold); :attr:`arrived` is
  how many frames have come so far. Reading a frame that has not arrived raises IndexError.
- ``signals`` is preallocated for the capacity: ``time_s`` is the frame grid ``k / fps``
  (rounded to the microsecond, as ``signals.csv`` keeps it), ``pressure_kpa`` is NaN until
  a frame's sample arrives (:meth:`append`).
- A camera that delivered no image for a frame reads as a black image (no marker is found
  in it), so the tracker goes on with the other cameras; a recorded run writes that black
  image too, and tracks offline to the same estimates.
- Every image is kept read-only and C-contiguous, as a recording's frames are.
- Memory is bounded: frames before :meth:`release_before` are dropped (the runner keeps
  the recent ones that joining a marker and the views need).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from core.data.calibration import CameraCalibration
from core.data.live_groups import FrameGroup
from core.data.recording import MarkerSpec, Recording
from core.data.signals import Signals

DEFAULT_CAPACITY_S = 4 * 3600.0
"""The longest live run held without ``--duration``, s (a few MB of signals)."""


def _read_only(image: np.ndarray) -> np.ndarray:
    """The image as the recordings hand frames out: C-contiguous and read-only (the
    tracker's compiled kernels take the cameras' images as one tuple of one array type, so a
    writeable camera frame beside a read-only black one would not do)."""
    img = np.ascontiguousarray(image)
    img.setflags(write=False)
    return img


class LiveRecording(Recording):
    """The frames of a live run as they arrive (see the module docstring).

    Parameters
    ----------
    cameras : sequence of CameraCalibration
        The rig.
    fps : float
        The frame rate, frames/s (the grid of the frames' times).
    capacity : int
        The most frames the run can hold (``frame_count``).
    markers : MarkerSpec, optional
    label : str
        What the recording is called in messages (its ``path``).
    ecg : bool
        The run has an ECG source: the signals get an ``ecg_mv`` column (NaN until a frame
        arrives with its sample).
    """

    def __init__(self, cameras: Sequence[CameraCalibration], fps: float, capacity: int, *,
                 markers: MarkerSpec | None = None, label: str = "live", ecg: bool = False
                 ) -> None:
        capacity = int(capacity)
        if capacity < 2:
            raise ValueError(f"capacity must be at least 2 frames, got {capacity}")
        frame = np.arange(capacity, dtype=np.int64)
        signals = Signals(frame, np.round(frame / float(fps), 6), np.full(capacity, np.nan),
                          np.full(capacity, np.nan) if ecg else None)
        super().__init__(Path(label), fps=float(fps), frame_count=capacity,
                         cameras=tuple(cameras), signals=signals,
                         markers=markers or MarkerSpec(), ground_truth=None, sources=(),
                         metadata={"live": True})
        self.capture_time_s = np.full(capacity, np.nan)
        self.cameras_live = np.zeros((capacity, len(self.cameras)), bool)
        self._frames: dict[int, tuple[np.ndarray | None, ...]] = {}
        self._released = 0
        self._arrived = 0
        self._cond = threading.Condition()
        self._black = [self._make_black(c) for c in self.cameras]

    @staticmethod
    def _make_black(cam: CameraCalibration) -> np.ndarray:
        img = np.zeros((cam.height, cam.width, 3), np.uint8)
        img.setflags(write=False)
        return img

    @property
    def arrived(self) -> int:
        """Frames arrived so far (frames ``0..arrived-1``)."""
        return self._arrived

    @property
    def full(self) -> bool:
        return self._arrived >= self.frame_count

    def append(self, group: FrameGroup, pressure_kpa: float = math.nan,
               ecg_mv: float = math.nan) -> bool:
        """Frame ``group.frame`` arrived (it must be the next one), with its pressure (kPa,
        NaN: none) and its ECG sample (mV, NaN: none; kept where the recording has an ECG).
        False when the recording is full (the frame is not kept).

        Raises
        ------
        ValueError
            A group out of order, or of another camera count.
        """
        if len(group.images) != len(self.cameras):
            raise ValueError(f"a group of {len(group.images)} images for "
                             f"{len(self.cameras)} cameras")
        with self._cond:
            k = self._arrived
            if group.frame != k:
                raise ValueError(f"frame {group.frame} arrived, frame {k} was due")
            if k >= self.frame_count:
                return False
            self._frames[k] = tuple(None if im is None else _read_only(im)
                                    for im in group.images)
            self.capture_time_s[k] = group.capture_time_s
            self.cameras_live[k] = group.cameras_live
            if math.isfinite(pressure_kpa):
                self.signals.pressure_kpa[k] = round(float(pressure_kpa), 6)
            if math.isfinite(ecg_mv) and self.signals.ecg_mv is not None:
                self.signals.ecg_mv[k] = round(float(ecg_mv), 6)
            self._arrived = k + 1
            self._cond.notify_all()
        return True

    def wait_for(self, count: int, timeout_s: float) -> bool:
        """Wait until ``count`` frames have arrived (or ``timeout_s``); whether they have."""
        with self._cond:
            return self._cond.wait_for(lambda: self._arrived >= count, timeout_s)

    def wake(self) -> None:
        """Wake whoever waits in :meth:`wait_for` (to look at something else)."""
        with self._cond:
            self._cond.notify_all()

    def release_before(self, frame: int) -> None:
        """Forget the images of frames before ``frame`` (their signals stay)."""
        with self._cond:
            for k in range(self._released, min(frame, self._arrived)):
                self._frames.pop(k, None)
            self._released = max(self._released, min(frame, self._arrived))

    def group_images(self, k: int) -> tuple[np.ndarray | None, ...]:
        """Frame ``k`` as it arrived: per camera its image, or None where none came."""
        with self._cond:
            if not self._released <= k < self._arrived:
                raise IndexError(self._missing(k))
            return self._frames[k]

    def _missing(self, k: int) -> str:
        if k >= self._arrived:
            return f"frame {k} has not arrived yet (frames 0..{self._arrived - 1} have)"
        return f"frame {k} is no longer kept (a live run keeps frames from {self._released})"

    def image(self, camera: int, k: int) -> np.ndarray:
        """Frame ``k`` of camera ``camera``: (H, W, 3) uint8 BGR, read-only; black where the
        camera delivered none."""
        if not 0 <= camera < len(self.cameras):
            raise IndexError(f"camera index {camera} out of range 0..{len(self.cameras) - 1}")
        img = self.group_images(k)[camera]
        return self._black[camera] if img is None else img

    def images(self, k: int) -> list[np.ndarray]:
        imgs = self.group_images(k)
        return [self._black[c] if im is None else im for c, im in enumerate(imgs)]

    def signals_until(self, count: int, start: int = 0) -> Signals:
        """The signals of frames ``start..count-1`` (from 0: what a recording of them
        holds)."""
        s, k = self.signals, slice(start, count)
        return Signals(s.frame[k].copy(), s.time_s[k].copy(), s.pressure_kpa[k].copy(),
                       None if s.ecg_mv is None else s.ecg_mv[k].copy())

    def close(self) -> None:
        with self._cond:
            self._frames.clear()
