"""Strict reading of a recording's JSON and the plausible range of every number in it.

The ranges are wide enough for any real rig (a microscope's to a room's, 0.1 to 100 000 fps)
and narrow enough to refuse what no rig produces (``1e300``, JSON's ``1e999`` = infinity, a
zero or negative focal length). Each is a named constant here and is listed for users in
``docs/recording-format.md``; a value outside its range is refused with a message that names
the field, the range and the value found.

Python's ``json`` is lenient where a contract should not be: it accepts ``NaN`` and
``Infinity`` tokens, duplicate keys (the last one wins), lone surrogates in strings (which
fail much later, when printed), and ``true`` where a number is expected (``bool`` is an
``int``). :func:`read_json_object` and the ``number``/``integer``/``numeric_array`` helpers
refuse all of these.
"""

from __future__ import annotations

import csv
import io
import json
import math
import unicodedata
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import RecordingError

# ---------------------------------------------------------------------------- ranges

#: frames per second
FPS_RANGE = (0.1, 100_000.0)
#: frames in one recording
FRAME_COUNT_RANGE = (1, 10_000_000)
#: image width and height, pixels
IMAGE_SIZE_RANGE = (8, 65_536)
#: focal lengths fx, fy as a multiple of the larger image side (fields of view of about
#: 170 degrees down to 0.06 degrees)
FOCAL_PER_SIDE_RANGE = (0.05, 1000.0)
#: fy / fx (pixel aspect ratio)
ASPECT_RANGE = (0.1, 10.0)
#: principal point: at most one image width (height) beyond the image's border
PRINCIPAL_POINT_MARGIN = 1.0
#: |skew| K[0][1] relative to fx
SKEW_MAX = 1.0
#: |coefficient| of the radial, rational and thin-prism distortion terms
DIST_RADIAL_MAX = 1.0e4
#: |p1|, |p2| (tangential distortion)
DIST_TANGENTIAL_MAX = 1.0
#: |tau_x|, |tau_y| (sensor tilt of the 14-term model), radians
DIST_TILT_MAX = math.pi / 2
#: |t_x|, |t_y|, |t_z| of a camera's translation, mm (100 m)
TRANSLATION_MAX_MM = 1.0e5
#: two cameras' centres must be at least this far apart, mm (a stereo baseline)
MIN_BASELINE_MM = 1.0
#: physical marker diameter, mm
MARKER_DIAMETER_RANGE_MM = (0.1, 100.0)
#: pressure samples, kPa: from vacuum (as gauge pressure) to ten atmospheres
PRESSURE_RANGE_KPA = (-101.3, 1000.0)
#: ECG samples, mV
ECG_RANGE_MV = (-1000.0, 1000.0)
#: |time_s|, s (Unix timestamps fit)
TIME_MAX_S = 1.0e10
#: fps and signals.csv's time_s may disagree by this fraction of the recording's span, plus
#: one frame period (timestamp jitter and rounding of a real acquisition pass easily)
FPS_TIME_TOLERANCE = 0.05
#: |coordinate| of a true marker position, mm
GROUND_TRUTH_MAX_MM = 1.0e5
#: largest recording.json, bytes
MAX_JSON_BYTES = 10 * 2**20
#: deepest nesting of objects and lists in recording.json
MAX_JSON_DEPTH = 64

# ---------------------------------------------------------------------------- JSON


class _JsonProblem(ValueError):
    """A JSON text that parses but breaks the contract (duplicate key, NaN token)."""


def _no_constants(token: str) -> Any:
    raise _JsonProblem(f"{token} is not a JSON number; write a finite number")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _JsonProblem(f"key {printable(k)!r} appears twice in one object")
        out[k] = v
    return out


