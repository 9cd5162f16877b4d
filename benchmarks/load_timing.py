"""Time per frame without a pressure signal against the pressure-driven tracker, in one run.

Both sessions track the same recording, their frames interleaved (frame k of one, then of
the other, the order alternating), so that both see the same machine: on a machine whose
speed drifts (other work, frequency), two runs one after the other differ by more than the
latent load's cost. Both start tracking at the later of their initialization windows' ends.
Prints one JSON object: per load the median time of each stage and of the whole loop (from
decoded images), and the ratio latent / pressure of the medians (the goal: at most 1.3).

    python benchmarks/load_timing.py                       # the bundled sample
    python benchmarks/load_timing.py --recording DIR --repeat 3
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.blas import single_threaded_blas  # noqa: E402
from core.data import load_recording  # noqa: E402
from core.tracking import TrackingConfig, TrackingSession  # noqa: E402

LOADS = ("pressure", "latent")


def interleaved(recording: Path) -> dict:
    """One interleaved run: per load, per stage, the per-frame times (ms)."""
    rec = load_recording(recording)
    try:
        sessions = {}
        for load in LOADS:
            s = TrackingSession(rec, TrackingConfig(load=load))
            s.start_initialization()
            sessions[load] = s
        start = max(s.frame for s in sessions.values()) + 1
        for s in sessions.values():
            while s.frame + 1 < start:
                s.step()
        times: dict[str, dict[str, list[float]]] = {k: {} for k in LOADS}
        k = start
        while k < rec.frame_count:
            for load in (LOADS if k % 2 else LOADS[::-1]):
                r = sessions[load].step()
                for stage, ms in r.timings_ms.items():
                    times[load].setdefault(stage, []).append(ms)
            k += 1
        return {"frames": rec.frame_count - start, "times": times}
    finally:
        rec.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recording", type=Path, default=ROOT / "sample_data" / "standard")
    ap.add_argument("--repeat", type=int, default=1, help="interleaved runs (medians over all)")
    args = ap.parse_args(argv)
    single_threaded_blas()  # as the command line runs the tracker
    runs = [interleaved(args.recording) for _ in range(max(1, args.repeat))]
    out: dict = {"benchmark": "load_timing", "recording": str(args.recording),
                 "frames_per_run": runs[0]["frames"], "runs": len(runs)}
    medians = {}
    for load in LOADS:
        stages = runs[0]["times"][load].keys()
        medians[load] = {st: float(np.median(np.concatenate(
            [r["times"][load][st] for r in runs]))) for st in stages}
    out["median_ms"] = {load: {st: round(v, 3) for st, v in m.items()}
                        for load, m in medians.items()}
    out["ratio_total"] = round(medians["latent"]["total"] / medians["pressure"]["total"], 3)
    out["per_run_ratio"] = [round(float(np.median(r["times"]["latent"]["total"])
                                        / np.median(r["times"]["pressure"]["total"])), 3)
                            for r in runs]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
