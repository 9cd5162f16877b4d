"""Benchmark of the vision front end; prints one JSON object.

On the bundled sample (``sample_data/standard``; generated into a temporary folder when it is
not there) and on the ``hard`` and ``fast`` scenarios (generated into a temporary folder):

- reconstruction error against the ground truth (mean, RMS, 95th percentile, mm; every
  reconstructed point matched to the nearest true marker), recall (share of the (marker,
  frame) pairs visible in at least two cameras that are reconstructed), false reconstructions
  (share of points further than 1 mm from every true marker). Two ways: frame by frame
  without any prediction (whole-image detection and the correspondence analysis alone), and
  with the measurement-based tracker (the points of its confirmed tracks), whose tracks give
  the predictions that enable the prediction gate and the two-view fallback;
- time per frame of whole-image detection, of windowed detection (windows around the
  projected true positions, sized as the tracker sizes them: the nearest marker's radius
  times ``MeasureConfig.marker_margin`` plus ``window_sigmas`` times the pixel noise, the
  least spread a prediction has) and of the correspondence analysis. Each detection mode
  runs first on the freshly decoded images of every other frame (as the tracker meets
  them: the reported time) and second on the others (``*_cached_ms_per_frame``: the images
  then in the processor's cache);
- agreement of the two-view reconstruction with ``cv2.triangulatePoints`` on noise-free data
  and the speed of the batched linear reconstruction against a per-point
  ``cv2.triangulatePoints`` loop (ratio, same run).

BLAS runs on one thread. Timings on a shared machine are noisy; medians over the frames are
reported, as wall-clock time and as the process's CPU time (all threads, so an upper bound
of the work done; less disturbed by other processes than the wall clock).

Usage: ``python benchmarks/vision.py [--frames-hard N] [--frames-fast N] [--frames-sample N]``
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.data import load_recording  # noqa: E402
from core.tracking.config import TrackingConfig  # noqa: E402
from core.tracking.frame_step import MeasureConfig  # noqa: E402
from core.vision import (  # noqa: E402
    MarkerDetector,
    MeasurementTracker,
    Rig,
    find_correspondences,
    linear_triangulate,
    triangulate,
)


def _errors(points: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point to its nearest true marker and that marker's index."""
    if points.shape[0] == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    d = np.linalg.norm(points[:, None] - truth[None], axis=2)
    d = np.where(np.isfinite(d), d, np.inf)
    return d.min(axis=1), d.argmin(axis=1)


class _Score:
    def __init__(self) -> None:
        self.err: list[float] = []
        self.n_points = 0
        self.n_false = 0
        self.n_visible = 0
        self.n_found = 0
        self.n_two_view = 0

    def add(self, points: np.ndarray, n_views: np.ndarray, truth: np.ndarray,
            visible2: np.ndarray) -> None:
        e, m = _errors(points, truth)
        ok = e <= 1.0
        self.err += e[ok].tolist()
        self.n_points += points.shape[0]
        self.n_false += int((~ok).sum())
        self.n_two_view += int((n_views[ok] == 2).sum())
        hit = np.zeros(truth.shape[0], bool)
        hit[m[ok]] = True
        self.n_visible += int(visible2.sum())
        self.n_found += int((hit & visible2).sum())

    def result(self) -> dict[str, float | int]:
        e = np.array(self.err)
        return {
            "error_mean_mm": float(e.mean()) if e.size else float("nan"),
            "error_rms_mm": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
            "error_p95_mm": float(np.percentile(e, 95)) if e.size else float("nan"),
            "recall": self.n_found / max(self.n_visible, 1),
            "false_share": self.n_false / max(self.n_points, 1),
            "points": self.n_points,
            "false_points": self.n_false,
            "two_view_points": self.n_two_view,
        }


