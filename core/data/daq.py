"""A DAQ's CSV: the heart pressure and ECG sampled on the acquisition's own clock, read and
resampled onto the frame times.

The DAQ file has a header row, a time column (found by name, :data:`TIME_COLUMN_NAMES`, or
named by the user) and value columns; an empty field is a missing sample. Each signal is
interpolated linearly in time onto the frames' instants; a frame between two samples further
apart than ``max_gap_s`` gets NaN (a missing sample), a frame outside the samples is refused.
Used by :mod:`core.data.assemble`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.data.checks import (
    ECG_RANGE_MV,
    PRESSURE_RANGE_KPA,
    TIME_MAX_S,
    csv_rows,
)
from core.data.signals import ECG_COLUMN, PRESSURE_COLUMN, read_csv_text
from core.errors import RecordingError

#: the recording's signals that a DAQ column may fill
SIGNAL_TARGETS = (PRESSURE_COLUMN, ECG_COLUMN)
#: names a DAQ file's time column usually has (first found wins, case-insensitive)
TIME_COLUMN_NAMES = ("time_s", "time", "t", "timestamp", "seconds", "time [s]", "time (s)")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "min": 60.0}
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_MAX_DAQ_BYTES = 2**31


@dataclass(frozen=True)
class DaqSpec:
    """How to read the DAQ's CSV.

    Attributes
    ----------
    columns : mapping of str to str
        Recording signal (``pressure_kpa``, ``ecg_mv``) -> the DAQ column that holds it.
        Empty: the DAQ's columns named ``pressure_kpa`` / ``ecg_mv``, if any.
    scales : mapping of str to float
        Recording signal -> factor from the DAQ column's unit (``pressure_kpa``: 0.133322 for
        mmHg); default 1.
    time_column : str or None
        The DAQ's time column; None: the first of :data:`TIME_COLUMN_NAMES` present.
    time_unit : {"s", "ms", "us", "ns", "min"}
        The unit of the time column.
    offset_s : float
        The DAQ's clock minus the cameras', s: without frame timestamps, the DAQ clock's
        reading at frame 0.
    max_gap_s : float or None
        Longest stretch between two samples bridged by interpolation, s; None: ten times
        the median sampling interval.
    """

    columns: Mapping[str, str] = field(default_factory=dict)
    scales: Mapping[str, float] = field(default_factory=dict)
    time_column: str | None = None
    time_unit: str = "s"
    offset_s: float = 0.0
    max_gap_s: float | None = None

    def __post_init__(self) -> None:
        for target in (*self.columns, *self.scales):
            if target not in SIGNAL_TARGETS:
                raise ValueError(f"unknown signal {target!r}; the recording holds "
                                 f"{', '.join(SIGNAL_TARGETS)}")
        for target, s in self.scales.items():
            if not (math.isfinite(s) and s != 0):
                raise ValueError(f"the scale of {target} must be a finite non-zero number")
        if self.time_unit not in TIME_UNITS:
            raise ValueError(f"time unit must be one of {', '.join(TIME_UNITS)}")
        if not (math.isfinite(self.offset_s) and abs(self.offset_s) <= TIME_MAX_S):
            raise ValueError(f"offset_s must be a finite number of seconds, got {self.offset_s}")


@dataclass(frozen=True, eq=False)
class DaqSignals:
    """A DAQ's samples, read.

    Attributes
    ----------
    time_s : (N,) float64
        Sample times on the DAQ clock, s, strictly increasing.
    values : dict of str to (N,) float64
        Recording signal -> its samples in the recording's unit (kPa, mV); NaN where empty.
    sources : dict of str to str
        Recording signal -> the DAQ column it came from.
    """

    time_s: np.ndarray
    values: dict[str, np.ndarray]
    sources: dict[str, str]


def _read_table(path: Path, time_column: str | None, time_unit: str, what: str
                ) -> tuple[list[str], list[tuple[int, list[str]]], np.ndarray]:
    """A CSV's header, its data rows (with line numbers) and its time column in s, checked:
    every time a number, increasing."""
    text = read_csv_text(path, _MAX_DAQ_BYTES, f"no such {what}")
    rows = csv_rows(text, path)
    if len(rows) < 3:
        raise RecordingError(path, "needs a header row and at least two rows of numbers")
    header = [h.strip() for h in rows[0][1]]
    dup = sorted({h for h in header if h and header.count(h) > 1})
    if dup:
        raise RecordingError(path, f"header names column(s) {dup} more than once")
    if time_column is not None:
        i_time = column_index(header, time_column, "--time-column", path)
    else:
        lower = [h.lower() for h in header]
        found = [lower.index(n) for n in TIME_COLUMN_NAMES if n in lower]
        if not found:
            raise RecordingError(path, f"has no time column ({', '.join(TIME_COLUMN_NAMES)}); "
                                       f"name it with --time-column (its columns are "
                                       f"{_columns(header)})")
        i_time = found[0]
    body = rows[1:]
    time = np.empty(len(body))
    for k, (line, r) in enumerate(body):
        if len(r) != len(header):
            raise RecordingError(path, f"line {line}: {len(r)} fields, the header has "
                                       f"{len(header)}")
        t_txt = r[i_time].strip()
        if not _NUMBER.fullmatch(t_txt):
            raise RecordingError(path, f"line {line}: time {t_txt[:40]!r} is not a number "
                                       f"(column {header[i_time]!r})")
        time[k] = float(t_txt) * TIME_UNITS[time_unit]
    if not np.all(np.isfinite(time)) or np.abs(time).max() > TIME_MAX_S:
        raise RecordingError(path, f"times must be finite and within {TIME_MAX_S:g} s")
    step = np.diff(time)
    if np.any(step <= 0):
        bad = int(np.flatnonzero(step <= 0)[0]) + 1
        raise RecordingError(path, f"line {body[bad][0]}: time {header[i_time]} must increase "
                                   "from row to row")
    return header, body, time


def _columns(header: Sequence[str]) -> str:
    return ", ".join(repr(h) for h in header[:12]) + (", ..." if len(header) > 12 else "")


def column_index(header: Sequence[str], name: str, option: str, path: Path) -> int:
    """The index of column ``name`` (RecordingError naming ``option`` and the columns)."""
    if name not in header:
        raise RecordingError(path, f"has no column {name!r} ({option}); its columns are "
                                   f"{_columns(header)}")
    return list(header).index(name)


def read_daq(path: Path | str, spec: DaqSpec) -> DaqSignals:
    """Read the DAQ's CSV (a header row, then one row per sample).

    Raises
    ------
    RecordingError
        Naming the file (and line) at fault: no such column, a field that is not a number,
        times that do not increase.
    """
    path = Path(path)
    header, body, time = _read_table(path, spec.time_column, spec.time_unit,
                                     "signals file (a CSV with a time column and value "
                                     "columns)")
    sources = dict(spec.columns)
    if not sources:
        sources = {t: t for t in SIGNAL_TARGETS if t in header}
    cols = {t: column_index(header, name, f"--column {t}={name}", path)
            for t, name in sources.items()}
    values = {t: np.full(len(body), np.nan) for t in cols}
    for k, (line, r) in enumerate(body):
        for target, i in cols.items():
            v = r[i].strip()
            if not v:
                continue
            if not _NUMBER.fullmatch(v):
                raise RecordingError(path, f"line {line}: {header[i]} {v[:40]!r} is not a "
                                           "number (leave the field empty for a missing "
                                           "sample)")
            values[target][k] = float(v) * spec.scales.get(target, 1.0)
    for target, v in values.items():
        if not np.isfinite(v).any():
            raise RecordingError(path, f"column {sources[target]!r} ({target}) holds no "
                                       "sample")
    return DaqSignals(time_s=time, values=values, sources=sources)


def read_frame_times(path: Path | str, *, time_column: str | None = None,
                     time_unit: str = "s") -> np.ndarray:
    """The frames' own timestamps: a CSV with a header and one row per frame.

    Returns
    -------
    (T,) float64
        Frame times, s, increasing (on the cameras' clock; ``offset_s`` maps it to the
        DAQ's).

    Raises
    ------
    RecordingError
        Naming the file and line at fault.
    """
    if time_unit not in TIME_UNITS:
        raise ValueError(f"time unit must be one of {', '.join(TIME_UNITS)}")
    return _read_table(Path(path), time_column, time_unit,
                       "frame times file (a CSV with a time column, one row per frame)")[2]


def resample(daq: DaqSignals, frame_time_s: np.ndarray, *, max_gap_s: float | None = None,
             where: Path | None = None) -> dict[str, np.ndarray]:
    """Each DAQ signal linearly interpolated at ``frame_time_s`` (DAQ clock, s).

    A frame between two samples more than ``max_gap_s`` apart (default ten median sampling
    intervals) gets NaN.

    Raises
    ------
    RecordingError
        When the frame times reach outside the DAQ's samples (naming ``where``).
    """
    t = daq.time_s
    lo, hi = float(frame_time_s[0]), float(frame_time_s[-1])
    # times written to the microsecond (as signals.csv has them) put a frame at the last
    # sample a fraction of a microsecond past it: that is the sample, not a gap
    tol = max(1e-9 * max(1.0, abs(t[0]), abs(t[-1])), 1e-6,
              0.01 * float(np.median(np.diff(t))) if t.size > 1 else 0.0)
    if lo < t[0] - tol or hi > t[-1] + tol:
        raise RecordingError(where, f"its samples span {t[0]:.9g}..{t[-1]:.9g} s, but the "
                                    f"frames lie at {lo:.9g}..{hi:.9g} s on its clock; the "
                                    "signals must cover every frame (check --offset-s, --fps "
                                    "and --time-unit)")
    gap = 10.0 * float(np.median(np.diff(t))) if max_gap_s is None else float(max_gap_s)
    out = {}
    ft = np.clip(frame_time_s, t[0], t[-1])
    for target, v in daq.values.items():
        ok = np.isfinite(v)
        tv, vv = t[ok], v[ok]
        r = np.interp(ft, tv, vv)
        j = np.searchsorted(tv, ft, side="right")
        before = tv[np.clip(j - 1, 0, tv.size - 1)]
        after = tv[np.clip(j, 0, tv.size - 1)]
        exact = np.isin(ft, tv)
        bad = ((j == 0) | (j == tv.size) | (after - before > gap)) & ~exact
        r[bad] = np.nan
        out[target] = r
    return out


def check_ranges(values: Mapping[str, np.ndarray], sources: Mapping[str, str],
                  where: Path) -> None:
    """Refuse signals outside the recording's plausible ranges, naming the DAQ column."""
    ranges = {PRESSURE_COLUMN: (PRESSURE_RANGE_KPA, "kPa", "0.133322 for mmHg"),
              ECG_COLUMN: (ECG_RANGE_MV, "mV", "1000 for V")}
    for target, v in values.items():
        (lo, hi), unit, example = ranges[target]
        ok = v[np.isfinite(v)]
        bad = ok[(ok < lo) | (ok > hi)]
        if bad.size:
            raise RecordingError(where, f"column {sources[target]!r} as {target}: {bad[0]:g} "
                                        f"lies outside the plausible range {lo:g}..{hi:g} "
                                        f"{unit}; check its unit (--scale {target}=F, e.g. "
                                        f"{example})")


__all__ = ["SIGNAL_TARGETS", "TIME_COLUMN_NAMES", "TIME_UNITS", "DaqSignals", "DaqSpec",
           "check_ranges", "column_index", "read_daq", "read_frame_times", "resample"]
