"""Random access to one camera's frames (a video file or a folder of images).

Frames are decoded on demand. A bounded LRU cache keeps the most recently used frames, so
that scrubbing back and forth in the app does not decode the same frame twice, and reading
forward through a video decodes each frame once (no seek).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import RecordingError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEFAULT_CACHE_FRAMES = 64


class FrameSource:
    """Base class: ``read(k)`` returns frame ``k`` as (H, W, 3) uint8 BGR; thread-safe."""

    def __init__(self, path: Path, cache_frames: int = DEFAULT_CACHE_FRAMES) -> None:
        if cache_frames < 1:
            raise ValueError(f"cache_frames must be >= 1, got {cache_frames}")
        self.path = path
        self.cache_frames = cache_frames
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    @property
    def frame_count(self) -> int:
        raise NotImplementedError

    def read(self, k: int) -> np.ndarray:
        with self._lock:
            img = self._cache.get(k)
            if img is not None:
                self._cache.move_to_end(k)
                return img
            img = self._decode(k)
            img.setflags(write=False)
            self._cache[k] = img
            if len(self._cache) > self.cache_frames:
                self._cache.popitem(last=False)
            return img

    def _decode(self, k: int) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        with self._lock:
            self._cache.clear()


class VideoFrames(FrameSource):
    """Frames of a video file that OpenCV's ``VideoCapture`` reads."""

    def __init__(self, path: Path, cache_frames: int = DEFAULT_CACHE_FRAMES) -> None:
        import cv2

        super().__init__(path, cache_frames)
        if not path.is_file():
            raise RecordingError(path, "video file not found")
        self._cap: Any = cv2.VideoCapture(str(path))
        if not self._cap.isOpened():
            raise RecordingError(path, "unreadable video: OpenCV cannot open it (truncated, "
                                       "corrupt, or an unsupported codec)")
        self._count = int(round(self._cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        if self._count <= 0:
            raise RecordingError(path, "unreadable video: it reports no frames")
        self._next = 0  # index of the frame the capture will return next

    @property
    def frame_count(self) -> int:
        return self._count

    def _decode(self, k: int) -> np.ndarray:
        import cv2

        if not 0 <= k < self._count:
            raise IndexError(f"frame {k} out of range 0..{self._count - 1}")
        if k != self._next:
            if 0 < k - self._next <= 8:  # a short skip forward: grabbing beats seeking
                for _ in range(k - self._next):
                    self._cap.grab()
            else:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, k)
        ok, img = self._cap.read()
        if not ok or img is None:
            self._next = -1
            raise RecordingError(self.path, f"frame {k} cannot be decoded: the video is "
                                            f"truncated or corrupt (it claims {self._count} "
                                            "frames)")
        self._next = k + 1
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        return np.ascontiguousarray(img)

    def close(self) -> None:
        super().close()
        with self._lock:
            self._cap.release()


class ImageFolderFrames(FrameSource):
    """Frames stored as numbered images in a folder; sorting the names sorts the frames."""

    def __init__(self, path: Path, cache_frames: int = DEFAULT_CACHE_FRAMES) -> None:
        super().__init__(path, cache_frames)
        self._files = sorted(p for p in path.iterdir()
                             if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            kinds = ", ".join(IMAGE_SUFFIXES)
            raise RecordingError(path, f"image folder holds no images ({kinds})")

    @property
    def frame_count(self) -> int:
        return len(self._files)

    def _decode(self, k: int) -> np.ndarray:
        import cv2

        if not 0 <= k < len(self._files):
            raise IndexError(f"frame {k} out of range 0..{len(self._files) - 1}")
        f = self._files[k]
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise RecordingError(f, "unreadable image (corrupt or not an image)")
        return img
