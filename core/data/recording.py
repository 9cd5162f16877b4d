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
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from core.data import checks
from core.data.checks import (
    escaped,
    integer,
    number,
    number_list,
    numeric_array,
    os_reason,
    plain_text,
    printable,
    read_json_object,
)
from core.data.frames import FrameSource, ImageFolderFrames, VideoFrames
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
#: most true markers in a ground truth
MAX_TRUE_MARKERS = 10_000
#: most bytes of all arrays of a ground_truth.npz together, uncompressed
MAX_GROUND_TRUTH_BYTES = 2**31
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
    cameras = tuple(_parse_camera(c, i, meta_path) for i, c in enumerate(cams_json))
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise RecordingError(meta_path, f"camera names must be unique, found {names}")
    _check_baselines(cameras, meta_path)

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
            gt, gt_warnings = _read_ground_truth(gt_path, frame_count, len(cameras))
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


def _parse_camera(c: Any, i: int, where: Path) -> CameraCalibration:
    if not isinstance(c, dict):
        raise RecordingError(where, f"cameras[{i}] must be an object")
    name = plain_text(c.get("name", f"cam{i}"), f"cameras[{i}].name", where, max_length=64)
    label = f"camera {name!r}"
    width = integer(c.get("width"), f"{label}: width", where, *checks.IMAGE_SIZE_RANGE)
    height = integer(c.get("height"), f"{label}: height", where, *checks.IMAGE_SIZE_RANGE)
    frames = plain_text(c.get("frames"), f"{label}: frames", where, max_length=4096)
    if "P" in c:
        if any(k in c for k in ("K", "R", "t")):
            raise RecordingError(where, f"{label}: give either P or K/R/t, not both")
        P = numeric_array(c["P"], (3, 4), f"{label}: P", where)
        scale = float(np.abs(P).max())
        if scale == 0.0:
            raise RecordingError(where, f"{label}: P is all zeros")
        K, R, t = decompose_projection(P / scale, where=where, label=label)  # P is scale-free
        dist = np.zeros(0)
        if c.get("dist"):
            raise RecordingError(where, f"{label}: a P-matrix camera cannot carry distortion")
        source: Literal["KRt", "P"] = "P"
    else:
        for key in ("K", "R", "t"):
            if key not in c:
                raise RecordingError(where, f"{label}: missing {key!r} (or give a 3x4 'P')")
        K = numeric_array(c["K"], (3, 3), f"{label}: K", where)
        R = numeric_array(c["R"], (3, 3), f"{label}: R", where)
        t = numeric_array(c["t"], (3,), f"{label}: t", where)
        raw = c.get("dist")
        dist = np.zeros(0) if raw is None else number_list(raw, f"{label}: dist", where)
        if dist.size not in _DIST_LENGTHS:
            raise RecordingError(where, f"{label}: dist must hold 0, 4, 5, 8, 12 or 14 numbers "
                                        f"(OpenCV order), found {dist.size}")
        _check_distortion(dist, where, label)
        source = "KRt"
    _check_intrinsics(K, where, label)
    _check_intrinsic_ranges(K, width, height, where, label)
    _check_rotation(R, where, label)
    lim = checks.TRANSLATION_MAX_MM
    if np.abs(t).max() > lim:
        raise RecordingError(where, f"{label}: t = {np.array2string(t, precision=4)} mm; each "
                                    f"component must lie in -{lim:g}..{lim:g} mm (t is in mm: "
                                    "check its unit)")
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


def _check_intrinsic_ranges(K: np.ndarray, width: int, height: int, where: Path,
                            label: str) -> None:
    side = max(width, height)
    lo, hi = (side * f for f in checks.FOCAL_PER_SIDE_RANGE)
    for name, f in (("fx (K[0][0])", K[0, 0]), ("fy (K[1][1])", K[1, 1])):
        if not lo <= f <= hi:
            raise RecordingError(where, f"{label}: focal length {name} = {f:g} px; for "
                                        f"{width}x{height} images it must lie in {lo:g}..{hi:g} "
                                        "px (0.05 to 1000 times the larger side)")
    aspect = K[1, 1] / K[0, 0]
    if not checks.ASPECT_RANGE[0] <= aspect <= checks.ASPECT_RANGE[1]:
        raise RecordingError(where, f"{label}: fy / fx = {aspect:.3g}; pixels are not that far "
                                    "from square (0.1..10)")
    if abs(K[0, 1]) > checks.SKEW_MAX * K[0, 0]:
        raise RecordingError(where, f"{label}: skew K[0][1] = {K[0, 1]:g} exceeds fx")
    m = checks.PRINCIPAL_POINT_MARGIN
    for name, c, size in (("cx (K[0][2])", K[0, 2], width), ("cy (K[1][2])", K[1, 2], height)):
        if not -m * size <= c <= (1 + m) * size:
            raise RecordingError(where, f"{label}: principal point {name} = {c:g} px lies more "
                                        f"than one image size outside the {width}x{height} "
                                        f"image ({-m * size:g}..{(1 + m) * size:g} px)")


def _check_distortion(dist: np.ndarray, where: Path, label: str) -> None:
    # OpenCV order: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]]
    names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x",
             "tau_y")
    for i, v in enumerate(dist):
        if names[i] in ("p1", "p2"):
            lim, unit = checks.DIST_TANGENTIAL_MAX, ""
        elif names[i].startswith("tau"):
            lim, unit = checks.DIST_TILT_MAX, " rad"
        else:
            lim, unit = checks.DIST_RADIAL_MAX, ""
        if abs(v) > lim:
            raise RecordingError(where, f"{label}: distortion {names[i]} (dist[{i}]) = {v:g}; "
                                        f"it must lie in -{lim:g}..{lim:g}{unit}")


