"""Convert the beating-heart phantom's point tracks (MATLAB ``measures``) into a tracks CSV.

The source file holds one array ``measures`` of shape (3 M, T): rows ``3p, 3p+1, 3p+2`` are
point p's x, y and z in mm, columns are consecutive frames. This writes the CSV tracks file
of ``core/data/tracks.py`` (``frame,point,x_mm,y_mm,z_mm``, point ids 0 .. M-1 in the source's
row order, coordinates rounded to 1e-6 mm), without ``time_s``: the source states no frame
rate, so a reader gives one (``--fps``). The source's licence file, when it lies beside the
input, is copied beside the output.

    .venv/bin/python benchmarks/convert_phantom.py measuresPhantom.mat \\
        --out sample_data/phantom/tracks.csv [--overwrite]

``--facts TRACKS`` prints, as JSON, what ``sample_data/phantom/README.md`` says of the motion
(period, regularity, geometry, noise, spikes), measured on the training frames 0-599 of a
tracks file read at the assumed 25 fps (the figures in frames do not depend on it):

    .venv/bin/python benchmarks/convert_phantom.py --facts sample_data/phantom/tracks.csv
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import scipy.io

from core.data.tracks import PointTracks, load_tracks, write_tracks_csv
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


def phantom_facts(tracks: PointTracks, train: tuple[int, int] = (0, 600),
                  poi: int = 3, spike_sigma: float = 6.0) -> dict[str, object]:
    """The motion's facts on the training frames (positions in mm, periods in frames).

    - ``period_frames``: the harmonic fit's period (:func:`real_tracks.find_period`) on the
      training frames, on each half of them and on the frames after them;
    - ``local_period_frames``: mean, std, min, max of the period fitted on windows of four
      beats (regularity; a living heart varies by about 15 %);
    - ``poi_barycentric``: the point of interest's barycentric coordinates in the triangle
      of the other three (projected onto its plane; all > 0: inside), min and max over the
      frames, and its distance from that plane;
    - ``noise_robust_std_mm``: per point and axis, 1.4826 x the median absolute deviation of
      the residual of the training frames' harmonic fit (an upper bound of the noise: it
      holds any beat-to-beat variation too);
    - ``spikes``: residuals above ``spike_sigma`` of those robust deviations;
    - ``low_frequency_share``: the share of the variance below half the heart rate
      (respiration or drift), and the peak-to-peak of the per-beat means.
    """
    import real_tracks as rt

    a, b = train
    P = np.asarray(tracks.positions)
    T, M, _ = P.shape
    t = np.asarray(tracks.time_s)
    fps = tracks.fps
    flat = P.reshape(T, 3 * M)

    def period(lo: int, hi: int) -> float:
        return rt.find_period(t[lo:hi], flat[lo:hi], fps) * fps

    h = rt.HarmonicPredictor()
    fitted = h.fit(tracks.window(a, b))
    beat = float(fitted["period_frames"])
    win = int(round(4 * beat))
    local = []
    for s in range(a, b - win + 1, int(round(beat))):
        local.append(rt.find_period(t[s:s + win], flat[s:s + win], fps) * fps)
    others = [m for m in range(M) if m != poi]
    bary, off = [], []
    for k in range(T):
        p0, p1, p2 = P[k, others]
        E = np.stack([p0 - p2, p1 - p2], axis=1)
        lam, *_ = np.linalg.lstsq(E, P[k, poi] - p2, rcond=None)
        bary.append([lam[0], lam[1], 1.0 - lam.sum()])
        off.append(float(np.linalg.norm(E @ lam - (P[k, poi] - p2))))
    bary_a = np.array(bary)
    R = P - h.value(t)
    Rt = R[a:b]
    rob = 1.4826 * np.median(np.abs(Rt - np.median(Rt, axis=0)), axis=0)
    z = np.abs(R) / rob
    spikes = [{"frame": int(k), "point": int(tracks.point_id[m]), "axis": "xyz"[c],
               "residual_mm": round(float(R[k, m, c]), 3), "sigma": round(float(z[k, m, c]), 1)}
              for k, m, c in np.argwhere(z > spike_sigma)]
    Y = flat[a:b] - flat[a:b].mean(axis=0)
    F = np.abs(np.fft.rfft(Y, axis=0)) ** 2
    f = np.fft.rfftfreq(b - a)
    low = (f > 0) & (f < 0.5 / beat)
    n_beats = int((b - a) // beat)
    means = np.array([P[a + int(round(i * beat)) : a + int(round((i + 1) * beat))].mean(axis=0)
                      for i in range(n_beats)])
    iu = np.triu_indices(M, 1)
    dist = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1)[:, iu[0], iu[1]]

    def r(x: object, n: int = 3) -> object:
        return np.round(np.asarray(x, dtype=np.float64), n).tolist()

    return {
        "frames": T, "points": [int(i) for i in tracks.point_id], "train": [a, b],
        "harmonic_fit": fitted,
        "period_frames": {"train": period(a, b), "first_half": period(a, (a + b) // 2),
                          "second_half": period((a + b) // 2, b),
                          "after_train": period(b, T) if T - b >= 3 * beat else None},
        "local_period_frames": {"windows": len(local), "mean": float(np.mean(local)),
                                "std": float(np.std(local)), "min": float(np.min(local)),
                                "max": float(np.max(local))},
        "poi": int(tracks.point_id[poi]),
        "poi_barycentric": {"min": r(bary_a.min(axis=0)), "max": r(bary_a.max(axis=0)),
                            "inside_every_frame": bool(np.all(bary_a > 0))},
        "poi_off_plane_mm": {"min": float(np.min(off)), "mean": float(np.mean(off)),
                             "max": float(np.max(off))},
        "poi_peak_to_peak_mm": r(np.ptp(P[a:b, poi], axis=0)),
        "depth_z_mm": [float(np.nanmin(P[..., 2])), float(np.nanmax(P[..., 2]))],
        "point_distances_mm": [float(dist.min()), float(dist.max())],
        "noise_robust_std_mm": r(rob),
        "spikes": spikes,
        "low_frequency_share": float(F[low].sum() / F[1:].sum()),
        "beat_mean_peak_to_peak_mm": r(np.ptp(means, axis=0)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mat", type=Path, nargs="?", help="the MATLAB file with 'measures'")
    parser.add_argument("--out", type=Path, help="the tracks CSV to write")
    parser.add_argument("--overwrite", action="store_true", help="replace existing files")
    parser.add_argument("--facts", type=Path, default=None, metavar="TRACKS",
                        help="print the motion's facts of a tracks file instead (JSON)")
    args = parser.parse_args(argv)
    if args.facts is not None:
        try:
            facts = phantom_facts(load_tracks(args.facts, fps=NOMINAL_FPS))
        except HeartTrackerError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(facts, indent=1))
        return 0
    if args.mat is None or args.out is None:
        parser.error("give the MATLAB file and --out (or --facts TRACKS)")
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
