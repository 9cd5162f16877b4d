"""Long-run stability: the bundled sample in a loop, tracked for many frames; prints JSON.

Reports the resident memory at the start and the end of the tracking (constant memory: the
session keeps a bounded history), whether the filter's covariance is still symmetric
positive definite, the estimate error in the last loop, and the time per frame.

Usage: ``python benchmarks/long_run.py [--frames 100000] [--history 300]``
(100,000 frames take about 10-15 minutes on a 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.blas import single_threaded_blas  # noqa: E402

single_threaded_blas()

from core.data import load_recording  # noqa: E402
from core.data.looped import LoopedRecording  # noqa: E402
from core.tracking.session import TrackingSession  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "standard"


def rss_mb() -> float:
    """Current resident set size, MB (Linux /proc)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--history", type=int, default=300)
    args = ap.parse_args(argv)
    base = load_recording(SAMPLE)
    repeats = int(np.ceil(args.frames / base.frame_count))
    rec = LoopedRecording(base, repeats)
    s = TrackingSession(rec, history_frames=args.history)  # type: ignore[arg-type]
    s.start_initialization()
    stop = min(args.frames, rec.frame_count) - 1
    rss = [rss_mb()]
    times: list[float] = []
    t0 = time.perf_counter()
    while s.frame < stop:
        times.append(s.step().timings_ms["total"])
        if len(times) % max(1, stop // 10) == 0:
            rss.append(rss_mb())
    wall = time.perf_counter() - t0
    rss.append(rss_mb())
    assert s.kf is not None
    P = s.kf.P_internal
    try:
        np.linalg.cholesky(0.5 * (P + P.T))
        spd = True
    except np.linalg.LinAlgError:
        spd = False
    gt = rec.ground_truth
    err = float("nan")
    if gt is not None:
        errs = []
        for r in s.history.records:
            d = np.linalg.norm(r.estimate[:, None] - gt.positions[r.frame][None], axis=2)
            errs.append(np.nanmin(d, axis=1))
        err = float(np.nanmean(np.concatenate(errs)))
    out = {
        "frames": int(s.frame + 1),
        "history_frames": args.history,
        "rss_mb_start": round(rss[0], 1),
        "rss_mb_end": round(rss[-1], 1),
        "rss_mb_samples": [round(x, 1) for x in rss],
        "covariance_symmetric_error": float(np.abs(P - P.T).max()),
        "covariance_positive_definite": spd,
        "covariance_min_eigenvalue": float(np.linalg.eigvalsh(0.5 * (P + P.T)).min()),
        "estimate_error_last_history_mean_mm": err,
        "time_per_frame_ms": {"median": float(np.median(times)),
                              "p99": float(np.percentile(times, 99))},
        "wall_s": round(wall, 1),
        "landmarks": int(s.landmarks.ids.size),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
