"""``signals.csv``: the per-frame signals of a recording (frame times, pressure, ECG).

Columns, in any order after a header row: ``frame`` and ``time_s`` (required), and the
optional ``pressure_kpa`` (the measured heart pressure) and ``ecg_mv`` (an ECG lead). A
recording whose ``pressure_kpa`` column is absent, or whose every pressure field is empty, is
a recording without pressure; the same holds for the ECG. Other columns are ignored.

The file may carry a byte-order mark (UTF-8, as spreadsheet programs save it, or UTF-16);
numbers are plain decimals (``12.5``, ``-3e-2``): no ``NaN``, ``inf``, hexadecimal or digit
separators. A missing sample is an empty field.
"""

from __future__ import annotations

import codecs
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.data.checks import (
    ECG_RANGE_MV,
    FPS_TIME_TOLERANCE,
    PRESSURE_RANGE_KPA,
    TIME_MAX_S,
    csv_rows,
    os_reason,
)
from core.errors import RecordingError

FRAME_COLUMN = "frame"
TIME_COLUMN = "time_s"
PRESSURE_COLUMN = "pressure_kpa"
ECG_COLUMN = "ecg_mv"
#: the columns of version 1's first release, still the usual ones
SIGNALS_HEADER = (FRAME_COLUMN, TIME_COLUMN, PRESSURE_COLUMN)
#: how ``info`` and ``track`` say that a recording has no pressure
NO_PRESSURE = ("signals.csv has no pressure signal (no pressure_kpa column, or every sample "
               "empty)")
_KNOWN = (FRAME_COLUMN, TIME_COLUMN, PRESSURE_COLUMN, ECG_COLUMN)
#: largest signals.csv, bytes
MAX_SIGNALS_BYTES = 2**30

