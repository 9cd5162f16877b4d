"""``ground_truth.npz``: the true marker positions of a synthetic or phantom recording.

Read without unpickling: the shapes and types of every member are taken from the array
headers before anything is loaded, object arrays and foreign members are refused, and what
loads but would give meaningless metrics (integer-typed or all-NaN positions) is said as a
warning.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.data import checks
from core.data.checks import printable
from core.errors import RecordingError

#: most true markers in a ground truth
MAX_TRUE_MARKERS = 10_000
#: most bytes of all arrays of a ground_truth.npz together, uncompressed
MAX_GROUND_TRUTH_BYTES = 2**31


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
    return read_ground_truth_and_warnings(path, frame_count, camera_count)[0]


def read_ground_truth_and_warnings(path: Path, frame_count: int, camera_count: int
                                   ) -> tuple[GroundTruth, list[str]]:
    """:func:`read_ground_truth`, and why it may give meaningless metrics (warnings)."""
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
