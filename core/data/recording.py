"""The recording contract: load, validate and write recording folders (format version 1).

The format is described for users in ``docs/recording-format.md``. A recording is one folder
with ``recording.json``, ``signals.csv``, one video file or image folder per camera and an
optional ``ground_truth.npz``. Nothing is ever unpickled.

Every problem found while loading raises :class:`core.errors.RecordingError` naming the file
and the problem; nothing is silently guessed.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from core.data.frames import FrameSource, ImageFolderFrames, VideoFrames
from core.errors import RecordingError

FORMAT_NAME = "heart-recording"
FORMAT_VERSION = 1
RECORDING_JSON = "recording.json"
DEFAULT_SIGNALS = "signals.csv"
DEFAULT_GROUND_TRUTH = "ground_truth.npz"
SIGNALS_HEADER = ("frame", "time_s", "pressure_kpa")
_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)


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


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """One camera of the rig, OpenCV convention: ``x_c = R @ X + t``, then ``K`` and ``dist``.

    Attributes
    ----------
    name : str
        Camera name, unique in the recording.
    width, height : int
        Image size, pixels.
    K : (3, 3) float64
        Intrinsic matrix, pixels; pixel (0, 0) is the centre of the top-left pixel.
    dist : (D,) float64
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]); empty for none.
    R : (3, 3) float64
        Rotation world -> camera (``R_cam_world``).
    t : (3,) float64
        Translation world -> camera, mm.
    frames : str
        Video file or image folder, relative to the recording folder.
    source : {"KRt", "P"}
        How the calibration is (or will be) written in ``recording.json``: as ``K/R/t`` or as a
        3x4 projection matrix ``P`` (then ``dist`` must be empty).
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    frames: str
    source: Literal["KRt", "P"] = "KRt"

    @property
    def P(self) -> np.ndarray:
        """(3, 4) float64 projection matrix ``K [R | t]`` (ignores distortion)."""
        return self.K @ np.hstack([self.R, self.t.reshape(3, 1)])

    @property
    def center_world(self) -> np.ndarray:
        """(3,) float64, mm: the camera centre in world coordinates."""
        return -self.R.T @ self.t

    def to_json(self) -> dict[str, Any]:
        """The camera's entry in ``recording.json``."""
        out: dict[str, Any] = {"name": self.name, "width": int(self.width),
                               "height": int(self.height)}
        if self.source == "P":
            if self.dist.size and np.any(self.dist != 0):
                raise ValueError(f"camera {self.name!r}: a P-matrix camera has no distortion")
            out["P"] = self.P.tolist()
        else:
            out["K"] = self.K.tolist()
            out["dist"] = self.dist.tolist()
            out["R"] = self.R.tolist()
            out["t"] = self.t.tolist()
        out["frames"] = self.frames
        return out