def printable(text: str) -> str:
    """``text`` with what cannot be printed (lone surrogates) written as escapes."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def escaped(text: str) -> str:
    """``text`` with every non-printable character (line break, NUL, lone surrogate, ...)
    written as its Python escape: one printable line."""
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text)


def read_json_object(path: Path) -> dict[str, Any]:
    """Read ``path`` as one JSON object, strictly (see the module docstring).

    Raises
    ------
    RecordingError
        Naming ``path`` and what is wrong with it.
    """
    try:
        if not path.is_file():
            raise RecordingError(path, "missing; every recording folder needs a recording.json")
        size = path.stat().st_size
        if size > MAX_JSON_BYTES:
            raise RecordingError(path, f"is {size} bytes; a recording.json is a few kilobytes "
                                       f"(at most {MAX_JSON_BYTES} bytes are read)")
        raw = path.read_bytes()
    except OSError as e:
        raise RecordingError(path, f"cannot be read ({os_reason(e)})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise RecordingError(path, f"not UTF-8 text (byte {e.start})") from None
    try:
        meta = json.loads(text, parse_constant=_no_constants, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as e:
        raise RecordingError(path, f"invalid JSON at line {e.lineno}, column {e.colno}: "
                                   f"{e.msg}") from None
    except RecursionError:
        raise RecordingError(path, f"nested too deeply (at most {MAX_JSON_DEPTH} levels of "
                                   "objects and lists)") from None
    except ValueError as e:  # _JsonProblem, or an integer of too many digits
        raise RecordingError(path, f"invalid JSON: {one_line(str(e))}") from None
    if not isinstance(meta, dict):
        raise RecordingError(path, "must hold one JSON object")
    _check_tree(meta, path)
    return meta


def _check_tree(meta: dict[str, Any], where: Path) -> None:
    """Bounded depth, and every string (keys too) encodable: no lone surrogates."""
    stack: list[tuple[Any, str, int]] = [(meta, "", 0)]
    while stack:
        value, at, depth = stack.pop()
        if depth > MAX_JSON_DEPTH:
            raise RecordingError(where, f"nested too deeply at {at} (at most {MAX_JSON_DEPTH} "
                                        "levels of objects and lists)")
        if isinstance(value, dict):
            for k, v in value.items():
                key = printable(k)
                if key != k:
                    raise RecordingError(where, f"key {key!r} under {at or 'the top'} holds "
                                                "an invalid character (a lone surrogate)")
                stack.append((v, f"{at}.{k}" if at else k, depth + 1))
        elif isinstance(value, list):
            stack.extend((v, f"{at}[{i}]", depth + 1) for i, v in enumerate(value))
        elif isinstance(value, str) and printable(value) != value:
            raise RecordingError(where, f"{at} holds an invalid character (a lone surrogate): "
                                        f"{printable(value)!r}")


def os_reason(e: OSError) -> str:
    """The reason of an OSError in words (``File name too long``), one line."""
    return one_line(e.strerror or str(e) or type(e).__name__)


def one_line(text: str) -> str:
    """``text`` on one line (line breaks and other control characters become spaces)."""
    return " ".join("".join(" " if unicodedata.category(c)[0] == "C" else c
                            for c in text).split())


def csv_rows(text: str, path: Path) -> list[tuple[int, list[str]]]:
    """The non-blank rows of CSV ``text`` with their line numbers (for messages).

    Raises
    ------
    RecordingError
        For text that is not valid CSV, naming ``path`` and the line.
    """
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: list[tuple[int, list[str]]] = []
    try:
        for r in reader:
            if r and any(x.strip() for x in r):
                rows.append((reader.line_num, r))
    except csv.Error as e:
        raise RecordingError(path, f"line {reader.line_num}: not valid CSV "
                                   f"({one_line(str(e))})") from None
    return rows


def plain_text(value: Any, what: str, where: Path, *, max_length: int = 255) -> str:
    """A non-empty string of printable characters (a name or a relative path)."""
    if not isinstance(value, str) or not value:
        raise RecordingError(where, f"{what} must be a non-empty string, found {_show(value)}")
    if len(value) > max_length:
        raise RecordingError(where, f"{what} is {len(value)} characters long; at most "
                                    f"{max_length} are allowed")
    if any(unicodedata.category(c)[0] == "C" for c in value):
        raise RecordingError(where, f"{what} {printable(value)!r} holds a control character "
                                    "(a line break, tab, NUL, ...)")
    return value


# ---------------------------------------------------------------------------- numbers


def _show(v: Any) -> str:
    """A short, one-line rendering of a JSON value for a message."""
    text = printable(json.dumps(v)) if not isinstance(v, float) else repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def is_number(v: Any) -> bool:
    """A JSON number: int or float, not bool."""
    return isinstance(v, int | float) and not isinstance(v, bool)


def number(v: Any, what: str, where: Path, lo: float, hi: float, unit: str = "") -> float:
    """A finite number in ``[lo, hi]``."""
    u = f" {unit}" if unit else ""
    if not is_number(v):
        raise RecordingError(where, f"{what} must be a number ({lo:g}..{hi:g}{u}), found "
                                    f"{_show(v)}")
    try:
        x = float(v)
    except OverflowError:  # an integer beyond float64
        x = math.inf if v > 0 else -math.inf
    if not math.isfinite(x):
        raise RecordingError(where, f"{what} must be finite ({lo:g}..{hi:g}{u}), found {x!r}")
    if not lo <= x <= hi:
        raise RecordingError(where, f"{what} must lie in {lo:g}..{hi:g}{u}, found {x:g}")
    return x


def integer(v: Any, what: str, where: Path, lo: int, hi: int) -> int:
    """An integer (not bool, not 1.0) in ``[lo, hi]``."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise RecordingError(where, f"{what} must be an integer ({lo}..{hi}), found {_show(v)}")
    if not lo <= v <= hi:
        raise RecordingError(where, f"{what} must lie in {lo}..{hi}, found {_show(v)}")
    return int(v)


def numeric_array(value: Any, shape: tuple[int, ...], what: str, where: Path) -> np.ndarray:
    """A nested JSON list of finite numbers with exactly ``shape``: (shape) float64."""
    def fail(found: str) -> RecordingError:
        dims = "x".join(map(str, shape))
        return RecordingError(where, f"{what} must be a {dims} array of finite numbers, "
                                     f"found {found}")

    def walk(v: Any, dims: tuple[int, ...]) -> list[Any]:
        if not dims:
            if not is_number(v):
                raise fail(_show(v))
            return [v]
        if not isinstance(v, list) or len(v) != dims[0]:
            raise fail(_show(v))
        out: list[Any] = []
        for x in v:
            out.extend(walk(x, dims[1:]))
        return out

    flat = walk(value, shape)
    try:
        arr = np.array([float(x) for x in flat], dtype=np.float64).reshape(shape)
    except OverflowError:  # an integer beyond float64
        raise fail("a number too large") from None
    if not np.all(np.isfinite(arr)):
        raise fail("a non-finite value")
    return arr


def number_list(value: Any, what: str, where: Path) -> np.ndarray:
    """A flat JSON list of finite numbers: (N,) float64."""
    if not isinstance(value, list):
        raise RecordingError(where, f"{what} must be a list of numbers, found {_show(value)}")
    return numeric_array(value, (len(value),), what, where)
