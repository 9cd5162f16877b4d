"""Kalman step time against filterpy's KalmanFilter, on the same matrices in the same run.

Prints JSON. One "step" is a time update driven by the scalar input plus a measurement update
with every landmark (3 rows each). Systems: the quasi-static surface-patch system of
``core.estimation.systems`` (360 states, spectral radius ~0.27, one input), with 26, 100 and
200 landmarks. Timed: filterpy (``predict(u)`` with B, ``update(z)`` with H, R), this
package's full recursion (gain caching off), its steady-state cached-gain path (after the
covariance converged) and the filter on the POD-reduced model. BLAS runs on one thread.

    .venv/bin/python benchmarks/estimation.py [--landmarks 26 100 200] [--steps 30]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from filterpy.kalman import KalmanFilter as FilterpyKF  # noqa: E402

from core.estimation import (  # noqa: E402
    FilterConfig,
    KalmanFilter,
    quasi_static_system,
    reduce_system,
    simulate,
)

CW_KPA2 = 1.0
CV_MM2 = 0.0081
P0 = 0.1


def time_steps(step, count: int) -> tuple[float, float]:
    """Median and mean seconds per call of ``step(k)`` over ``count`` calls."""
    times = np.empty(count)
    for k in range(count):
        t0 = time.perf_counter()
        step(k)
        times[k] = time.perf_counter() - t0
    return float(np.median(times)), float(np.mean(times))


def bench(n_landmarks: int, steps: int, fast_steps: int) -> dict:
    system = quasi_static_system(n_nodes=60, n_landmarks=n_landmarks, seed=0)
    n, m = system.n, 3 * n_landmarks
    total = 200 + max(steps, fast_steps)
    u = 10.0 * np.sin(2 * np.pi * 0.2 * 0.04 * np.arange(total)) + 50.0
    _, Y = simulate(system, u, CW_KPA2, CV_MM2, np.zeros(n), seed=1)
    ids = np.arange(n_landmarks)
    rows = system.rows_by_id()
    Q = system.B @ system.B.T * CW_KPA2

    # filterpy
    ref = FilterpyKF(dim_x=n, dim_z=m, dim_u=1)
    ref.F, ref.B, ref.H = system.A.copy(), system.B.copy(), system.H.copy()
    ref.Q, ref.R = Q.copy(), CV_MM2 * np.eye(m)
    ref.x, ref.P = np.zeros((n, 1)), P0 * np.eye(n)

    def ref_step(k: int) -> None:
        ref.predict(u=np.array([[u[k]]]))
        ref.update(Y[k + 1].reshape(-1))

    def make(**kwargs) -> KalmanFilter:
        kf = KalmanFilter(
            system.A,
            system.B,
            CW_KPA2,
            CV_MM2,
            np.zeros(n),
            P0 * np.eye(n),
            landmark_rows=rows,
            **kwargs,
        )
        kf.update(Y[0], ids)
        return kf

    full = make(config=FilterConfig(cache_gains=False))
    ref.update(Y[0].reshape(-1))

    def full_step(k: int) -> None:
        full.predict(u[k])
        full.update(Y[k + 1], ids)

    ref_med, ref_mean = time_steps(ref_step, steps)
    full_med, full_mean = time_steps(full_step, steps)
    agreement = float(np.max(np.abs(full.x - ref.x[:, 0])))

    cached = make()
    for k in range(100):  # converge; the cached path starts within 20-30 frames
        cached.predict(u[k])
        cached.update(Y[k + 1], ids)
    assert cached.used_cached_gain

    def cached_step(k: int) -> None:
        cached.predict(u[100 + k])
        cached.update(Y[101 + k], ids)

    t0 = time.perf_counter()
    reduction = reduce_system(system.A, system.B, tolerance=1e-8)
    reduce_s = time.perf_counter() - t0
    reduced = make(reduction=reduction)
    reduced_full = make(reduction=reduction, config=FilterConfig(cache_gains=False))
    for k in range(100):
        reduced.predict(u[k])
        reduced.update(Y[k + 1], ids)
        reduced_full.predict(u[k])
        reduced_full.update(Y[k + 1], ids)
    # the reduced filter tracks the full one (after the initial transient)
    check = make()
    for k in range(100):
        check.predict(u[k])
        check.update(Y[k + 1], ids)
    reduced_gap_mm = float(np.max(np.abs(check.landmark_means() - reduced.landmark_means())))

    def reduced_step(k: int) -> None:
        reduced.predict(u[100 + k])
        reduced.update(Y[101 + k], ids)

    def reduced_full_step(k: int) -> None:
        reduced_full.predict(u[100 + k])
        reduced_full.update(Y[101 + k], ids)

    cached_med, cached_mean = time_steps(cached_step, fast_steps)
    red_med, red_mean = time_steps(reduced_step, fast_steps)
    redf_med, redf_mean = time_steps(reduced_full_step, fast_steps)
    return {
        "landmarks": n_landmarks,
        "states": n,
        "measurements": m,
        "filterpy_ms": {"median": ref_med * 1e3, "mean": ref_mean * 1e3},
        "full_recursion_ms": {"median": full_med * 1e3, "mean": full_mean * 1e3},
        "cached_gain_us": {"median": cached_med * 1e6, "mean": cached_mean * 1e6},
        "reduced_cached_us": {"median": red_med * 1e6, "mean": red_mean * 1e6},
        "reduced_full_recursion_us": {"median": redf_med * 1e6, "mean": redf_mean * 1e6},
        "reduced_states": reduction.k,
        "reduced_relative_error": reduction.relative_error,
        "reduction_time_s": reduce_s,
        "max_state_difference_full_vs_filterpy": agreement,
        "max_landmark_difference_reduced_vs_full_mm": reduced_gap_mm,
        "speedup_vs_filterpy (median)": {
            "full_recursion": ref_med / full_med,
            "cached_gain": ref_med / cached_med,
            "reduced_cached": ref_med / red_med,
            "reduced_full_recursion": ref_med / redf_med,
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--landmarks", type=int, nargs="+", default=[26, 100, 200])
    parser.add_argument("--steps", type=int, default=30, help="timed steps (slow paths)")
    parser.add_argument("--fast-steps", type=int, default=2000, help="timed steps (fast paths)")
    args = parser.parse_args()
    results = [bench(L, args.steps, args.fast_steps) for L in args.landmarks]
    print(
        json.dumps(
            {
                "benchmark": "kalman_step",
                "machine": platform.processor() or platform.machine(),
                "blas_threads": 1,
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
