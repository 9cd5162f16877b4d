"""The calibration videos of a rig: one video file or image folder per camera, in step.

Frame ``k`` of every camera was taken at the same instant, so every camera must have the
same number of frames, and every frame of one camera the same size. Both are checked here,
with one line naming the file (and the frame) at fault.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from core.data.frames import FrameSource, ImageFolderFrames, VideoFrames
from core.errors import RecordingError


def open_frames(path: Path | str) -> FrameSource:
    """A video file or an image folder as a :class:`core.data.frames.FrameSource`.

    Raises
    ------
    RecordingError
        Missing, unreadable, or a folder without images.
    """
    path = Path(path)
    if path.is_dir():
        return ImageFolderFrames(path, cache_frames=2)
    if not path.exists():
        raise RecordingError(path, "not found (give a video file or a folder of images)")
    return VideoFrames(path, cache_frames=2)


class CalibrationFrames:
    """The cameras' frame sources, checked to be in step.

    Parameters
    ----------
    paths : sequence of Path or str
        One video file or image folder per camera.
    names : sequence of str, optional
        Camera names; default: the file (or folder) stems.

    Raises
    ------
    RecordingError
        A source cannot be read, two sources have different frame counts, or two cameras
        have the same name.
    """

    def __init__(self, paths: Sequence[Path | str], names: Sequence[str] | None = None) -> None:
        self.paths = [Path(p) for p in paths]
        self.names = list(names) if names is not None else [p.stem for p in self.paths]
        if len(self.names) != len(self.paths):
            raise RecordingError(None, f"--names gives {len(self.names)} names for "
                                       f"{len(self.paths)} videos")
        for i, n in enumerate(self.names):
            if not n or self.names.index(n) != i:
                raise RecordingError(self.paths[i], f"camera name {n!r} is empty or used "
                                                    "twice; name the cameras with --names")
        self.sources: list[FrameSource] = []
        try:
            for p in self.paths:
                self.sources.append(open_frames(p))
            counts = [s.frame_count for s in self.sources]
            for p, n in zip(self.paths, counts, strict=True):
                if n != counts[0]:
                    raise RecordingError(p, f"has {n} frames but {self.paths[0]} has "
                                            f"{counts[0]}; the videos must be taken at the "
                                            "same instants (frame i of each), so of equal "
                                            "length")
            self.sizes: list[tuple[int, int] | None] = [None] * len(self.sources)
        except BaseException:
            self.close()
            raise

    @property
    def camera_count(self) -> int:
        return len(self.sources)

    @property
    def frame_count(self) -> int:
        return self.sources[0].frame_count

    def size(self, c: int) -> tuple[int, int]:
        """(width, height) of camera ``c``'s frames, px (read from its first frame)."""
        if self.sizes[c] is None:
            self.image(c, 0)
        size = self.sizes[c]
        assert size is not None
        return size

    def image(self, c: int, k: int) -> np.ndarray:
        """Frame ``k`` of camera ``c``, (H, W, 3) uint8 BGR.

        Raises
        ------
        RecordingError
            The frame cannot be decoded, or its size differs from the camera's first frame.
        """
        src = self.sources[c]
        img = src.read(k)
        size = (int(img.shape[1]), int(img.shape[0]))
        if self.sizes[c] is None:
            self.sizes[c] = size
        elif size != self.sizes[c]:
            w, h = self.sizes[c]  # type: ignore[misc]
            where = src.files[k] if isinstance(src, ImageFolderFrames) else src.path
            raise RecordingError(where, f"frame {k} is {size[0]}x{size[1]} but the camera's "
                                        f"first frame is {w}x{h}; all frames of a camera "
                                        "must have one size")
        return img

    def close(self) -> None:
        for s in self.sources:
            s.close()


__all__ = ["CalibrationFrames", "open_frames"]
