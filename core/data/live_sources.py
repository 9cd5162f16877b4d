"""Live frame sources: cameras (OpenCV) or a replayed recording, one thread per camera.

Every source hands each frame to a callback as a :class:`SourceFrame`, stamped with its
capture time (``time.time()``, s since the epoch, taken right after the frame was read).
:class:`core.data.live_groups.FrameGrouper` groups the cameras' frames by time.

- :class:`OpenCVCameras`: one ``cv2.VideoCapture`` per camera: a device index (``0``), a
  URL (``rtsp://...``, ``http://...``, a video file) or a GStreamer pipeline (a text with
  ``!`` in it, ending in ``appsink``). Each camera is read in its own thread; a camera whose
  reads fail is retried (a camera that comes back resumes delivering).
- :class:`ReplaySource`: a recording's frames released at its frame rate (times ``speed``)
  as if they came from cameras: what tests, demos and the app use. Its frames carry their
  recording frame index, so grouping does not depend on thread timing.

Fault injection (:class:`CameraDrop`, ``--drop-camera C@A:B``): camera ``C`` (an index, or
``all``) delivers nothing from second ``A`` to second ``B`` (``A <= t < B``). For a replay
the seconds are the recording's time (frame ``k`` at ``k / fps``); for live cameras, the
seconds since the start of the run.

This is the data room: the only one that reads devices and files.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from core.data.recording import Recording
from core.errors import LiveError


@dataclass(frozen=True, eq=False)
class SourceFrame:
    """One camera's frame as it arrived.

    Attributes
    ----------
    camera : int
        The camera's index in the rig.
    capture_time_s : float, s since the epoch
        Wall-clock time at which the frame was read (``time.time()``).
    image : (H, W, 3) uint8, BGR, or None
        None: the camera has no frame for ``index`` (a replay's dropped camera says so, so
        that grouping it never waits on a clock).
    index : int or None
        The source's own frame index (a replay's recording frame); None for cameras, whose
        frames are grouped by their capture times.
    """

    camera: int
    capture_time_s: float
    image: np.ndarray | None
    index: int | None = None


Deliver = Callable[[SourceFrame], None]


@dataclass(frozen=True)
class CameraDrop:
    """Camera ``camera`` (None: every camera) delivers nothing for ``start_s <= t < stop_s``.

    ``t`` is the recording's time for a replay, the seconds since the start for cameras."""

    camera: int | None
    start_s: float
    stop_s: float

    def covers(self, camera: int, t_s: float) -> bool:
        return (self.camera is None or self.camera == camera) and self.start_s <= t_s < self.stop_s

    @classmethod
    def parse(cls, text: str, camera_count: int | None = None) -> CameraDrop:
        """``"1@10:13"`` (camera 1 from 10 s to 13 s) or ``"all@4:5.5"``.

        Raises
        ------
        LiveError
            Not of that form, an empty span, or a camera the rig does not have.
        """
        m = re.fullmatch(r"\s*(all|\d+)\s*@\s*([0-9.eE+-]+)\s*:\s*([0-9.eE+-]+)\s*", text)
        how = "write it as CAMERA@A:B in seconds, e.g. 1@10:13 or all@10:13"
        if m is None:
            raise LiveError(f"--drop-camera {text!r}: {how}")
        try:
            a, b = float(m.group(2)), float(m.group(3))
        except ValueError:
            raise LiveError(f"--drop-camera {text!r}: {how}") from None
        if not (math.isfinite(a) and math.isfinite(b) and 0 <= a < b):
            raise LiveError(f"--drop-camera {text!r}: the span A:B must have 0 <= A < B "
                            "(seconds)")
        cam = None if m.group(1) == "all" else int(m.group(1))
        if cam is not None and camera_count is not None and cam >= camera_count:
            raise LiveError(f"--drop-camera {text!r}: there is no camera {cam} (the cameras "
                            f"are 0..{camera_count - 1})")
        return cls(cam, a, b)


