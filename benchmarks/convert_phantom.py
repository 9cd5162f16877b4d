"""Convert the beating-heart phantom's point tracks (MATLAB ``measures``) into a tracks CSV.

The source file holds one array ``measures`` of shape (3 M, T): rows ``3p, 3p+1, 3p+2`` are
point p's x, y and z in mm, columns are consecutive frames. This writes the CSV tracks file
of ``core/data/tracks.py`` (``frame,point,x_mm,y_mm,z_mm``, point ids 0 .. M-1 in the source's
row order, coordinates rounded to 1e-6 mm), without ``time_s``: the source states no frame
rate, so a reader gives one (``--fps``). The source's licence file, when it lies beside the
input, is copied beside the output.

    .venv/bin/python benchmarks/convert_phantom.py measuresPhantom.mat \\
        --out sample_data/phantom/tracks.csv [--overwrite]
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np
import scipy.io

from core.data.tracks import PointTracks, write_tracks_csv
from core.errors import HeartTrackerError, RecordingError

NOMINAL_FPS = 25.0
"""Only for the in-memory tracks; the CSV is written without times."""


def measures_to_tracks(measures: np.ndarray, source: Path | None = None) -> PointTracks:
    """Tracks from a (3 M, T) array whose rows 3p..3p+2 are point p's x, y, z (mm).

    Parameters
    ----------
    measures : (3 M, T) float64, mm
        The source array, one column per frame.
    source : Path or None
        The file it came from, for messages.

    Returns
    -------
    PointTracks
        positions (T, M, 3) mm, point ids 0 .. M-1, times at :data:`NOMINAL_FPS`.
    """
    a = np.asarray(measures)
    if a.ndim != 2 or a.shape[0] % 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise RecordingError(source, f"'measures' must be a (3 M, T) array, found {a.shape}")
    if a.dtype.kind not in "fiu":
        raise RecordingError(source, f"'measures' must be numeric, found {a.dtype}")
    M, T = a.shape[0] // 3, a.shape[1]
    positions = a.astype(np.float64).reshape(M, 3, T).transpose(2, 0, 1)
    if np.any(np.isinf(positions)):
        raise RecordingError(source, "'measures' holds infinite values")
    return PointTracks(positions, np.arange(M), np.arange(T) / NOMINAL_FPS, NOMINAL_FPS, source)


def read_measures(path: Path) -> np.ndarray:
    """The ``measures`` array of a MATLAB (v5) file."""
    if not path.is_file():
        raise RecordingError(path, "no such file")
    try:
        mat = scipy.io.loadmat(path)
    except (ValueError, OSError, NotImplementedError) as e:
        raise RecordingError(path, f"not a readable MATLAB v5 file ({e})") from None
    if "measures" not in mat:
        names = sorted(k for k in mat if not k.startswith("__"))
        raise RecordingError(path, f"no variable 'measures' (found {names})")
    return mat["measures"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mat", type=Path, help="the MATLAB file with 'measures'")
    parser.add_argument("--out", type=Path, required=True, help="the tracks CSV to write")
    parser.add_argument("--overwrite", action="store_true", help="replace existing files")
    args = parser.parse_args(argv)
    try:
        tracks = measures_to_tracks(read_measures(args.mat), args.mat)
        licence = args.mat.parent / "LICENSE"
        target = args.out.parent / "LICENSE"
        if licence.is_file() and target.exists() and not args.overwrite \
                and target.read_bytes() != licence.read_bytes():
            raise RecordingError(target, "exists with other text; move it or --overwrite")
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_tracks_csv(args.out, tracks, with_time=False, overwrite=args.overwrite)
        if licence.is_file():
            shutil.copyfile(licence, target)
    except HeartTrackerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{args.out}: {tracks.frame_count} frames, {tracks.point_count} points")
    return 0


if __name__ == "__main__":
    sys.exit(main())