@dataclass(frozen=True, eq=False)
class Signals:
    """The per-frame signals of ``signals.csv``.

    Attributes
    ----------
    frame : (T,) int64
        Frame indices 0..T-1.
    time_s : (T,) float64
        Acquisition time of each frame, s.
    pressure_kpa : (T,) float64
        Measured heart pressure, kPa; NaN where the sample is missing.
    """

    frame: np.ndarray
    time_s: np.ndarray
    pressure_kpa: np.ndarray

    @property
    def missing_frames(self) -> np.ndarray:
        """(K,) int64: frames whose pressure sample is missing."""
        return self.frame[~np.isfinite(self.pressure_kpa)]

    def pressure_filled(self) -> np.ndarray:
        """(T,) float64, kPa: pressure with missing samples linearly interpolated in time."""
        p = self.pressure_kpa
        ok = np.isfinite(p)
        if ok.all() or not ok.any():
            return p.copy()
        return np.interp(self.time_s, self.time_s[ok], p[ok])


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Optional ground truth of a synthetic or phantom recording.

    Attributes
    ----------
    positions : (T, M, 3) float64
        True marker centres in the world frame, mm; NaN where a marker does not exist yet.
    visible : (T, C, M) bool or None
        Whether marker m is visible in camera c at frame t.
    extras : dict of str to ndarray
        Further arrays of the file, kept for evaluation (never object arrays).
    """

    positions: np.ndarray
    visible: np.ndarray | None = None
    extras: dict[str, np.ndarray] = field(default_factory=dict)


class Recording:
    """A loaded, validated recording with random access to its frames.

    Use :func:`load_recording` to make one. Frames are decoded on demand through a bounded
    per-camera cache, so scrubbing back and forth stays cheap.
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
        p = self.signals.pressure_kpa
        lines = [
            f"recording   {self.path}",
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
        missing = self.signals.missing_frames
        if np.isfinite(p).any():
            lines.append(
                f"pressure    {np.nanmin(p):.2f} .. {np.nanmax(p):.2f} kPa"
                + (f", {missing.size} missing sample(s): frames {_ranges(missing)}"
                   if missing.size else "")
            )
        else:
            lines.append("pressure    no samples")
        m = self.markers
        lines.append(f"markers     {m.diameter_mm:g} mm, HSV {list(m.hsv_min)}..{list(m.hsv_max)}")
        if self.ground_truth is not None:
            gt = self.ground_truth.positions
            lines.append(f"truth       {gt.shape[1]} markers")
        else:
            lines.append("truth       none")
        return "\n".join(lines)


def _ranges(frames: np.ndarray, limit: int = 8) -> str:
    parts: list[str] = []
    if frames.size == 0:
        return ""
    start = prev = int(frames[0])
    for f in list(map(int, frames[1:])) + [None]:  # type: ignore[list-item]
        if f is not None and f == prev + 1:
            prev = f
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if f is not None:
            start = prev = f
    text = ", ".join(parts[:limit])
    return text + (", ..." if len(parts) > limit else "")


# ---------------------------------------------------------------------------- loading


def load_recording(path: Path | str, *, check_frames: bool = True) -> Recording:
    """Load and validate a recording folder.

    Parameters
    ----------
    path : Path or str
        The recording folder (or its ``recording.json``).
    check_frames : bool
        Open every camera's frames and check their count, size and that the last frame
        decodes (catches truncated videos). On by default.

    Raises
    ------
    RecordingError
        Naming the file at fault and the problem.
    """
    folder = Path(path)
    if folder.name == RECORDING_JSON and folder.is_file():
        folder = folder.parent
    if not folder.exists():
        raise RecordingError(folder, "no such recording folder")
    if not folder.is_dir():
        raise RecordingError(folder, "not a folder; a recording is a folder with recording.json")
    folder = folder.resolve()
    meta_path = folder / RECORDING_JSON
    meta = _read_json(meta_path)

    fmt = meta.get("format")
    if fmt != FORMAT_NAME:
        raise RecordingError(meta_path, f'"format" must be "{FORMAT_NAME}", found {fmt!r}')
    version = meta.get("version")
    if version != FORMAT_VERSION:
        raise RecordingError(
            meta_path,
            f"unknown format version {version!r}; this tool reads version {FORMAT_VERSION}",
        )
    units = meta.get("units", "mm")
    if units != "mm":
        raise RecordingError(meta_path, f'"units" must be "mm" in version 1, found {units!r}')
    fps = _positive_number(meta, "fps", meta_path)
    frame_count = meta.get("frame_count")
    if isinstance(frame_count, bool) or not isinstance(frame_count, int) or frame_count < 1:
        raise RecordingError(meta_path, f'"frame_count" must be a positive integer, '
                                        f"found {frame_count!r}")

    cams_json = meta.get("cameras")
    if not isinstance(cams_json, list):
        raise RecordingError(meta_path, '"cameras" must be a list of camera objects')
    if len(cams_json) < 2:
        raise RecordingError(meta_path, f"at least 2 cameras are needed for 3D reconstruction, "
                                        f"found {len(cams_json)}")
    if len(cams_json) > 3:
        raise RecordingError(meta_path, f"at most 3 cameras are supported, found {len(cams_json)}")
    cameras = tuple(_parse_camera(c, i, meta_path, folder) for i, c in enumerate(cams_json))
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise RecordingError(meta_path, f"camera names must be unique, found {names}")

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
        signals_path = _inside(folder, signals_rel, meta_path, "signals")
        signals = read_signals(signals_path, frame_count)
        gt: GroundTruth | None = None
        gt_rel = meta.get("ground_truth")
        if gt_rel is not None:
            gt_path = _inside(folder, gt_rel, meta_path, "ground_truth")
            gt = read_ground_truth(gt_path, frame_count, len(cameras))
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
    )


def _read_json(meta_path: Path) -> dict[str, Any]:
    if not meta_path.is_file():
        raise RecordingError(meta_path, "missing; every recording folder needs a recording.json")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise RecordingError(meta_path, "not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise RecordingError(meta_path, f"invalid JSON at line {e.lineno}, column {e.colno}: "
                                        f"{e.msg}") from None
    if not isinstance(meta, dict):
        raise RecordingError(meta_path, "must hold one JSON object")
    return meta


