"""3D point tracks as input: read, check and write tracks files (CSV or NPZ).

A tracks file holds the 3D positions of M surface points over T frames, in mm, as other rigs
and the literature share heart motion. Two forms, read by :func:`load_tracks`:

- CSV, one row per measured point per frame, header ``frame,point,x_mm,y_mm,z_mm`` and an
  optional ``time_s`` (other columns are ignored)::

      frame,point,x_mm,y_mm,z_mm
      0,0,5.4547,-9.5113,52.5021
      0,1,-1.3820,1.7778,50.2992

  A missing row means that the point was not measured on that frame; a measured row needs
  finite coordinates (no empty field, no ``nan``). ``frame`` is a whole number >= 0, the
  frames run 0 .. (largest frame), rows may come in any order. ``point`` is the point's id, a
  whole number >= 0; it is kept as given (stable ids, sorted by number, never renumbered).
  A UTF-8 byte-order mark is accepted.
- NPZ (``numpy.savez``, nothing pickled): ``positions`` (T, M, 3) float, mm, NaN where not
  measured; optional ``time_s`` (T,) and ``point_id`` (M,) integers (default 0 .. M-1).

Time: the frames' times come from ``time_s`` when the file has it (a frame with no row in a
CSV gets its time by linear interpolation between its neighbours), else from ``fps``
(``time_s = frame / fps``). With both, they must agree within 1 %; without either, the file
is refused.

Every problem raises :class:`core.errors.RecordingError` whose message starts with the file
and, for a CSV, the line: ``tracks.csv: line 7: frame 3, point 1 appears twice (first on line
5)``. Nothing is guessed.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.data.checks import csv_rows
from core.errors import RecordingError

TRACKS_HEADER = ("frame", "point", "x_mm", "y_mm", "z_mm")
"""The CSV columns every tracks file needs (``time_s`` is optional)."""

MIN_POINTS = 4
"""Fewest points a tracks file must hold (the patch needs a 3D hull around its points)."""

_FPS_TOLERANCE = 0.01


@dataclass(frozen=True, eq=False)
class PointTracks:
    """3D point tracks, as read from a tracks file.

    Attributes
    ----------
    positions : (T, M, 3) float64, mm
        Position of point m on frame k; NaN where it was not measured. Read-only.
    point_id : (M,) int64
        The input's own point ids, ascending; ``positions[:, m]`` is point ``point_id[m]``.
    time_s : (T,) float64, s
        Time of each frame, strictly increasing.
    fps : float
        Frame rate, frames per second (given, or the inverse of the least-squares slope of
        ``time_s`` over the frame number).
    source : Path or None
        The file the tracks came from (None when built in memory).
    """

    positions: np.ndarray
    point_id: np.ndarray
    time_s: np.ndarray
    fps: float
    source: Path | None = None

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        ids = np.asarray(self.point_id, dtype=np.int64)
        t = np.asarray(self.time_s, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[2] != 3:
            raise ValueError(f"positions must be (T, M, 3), got {pos.shape}")
        if ids.shape != (pos.shape[1],) or t.shape != (pos.shape[0],):
            raise ValueError(f"point_id must be (M,) and time_s (T,) for positions {pos.shape}")
        for name, arr in (("positions", pos), ("point_id", ids), ("time_s", t)):
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def frame_count(self) -> int:
        """T, the number of frames."""
        return int(self.positions.shape[0])

    @property
    def point_count(self) -> int:
        """M, the number of points."""
        return int(self.positions.shape[1])

    @property
    def measured(self) -> np.ndarray:
        """(T, M) bool: point m was measured on frame k."""
        return np.all(np.isfinite(self.positions), axis=2)

    def window(self, start: int, stop: int) -> PointTracks:
        """The frames ``start <= k < stop`` as tracks of their own (times kept)."""
        if not 0 <= start < stop <= self.frame_count:
            raise ValueError(f"window {start}:{stop} outside the {self.frame_count} frames")
        return PointTracks(self.positions[start:stop], self.point_id, self.time_s[start:stop],
                           self.fps, self.source)

    def column_of(self, point_id: int) -> int:
        """Index m of point ``point_id`` in :attr:`positions` (KeyError when absent)."""
        hits = np.flatnonzero(self.point_id == point_id)
        if hits.size == 0:
            raise KeyError(point_id)
        return int(hits[0])

    def require_points(self, ids: Iterable[int], *, what: str) -> None:
        """Check that every id in ``ids`` is a point of these tracks.

        Parameters
        ----------
        ids : iterable of int
            Point ids named by the user.
        what : str
            Where they were named, for the message (e.g. ``"--occlude-points 3@600:700"``).

        Raises
        ------
        RecordingError
            Naming the file, ``what``, the unknown id(s) and the ids that exist.
        """
        known = set(int(i) for i in self.point_id)
        unknown = sorted({int(i) for i in ids} - known)
        if unknown:
            names = ", ".join(str(i) for i in unknown)
            raise RecordingError(self.source, f"{what} names point(s) {names}, which the file "
                                              f"does not have; its points are "
                                              f"{_id_list(self.point_id)}")


def _id_list(ids: np.ndarray) -> str:
    n = [int(i) for i in ids]
    return ", ".join(map(str, n)) if len(n) <= 12 else f"{n[0]} .. {n[-1]} ({len(n)})"


def load_tracks(path: Path | str, *, fps: float | None = None) -> PointTracks:
    """Read a tracks file (``.csv`` or ``.npz``), check it and return its tracks.

    Parameters
    ----------
    path : Path or str
        The file; its suffix (``.csv`` or ``.npz``, any case) says the form.
    fps : float or None
        Frame rate, frames per second. Required when the file has no ``time_s``; when it has
        one, the two must agree.

    Returns
    -------
    PointTracks

    Raises
    ------
    RecordingError
        On any problem, naming the file (and the CSV line) and what is wrong.
    """
    path = Path(path)
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise RecordingError(path, f"the frame rate must be a positive number, got {fps!r}")
    if not path.is_file():
        raise RecordingError(path, "no such tracks file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        positions, ids, time_s = _read_csv(path)
    elif suffix == ".npz":
        positions, ids, time_s = _read_npz(path)
    else:
        raise RecordingError(path, "a tracks file must end in .csv or .npz")
    if positions.shape[1] < MIN_POINTS:
        raise RecordingError(path, f"{positions.shape[1]} point(s) (ids {_id_list(ids)}); a "
                                   f"tracks file needs at least {MIN_POINTS} points")
    never = np.flatnonzero(~np.any(np.all(np.isfinite(positions), axis=2), axis=0))
    if never.size:
        raise RecordingError(path, f"point(s) {_id_list(ids[never])} are never measured; "
                                   "leave them out of the file")
    time_s, fps_out = _resolve_time(path, positions.shape[0], time_s, fps)
    return PointTracks(positions, ids, time_s, fps_out, path)


def _resolve_time(path: Path, T: int, time_s: np.ndarray | None,
                  fps: float | None) -> tuple[np.ndarray, float]:
    if time_s is None:
        if fps is None:
            raise RecordingError(path, "no time_s in the file and no frame rate given; give "
                                       "the frame rate (--fps F, frames per second)")
        return np.arange(T) / fps, float(fps)
    if T > 1:
        dt = np.diff(time_s)
        if np.any(dt <= 0):
            k = int(np.flatnonzero(dt <= 0)[0]) + 1
            raise RecordingError(path, f"time_s must increase from frame to frame; frame {k} "
                                       f"({time_s[k]:g} s) is not after frame {k - 1} "
                                       f"({time_s[k - 1]:g} s)")
        # the slope of time over frame: robust to rounded or jittered time stamps
        fps_file = 1.0 / float(np.polyfit(np.arange(T, dtype=np.float64), time_s, 1)[0])
    else:
        if fps is None:
            raise RecordingError(path, "one frame: give the frame rate (--fps F)")
        fps_file = float(fps)
    if fps is not None and abs(fps_file - fps) > _FPS_TOLERANCE * fps:
        raise RecordingError(path, f"time_s gives {fps_file:.4g} frames per second, the given "
                                   f"frame rate is {fps:g}; give no frame rate or the right one")
    return time_s, fps_file


def _parse_number(path: Path, line: int, name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        shown = "an empty field" if text == "" else repr(text)
        raise RecordingError(path, f"line {line}: {name} is {shown}, not a number; leave out "
                                   "the row of a point that was not measured") from None
    if not math.isfinite(value):
        raise RecordingError(path, f"line {line}: {name} is {text!r}, not a finite number; "
                                   "leave out the row of a point that was not measured")
    return value


def _parse_index(path: Path, line: int, name: str, text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        try:
            f = float(text)
        except ValueError:
            f = math.nan
        if not (math.isfinite(f) and f.is_integer()):
            shown = "an empty field" if text == "" else repr(text)
            raise RecordingError(path, f"line {line}: {name} is {shown}, not a whole "
                                       "number") from None
        value = int(f)
    if value < 0:
        raise RecordingError(path, f"line {line}: {name} is {value}; {name}s start at 0")
    return value


def _read_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise RecordingError(path, "not UTF-8 text") from None
    header: tuple[str, ...] | None = None
    rows: list[tuple[int, int, int, float, float, float, float | None]] = []
    has_time = False
    idx: list[int] = []
    seen: dict[tuple[int, int], int] = {}
    for line, r in csv_rows(text, path):
        if header is None:
            header = tuple(x.strip() for x in r)
            missing = [h for h in TRACKS_HEADER if h not in header]
            if missing:
                raise RecordingError(path, f"line {line}: header lacks column(s) "
                                           f"{', '.join(missing)}; expected "
                                           f"{','.join(TRACKS_HEADER)}[,time_s]")
            dup = sorted({h for h in header if header.count(h) > 1 and h})
            if dup:
                raise RecordingError(path, f"line {line}: column(s) {', '.join(dup)} "
                                           "appear more than once in the header")
            has_time = "time_s" in header
            idx = [header.index(h) for h in TRACKS_HEADER]
            if has_time:
                idx.append(header.index("time_s"))
            continue
        if len(r) != len(header):
            raise RecordingError(path, f"line {line}: {len(r)} fields, the header has "
                                       f"{len(header)}")
        f_txt, p_txt, x_txt, y_txt, z_txt, *t_txt = (r[i].strip() for i in idx)
        frame = _parse_index(path, line, "frame", f_txt)
        point = _parse_index(path, line, "point", p_txt)
        key = (frame, point)
        if key in seen:
            raise RecordingError(path, f"line {line}: frame {frame}, point {point} appears "
                                       f"twice (first on line {seen[key]}); one row per "
                                       "point per frame")
        seen[key] = line
        x, y, z = (_parse_number(path, line, n, s) for n, s in
                   zip(("x_mm", "y_mm", "z_mm"), (x_txt, y_txt, z_txt), strict=True))
        t = _parse_number(path, line, "time_s", t_txt[0]) if has_time else None
        rows.append((line, frame, point, x, y, z, t))
    if header is None:
        raise RecordingError(path, f"empty; expected a header {','.join(TRACKS_HEADER)}")
    if not rows:
        raise RecordingError(path, "no rows after the header; a tracks file needs measurements")
    lines = np.array([r[0] for r in rows], dtype=np.int64)
    frames = np.array([r[1] for r in rows], dtype=np.int64)
    points = np.array([r[2] for r in rows], dtype=np.int64)
    coords = np.array([r[3:6] for r in rows], dtype=np.float64)
    ids = np.unique(points)
    T = int(frames.max()) + 1
    positions = np.full((T, ids.size, 3), np.nan)
    positions[frames, np.searchsorted(ids, points)] = coords
    time_s = None
    if has_time:
        t_rows = np.array([r[6] for r in rows], dtype=np.float64)
        time_s = _frame_times(path, T, frames, t_rows, lines)
    return positions, ids, time_s


def _frame_times(path: Path, T: int, frames: np.ndarray, t_rows: np.ndarray,
                 lines: np.ndarray) -> np.ndarray:
    """One time per frame from the rows' ``time_s``; frames without rows interpolated."""
    time_s = np.full(T, np.nan)
    first_line = np.zeros(T, dtype=np.int64)
    order = np.argsort(lines, kind="stable")
    for n in order:
        k = int(frames[n])
        if np.isnan(time_s[k]):
            time_s[k] = t_rows[n]
            first_line[k] = lines[n]
        elif abs(t_rows[n] - time_s[k]) > 1e-9 * max(1.0, abs(time_s[k])):
            raise RecordingError(path, f"line {lines[n]}: time_s {t_rows[n]:g} differs from "
                                       f"{time_s[k]:g} on line {first_line[k]} of the same "
                                       f"frame {k}; one time per frame")
    known = np.flatnonzero(np.isfinite(time_s))
    dt = np.diff(time_s[known])
    if np.any(dt <= 0):
        j = int(np.flatnonzero(dt <= 0)[0]) + 1
        k = int(known[j])
        raise RecordingError(path, f"line {first_line[k]}: time_s must increase with the frame;"
                                   f" frame {k} ({time_s[k]:g} s) is not after frame "
                                   f"{known[j - 1]} ({time_s[known[j - 1]]:g} s)")
    missing = np.flatnonzero(np.isnan(time_s))
    if missing.size:
        if known.size < 2:
            raise RecordingError(path, "time_s is known on one frame only; the times of the "
                                       "other frames cannot be told")
        # inside: linear between neighbours; before the first known frame: the first interval
        step = (time_s[known[1]] - time_s[known[0]]) / (known[1] - known[0])
        time_s[missing] = np.interp(missing, known, time_s[known],
                                    left=np.nan, right=np.nan)
        before = missing[missing < known[0]]
        time_s[before] = time_s[known[0]] - (known[0] - before) * step
    return time_s