class CameraThreads:
    """Base class of the sources: one reading thread per camera.

    A subclass implements :meth:`_read` (the next frame of one camera, or None at its end)
    and may implement :meth:`_drop_time` (the time a :class:`CameraDrop` is judged by).

    Attributes
    ----------
    camera_count : int
    fps : float, frames/s: the rate frames are grouped at
    finished : bool: every camera's thread has ended (a replay's end)
    dropped_frames : int: frames withheld by :attr:`drops`
    group_wait_s : float or None: how long the grouper waits for a silent camera (None:
        its default, 1.5 frame periods)
    announces_drops : bool: a frame withheld by :attr:`drops` is delivered as a frame
        without an image (a replay), instead of not at all (cameras)
    """

    group_wait_s: float | None = None
    announces_drops = False

    def __init__(self, camera_count: int, fps: float, drops: Sequence[CameraDrop] = ()
                 ) -> None:
        self.camera_count = int(camera_count)
        self.fps = float(fps)
        self.drops = tuple(drops)
        self.dropped_frames = 0
        self.notices: deque[str] = deque(maxlen=50)  # sentences for a person, taken by
        # the runner (a camera that fails, frames of a wrong size)
        self.start_time_s = math.nan
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._deliver: Deliver | None = None
        self._on_end: Callable[[], None] | None = None
        self._alive = 0
        self._count_lock = threading.Lock()

    @property
    def finished(self) -> bool:
        return bool(self._threads) and self._alive == 0

    def start(self, deliver: Deliver, on_end: Callable[[], None] | None = None) -> None:
        """Start the threads; ``deliver`` gets every frame (from the cameras' threads),
        ``on_end`` is called once every camera has ended."""
        self._deliver, self._on_end = deliver, on_end
        self.start_time_s = time.time()
        self._alive = self.camera_count
        for c in range(self.camera_count):
            t = threading.Thread(target=self._run, args=(c,), name=f"live-camera-{c}",
                                 daemon=True)
            self._threads.append(t)
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        """Stop every thread and release the cameras."""
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._release()

    def _run(self, camera: int) -> None:
        assert self._deliver is not None
        try:
            while not self._stop.is_set():
                got = self._read(camera)
                if got is None:
                    break
                image, index = got
                t = self._capture_time(index)
                if any(d.covers(camera, self._drop_time(index, t)) for d in self.drops):
                    with self._count_lock:
                        self.dropped_frames += 1
                    if self.announces_drops:
                        self._deliver(SourceFrame(camera, t, None, index))
                    continue
                self._deliver(SourceFrame(camera, t, image, index))
        finally:
            with self._count_lock:
                self._alive -= 1
                last = self._alive == 0
            if last and self._on_end is not None:
                self._on_end()

    def _drop_time(self, index: int | None, t: float) -> float:
        return t - self.start_time_s

    def _capture_time(self, index: int | None) -> float:
        """The capture time (wall clock, s) of the frame just read: when it was read."""
        return time.time()

    def _read(self, camera: int) -> tuple[np.ndarray, int | None] | None:
        raise NotImplementedError

    def _release(self) -> None:
        pass


DECODE_LEAD_PERIODS = 0.4
"""A replay decodes a frame this many frame periods before its release: not at once after
the previous release, where the three cameras' decoding would take the cores from the
tracking of the frame just released and spread the next release over a millisecond (measured
on the sample, 30 fps, 2 cores: 1.1 ms between the first and the last camera's stamp)."""


