"""Other tools' calibration files, read into a rig and written from one.

Three families of files (described for users in ``docs/rig-format.md``):

- **anipose** ``calibration.toml``: one table per camera (``[cam_0]`` ...) with ``name``,
  ``size`` ([width, height]), ``matrix`` (K), ``distortions`` (OpenCV order), ``rotation``
  (a Rodrigues vector) and ``translation``, world -> camera, in the calibration board's
  units; an optional ``[metadata]`` table.
- **OpenCV FileStorage** (YAML or XML) as ``stereoCalibrate`` results, or a single camera's
  calibration, are written: see :mod:`core.data.rig_opencv`.
- **P matrices**: a text file of 3N rows of 4 numbers, one 3x4 projection matrix per camera
  (as multi-camera self-calibration toolboxes write them), decomposed as ``recording.json``'s
  ``P`` is.

Every camera read is checked by :func:`core.data.calibration.parse_camera` (through
:func:`core.data.rig.parse_rig`), so a file from elsewhere meets the same ranges as a
recording. Problems raise :class:`core.errors.RecordingError` naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from core.data.calibration import CameraCalibration
from core.data.checks import one_line, os_reason
from core.data.output import StagedOutput, json_safe, write_file_atomic
from core.data.rig import MAX_RIG_CAMERAS, Rig, check_rig_cameras, load_rig, parse_rig, rig_json
from core.data.rig_opencv import (
    SHARED_KEYS,
    Storage,
    matrix_to_rodrigues,
    opencv_cameras,
    read_opencv,
    read_text,
    rodrigues_to_matrix,
    write_opencv,
)
from core.errors import OutputError, RecordingError

ImportFormat = Literal["rig", "anipose", "opencv", "p-matrices"]
ExportFormat = Literal["anipose", "opencv", "p-matrices"]
IMPORT_FORMATS: tuple[str, ...] = ("rig", "anipose", "opencv", "p-matrices")
EXPORT_FORMATS: tuple[str, ...] = ("anipose", "opencv", "p-matrices")
OPENCV_SUFFIXES = (".yml", ".yaml", ".xml")
#: largest calibration file read, bytes
MAX_FILE_BYTES = 10 * 2**20
_SUFFIX_FORMAT = {".toml": "anipose", ".json": "rig", ".txt": "p-matrices",
                  ".dat": "p-matrices", ".pmat": "p-matrices", ".cal": "p-matrices",
                  **{s: "opencv" for s in OPENCV_SUFFIXES}}


@dataclasses.dataclass(frozen=True)
class ImportOptions:
    """What an imported file may lack, given by the user.

    Attributes
    ----------
    size : (2,) tuple of int or None
        Image (width, height), pixels, for files that do not say (P matrices, a stereo file
        without ``image_width``/``image_height``); a file that says wins only if they agree.
    units_mm : float
        Millimetres per unit of the file's translations (anipose and OpenCV files are in the
        calibration board's units: 1 for a board measured in mm, 10 for cm, 1000 for m).
    names : tuple of str or None
        New camera names, in file order (default: the file's names, else cam0, cam1, ...).
    """

    size: tuple[int, int] | None = None
    units_mm: float = 1.0
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.units_mm) and self.units_mm > 0):
            raise ValueError(f"units_mm must be a positive number, got {self.units_mm}")


def guess_format(path: Path) -> str:
    """The import format that ``path``'s suffix names (``.toml``: anipose, ...).

    Raises
    ------
    RecordingError
        For a suffix that names none.
    """
    fmt = _SUFFIX_FORMAT.get(path.suffix.lower())
    if fmt is None:
        raise RecordingError(path, f"cannot tell the format from the suffix "
                                   f"{path.suffix or '(none)'!r}; name it with --from "
                                   f"({', '.join(IMPORT_FORMATS)})")
    return fmt


# ---------------------------------------------------------------------------- import


def read_rig_file(path: Path | str, fmt: str | None = None,
                  options: ImportOptions | None = None) -> Rig:
    """Read another tool's calibration file (or a ``rig.json``) as a checked rig.

    Parameters
    ----------
    path : Path or str
        The file.
    fmt : {"rig", "anipose", "opencv", "p-matrices"} or None
        Its format; None: from the suffix (:func:`guess_format`).
    options : ImportOptions, optional
        Image size, translation units and names the file lacks.

    Returns
    -------
    Rig
        Translations in mm, OpenCV convention ``x_c = R @ X + t``.

    Raises
    ------
    RecordingError
        Naming ``path`` and what is wrong or missing.
    """
    path = Path(path)
    opts = options or ImportOptions()
    fmt = fmt or guess_format(path)
    if fmt not in IMPORT_FORMATS:
        raise RecordingError(path, f"unknown format {fmt!r}; choose {', '.join(IMPORT_FORMATS)}")
    _check_file(path)
    if fmt == "rig":
        rig = _read_json_rig(path)
        if opts.units_mm != 1.0:
            raise RecordingError(path, "is in mm already; --units-mm is for other tools' files")
        return _finish([_camera_dict(c) for c in rig.cameras], rig.calibration,
                       rig.world_frame, dataclasses.replace(opts, units_mm=1.0), path)
    reader: Callable[[Path], tuple[list[dict[str, Any]], dict[str, Any], str]] = {
        "anipose": _read_anipose, "opencv": read_opencv, "p-matrices": _read_p_matrices,
    }[fmt]
    return _finish(*reader(path), opts, path)


def read_rig_files(paths: Sequence[Path | str], fmt: str | None = None,
                   options: ImportOptions | None = None) -> Rig:
    """Several calibration files as one rig.

    OpenCV files whose keys do not overlap are one calibration split in two (``intrinsics.yml``
    with ``M1``/``D1``/``M2``/``D2`` and ``extrinsics.yml`` with ``R``/``T``, as OpenCV's
    stereo sample writes them) and are read as one file. Otherwise each file gives its own
    cameras (single-camera files with their poses, say), all in one world frame.

    Raises
    ------
    RecordingError
        Naming the file at fault (for cameras that clash, the file that brought the second).
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValueError("read_rig_files needs at least one file")
    if len(paths) == 1:
        return read_rig_file(paths[0], fmt, options)
    opts = options or ImportOptions()
    formats = [fmt or guess_format(p) for p in paths]
    if all(f == "opencv" for f in formats):
        for p in paths:
            _check_file(p)
        storages = [Storage(p) for p in paths]
        keys = [set(st.values) - SHARED_KEYS for st in storages]
        if all(not (keys[i] & keys[j]) for i in range(len(keys))
               for j in range(i + 1, len(keys))):
            merged = storages[0]
            for st in storages[1:]:
                merged.values.update(st.values)
            return _finish(*opencv_cameras(merged), opts, paths[-1])
    if opts.names is not None:
        raise RecordingError(paths[0], "--names renames the cameras of one file; with several "
                                       "files, rename them in a second import")
    cameras: list[CameraCalibration] = []
    reports = []
    for p, f in zip(paths, formats, strict=True):
        rig = read_rig_file(p, f, opts)
        cameras += rig.cameras
        reports.append(rig.calibration)
        check_rig_cameras(cameras, p)  # names the file whose camera clashes with the others'
    return Rig(tuple(cameras), {"imported_from": reports},
               "the world frames of the files, taken to be one")


def _check_file(path: Path) -> None:
    if path.is_dir():
        raise RecordingError(path, "is a folder; give a calibration file")
    if not path.is_file():
        raise RecordingError(path, "no such file")
    try:
        size = path.stat().st_size
    except OSError as e:
        raise RecordingError(path, f"cannot be read ({os_reason(e)})") from None
    if size > MAX_FILE_BYTES:
        raise RecordingError(path, f"is {size} bytes; a calibration file is a few kilobytes "
                                   f"(at most {MAX_FILE_BYTES} are read)")


def _finish(cams: list[dict[str, Any]], calibration: dict[str, Any] | None, world: str | None,
            opts: ImportOptions, path: Path) -> Rig:
    """Units, size and names applied to the cameras read, then the rig checked."""
    for c in cams:
        if "t" in c:
            c["t"] = [float(x) * opts.units_mm for x in c["t"]]
        elif "P" in c:
            P = np.array(c["P"], dtype=float)
            P[:, 3] *= opts.units_mm
            c["P"] = P.tolist()
    _apply_size(cams, opts.size, path)
    if opts.names is not None:
        if len(opts.names) != len(cams):
            raise RecordingError(path, f"holds {len(cams)} cameras, but {len(opts.names)} "
                                       f"names were given ({', '.join(opts.names)})")
        for c, n in zip(cams, opts.names, strict=True):
            c["name"] = n
    meta = {"format": "heart-rig", "version": 1, "units": "mm", "cameras": cams}
    if calibration is not None:
        meta["calibration"] = json.loads(json.dumps(json_safe(calibration), default=str))
    if world:
        meta["world_frame"] = world
    return parse_rig(meta, path)


def _camera_dict(cam: CameraCalibration) -> dict[str, Any]:
    d = rig_json([cam])["cameras"][0]
    return dict(d)


def _read_json_rig(path: Path) -> Rig:
    """A ``rig.json``, or the rig of a ``recording.json`` (its cameras without frames)."""
    from core.data.checks import read_json_object

    meta = read_json_object(path)
    if meta.get("format") == "heart-recording":
        cams = meta.get("cameras")
        if isinstance(cams, list):
            cams = [{k: v for k, v in c.items() if k != "frames"} if isinstance(c, dict)
                    else c for c in cams]
        return parse_rig({"format": "heart-rig", "version": 1, "units": meta.get("units", "mm"),
                          "cameras": cams,
                          "world_frame": f"the world frame of the recording {path.parent.name}"},
                         path)
    return load_rig(path)


def _apply_size(cams: list[dict[str, Any]], size: tuple[int, int] | None, path: Path) -> None:
    for i, c in enumerate(cams):
        have = (c.get("width"), c.get("height"))
        if have == (None, None):
            if size is None:
                raise RecordingError(path, f"camera {c.get('name', i)!r}: the file does not give "
                                           "the image size; give it with --size WIDTHxHEIGHT")
            c["width"], c["height"] = int(size[0]), int(size[1])
        elif size is not None and have != tuple(size):
            raise RecordingError(path, f"camera {c.get('name', i)!r}: the file says "
                                       f"{have[0]}x{have[1]} images but --size says "
                                       f"{size[0]}x{size[1]}")


def _read_anipose(path: Path) -> tuple[list[dict[str, Any]], dict[str, Any], str]:
    try:
        doc = tomllib.loads(read_text(path))
    except tomllib.TOMLDecodeError as e:
        raise RecordingError(path, f"invalid TOML: {one_line(str(e))}") from None
    tables = {k: v for k, v in doc.items() if k != "metadata"}
    if not tables:
        raise RecordingError(path, "holds no camera table ([cam_0], [cam_1], ...); is it an "
                                   "anipose calibration.toml?")
    if len(tables) > MAX_RIG_CAMERAS:
        raise RecordingError(path, f"holds {len(tables)} tables; at most {MAX_RIG_CAMERAS} "
                                   "cameras are read")

    def order(key: str) -> tuple[int, int, str]:
        m = re.fullmatch(r"cam_(\d+)", key)
        return (0, int(m.group(1)), key) if m else (1, 0, key)

    cams = []
    for key in sorted(tables, key=order):
        t = tables[key]
        where = f"[{key}]"
        if not isinstance(t, dict):
            raise RecordingError(path, f"{key!r} must be a table of a camera ([cam_0] ...)")
        if t.get("fisheye"):
            raise RecordingError(path, f"{where}: a fisheye camera; the recording format uses "
                                       "OpenCV's pinhole distortion model only")
        missing = [k for k in ("size", "matrix", "rotation", "translation") if k not in t]
        if missing:
            raise RecordingError(path, f"{where}: missing {', '.join(map(repr, missing))} (an "
                                       "anipose camera has name, size, matrix, distortions, "
                                       "rotation, translation)")
        size = _numbers(t["size"], (2,), f"{where} size", path)
        if np.any(size != np.round(size)):
            raise RecordingError(path, f"{where} size must be two integers [width, height]")
        rvec = _numbers(t["rotation"], (3,), f"{where} rotation", path)
        name = t.get("name", key)
        cams.append({
            "name": str(name) if isinstance(name, int) and not isinstance(name, bool) else name,
            "width": int(size[0]), "height": int(size[1]),
            "K": _numbers(t["matrix"], (3, 3), f"{where} matrix", path).tolist(),
            "dist": _numbers(t.get("distortions", []), None, f"{where} distortions",
                             path).tolist(),
            "R": rodrigues_to_matrix(rvec).tolist(),
            "t": _numbers(t["translation"], (3,), f"{where} translation", path).tolist(),
        })
    meta = doc.get("metadata")
    calibration = {"imported_from": "anipose calibration.toml", "file": path.name}
    if isinstance(meta, dict):
        calibration["metadata"] = meta
    return cams, calibration, f"the world frame of the anipose calibration {path.name}"


def _numbers(v: Any, shape: tuple[int, ...] | None, what: str, path: Path) -> np.ndarray:
    """Nested lists of finite numbers (not booleans) of ``shape`` (None: a flat list)."""
    def flat(x: Any) -> bool:
        return isinstance(x, int | float) and not isinstance(x, bool)

    try:
        if isinstance(v, list) and shape is None and not all(flat(x) for x in v):
            raise ValueError
        if not isinstance(v, list):
            raise ValueError
        arr = np.array(v, dtype=float)
        stack = [v]
        while stack:
            x = stack.pop()
            if isinstance(x, list):
                stack.extend(x)
            elif not flat(x):
                raise ValueError
    except (ValueError, TypeError, OverflowError):
        dims = "a list of numbers" if shape is None else f"{'x'.join(map(str, shape))} numbers"
        raise RecordingError(path, f"{what} must be {dims}, found {one_line(repr(v))[:60]}") \
            from None
    if shape is not None and arr.shape != shape:
        raise RecordingError(path, f"{what} must be {'x'.join(map(str, shape))} numbers, "
                                   f"found shape {'x'.join(map(str, arr.shape)) or 'scalar'}")
    if not np.all(np.isfinite(arr)):
        raise RecordingError(path, f"{what} holds a non-finite number")
    return arr


def _read_p_matrices(path: Path) -> tuple[list[dict[str, Any]], dict[str, Any], str]:
    rows: list[list[float]] = []
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
        text = line.split("#", 1)[0].replace(",", " ").replace(";", " ").strip()
        if not text:
            continue
        try:
            vals = [float(x) for x in text.split()]
        except ValueError:
            raise RecordingError(path, f"line {lineno}: not a row of numbers: "
                                       f"{one_line(line)[:60]!r}") from None
        if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
            raise RecordingError(path, f"line {lineno}: a row of a 3x4 P matrix holds 4 finite "
                                       f"numbers, found {one_line(line)[:60]!r}")
        rows.append(vals)
    if not rows or len(rows) % 3:
        raise RecordingError(path, f"holds {len(rows)} rows of 4 numbers; 3x4 P matrices give "
                                   "3 rows per camera")
    n = len(rows) // 3
    if n > MAX_RIG_CAMERAS:
        raise RecordingError(path, f"holds {n} P matrices; at most {MAX_RIG_CAMERAS} cameras")
    cams = [{"name": f"cam{i}", "P": rows[3 * i:3 * i + 3]} for i in range(n)]
    return cams, {"imported_from": "3x4 P matrices", "file": path.name}, \
        f"the world frame of the P matrices in {path.name}"


# ---------------------------------------------------------------------------- export


def export_rig(rig: Rig, path: Path | str, fmt: str, *, overwrite: bool = False) -> Path:
    """Write ``rig`` as another tool's calibration file (see the module docstring).

    ``anipose``: one ``[cam_i]`` table per camera, translations in mm. ``opencv``: one camera
    as a single camera's calibration (``camera_matrix`` ... and its pose as ``R``/``T``);
    two or more as a stereo file (``K1``/``D1``/``K2``/``D2``/``R``/``T``, further cameras
    ``K3``/``D3``/``R13``/``T13`` relative to camera 1, the first camera's pose as
    ``R_world``/``T_world`` and the names as ``camera_names``). ``p-matrices``: 3 rows of 4
    numbers per camera (loses the distortion: refused for a rig that has some).

    Raises
    ------
    RecordingError
        A rig the format cannot hold.
    core.errors.OutputError
        An existing ``path`` without ``overwrite``, a suffix the format cannot be written
        under, or a file system refusal.
    """
    path = Path(path)
    if fmt not in EXPORT_FORMATS:
        raise OutputError(path, f"unknown format {fmt!r}; choose {', '.join(EXPORT_FORMATS)}")
    if fmt == "opencv" and path.suffix.lower() not in OPENCV_SUFFIXES:
        raise OutputError(path, "an OpenCV FileStorage file is named .yml, .yaml or .xml (the "
                                "suffix chooses YAML or XML)")
    if fmt == "p-matrices":
        bad = [c.name for c in rig.cameras if c.dist.size and np.any(c.dist != 0)]
        if bad:
            raise RecordingError(path, f"camera {bad[0]!r} has lens distortion, which a 3x4 P "
                                       "matrix cannot hold; export to anipose or opencv instead")
    check_rig_cameras(rig.cameras, path)
    staged = StagedOutput(path, option="--out file", kind="file", overwrite=overwrite)
    staged.check()
    with staged:
        target = staged.path()
        if fmt == "anipose":
            text = anipose_text(rig)
            write_file_atomic(target, lambda f: f.write(text.encode("utf-8")))
        elif fmt == "p-matrices":
            text = p_matrices_text(rig)
            write_file_atomic(target, lambda f: f.write(text.encode("utf-8")))
        else:
            write_opencv(rig, target)
        staged.commit()
    return path


def _toml_string(s: str) -> str:
    return json.dumps(s, ensure_ascii=False)  # a TOML basic string for printable text


def _toml_list(values: Sequence[Any]) -> str:
    return "[" + ", ".join(repr(float(v)) if not isinstance(v, list) else _toml_list(v)
                           for v in values) + "]"


def anipose_text(rig: Rig) -> str:
    """``rig`` as an anipose ``calibration.toml`` (translations in mm)."""
    out = []
    for i, c in enumerate(rig.cameras):
        dist = c.dist.tolist() if c.dist.size else [0.0] * 5
        out += [f"[cam_{i}]",
                f"name = {_toml_string(c.name)}",
                f"size = [{int(c.width)}, {int(c.height)}]",
                f"matrix = {_toml_list(c.K.tolist())}",
                f"distortions = {_toml_list(dist)}",
                f"rotation = {_toml_list(matrix_to_rodrigues(c.R).tolist())}",
                f"translation = {_toml_list(c.t.tolist())}",
                ""]
    out += ["[metadata]", "adjusted = false", 'units = "mm"', ""]
    return "\n".join(out)


def p_matrices_text(rig: Rig) -> str:
    """``rig`` as 3x4 projection matrices, 3 rows per camera (world in mm)."""
    lines = [f"# 3x4 projection matrices K [R | t], world in mm, cameras: "
             f"{', '.join(c.name for c in rig.cameras)}"]
    for c in rig.cameras:
        lines += [" ".join(repr(float(v)) for v in row) for row in c.P]
    return "\n".join(lines) + "\n"


__all__ = ["EXPORT_FORMATS", "IMPORT_FORMATS", "OPENCV_SUFFIXES", "ImportOptions",
           "anipose_text", "export_rig", "guess_format", "p_matrices_text", "read_rig_file",
           "read_rig_files"]