def evaluate(folder: Path, max_frames: int | None) -> dict[str, object]:
    rec = load_recording(folder)
    gt = rec.ground_truth
    if gt is None or gt.visible is None:
        raise SystemExit(f"{folder}: needs ground truth with visibility")
    rig = Rig(list(rec.cameras))
    det = MarkerDetector(rig, rec.markers)
    tracker = MeasurementTracker(rig)
    n = rec.frame_count if max_frames is None else min(max_frames, rec.frame_count)
    plain, tracked = _Score(), _Score()
    t_whole, t_win, t_corr = [], [], []
    c_whole, c_win = [], []
    mcfg, tcfg = MeasureConfig(), TrackingConfig()
    radii = []
    # each mode first on the fresh images of every other frame (as the tracking loop and
    # the initialization meet them, straight from the decoder), second on the others (the
    # images then in the cache)
    fresh_whole, fresh_win = [], []
    for k in range(n):
        images = rec.images(k)
        truth = gt.positions[k]
        exists = np.all(np.isfinite(truth), axis=1)
        visible2 = (gt.visible[k].sum(axis=0) >= 2) & exists
        centres = [cam.project(truth[exists & gt.visible[k, c]])
                   for c, cam in enumerate(rig.cameras)]
        depth = rig.stack.depth(truth[exists])
        radius = max(float(det.marker_radius_px(c, depth[c].min())) for c in range(len(rig)))
        radius = radius * mcfg.marker_margin + mcfg.window_sigmas * tcfg.pixel_sigma_px
        radii.append(radius)
        for mode in ("windows", "whole") if k % 2 == 0 else ("whole", "windows"):
            c0 = time.process_time()
            t0 = time.perf_counter()
            if mode == "whole":
                dets = det.detect(images)
            else:
                det.detect_windows(images, centres, radius)
            t1 = time.perf_counter()
            if mode == "whole":
                t_whole.append(t1 - t0)
                c_whole.append(time.process_time() - c0)
                fresh_whole.append(k % 2 == 1)
            else:
                t_win.append(t1 - t0)
                c_win.append(time.process_time() - c0)
                fresh_win.append(k % 2 == 0)
        t1 = time.perf_counter()
        corr = find_correspondences(rig, dets)
        t_corr.append(time.perf_counter() - t1)
        plain.add(corr.points_world, corr.n_views, truth, visible2)
        tracker.update(k, dets)
        pts, nv, _ = tracker.last_measurements()
        tracked.add(pts, nv, truth, visible2)
    fw, fn = np.array(fresh_whole), np.array(fresh_win)
    t_whole_a, t_win_a = np.array(t_whole), np.array(t_win)
    c_whole_a, c_win_a = np.array(c_whole), np.array(c_win)
    rec.close()
    return {
        "frames": n,
        "markers": int(gt.positions.shape[1]),
        "detector_scale": det.scale,
        "marker_radius_px": round(det.expected_radius_px(0), 2),
        "per_frame": plain.result(),
        "with_measurement_tracking": tracked.result(),
        "tracks": len(tracker.tracks),
        "whole_image_ms_per_frame": 1e3 * float(np.median(t_whole_a[fw])),
        "whole_image_cpu_ms_per_frame": 1e3 * float(np.median(c_whole_a[fw])),
        "whole_image_cached_ms_per_frame": 1e3 * float(np.median(t_whole_a[~fw])),
        "windowed_ms_per_frame": 1e3 * float(np.median(t_win_a[fn])),
        "windowed_cpu_ms_per_frame": 1e3 * float(np.median(c_win_a[fn])),
        "windowed_cached_ms_per_frame": 1e3 * float(np.median(t_win_a[~fn])),
        "window_radius_px": round(float(np.median(radii)), 1),
        "correspondence_ms_per_frame": 1e3 * float(np.median(t_corr)),
    }


def triangulation_checks(folder: Path) -> dict[str, float]:
    rec = load_recording(folder, check_frames=False)
    rig = Rig(list(rec.cameras))
    rec.close()
    c0, c1 = rig.cameras[0], rig.cameras[1]
    rng = np.random.default_rng(0)
    X = rig.working_point() + rng.normal(0, 15.0, (1000, 3))
    uv0, uv1 = c0.project(X), c1.project(X)
    # ours: from the measured (distorted) pixels; OpenCV: from the undistorted ideal pixels
    ours = triangulate([c0, c1], np.stack([uv0, uv1], axis=1)).points_world
    id0, id1 = c0.undistort_to_ideal(uv0), c1.undistort_to_ideal(uv1)
    ref = cv2.triangulatePoints(c0.P, c1.P, id0.T, id1.T)
    ref = (ref[:3] / ref[3]).T
    out = {"two_view_vs_cv2_max_mm": float(np.abs(ours - ref).max()),
           "two_view_vs_truth_max_mm": float(np.abs(ours - X).max())}
    norm = np.stack([c0.ideal_to_normalized(id0), c1.ideal_to_normalized(id1)], axis=1)
    for n in (26, 1000):
        reps = 20 if n == 26 else 3
        t_ours = min(_timeit(lambda n=n: linear_triangulate([c0, c1], norm[:n]), reps))
        t_cv = min(_timeit(lambda n=n: [cv2.triangulatePoints(c0.P, c1.P, id0[i:i + 1].T,
                                                              id1[i:i + 1].T)
                                        for i in range(n)], reps))
        out[f"batched_ms_{n}"] = 1e3 * t_ours
        out[f"cv2_loop_ms_{n}"] = 1e3 * t_cv
        out[f"speedup_vs_cv2_loop_{n}"] = t_cv / t_ours
    return out


def _timeit(fn, reps: int) -> list[float]:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames-sample", type=int, default=None,
                    help="frames of the sample to evaluate (all by default)")
    ap.add_argument("--frames-hard", type=int, default=330,
                    help="frames of the hard scenario (330 = 11 s: late markers, instrument)")
    ap.add_argument("--frames-fast", type=int, default=180, help="frames of the fast scenario")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from core.data.synth import write_scenario

    result: dict[str, object] = {"cv2_threads": cv2.getNumThreads(), "blas_threads": 1}
    with tempfile.TemporaryDirectory() as tmp:
        sample = ROOT / "sample_data" / "standard"
        if not (sample / "recording.json").is_file():
            sample = Path(tmp) / "standard"
            write_scenario(sample, "standard", args.seed, frame_count=args.frames_sample or 150)
            result["sample_note"] = "sample_data/standard absent: generated with seed " \
                                    f"{args.seed}"
        result["sample"] = evaluate(sample, args.frames_sample)
        result["triangulation"] = triangulation_checks(sample)
        for name, frames in (("hard", args.frames_hard), ("fast", args.frames_fast)):
            out = Path(tmp) / name
            write_scenario(out, name, args.seed, frame_count=frames)
            result[name] = evaluate(out, None)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