_INT = re.compile(r"[+-]?\d{1,18}")
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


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
        Measured heart pressure, kPa; NaN where the sample is missing, all NaN for a
        recording without pressure.
    ecg_mv : (T,) float64 or None
        ECG, mV; NaN where the sample is missing; None for a recording without ECG.
    """

    frame: np.ndarray
    time_s: np.ndarray
    pressure_kpa: np.ndarray
    ecg_mv: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = np.shape(self.frame)
        for name in ("time_s", "pressure_kpa", "ecg_mv"):
            v = getattr(self, name)
            if v is not None and np.shape(v) != n:
                raise ValueError(f"Signals.{name} must have the shape of frame {n}, "
                                 f"got {np.shape(v)}")

    @property
    def has_pressure(self) -> bool:
        """Whether any pressure sample is present (a recording with a pressure signal)."""
        return bool(np.isfinite(self.pressure_kpa).any())

    @property
    def has_ecg(self) -> bool:
        """Whether any ECG sample is present."""
        return self.ecg_mv is not None and bool(np.isfinite(self.ecg_mv).any())

    @property
    def missing_frames(self) -> np.ndarray:
        """(K,) int64: frames whose pressure sample is missing (none without pressure)."""
        if not self.has_pressure:
            return self.frame[:0]
        return self.frame[~np.isfinite(self.pressure_kpa)]

    @property
    def missing_ecg_frames(self) -> np.ndarray:
        """(K,) int64: frames whose ECG sample is missing (none without ECG)."""
        if self.ecg_mv is None or not self.has_ecg:
            return self.frame[:0]
        return self.frame[~np.isfinite(self.ecg_mv)]

    def pressure_filled(self) -> np.ndarray:
        """(T,) float64, kPa: pressure with missing samples linearly interpolated in time."""
        p = self.pressure_kpa
        ok = np.isfinite(p)
        if ok.all() or not ok.any():
            return p.copy()
        return np.interp(self.time_s, self.time_s[ok], p[ok])


def frame_ranges(frames: np.ndarray, limit: int = 8) -> str:
    """``"3, 7-9, 12"``: frame indices as ranges, the first ``limit`` of them."""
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


def signal_warnings(signals: Signals, path: Path) -> list[str]:
    """What a user should know about usable signals: missing samples, by frame."""
    out = []
    miss = signals.missing_frames
    if miss.size:
        out.append(f"{path}: {miss.size} frame(s) lack a pressure sample (frames "
                   f"{frame_ranges(miss)}); the tracker interpolates them")
    miss = signals.missing_ecg_frames
    if miss.size:
        out.append(f"{path}: {miss.size} frame(s) lack an ECG sample (frames "
                   f"{frame_ranges(miss)})")
    return out


def read_csv_text(path: Path, max_bytes: int, missing: str) -> str:
    """The text of a CSV file (UTF-8, with or without its BOM, or UTF-16 with its BOM),
    refused with :class:`RecordingError` (naming ``path``) when it is missing (``missing``
    says what was expected), larger than ``max_bytes``, unreadable or not text."""
    try:
        if not path.is_file():
            raise RecordingError(path, missing)
        size = path.stat().st_size
        if size > max_bytes:
            raise RecordingError(path, f"is {size} bytes; at most {max_bytes} are read")
        raw = path.read_bytes()
    except OSError as e:
        raise RecordingError(path, f"cannot be read ({os_reason(e)})") from None
    return _decode(raw, path)


def _decode(raw: bytes, path: Path) -> str:
    try:
        if raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
            return raw.decode("utf-16")
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise RecordingError(path, f"not UTF-8 text (byte {e.start}); save it as UTF-8 "
                                   "CSV") from None


def _number(txt: str, column: str, line: int, path: Path, lo: float, hi: float,
            unit: str) -> float:
    if not _NUMBER.fullmatch(txt):
        hint = (" (leave the field empty for a missing sample)"
                if column in (PRESSURE_COLUMN, ECG_COLUMN) else "")
        raise RecordingError(path, f"line {line}: {column} {txt[:40]!r} is not a number{hint}")
    x = float(txt)
    if not lo <= x <= hi:
        raise RecordingError(path, f"line {line}: {column} {txt[:40]} lies outside the "
                                   f"plausible range {lo:g}..{hi:g} {unit}")
    return x


def read_signals(path: Path, frame_count: int) -> Signals:
    """Read and check ``signals.csv`` against the recording's frame count.

    Raises
    ------
    RecordingError
        Naming the file, the line and what is wrong.
    """
    return read_signals_and_warnings(path, frame_count)[0]


def read_signals_and_warnings(path: Path, frame_count: int) -> tuple[Signals, list[str]]:
    """:func:`read_signals`, and what the user should know: missing samples by frame,
    columns that are not part of the format (ignored)."""
    rows = csv_rows(read_csv_text(path, MAX_SIGNALS_BYTES,
                                  "missing; signals.csv (frame,time_s[,pressure_kpa]"
                                  "[,ecg_mv]) is required"), path)
    if not rows:
        raise RecordingError(path, "empty; expected a header frame,time_s,pressure_kpa")
    header = [x.strip() for x in rows[0][1]]
    named = [h for h in header if h]
    dup = sorted({h for h in named if named.count(h) > 1})
    if dup:
        raise RecordingError(path, f"header names column(s) {dup} more than once")
    missing_cols = [h for h in (FRAME_COLUMN, TIME_COLUMN) if h not in header]
    if missing_cols:
        raise RecordingError(path, f"header lacks column(s) {missing_cols}; expected "
                                   f"frame,time_s[,pressure_kpa][,ecg_mv]")
    body = rows[1:]
    if len(body) != frame_count:
        few = "too few" if len(body) < frame_count else "too many"
        raise RecordingError(path, f"{few} rows: {len(body)} data rows for frame_count "
                                   f"{frame_count}; one row per frame is required")
    i_frame, i_time = header.index(FRAME_COLUMN), header.index(TIME_COLUMN)
    i_p = header.index(PRESSURE_COLUMN) if PRESSURE_COLUMN in header else None
    i_e = header.index(ECG_COLUMN) if ECG_COLUMN in header else None
    frame = np.empty(frame_count, np.int64)
    time_s = np.empty(frame_count)
    pressure = np.full(frame_count, np.nan)
    ecg = np.full(frame_count, np.nan) if i_e is not None else None
    for n, (line, r) in enumerate(body):
        if len(r) != len(header):
            raise RecordingError(path, f"line {line}: {len(r)} fields, the header has "
                                       f"{len(header)}")
        f_txt, t_txt = r[i_frame].strip(), r[i_time].strip()
        if not _INT.fullmatch(f_txt):
            raise RecordingError(path, f"line {line}: frame {f_txt[:40]!r} is not an integer")
        frame[n] = int(f_txt)
        time_s[n] = _number(t_txt, TIME_COLUMN, line, path, -TIME_MAX_S, TIME_MAX_S, "s")
        if i_p is not None and (p_txt := r[i_p].strip()):
            pressure[n] = _number(p_txt, PRESSURE_COLUMN, line, path, *PRESSURE_RANGE_KPA,
                                  "kPa")
        if ecg is not None and i_e is not None and (e_txt := r[i_e].strip()):
            ecg[n] = _number(e_txt, ECG_COLUMN, line, path, *ECG_RANGE_MV, "mV")
    if not np.array_equal(frame, np.arange(frame_count)):
        bad = int(np.flatnonzero(frame != np.arange(frame_count))[0])
        raise RecordingError(path, f"line {body[bad][0]}: frame {frame[bad]} out of order; "
                                   f"rows must be frames 0..{frame_count - 1} in order")
    if frame_count > 1 and np.any(np.diff(time_s) <= 0):
        bad = int(np.flatnonzero(np.diff(time_s) <= 0)[0]) + 1
        raise RecordingError(path, f"line {body[bad][0]}: time_s must increase from frame to "
                                   "frame")
    if ecg is not None and not np.isfinite(ecg).any():
        ecg = None  # an empty ECG column: a recording without ECG
    signals = Signals(frame=frame, time_s=time_s, pressure_kpa=pressure, ecg_mv=ecg)
    warnings = signal_warnings(signals, path)
    unknown = [h for h in header if h and h not in _KNOWN]
    if unknown:
        warnings.append(f"{path}: column(s) {unknown} are not part of the format and are "
                        f"ignored (known: {', '.join(_KNOWN)})")
    return signals, warnings


def check_fps(fps: float, time_s: np.ndarray, json_path: Path, signals_path: Path) -> None:
    """Refuse an ``fps`` that disagrees with the frame times (beyond timing jitter).

    The span of ``time_s`` must be ``(T - 1) / fps`` within ``FPS_TIME_TOLERANCE`` of it
    plus one frame period: the span averages out per-frame jitter and timestamp rounding,
    which a real acquisition has; a wrong ``fps`` is off by far more.
    """
    T = int(time_s.size)
    if T < 2:
        return
    span = float(time_s[-1] - time_s[0])
    expected = (T - 1) / fps
    if abs(span - expected) > FPS_TIME_TOLERANCE * expected + 1.0 / fps:
        measured = (T - 1) / span
        raise RecordingError(
            signals_path,
            f"time_s spans {span:.6g} s over {T} frames ({measured:.6g} fps), but "
            f"{json_path.name} says fps {fps:g} ({expected:.6g} s); correct the one that is "
            "wrong",
        )


def write_signals(path: Path, signals: Signals) -> None:
    """Write ``signals.csv``: the pressure column only with pressure, the ECG column only
    with an ECG; a NaN sample becomes an empty field."""
    cols: list[tuple[str, np.ndarray]] = []
    if signals.has_pressure:
        cols.append((PRESSURE_COLUMN, np.asarray(signals.pressure_kpa, np.float64)))
    if signals.ecg_mv is not None:
        cols.append((ECG_COLUMN, np.asarray(signals.ecg_mv, np.float64)))
    lines = [",".join([FRAME_COLUMN, TIME_COLUMN, *(c for c, _ in cols)])]
    for n, (f, t) in enumerate(zip(signals.frame, signals.time_s, strict=True)):
        fields = [str(int(f)), f"{t:.6f}"]
        fields += ["" if not np.isfinite(v[n]) else f"{v[n]:.6f}" for _, v in cols]
        lines.append(",".join(fields))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
