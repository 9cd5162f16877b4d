"""The recording contract: load, validate and write recording folders (format version 1).

The format is described for users in ``docs/recording-format.md``. A recording is one folder
with ``recording.json``, ``signals.csv``, one video file or image folder per camera and an
optional ``ground_truth.npz``. Nothing is ever unpickled.

Every problem found while loading raises :class:`core.errors.RecordingError` naming the file
and the problem; nothing is silently guessed.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.data import checks
from core.data.calibration import (  # CameraCalibration, decompose_projection: used from here
    CameraCalibration,
    check_baselines,
    decompose_projection,  # noqa: F401
    parse_camera,
)
from core.data.checks import (
    escaped,
    integer,
    number,
    os_reason,
    plain_text,
    printable,
    read_json_object,
)
from core.data.frames import FrameSource, ImageFolderFrames, VideoFrames
from core.data.ground_truth import (  # GroundTruth, read/write_ground_truth: used from here
    GroundTruth,
    read_ground_truth,  # noqa: F401
    read_ground_truth_and_warnings,
    write_ground_truth,
)
from core.data.signals import (  # Signals, read/write_signals re-exported: used from here
    NO_PRESSURE,
    SIGNALS_HEADER,  # noqa: F401
    Signals,
    check_fps,
    frame_ranges,
    read_signals,  # noqa: F401
    read_signals_and_warnings,
    write_signals,
)
from core.errors import RecordingError

FORMAT_NAME = "heart-recording"
FORMAT_VERSION = 1
RECORDING_JSON = "recording.json"
DEFAULT_SIGNALS = "signals.csv"
DEFAULT_GROUND_TRUTH = "ground_truth.npz"


@dataclass(frozen=True)
class MarkerSpec:
    """The artificial landmarks' appearance.

    Attributes
    ----------
    diameter_mm : float
        Physical diameter of a marker disk, mm.
    hsv_min, hsv_max : (3,) tuple of int
        Inclusive colour range in OpenCV HSV (H in 0..179, S and V in 0..255).
    """

    diameter_mm: float = 5.0
    hsv_min: tuple[int, int, int] = (35, 80, 60)
    hsv_max: tuple[int, int, int] = (85, 255, 255)


class Recording:
    """A loaded, validated recording with random access to its frames.

    Use :func:`load_recording` to make one. Frames are decoded on demand through a bounded
    per-camera cache, so scrubbing back and forth stays cheap.

    ``warnings`` holds what the loader found usable but worth telling the user (missing
    samples, a suspicious ground truth), one line each; every command and the app show them.
    """

    def __init__(
        self,
        path: Path,
        *,
        fps: float,
        frame_count: int,
        cameras: tuple[CameraCalibration, ...],
        signals: Signals,
        markers: MarkerSpec,
        ground_truth: GroundTruth | None,
        sources: tuple[FrameSource, ...],
        metadata: dict[str, Any],
        warnings: tuple[str, ...] = (),
    ) -> None:
        self.path = path
        self.fps = fps
        self.frame_count = frame_count
        self.cameras = cameras
        self.signals = signals
        self.markers = markers
        self.ground_truth = ground_truth
        self._sources = sources
        self.metadata = metadata
        self.warnings = tuple(warnings)

    @property
    def camera_count(self) -> int:
        return len(self.cameras)

    @property
    def duration_s(self) -> float:
        return self.frame_count / self.fps

    def image(self, camera: int, k: int) -> np.ndarray:
        """Frame ``k`` of camera ``camera``: (H, W, 3) uint8, BGR."""
        if not 0 <= camera < len(self._sources):
            raise IndexError(f"camera index {camera} out of range 0..{len(self._sources) - 1}")
        if not 0 <= k < self.frame_count:
            raise IndexError(f"frame {k} out of range 0..{self.frame_count - 1}")
        return self._sources[camera].read(k)

    def images(self, k: int) -> list[np.ndarray]:
        """Frame ``k`` of every camera, in camera order: list of (H, W, 3) uint8, BGR."""
        return [self.image(c, k) for c in range(len(self._sources))]

    def close(self) -> None:
        for s in self._sources:
            s.close()

    def summary(self) -> str:
        """A human-readable multi-line summary (what ``heart-tracker info`` prints)."""
        sig = self.signals
        lines = [
            f"recording   {printable(str(self.path))}",
            f"frames      {self.frame_count} at {self.fps:g} fps ({self.duration_s:.2f} s)",
            f"cameras     {len(self.cameras)}",
        ]
        for cam in self.cameras:
            fx, fy = cam.K[0, 0], cam.K[1, 1]
            dist_mm = float(np.linalg.norm(cam.center_world))
            lines.append(
                f"  {cam.name:<8} {cam.width}x{cam.height}  f=({fx:.1f}, {fy:.1f}) px  "
                f"centre {dist_mm:.1f} mm from origin  calib={cam.source}  frames={cam.frames}"
            )
        if sig.has_pressure:
            p, missing = sig.pressure_kpa, sig.missing_frames
            lines.append(
                f"pressure    {np.nanmin(p):.2f} .. {np.nanmax(p):.2f} kPa"
                + (f", {missing.size} missing sample(s): frames {frame_ranges(missing)}"
                   if missing.size else "")
            )
        else:
            lines.append(f"pressure    none: {NO_PRESSURE}")
        if sig.has_ecg and sig.ecg_mv is not None:
            e, missing = sig.ecg_mv, sig.missing_ecg_frames
            lines.append(
                f"ecg         {np.nanmin(e):.2f} .. {np.nanmax(e):.2f} mV"
                + (f", {missing.size} missing sample(s): frames {frame_ranges(missing)}"
                   if missing.size else "")
            )
        else:
            lines.append("ecg         none")
        m = self.markers
        lines.append(f"markers     {m.diameter_mm:g} mm, HSV {list(m.hsv_min)}..{list(m.hsv_max)}")
        if self.ground_truth is not None:
            gt = self.ground_truth.positions
            lines.append(f"truth       {gt.shape[1]} markers")
        else:
            lines.append("truth       none")
        return "\n".join(lines)


# ---------------------------------------------------------------------------- loading


def load_recording(path: Path | str, *, check_frames: bool = True) -> Recording:
    """Load and validate a recording folder.

    Parameters
    ----------
    path : Path or str
        The recording folder (or its ``recording.json``).
    check_frames : bool
        Open every camera's frames and check them: a video's frame count and that its first
        and last frames decode at the calibrated size (catches truncated videos); every image
        of an image folder (its header: intact, readable, the calibrated size) and the first
        and last decoded. On by default.

    Raises
    ------
    RecordingError
        Naming the file at fault and the problem, in one line. Whatever the file system or
        a parser raises on bad input ends as one.
    """
    folder = Path(path)
    try:
        return _load(folder, check_frames)
    except RecordingError as e:
        if escaped(str(e)) == str(e):
            raise
        # a path with a line break or undecodable bytes: said with escapes, on one line
        raise RecordingError(None if e.path is None else escaped(str(e.path)),
                             escaped(e.problem)) from None
    except OSError as e:  # a path too long, a permission, an I/O error, ...
        where = e.filename if isinstance(e.filename, str | Path) else folder
        raise RecordingError(printable(str(where)), f"cannot be read ({os_reason(e)})") from None
    except RecursionError:
        raise RecordingError(folder, "nested too deeply to read") from None
    except MemoryError:
        raise RecordingError(folder, "too large to load into memory") from None


def _load(folder: Path, check_frames: bool) -> Recording:
    if "\x00" in str(folder):
        raise RecordingError(printable(repr(str(folder))), "a path cannot hold a NUL character")
    if folder.name == RECORDING_JSON and folder.is_file():
        folder = folder.parent
    if not folder.exists():
        raise RecordingError(folder, "no such recording folder")
    if not folder.is_dir():
        raise RecordingError(folder, "not a folder; a recording is a folder with recording.json")
    folder = folder.resolve()
    meta_path = folder / RECORDING_JSON
    meta = read_json_object(meta_path)
    warnings: list[str] = []

    fmt = meta.get("format")
    if fmt != FORMAT_NAME:
        raise RecordingError(meta_path, f'"format" must be "{FORMAT_NAME}", found '
                                        f"{checks._show(fmt)}")
    version = meta.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version != FORMAT_VERSION:
        raise RecordingError(
            meta_path,
            f"unknown format version {checks._show(version)}; this tool reads version "
            f"{FORMAT_VERSION} (the integer {FORMAT_VERSION})",
        )
    units = meta.get("units", "mm")
    if units != "mm":
        raise RecordingError(meta_path, f'"units" must be "mm" in version 1, found '
                                        f"{checks._show(units)}")
    fps = number(meta.get("fps"), '"fps"', meta_path, *checks.FPS_RANGE, "frames per second")
    frame_count = integer(meta.get("frame_count"), '"frame_count"', meta_path,
                          *checks.FRAME_COUNT_RANGE)

    cams_json = meta.get("cameras")
    if not isinstance(cams_json, list):
        raise RecordingError(meta_path, '"cameras" must be a list of camera objects')
    if len(cams_json) < 2:
        raise RecordingError(meta_path, f"at least 2 cameras are needed for 3D reconstruction, "
                                        f"found {len(cams_json)}")
    if len(cams_json) > 3:
        raise RecordingError(meta_path, f"at most 3 cameras are supported, found {len(cams_json)}")
    cameras = tuple(parse_camera(c, i, meta_path) for i, c in enumerate(cams_json))
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise RecordingError(meta_path, f"camera names must be unique, found {names}")
    check_baselines(cameras, meta_path)

    markers = _parse_markers(meta.get("markers"), meta_path)
    sources: list[FrameSource] = []
    try:
        for cam in cameras:
            fpath = _inside(folder, cam.frames, meta_path, f"camera {cam.name!r} frames")
            src = _open_frames(fpath, cam)
            sources.append(src)
            if check_frames:
                _check_source(src, fpath, cam, frame_count)
        signals_rel = meta.get("signals", DEFAULT_SIGNALS)
        signals_path = _inside(folder, signals_rel, meta_path, '"signals"')
        signals, signal_warnings = read_signals_and_warnings(signals_path, frame_count)
        check_fps(fps, signals.time_s, meta_path, signals_path)
        warnings += signal_warnings
        gt: GroundTruth | None = None
        gt_rel = meta.get("ground_truth")
        if gt_rel is not None:
            gt_path = _inside(folder, gt_rel, meta_path, '"ground_truth"')
            gt, gt_warnings = read_ground_truth_and_warnings(gt_path, frame_count, len(cameras))
            warnings += gt_warnings
    except BaseException:
        for s in sources:
            s.close()
        raise
    return Recording(
        folder,
        fps=fps,
        frame_count=frame_count,
        cameras=cameras,
        signals=signals,
        markers=markers,
        ground_truth=gt,
        sources=tuple(sources),
        metadata=meta,
        warnings=tuple(warnings),
    )


def _parse_markers(m: Any, where: Path) -> MarkerSpec:
    if m is None:
        return MarkerSpec()
    if not isinstance(m, dict):
        raise RecordingError(where, '"markers" must be an object')
    d = MarkerSpec()
    diameter = number(m.get("diameter_mm", d.diameter_mm), "markers.diameter_mm", where,
                      *checks.MARKER_DIAMETER_RANGE_MM, "mm")
    lo = _hsv(m.get("hsv_min", list(d.hsv_min)), "markers.hsv_min", where)
    hi = _hsv(m.get("hsv_max", list(d.hsv_max)), "markers.hsv_max", where)
    if any(a > b for a, b in zip(lo, hi, strict=True)):
        raise RecordingError(where, f"markers.hsv_min {list(lo)} exceeds hsv_max {list(hi)}")
    return MarkerSpec(diameter, lo, hi)


def _hsv(v: Any, what: str, where: Path) -> tuple[int, int, int]:
    if (not isinstance(v, list) or len(v) != 3
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)):
        raise RecordingError(where, f"{what} must be three integers [H, S, V], found "
                                    f"{checks._show(v)}")
    h, s, val = v
    if not (0 <= h <= 179 and 0 <= s <= 255 and 0 <= val <= 255):
        raise RecordingError(where, f"{what} out of range (H 0..179, S and V 0..255): {v}")
    return (h, s, val)


def _inside(folder: Path, rel: Any, where: Path, what: str) -> Path:
    if not isinstance(rel, str) or not rel:
        raise RecordingError(where, f"{what} must be a path relative to the recording folder")
    plain_text(rel, what, where, max_length=4096)
    p = Path(rel)
    if p.is_absolute():
        raise RecordingError(where, f"{what} path {rel!r} is absolute; it must be relative to "
                                    "the recording folder")
    full = (folder / p).resolve()
    if not full.is_relative_to(folder):
        raise RecordingError(where, f"{what} path {rel!r} leaves the recording folder; "
                                    "keep every file inside it")
    return full


def _open_frames(path: Path, cam: CameraCalibration) -> FrameSource:
    if path.is_dir():
        src: FrameSource = ImageFolderFrames(path)
    elif not path.exists():
        raise RecordingError(path, f"camera {cam.name!r}: frames not found (a video file or a "
                                   "folder of numbered images)")
    else:
        src = VideoFrames(path)
    src.expected_size = (cam.width, cam.height)
    src.label = f"camera {cam.name!r}"
    return src


def _check_source(src: FrameSource, path: Path, cam: CameraCalibration, frame_count: int) -> None:
    n = src.frame_count
    if n != frame_count:
        raise RecordingError(path, f"camera {cam.name!r}: holds {n} frames but recording.json "
                                   f"says frame_count {frame_count}")
    if isinstance(src, ImageFolderFrames):
        src.check_all()  # every header: readable, intact, the calibrated size
    for k in (0, frame_count - 1):
        src.read(k)  # decodes; RecordingError on a truncated or unreadable file, or a size


# ---------------------------------------------------------------------------- writing


class RecordingWriter:
    """Write a recording folder frame by frame, then its metadata.

    ``recording.json`` is written last, by :meth:`close`, so a folder without it is visibly
    incomplete. An existing recording is never overwritten unless ``overwrite=True``.

    Parameters
    ----------
    folder : Path or str
        Output folder; created if needed.
    fps : float
        Frame rate, frames per second.
    cameras : sequence of CameraCalibration
        The rig; each camera's ``frames`` names its video (``.mp4``) or image folder.
    markers : MarkerSpec
        Marker appearance written to ``recording.json``.
    overwrite : bool
        Replace an existing recording in ``folder``.
    video_quality : float
        OpenCV ``VIDEOWRITER_PROP_QUALITY`` (0..100) for mp4 output.
    fourcc : str
        The codec of video output: ``"mp4v"`` (lossy, small), or ``"HFYU"`` (HuffYUV in an
        ``.avi``: lossless, about 2 ms a 640x480 frame, a third of a megabyte each) for a
        recording that must decode to exactly the frames written (a live run's).
    """

    def __init__(
        self,
        folder: Path | str,
        *,
        fps: float,
        cameras: Sequence[CameraCalibration],
        markers: MarkerSpec | None = None,
        overwrite: bool = False,
        video_quality: float = 95.0,
        extra_metadata: dict[str, Any] | None = None,
        fourcc: str = "mp4v",
    ) -> None:
        import cv2

        self.folder = Path(folder)
        if (self.folder / RECORDING_JSON).exists() and not overwrite:
            raise RecordingError(self.folder / RECORDING_JSON,
                                 "a recording already exists here; choose another folder or "
                                 "allow overwriting")
        if self.folder.exists() and not self.folder.is_dir():
            raise RecordingError(self.folder, "exists and is not a folder")
        if not 2 <= len(cameras) <= 3:
            raise ValueError(f"cameras: 2 or 3 cameras are allowed, got {len(cameras)}")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / RECORDING_JSON).unlink(missing_ok=True)
        self.fps = float(fps)
        self.cameras = tuple(cameras)
        self.markers = markers or MarkerSpec()
        self.extra_metadata = extra_metadata or {}
        self.frame_count = 0
        self._writers: list[Any] = []
        for cam in self.cameras:
            target = _inside(self.folder.resolve(), cam.frames, self.folder, "frames")
            if target.suffix.lower() in (".mp4", ".avi", ".mkv", ".mov"):
                if target.is_dir():
                    shutil.rmtree(target)
                target.unlink(missing_ok=True)
                w = cv2.VideoWriter(str(target), cv2.VideoWriter_fourcc(*fourcc), self.fps,
                                    (cam.width, cam.height))
                if not w.isOpened():
                    raise RecordingError(target, "OpenCV cannot open a video writer here")
                w.set(cv2.VIDEOWRITER_PROP_QUALITY, float(video_quality))
                self._writers.append(w)
            else:
                if target.exists():
                    if target.is_dir():
                        shutil.rmtree(target)
                    else:
                        target.unlink()
                target.mkdir(parents=True)
                self._writers.append(target)

    def write_frame(self, images: Sequence[np.ndarray]) -> None:
        """Append one synchronized frame: one (H, W, 3) uint8 BGR image per camera."""
        import cv2

        if len(images) != len(self.cameras):
            raise ValueError(f"images: expected {len(self.cameras)}, got {len(images)}")
        for cam, img, w in zip(self.cameras, images, self._writers, strict=True):
            if img.shape != (cam.height, cam.width, 3) or img.dtype != np.uint8:
                raise ValueError(f"camera {cam.name!r}: image must be ({cam.height}, {cam.width},"
                                 f" 3) uint8, got {img.shape} {img.dtype}")
            if isinstance(w, Path):
                cv2.imwrite(str(w / f"{self.frame_count:06d}.png"), img)
            else:
                w.write(img)
        self.frame_count += 1

    def close(self, signals: Signals, ground_truth: GroundTruth | None = None) -> Path:
        """Finish the videos and write ``signals.csv``, ``ground_truth.npz``, ``recording.json``.

        Returns the recording folder.
        """
        for w in self._writers:
            if not isinstance(w, Path):
                w.release()
        self._writers = []
        if signals.frame.shape[0] != self.frame_count:
            raise ValueError(f"signals: {signals.frame.shape[0]} rows for {self.frame_count} "
                             "written frames")
        write_signals(self.folder / DEFAULT_SIGNALS, signals)
        meta: dict[str, Any] = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "units": "mm",
            "fps": self.fps,
            "frame_count": self.frame_count,
            "cameras": [c.to_json() for c in self.cameras],
            "signals": DEFAULT_SIGNALS,
            "markers": {
                "diameter_mm": self.markers.diameter_mm,
                "hsv_min": list(self.markers.hsv_min),
                "hsv_max": list(self.markers.hsv_max),
            },
        }
        if ground_truth is not None:
            write_ground_truth(self.folder / DEFAULT_GROUND_TRUTH, ground_truth)
            meta["ground_truth"] = DEFAULT_GROUND_TRUTH
        meta.update(self.extra_metadata)
        (self.folder / RECORDING_JSON).write_text(json.dumps(meta, indent=2) + "\n",
                                                  encoding="utf-8")
        return self.folder