def _check_rotation(R: np.ndarray, where: Path, label: str) -> None:
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > 1e-6 or abs(det - 1.0) > 1e-6:
        raise RecordingError(
            where,
            f"{label}: R is not a rotation matrix (|R R^T - I| = {err:.2g}, det R = {det:.4g}); "
            "it must be orthonormal with determinant +1",
        )


def _check_baselines(cameras: Sequence[CameraCalibration], where: Path) -> None:
    for i in range(len(cameras)):
        for j in range(i + 1, len(cameras)):
            d = float(np.linalg.norm(cameras[i].center_world - cameras[j].center_world))
            if d < checks.MIN_BASELINE_MM:
                raise RecordingError(where, f"cameras {cameras[i].name!r} and "
                                            f"{cameras[j].name!r} sit at the same place "
                                            f"(centres {d:.3g} mm apart); 3D reconstruction "
                                            f"needs at least {checks.MIN_BASELINE_MM:g} mm")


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
    if not np.all(np.isfinite(P)) or abs(np.linalg.det(M)) < 1e-12 * max(
            1.0, float(np.abs(M).max())) ** 3:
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


def _npz_headers(path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype[Any]]]:
    """Shape and dtype of every array of an .npz, from the headers, before loading any."""
    out: dict[str, tuple[tuple[int, ...], np.dtype[Any]]] = {}
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                raise RecordingError(path, f"member {printable(info.filename)!r} is not a "
                                           "NumPy array (.npy)")
            with zf.open(info) as f:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(f)
                else:
                    shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            out[info.filename[:-4]] = (tuple(shape), dtype)
    return out


def read_ground_truth(path: Path, frame_count: int, camera_count: int) -> GroundTruth:
    """Read and check ``ground_truth.npz`` (never unpickles).

    ``positions`` is returned as float64. An integer-typed or an all-NaN one loads; the
    recording's ``warnings`` say why it is suspicious.
    """
    return _read_ground_truth(path, frame_count, camera_count)[0]


def _read_ground_truth(path: Path, frame_count: int, camera_count: int
                       ) -> tuple[GroundTruth, list[str]]:
    try:
        if not path.is_file():
            raise RecordingError(path, "missing, but recording.json names it as ground_truth")
        headers = _npz_headers(path)
        nbytes = 0
        for key, (shape, dtype) in headers.items():
            if dtype.hasobject:
                raise RecordingError(path, f"array {printable(key)!r} holds Python objects; "
                                           "ground truth must be plain numeric arrays (nothing "
                                           "is unpickled)")
            nbytes += int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
        if nbytes > MAX_GROUND_TRUTH_BYTES:
            raise RecordingError(path, f"its arrays hold {nbytes} bytes; at most "
                                       f"{MAX_GROUND_TRUTH_BYTES} are loaded")
        if "positions" not in headers:
            raise RecordingError(path, "lacks the 'positions' array (T, M, 3)")
        shape, dtype = headers["positions"]
        if dtype.kind not in "fiu" or len(shape) != 3 or shape[0] != frame_count \
                or shape[2] != 3 or not 1 <= shape[1] <= MAX_TRUE_MARKERS:
            raise RecordingError(path, f"'positions' must be a float array ({frame_count}, M, "
                                       f"3) with 1 <= M <= {MAX_TRUE_MARKERS}, found {dtype} "
                                       f"{shape}")
        with np.load(path, allow_pickle=False) as z:
            arrays = {key: np.asarray(z[key]) for key in headers}
    except RecordingError:
        raise
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile,
            NotImplementedError, RuntimeError) as e:  # a corrupt zip or array header
        raise RecordingError(path, f"not a readable .npz file ({type(e).__name__}: "
                                   f"{checks.one_line(str(e))[:120]})") from None
    pos_raw = arrays.pop("positions")
    pos = pos_raw.astype(np.float64)
    with np.errstate(invalid="ignore"):
        if np.isinf(pos).any():
            raise RecordingError(path, "'positions' holds infinite values; use NaN where a "
                                       "marker does not exist")
        lim = checks.GROUND_TRUTH_MAX_MM
        if np.nanmax(np.abs(pos), initial=0.0) > lim:
            raise RecordingError(path, f"'positions' holds coordinates beyond {lim:g} mm; "
                                       "positions are in mm, in the world frame")
    visible = arrays.pop("visible", None)
    if visible is not None:
        if visible.dtype != np.bool_ or visible.shape != (frame_count, camera_count, pos.shape[1]):
            raise RecordingError(path, f"'visible' must be a bool array ({frame_count}, "
                                       f"{camera_count}, {pos.shape[1]}), found {visible.dtype} "
                                       f"{visible.shape}")
    gt = GroundTruth(positions=pos, visible=visible, extras=arrays)
    return gt, _ground_truth_warnings(gt, pos_raw.dtype, path)


def _ground_truth_warnings(gt: GroundTruth, stored: np.dtype[Any], path: Path) -> list[str]:
    """Why a loaded ground truth may give meaningless metrics: integer-typed, all NaN."""
    out = []
    if stored.kind in "iu":
        out.append(f"{path}: 'positions' is integer-typed ({stored}); true positions in whole "
                   "millimetres are suspicious, metrics computed from it may not be meaningful")
    if not np.isfinite(gt.positions).any():
        out.append(f"{path}: 'positions' holds no finite value (all NaN); metrics computed from "
                   "it are not meaningful")
    return out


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