def _positive_number(obj: dict[str, Any], key: str, where: Path) -> float:
    v = obj.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise RecordingError(where, f'"{key}" must be a positive number, found {v!r}')
    return float(v)


def _matrix(value: Any, shape: tuple[int, ...], what: str, where: Path) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RecordingError(where, f"{what} must be a numeric array of shape {shape}") from None
    if arr.shape != shape:
        raise RecordingError(where, f"{what} must have shape {shape}, found {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise RecordingError(where, f"{what} holds non-finite values")
    return arr


def _parse_camera(c: Any, i: int, where: Path, folder: Path) -> CameraCalibration:
    if not isinstance(c, dict):
        raise RecordingError(where, f"cameras[{i}] must be an object")
    name = c.get("name", f"cam{i}")
    if not isinstance(name, str) or not name:
        raise RecordingError(where, f"cameras[{i}].name must be a non-empty string")
    label = f"camera {name!r}"
    width, height = c.get("width"), c.get("height")
    for key, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise RecordingError(where, f"{label}: {key} must be a positive integer, found {v!r}")
    frames = c.get("frames")
    if not isinstance(frames, str) or not frames:
        raise RecordingError(where, f"{label}: frames must name a video file or image folder")
    if "P" in c:
        if any(k in c for k in ("K", "R", "t")):
            raise RecordingError(where, f"{label}: give either P or K/R/t, not both")
        P = _matrix(c["P"], (3, 4), f"{label}: P", where)
        K, R, t = decompose_projection(P, where=where, label=label)
        dist = np.zeros(0)
        if c.get("dist"):
            raise RecordingError(where, f"{label}: a P-matrix camera cannot carry distortion")
        source: Literal["KRt", "P"] = "P"
    else:
        for key in ("K", "R", "t"):
            if key not in c:
                raise RecordingError(where, f"{label}: missing {key!r} (or give a 3x4 'P')")
        K = _matrix(c["K"], (3, 3), f"{label}: K", where)
        R = _matrix(c["R"], (3, 3), f"{label}: R", where)
        t = _matrix(c["t"], (3,), f"{label}: t", where)
        raw = c.get("dist") or []
        try:
            dist = np.asarray(raw, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise RecordingError(where, f"{label}: dist must be a list of numbers") from None
        if dist.size not in _DIST_LENGTHS or not np.all(np.isfinite(dist)):
            raise RecordingError(where, f"{label}: dist must hold 0, 4, 5, 8, 12 or 14 finite "
                                        f"numbers (OpenCV order), found {dist.size}")
        source = "KRt"
    _check_intrinsics(K, where, label)
    _check_rotation(R, where, label)
    return CameraCalibration(name=name, width=width, height=height, K=K, dist=dist, R=R, t=t,
                             frames=frames, source=source)


def _check_intrinsics(K: np.ndarray, where: Path, label: str) -> None:
    if abs(np.linalg.det(K)) < 1e-9 or np.linalg.cond(K) > 1e12:
        raise RecordingError(where, f"{label}: K is not invertible; check the focal lengths "
                                    f"(K[0][0], K[1][1]) and that K[2] is [0, 0, 1]")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise RecordingError(where, f"{label}: K must be upper triangular with last row [0, 0, 1]")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RecordingError(where, f"{label}: K must have positive focal lengths")


def _check_rotation(R: np.ndarray, where: Path, label: str) -> None:
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > 1e-6 or abs(det - 1.0) > 1e-6:
        raise RecordingError(
            where,
            f"{label}: R is not a rotation matrix (|R R^T - I| = {err:.2g}, det R = {det:.4g}); "
            "it must be orthonormal with determinant +1",
        )


def decompose_projection(
    P: np.ndarray, *, where: Path | None = None, label: str = "camera"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a 3x4 projection matrix into ``K`` (upper triangular, K[2,2]=1), ``R``, ``t``.

    Uses an RQ decomposition of the left 3x3 block with the signs fixed so that ``K`` has a
    positive diagonal and ``det R = +1``; the overall scale and sign of ``P`` are free.

    Parameters
    ----------
    P : (3, 4) float64
        Projection matrix mapping homogeneous world points (mm) to homogeneous pixels.
    """
    import scipy.linalg

    M = P[:, :3]
    if abs(np.linalg.det(M)) < 1e-12 * max(1.0, float(np.abs(M).max()) ** 3):
        raise RecordingError(where, f"{label}: P is degenerate (its left 3x3 block is singular)")
    # Make the scale such that the camera looks along +z for points in front of it.
    if np.linalg.det(M) < 0:
        P = -P
        M = P[:, :3]
    K, R = scipy.linalg.rq(M)
    S = np.diag(np.sign(np.diag(K)))
    K = K @ S
    R = S @ R
    t = np.linalg.solve(K, P[:, 3])
    scale = K[2, 2]
    K = K / scale
    if np.linalg.det(R) < 0:  # cannot happen after the sign fix above, kept as a guard
        R, t = -R, -t
    return K, R, t


def _parse_markers(m: Any, where: Path) -> MarkerSpec:
    if m is None:
        return MarkerSpec()
    if not isinstance(m, dict):
        raise RecordingError(where, '"markers" must be an object')
    d = MarkerSpec()
    diameter = m.get("diameter_mm", d.diameter_mm)
    if isinstance(diameter, bool) or not isinstance(diameter, int | float) or not diameter > 0:
        raise RecordingError(where, f"markers.diameter_mm must be a positive number, "
                                    f"found {diameter!r}")
    lo = _hsv(m.get("hsv_min", list(d.hsv_min)), "markers.hsv_min", where)
    hi = _hsv(m.get("hsv_max", list(d.hsv_max)), "markers.hsv_max", where)
    if any(a > b for a, b in zip(lo, hi, strict=True)):
        raise RecordingError(where, f"markers.hsv_min {list(lo)} exceeds hsv_max {list(hi)}")
    return MarkerSpec(float(diameter), lo, hi)


def _hsv(v: Any, what: str, where: Path) -> tuple[int, int, int]:
    if (not isinstance(v, list) or len(v) != 3
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)):
        raise RecordingError(where, f"{what} must be three integers [H, S, V], found {v!r}")
    h, s, val = v
    if not (0 <= h <= 179 and 0 <= s <= 255 and 0 <= val <= 255):
        raise RecordingError(where, f"{what} out of range (H 0..179, S and V 0..255): {v}")
    return (h, s, val)


def _inside(folder: Path, rel: Any, where: Path, what: str) -> Path:
    if not isinstance(rel, str) or not rel:
        raise RecordingError(where, f"{what} must be a path relative to the recording folder")
    p = Path(rel)
    if p.is_absolute():
        raise RecordingError(where, f"{what} path {rel!r} is absolute; it must be relative to "
                                    "the recording folder")
    full = (folder / p).resolve()
    if not full.is_relative_to(folder):
        raise RecordingError(where, f"{what} path {rel!r} leaves the recording folder; "
                                    "keep every file inside it")
    return full


def read_signals(path: Path, frame_count: int) -> Signals:
    """Read and check ``signals.csv`` against the recording's frame count."""
    if not path.is_file():
        raise RecordingError(path, "missing; signals.csv (frame,time_s,pressure_kpa) is required")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise RecordingError(path, "not UTF-8 text") from None
    rows = list(csv.reader(text.splitlines()))
    rows = [r for r in rows if r and any(x.strip() for x in r)]
    if not rows:
        raise RecordingError(path, "empty; expected a header frame,time_s,pressure_kpa")
    header = tuple(x.strip() for x in rows[0])
    missing_cols = [h for h in SIGNALS_HEADER if h not in header]
    if missing_cols:
        raise RecordingError(path, f"header lacks column(s) {missing_cols}; expected "
                                   f"{','.join(SIGNALS_HEADER)}")
    idx = [header.index(h) for h in SIGNALS_HEADER]
    body = rows[1:]
    if len(body) != frame_count:
        few = "too few" if len(body) < frame_count else "too many"
        raise RecordingError(path, f"{few} rows: {len(body)} data rows for frame_count "
                                   f"{frame_count}; one row per frame is required")
    frame = np.empty(frame_count, np.int64)
    time_s = np.empty(frame_count)
    pressure = np.empty(frame_count)
    for n, r in enumerate(body):
        line = n + 2
        if len(r) < len(header):
            raise RecordingError(path, f"line {line}: {len(r)} fields, header has {len(header)}")
        f_txt, t_txt, p_txt = (r[i].strip() for i in idx)
        try:
            frame[n] = int(f_txt)
        except ValueError:
            raise RecordingError(path, f"line {line}: frame {f_txt!r} is not an integer") from None
        try:
            time_s[n] = float(t_txt)
        except ValueError:
            raise RecordingError(path, f"line {line}: time_s {t_txt!r} is not a number") from None
        if p_txt == "":
            pressure[n] = np.nan
        else:
            try:
                pressure[n] = float(p_txt)
            except ValueError:
                raise RecordingError(path, f"line {line}: pressure_kpa {p_txt!r} is not a "
                                           "number (leave the field empty for a missing sample)"
                                     ) from None
            if not math.isfinite(pressure[n]):
                raise RecordingError(path, f"line {line}: pressure_kpa {p_txt!r} is not finite")
        if not math.isfinite(time_s[n]):
            raise RecordingError(path, f"line {line}: time_s {t_txt!r} is not finite")
    if not np.array_equal(frame, np.arange(frame_count)):
        bad = int(np.flatnonzero(frame != np.arange(frame_count))[0])
        raise RecordingError(path, f"line {bad + 2}: frame {frame[bad]} out of order; rows must "
                                   f"be frames 0..{frame_count - 1} in order")
    if frame_count > 1 and np.any(np.diff(time_s) <= 0):
        bad = int(np.flatnonzero(np.diff(time_s) <= 0)[0]) + 1
        raise RecordingError(path, f"line {bad + 2}: time_s must increase from frame to frame")
    return Signals(frame=frame, time_s=time_s, pressure_kpa=pressure)


def read_ground_truth(path: Path, frame_count: int, camera_count: int) -> GroundTruth:
    """Read and check ``ground_truth.npz`` (never unpickles)."""
    if not path.is_file():
        raise RecordingError(path, "missing, but recording.json names it as ground_truth")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {}
            for key in z.files:
                try:
                    arrays[key] = z[key]
                except ValueError:
                    raise RecordingError(path, f"array {key!r} holds Python objects; ground truth "
                                               "must be plain numeric arrays (nothing is "
                                               "unpickled)") from None
    except RecordingError:
        raise
    except Exception as e:  # zipfile.BadZipFile, OSError, ValueError from a corrupt header
        raise RecordingError(path, f"not a readable .npz file ({type(e).__name__}: {e})") from None
    if "positions" not in arrays:
        raise RecordingError(path, "lacks the 'positions' array (T, M, 3)")
    pos = arrays.pop("positions")
    if pos.dtype.kind not in "fiu" or pos.ndim != 3 or pos.shape[0] != frame_count \
            or pos.shape[2] != 3:
        raise RecordingError(path, f"'positions' must be a float array ({frame_count}, M, 3), "
                                   f"found {pos.dtype} {pos.shape}")
    visible = arrays.pop("visible", None)
    if visible is not None:
        if visible.dtype != np.bool_ or visible.shape != (frame_count, camera_count, pos.shape[1]):
            raise RecordingError(path, f"'visible' must be a bool array ({frame_count}, "
                                       f"{camera_count}, {pos.shape[1]}), found {visible.dtype} "
                                       f"{visible.shape}")
    return GroundTruth(positions=pos.astype(np.float64), visible=visible, extras=arrays)


def _open_frames(path: Path, cam: CameraCalibration) -> FrameSource:
    if path.is_dir():
        return ImageFolderFrames(path)
    if not path.exists():
        raise RecordingError(path, f"camera {cam.name!r}: frames not found (a video file or a "
                                   "folder of numbered images)")
    return VideoFrames(path)


def _check_source(src: FrameSource, path: Path, cam: CameraCalibration, frame_count: int) -> None:
    n = src.frame_count
    if n != frame_count:
        raise RecordingError(path, f"camera {cam.name!r}: holds {n} frames but recording.json "
                                   f"says frame_count {frame_count}")
    for k in (0, frame_count - 1):
        img = src.read(k)  # raises RecordingError on a truncated or unreadable file
        if img.shape[:2] != (cam.height, cam.width):
            raise RecordingError(path, f"camera {cam.name!r}: frame {k} is "
                                       f"{img.shape[1]}x{img.shape[0]}, calibration says "
                                       f"{cam.width}x{cam.height}")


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
                w = cv2.VideoWriter(str(target), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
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


def write_signals(path: Path, signals: Signals) -> None:
    """Write ``signals.csv``; a NaN pressure becomes an empty field."""
    lines = [",".join(SIGNALS_HEADER)]
    for f, t, p in zip(signals.frame, signals.time_s, signals.pressure_kpa, strict=True):
        lines.append(f"{int(f)},{t:.6f}," + ("" if not np.isfinite(p) else f"{p:.6f}"))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_ground_truth(path: Path, gt: GroundTruth) -> None:
    """Write ``ground_truth.npz`` (plain arrays only)."""
    arrays: dict[str, np.ndarray] = {"positions": np.asarray(gt.positions, np.float64)}
    if gt.visible is not None:
        arrays["visible"] = np.asarray(gt.visible, np.bool_)
    for k, v in gt.extras.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise ValueError(f"ground truth extra {k!r} is an object array")
        arrays[k] = a
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