class ReplaySource(CameraThreads):
    """A recording's frames released at its frame rate, as if from cameras.

    Frame ``k`` of every camera is released at ``start + (k - first) / (fps * speed)``, and
    stamped with that instant as its capture time.

    Parameters
    ----------
    recording : Recording
    speed : float
        Replay speed (1: real time; 10: ten times faster, for tests).
    drops : sequence of CameraDrop
        Cameras withheld over spans of the recording's time.
    first, stop : int
        Replay frames ``first <= k < stop`` (default: all).

    A replay's frames carry their index and a dropped camera says which frames it has not
    (:attr:`announces_drops`), so its grouping never waits on a clock
    (``group_wait_s`` is infinite): a frame that comes late because the machine is busy is
    still grouped with its own frame, and a replay groups the same on any machine.
    """

    group_wait_s = math.inf
    announces_drops = True

    def __init__(self, recording: Recording, *, speed: float = 1.0,
                 drops: Sequence[CameraDrop] = (), first: int = 0, stop: int | None = None
                 ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise LiveError(f"the replay speed must be a positive number, got {speed}")
        super().__init__(recording.camera_count, recording.fps * speed, drops)
        self.recording = recording
        self.speed = float(speed)
        self.first = int(first)
        self.stop_frame = recording.frame_count if stop is None else min(int(stop),
                                                                         recording.frame_count)
        if not 0 <= self.first < self.stop_frame:
            raise LiveError(f"replay frames {first}:{stop}: the recording has frames "
                            f"0..{recording.frame_count - 1}")
        self._next = [self.first] * self.camera_count

    def _read(self, camera: int) -> tuple[np.ndarray, int | None] | None:
        k = self._next[camera]
        if k >= self.stop_frame:
            return None
        self._next[camera] = k + 1
        due = self.start_time_s + (k - self.first) / self.fps
        early = due - DECODE_LEAD_PERIODS / self.fps - time.time()
        if early > 0 and self._stop.wait(early):
            return None
        if any(d.covers(camera, k / self.recording.fps) for d in self.drops):
            image = None  # not decoded: it is withheld anyway
        else:
            image = self.recording.image(camera, k)
        wait = due - time.time()
        if wait > 0 and self._stop.wait(wait):
            return None
        if image is None:
            return np.zeros((0, 0, 3), np.uint8), k
        return image, k

    def _drop_time(self, index: int | None, t: float) -> float:
        assert index is not None
        return index / self.recording.fps

    def _capture_time(self, index: int | None) -> float:
        """Frame ``index``'s release instant, the moment a camera would have exposed it (the
        frame is never handed over before it): a thread that wakes late, on a busy machine,
        does not hide its delay from the latency measured from this time."""
        assert index is not None
        return self.start_time_s + (index - self.first) / self.fps


def parse_camera_specs(tokens: Sequence[str]) -> list[int | str]:
    """``--cameras`` values: ``0,1,2`` (device indices), or one URL or GStreamer pipeline per
    token (a pipeline may hold commas, so only a token of integers is split).

    Raises
    ------
    LiveError
        No camera, or a negative index.
    """
    specs: list[int | str] = []
    for tok in tokens:
        parts = [p.strip() for p in tok.split(",")]
        if all(re.fullmatch(r"-?\d+", p) for p in parts):
            for p in parts:
                if int(p) < 0:
                    raise LiveError(f"--cameras {tok!r}: a device index is 0 or more")
                specs.append(int(p))
        elif tok.strip():
            specs.append(tok.strip())
    if not specs:
        raise LiveError("--cameras: name the cameras, e.g. --cameras 0,1,2")
    return specs


def describe_spec(spec: int | str) -> str:
    if isinstance(spec, int):
        return f"camera device {spec}"
    if "!" in spec:
        return f"GStreamer pipeline {spec!r}"
    return f"camera URL {spec!r}"


class OpenCVCameras(CameraThreads):
    """Cameras read with OpenCV, one ``VideoCapture`` and one thread each.

    Each camera is opened and its first frame read and checked against the calibrated size
    when the source is made, so that a camera that does not open, a URL that fails or a
    wrong frame size is refused at once.

    Parameters
    ----------
    specs : sequence of int or str
        Per camera: a device index, a URL, or a GStreamer pipeline (see the module
        docstring).
    sizes : sequence of (width, height)
        The calibrated image size of each camera, pixels.
    fps : float
        The frame rate the cameras run at, frames/s (the grouping's rate).
    drops : sequence of CameraDrop
    retry_s : float
        Pause before a failed read is tried again, s.
    reopen_after : int
        Failed reads in a row after which the camera is closed and opened again (a device
        unplugged and plugged back in, a stream that dropped).

    Raises
    ------
    LiveError
        A camera that does not open or delivers no frame, or frames of another size.
    """

    def __init__(self, specs: Sequence[int | str], sizes: Sequence[tuple[int, int]],
                 fps: float, *, drops: Sequence[CameraDrop] = (), retry_s: float = 0.2,
                 reopen_after: int = 10) -> None:
        import cv2

        if len(specs) != len(sizes):
            raise LiveError(f"--cameras: {len(specs)} camera(s) given, but the rig has "
                            f"{len(sizes)}")
        super().__init__(len(specs), fps, drops)
        self.specs = tuple(specs)
        self.sizes = tuple((int(w), int(h)) for w, h in sizes)
        self.retry_s = float(retry_s)
        self.reopen_after = int(reopen_after)
        self.read_failures = [0] * len(specs)
        self.wrong_size = [0] * len(specs)
        self._caps: list[cv2.VideoCapture] = []
        self._first: list[np.ndarray | None] = []
        try:
            for spec, size in zip(self.specs, self.sizes, strict=True):
                cap = self._open(spec)
                self._caps.append(cap)
                ok, img = cap.read()
                if not ok or img is None:
                    raise LiveError(f"{describe_spec(spec)} opened but delivered no frame")
                self._check_size(spec, img, size)
                self._first.append(img)
        except BaseException:
            self._release()
            raise

    @staticmethod
    def _open(spec: int | str) -> object:
        import cv2

        if isinstance(spec, int):
            cap = cv2.VideoCapture(spec)
        elif "!" in spec:
            cap = cv2.VideoCapture(spec, cv2.CAP_GSTREAMER)
        else:
            cap = cv2.VideoCapture(spec)
        if not cap.isOpened():
            cap.release()
            raise LiveError(f"{describe_spec(spec)} does not open (check that it is "
                            "connected, not in use, and that the index or address is right)")
        return cap

    @staticmethod
    def _check_size(spec: int | str, img: np.ndarray, size: tuple[int, int]) -> None:
        h, w = img.shape[:2]
        if (w, h) != size or img.ndim != 3 or img.shape[2] != 3:
            raise LiveError(f"{describe_spec(spec)} delivers {w}x{h} frames, but the rig "
                            f"calibrates it at {size[0]}x{size[1]}; set the camera's "
                            "resolution or use the rig calibrated for it")

    def _read(self, camera: int) -> tuple[np.ndarray, int | None] | None:
        first = self._first[camera]
        if first is not None:
            self._first[camera] = None
            return first, None
        failed = 0
        while not self._stop.is_set():
            cap = self._caps[camera]
            ok, img = cap.read()  # type: ignore[attr-defined]
            if ok and img is not None:
                h, w = img.shape[:2]
                if (w, h) == self.sizes[camera] and img.ndim == 3:
                    if failed >= self.reopen_after:
                        self.notices.append(f"{describe_spec(self.specs[camera])} delivers "
                                            "frames again")
                    return img, None
                if self.wrong_size[camera] == 0:
                    self.notices.append(
                        f"{describe_spec(self.specs[camera])} sent a {w}x{h} frame, the rig "
                        f"calibrates it at {self.sizes[camera][0]}x{self.sizes[camera][1]}: "
                        "such frames are dropped")
                self.wrong_size[camera] += 1
            else:
                self.read_failures[camera] += 1
                failed += 1
                if failed == self.reopen_after:
                    self.notices.append(f"{describe_spec(self.specs[camera])} fails to deliver;"
                                        " it is opened again until it does")
                if failed >= self.reopen_after:
                    self._reopen(camera)
            self._stop.wait(self.retry_s)
        return None

    def _reopen(self, camera: int) -> None:
        try:
            cap = self._open(self.specs[camera])
        except LiveError:
            return
        old, self._caps[camera] = self._caps[camera], cap
        old.release()  # type: ignore[attr-defined]

    def _release(self) -> None:
        for cap in self._caps:
            cap.release()  # type: ignore[attr-defined]
        self._caps = []