def _read_npz(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except ValueError as e:
        raise RecordingError(path, f"cannot be read as a plain NPZ file ({e}); write it "
                                   "with numpy.savez and no object arrays") from None
    except (OSError, EOFError) as e:
        raise RecordingError(path, f"not a readable NPZ file ({e})") from None
    if "positions" not in arrays:
        raise RecordingError(path, f"no 'positions' array (found {sorted(arrays) or 'none'}); "
                                   "expected positions (T, M, 3) in mm")
    pos = arrays["positions"]
    if pos.dtype.kind not in "fiu" or pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[0] < 1:
        raise RecordingError(path, f"positions must be a numeric (T, M, 3) array, found "
                                   f"{pos.dtype} {pos.shape}")
    pos = pos.astype(np.float64)
    if np.any(np.isinf(pos)):
        k, m, _ = np.argwhere(np.isinf(pos))[0]
        raise RecordingError(path, f"positions[{k}, {m}] is infinite; use NaN for a point "
                                   "that was not measured")
    partial = np.any(np.isnan(pos), axis=2) & ~np.all(np.isnan(pos), axis=2)
    if np.any(partial):
        k, m = np.argwhere(partial)[0]
        raise RecordingError(path, f"positions[{k}, {m}] is NaN in some coordinates only; a "
                                   "point is measured in all three or not at all")
    T, M = pos.shape[:2]
    if "point_id" in arrays:
        ids = arrays["point_id"]
        if ids.dtype.kind not in "iu" or ids.shape != (M,):
            raise RecordingError(path, f"point_id must be {M} integers (one per point of "
                                       f"positions), found {ids.dtype} {ids.shape}")
        ids = ids.astype(np.int64)
        if np.any(ids < 0):
            raise RecordingError(path, f"point_id {int(ids[ids < 0][0])} is negative; ids "
                                       "start at 0")
        uniq, counts = np.unique(ids, return_counts=True)
        if np.any(counts > 1):
            raise RecordingError(path, f"point_id {int(uniq[counts > 1][0])} appears more than "
                                       "once; ids must be unique")
        order = np.argsort(ids, kind="stable")
        ids, pos = ids[order], pos[:, order]
    else:
        ids = np.arange(M, dtype=np.int64)
    time_s = None
    if "time_s" in arrays:
        t = arrays["time_s"]
        if t.dtype.kind not in "fiu" or t.shape != (T,):
            raise RecordingError(path, f"time_s must be {T} numbers (one per frame), found "
                                       f"{t.dtype} {t.shape}")
        time_s = t.astype(np.float64)
        if not np.all(np.isfinite(time_s)):
            k = int(np.flatnonzero(~np.isfinite(time_s))[0])
            raise RecordingError(path, f"time_s[{k}] is not a finite number")
    return pos, ids, time_s


def check_window(tracks: PointTracks, start: int, stop: int, min_share: float) -> np.ndarray:
    """Check that every point is measured on enough frames of ``start <= k < stop``.

    The tracker calls this for its initialization window: a point seen on too few of its
    frames has no reliable rest position.

    Parameters
    ----------
    tracks : PointTracks
    start, stop : int
        The window, frames ``start`` .. ``stop - 1`` (inside the tracks).
    min_share : float
        Smallest share of the window's frames (0..1) on which each point must be measured.

    Returns
    -------
    (M,) float64
        The share of the window's frames on which each point is measured.

    Raises
    ------
    RecordingError
        Naming the file, the first point measured too rarely and the window.
    """
    if not 0.0 <= min_share <= 1.0:
        raise ValueError(f"min_share must lie in 0..1, got {min_share}")
    T = tracks.frame_count
    if not 0 <= start < stop <= T:
        raise RecordingError(tracks.source, f"window {start}:{stop} does not lie inside the "
                                            f"{T} frames 0:{T}; write it as A:B with "
                                            f"0 <= A < B <= {T}")
    share = tracks.measured[start:stop].mean(axis=0)
    bad = np.flatnonzero(share < min_share)
    if bad.size:
        m = int(bad[0])
        n = int(tracks.measured[start:stop, m].sum())
        raise RecordingError(tracks.source, f"point {int(tracks.point_id[m])} is measured on "
                                            f"{n} of the {stop - start} frames of the window "
                                            f"{start}:{stop}, fewer than the {min_share:.0%} "
                                            "needed; choose another window or leave the point "
                                            "out")
    return share


def write_tracks_csv(path: Path | str, tracks: PointTracks, *, with_time: bool = True,
                     overwrite: bool = False, decimals: int = 6) -> Path:
    """Write tracks as a CSV tracks file (one row per measured point per frame).

    Parameters
    ----------
    path : Path or str
        The file to write.
    tracks : PointTracks
    with_time : bool
        Write the ``time_s`` column (without it, a reader needs the frame rate).
    overwrite : bool
        Replace an existing file; without it an existing file is an error.
    decimals : int
        Decimal places of the coordinates (mm) and times (s).

    Returns
    -------
    Path
        The file written.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise RecordingError(path, "exists already; choose another file or overwrite it")
    header = [*TRACKS_HEADER, "time_s"] if with_time else list(TRACKS_HEADER)
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(header)
    fmt = f"{{:.{decimals}f}}"
    measured = tracks.measured
    for k in range(tracks.frame_count):
        for m in np.flatnonzero(measured[k]):
            row = [str(k), str(int(tracks.point_id[m])),
                   *(fmt.format(v) for v in tracks.positions[k, m])]
            if with_time:
                row.append(fmt.format(tracks.time_s[k]))
            w.writerow(row)
    path.write_text(out.getvalue(), encoding="utf-8")
    return path
