"""Random access to one camera's frames (a video file or a folder of images).

Frames are decoded on demand. A bounded LRU cache keeps the most recently used frames, so
that scrubbing back and forth in the app does not decode the same frame twice, and reading
forward through a video decodes each frame once (no seek).

Every error names the file and the frame. OpenCV's and FFmpeg's own log lines (such as
"moov atom not found", or libtiff's complaints, which go through OpenCV's log) are silenced
when this module is imported, so that a failure reaches the user as the project's one-line
message only; set ``OPENCV_LOG_LEVEL`` or ``OPENCV_FFMPEG_LOGLEVEL`` before starting to see
them again. libpng and libjpeg print their complaints straight to stderr, past any log level;
PNG and JPEG files are therefore checked here (signature, header, chunk checksums, end
marker) before they are handed to the decoder, so a truncated or corrupt file is reported by
this module and never reaches it.
"""

from __future__ import annotations

import os
import struct
import sys
import threading
import zlib
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import RecordingError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEFAULT_CACHE_FRAMES = 64
#: FFmpeg's AV_LOG_QUIET: nothing of libavformat's own logging reaches stderr
_FFMPEG_QUIET = "-8"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers that carry the image size (not DHT C4, JPG C8, DAC CC)
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE,
                       0xCF})


def quiet_opencv() -> None:
    """Silence OpenCV's and FFmpeg's log output, unless the user set its level by name."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", _FFMPEG_QUIET)  # read when FFmpeg starts
    if "OPENCV_LOG_LEVEL" in os.environ:
        return
    os.environ["OPENCV_LOG_LEVEL"] = "SILENT"  # read when OpenCV loads
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:  # already loaded: tell it directly
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


quiet_opencv()


class FrameSource:
    """Base class: ``read(k)`` returns frame ``k`` as (H, W, 3) uint8 BGR; thread-safe.

    ``expected_size`` (width, height), when set, is checked on every decoded frame.
    """

    def __init__(self, path: Path, cache_frames: int = DEFAULT_CACHE_FRAMES) -> None:
        if cache_frames < 1:
            raise ValueError(f"cache_frames must be >= 1, got {cache_frames}")
        self.path = path
        self.cache_frames = cache_frames
        self.expected_size: tuple[int, int] | None = None
        self.label = "frames"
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
            if self.expected_size is not None and (img.shape[1], img.shape[0]) \
                    != self.expected_size:
                w, h = self.expected_size
                raise RecordingError(self._frame_file(k), f"{self.label}: frame {k} is "
                                                          f"{img.shape[1]}x{img.shape[0]}, "
                                                          f"calibration says {w}x{h}")
            img.setflags(write=False)
            self._cache[k] = img
            if len(self._cache) > self.cache_frames:
                self._cache.popitem(last=False)
            return img

    def _frame_file(self, k: int) -> Path:
        """The file that holds frame ``k``."""
        return self.path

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
        count = self._cap.get(cv2.CAP_PROP_FRAME_COUNT)
        self._count = int(round(count)) if np.isfinite(count) and 0 < count < 2**31 else 0
        if self._count <= 0:
            self._cap.release()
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
            raise RecordingError(self.path, f"{self.label}: frame {k} cannot be decoded: the "
                                            f"video is truncated or corrupt (it claims "
                                            f"{self._count} frames)")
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
                             if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not self._files:
            kinds = ", ".join(IMAGE_SUFFIXES)
            raise RecordingError(path, f"image folder holds no images ({kinds})")

    @property
    def frame_count(self) -> int:
        return len(self._files)

    @property
    def files(self) -> tuple[Path, ...]:
        """The image files, in frame order."""
        return tuple(self._files)

    def _frame_file(self, k: int) -> Path:
        return self._files[k]

    def check_all(self) -> None:
        """Check every frame's header (readable, intact, the expected size) without decoding.

        PNG, JPEG and BMP files are checked from their bytes (see :func:`image_size`); other
        formats are decoded. About a millisecond per PNG frame of 640x480 (the chunk
        checksums are verified).

        Raises
        ------
        RecordingError
            Naming the first bad file and its frame index.
        """
        for k, f in enumerate(self._files):
            w, h = _image_size_or_error(f, k, self.label)
            if self.expected_size is not None and (w, h) != self.expected_size:
                ew, eh = self.expected_size
                raise RecordingError(f, f"{self.label}: frame {k} is {w}x{h}, calibration says "
                                        f"{ew}x{eh}")

    def _decode(self, k: int) -> np.ndarray:
        if not 0 <= k < len(self._files):
            raise IndexError(f"frame {k} out of range 0..{len(self._files) - 1}")
        f = self._files[k]
        data = _read_bytes(f, k, self.label)
        try:
            image_size(f, data)
        except _BadImage as e:
            raise RecordingError(f, f"{self.label}: frame {k}: {e}") from None
        img = _imdecode(data)
        if img is None:
            raise RecordingError(f, f"{self.label}: frame {k}: unreadable image (corrupt or "
                                    "not an image)")
        return img


# ---------------------------------------------------------------------------- image headers


class _BadImage(ValueError):
    """An image file whose structure is broken; the message says how."""


def _read_bytes(f: Path, k: int, label: str) -> bytes:
    try:
        return f.read_bytes()
    except OSError as e:
        raise RecordingError(f, f"{label}: frame {k} cannot be read ({e.strerror or e})") from None


def _image_size_or_error(f: Path, k: int, label: str) -> tuple[int, int]:
    try:
        return image_size(f, _read_bytes(f, k, label))
    except _BadImage as e:
        raise RecordingError(f, f"{label}: frame {k}: {e}") from None


def image_size(path: Path, data: bytes) -> tuple[int, int]:
    """(width, height) of an image file, checked from its bytes where the format allows.

    PNG: signature, IHDR first, every chunk's CRC, IEND present (catches truncation and
    corruption). JPEG: start marker, the segments up to the first scan, a frame header with
    the size, an end marker after the scan. BMP: header and pixel data present. Other
    formats are decoded by OpenCV.

    Parameters
    ----------
    path : Path
        The file (its suffix picks the format).
    data : bytes
        Its content.

    Raises
    ------
    ValueError
        (a private subclass) saying what is wrong.
    """
    suffix = path.suffix.lower()
    if suffix == ".png":
        return _png_size(data)
    if suffix in (".jpg", ".jpeg"):
        return _jpeg_size(data)
    if suffix == ".bmp":
        return _bmp_size(data)
    img = _imdecode(data)
    if img is None:
        raise _BadImage("unreadable image (corrupt or not an image)")
    return int(img.shape[1]), int(img.shape[0])


def _imdecode(data: bytes) -> np.ndarray | None:
    """OpenCV's decoding of an image file's bytes; None where it cannot."""
    import cv2

    if not data:
        return None
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        return None


def _png_size(data: bytes) -> tuple[int, int]:
    if not data.startswith(_PNG_SIGNATURE):
        raise _BadImage("not a PNG file (its signature is missing)")
    pos = len(_PNG_SIGNATURE)
    size: tuple[int, int] | None = None
    view = memoryview(data)
    while True:
        if pos + 8 > len(data):
            raise _BadImage("truncated PNG (it ends before its IEND chunk)")
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 8 + length + 4
        if end > len(data):
            raise _BadImage(f"truncated PNG (chunk {kind!r} runs past the end of the file)")
        crc = struct.unpack(">I", data[end - 4:end])[0]
        if zlib.crc32(view[pos + 4:end - 4]) != crc:
            raise _BadImage(f"corrupt PNG (chunk {kind!r} fails its checksum)")
        if size is None:
            if kind != b"IHDR" or length != 13:
                raise _BadImage("corrupt PNG (it does not start with an IHDR chunk)")
            w, h = struct.unpack(">II", data[pos + 8:pos + 16])
            if w == 0 or h == 0:
                raise _BadImage(f"corrupt PNG (size {w}x{h})")
            size = (int(w), int(h))
        if kind == b"IEND":
            return size
        pos = end


def _jpeg_size(data: bytes) -> tuple[int, int]:
    if not data.startswith(b"\xff\xd8"):
        raise _BadImage("not a JPEG file (its start marker is missing)")
    pos = 2
    size: tuple[int, int] | None = None
    n = len(data)
    while True:
        while pos < n and data[pos] == 0xFF and pos + 1 < n and data[pos + 1] == 0xFF:
            pos += 1  # fill bytes
        if pos + 4 > n:
            raise _BadImage("truncated JPEG (it ends before its image data)")
        if data[pos] != 0xFF:
            raise _BadImage(f"corrupt JPEG (no segment marker at byte {pos})")
        marker = data[pos + 1]
        if marker == 0xD9:
            raise _BadImage("corrupt JPEG (it ends before its image data)")
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        length = struct.unpack(">H", data[pos + 2:pos + 4])[0]
        if length < 2 or pos + 2 + length > n:
            raise _BadImage("truncated JPEG (a segment runs past the end of the file)")
        if marker in _JPEG_SOF:
            if length < 7:
                raise _BadImage("corrupt JPEG (short frame header)")
            h, w = struct.unpack(">HH", data[pos + 5:pos + 9])
            if w == 0 or h == 0:
                raise _BadImage(f"corrupt JPEG (size {w}x{h})")
            size = (int(w), int(h))
        if marker == 0xDA:  # start of scan: the entropy-coded data follows
            if size is None:
                raise _BadImage("corrupt JPEG (image data before a frame header)")
            if data.rfind(b"\xff\xd9", pos + 2 + length) < 0:
                raise _BadImage("truncated JPEG (its end marker is missing)")
            return size
        pos += 2 + length


def _bmp_size(data: bytes) -> tuple[int, int]:
    if len(data) < 30 or not data.startswith(b"BM"):
        raise _BadImage("not a BMP file (its header is missing or short)")
    offset, header = struct.unpack("<II", data[10:18])
    if header < 12 or len(data) < 14 + header:
        raise _BadImage("truncated BMP (short header)")
    if header == 12:
        w, h = struct.unpack("<HH", data[18:22])
        bpp, compression = struct.unpack("<H", data[24:26])[0], 0
    else:
        w, h = struct.unpack("<ii", data[18:26])
        bpp, compression = struct.unpack("<HI", data[28:34])
    h = abs(h)
    if w <= 0 or h == 0:
        raise _BadImage(f"corrupt BMP (size {w}x{h})")
    if compression == 0 and bpp in (1, 4, 8, 16, 24, 32):
        row = ((w * bpp + 31) // 32) * 4
        if len(data) < offset + row * h:
            raise _BadImage("truncated BMP (its pixel data is incomplete)")
    return int(w), int(h)
