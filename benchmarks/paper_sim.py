"""The paper's Table 1 (Section 7.1) over several seeds and readings, with run times; prints JSON.

Readings: ``default`` (PaperSimConfig(): 30 Hz, beta read in MPa/mm), ``100hz`` (time step
0.01 s) and ``beta_kpa_per_mm`` (the paper's beta = 0.9 read in kPa/mm: the cap floats on a
soft foundation). For each: the mean absolute z-error of every method (mean and spread over
the seeds), the ARX-to-physics ratio, the paper's numbers beside them, and the wall-clock
time of one run (BLAS on one thread; the machine may be shared, so times are noisy).

    .venv/bin/python benchmarks/paper_sim.py [--seeds 5] [--readings default 100hz ...]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from core.blas import single_threaded_blas
from core.experiments.paper_sim import PAPER_TABLE_1, PaperSimConfig, run_paper_simulation

READINGS: dict[str, PaperSimConfig] = {
    "default": PaperSimConfig(),
    "100hz": PaperSimConfig(dt_s=0.01),
    "beta_kpa_per_mm": PaperSimConfig(beta_kpa_per_mm=0.9),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0 .. N-1 per reading")
    parser.add_argument("--readings", nargs="+", default=list(READINGS), choices=list(READINGS))
    args = parser.parse_args()
    single_threaded_blas()
    out: dict[str, object] = {
        "machine": platform.processor() or platform.machine(),
        "paper": {k: {"mean_mm": m, "std_mm": s} for k, (m, s) in PAPER_TABLE_1.items()},
        "readings": {},
    }
    for name in args.readings:
        config = READINGS[name]
        rows, ratios, times = [], [], []
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            result = run_paper_simulation(config, seed=seed)
            times.append(time.perf_counter() - t0)
            rows.append({k: e.mean_abs_z_mm for k, e in result.errors.items()})
            ratios.append(result.ratio_arx_to_physics)
        methods = {
            key: {
                "mean_abs_z_mm": float(np.mean([r[key] for r in rows])),
                "spread_over_seeds_mm": float(np.std([r[key] for r in rows])),
                "min_mm": float(np.min([r[key] for r in rows])),
                "max_mm": float(np.max([r[key] for r in rows])),
            }
            for key in rows[0]
        }
        out["readings"][name] = {  # type: ignore[index]
            "dt_s": config.dt_s,
            "beta_kpa_per_mm": config.beta_kpa_per_mm,
            "pressure_amplitude_kpa": result.pressure_amplitude_kpa,
            "n_steps": config.n_steps,
            "seeds": args.seeds,
            "methods": methods,
            "ratio_arx_to_physics": {"mean": float(np.mean(ratios)),
                                     "min": float(np.min(ratios)),
                                     "max": float(np.max(ratios))},
            "one_step_pole": result.one_step_pole,
            "ratio_bound_1_over_sqrt_1_minus_a2": float(1 / np.sqrt(1 - result.one_step_pole**2)),
            "run_time_s": {"median": float(np.median(times)), "max": float(np.max(times))},
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
