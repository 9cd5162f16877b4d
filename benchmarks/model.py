"""Benchmark of the physical model: accuracy against exact elasticity, identification time.

Prints one JSON object:

- ``convergence``: relative RMS error of the static outer-surface displacement against node
  count, for Lame's pressurized thick-walled sphere (a = 40, b = 50 mm, 25 degree cap,
  exact displacement on the sides; and the model's Robin sides with the exact Robin data),
  and for a pressure-loaded slab in bending (exact plane-strain polynomial solution, Robin
  sides), for the weak form (default) and the paper's collocation;
- ``identification``: time and recovered parameters for two heartbeats (60 frames, 30 fps)
  of 26 landmarks, noise 0.05 mm, for the paper layout and the default refined layout.

Run: ``.venv/bin/python benchmarks/model.py`` (about 3-6 minutes on a loaded 2-core machine;
timings are noisy there).
"""

from __future__ import annotations

import json
import time

import numpy as np

from core.blas import single_threaded_blas
from core.errors import ModelError
from core.model.geometry import LayoutConfig
from core.model.identification import identify_parameters
from core.model.params import MaterialParams
from core.model.state_space import HeartModel
from core.model.validation import LameCase, cap_landmarks, lame_cap_error, slab_error

LAYOUTS: list[tuple[str, LayoutConfig | None]] = [
    ("paper", None),
    ("refined", LayoutConfig(n_layers=3, target_columns=15)),
    ("refined", LayoutConfig(n_layers=3, target_columns=30)),
    ("refined", LayoutConfig(n_layers=4, target_columns=30)),
    ("refined", LayoutConfig(n_layers=5, target_columns=30)),
    ("refined", LayoutConfig(n_layers=5, target_columns=60)),
]


def _row(layout: str, cfg: LayoutConfig | None, method: str) -> dict[str, object]:
    row: dict[str, object] = {
        "layout": layout,
        "n_layers": 2 if cfg is None else cfg.n_layers,
        "target_columns": None if cfg is None else cfg.target_columns,
        "method": method,
    }
    t0 = time.perf_counter()
    for name, fn, side in (
        ("lame_displacement_sides", lame_cap_error, "displacement"),
        ("lame_robin_sides", lame_cap_error, "robin"),
        ("slab_robin_sides", slab_error, "robin"),
    ):
        if name.startswith("slab") and layout == "paper":
            # Two flat node layers: the quadratic MLS basis is singular through the wall.
            row[name] = "singular (two flat layers)"
            continue
        try:
            res = fn(layout=layout, layout_config=cfg, side=side, method=method)  # type: ignore[operator]
        except ModelError as exc:
            row[name] = f"ModelError: {exc}"[:80]
            continue
        row[name] = round(res["relative_error"], 5)
        row["n_nodes"], row["n_states"] = res["n_nodes"], res["n_states"]
    row["seconds"] = round(time.perf_counter() - t0, 2)
    return row


def _identification(layout: str) -> dict[str, object]:
    points = cap_landmarks(LameCase(), 26)
    true = MaterialParams(E_kpa=12.0, nu=0.4, eta2=0.05, beta=0.3)
    t0 = time.perf_counter()
    model = HeartModel.build(points, normal_hint=np.array([0.0, 0.0, 1.0]), layout=layout,
                             params=true)
    build_s = time.perf_counter() - t0
    t = np.arange(60) / 30.0
    pressure = 1.0 + 0.8 * np.sin(2 * np.pi * 1.2 * t) + 0.3 * np.sin(2 * np.pi * 2.4 * t + 0.5)
    states = model.simulate(pressure)
    u = (states[:, model.n_states // 2 :] @ model.shape_matrix(points).T).reshape(60, -1, 3)
    rng = np.random.default_rng(0)
    measured = points - 0.3 + u + rng.normal(0.0, 0.05, u.shape)
    prior = model.with_params(MaterialParams())
    res = identify_parameters(prior, measured, pressure, reference_positions_mm=points,
                              sigma_mm=0.05)
    return {
        "layout": layout,
        "n_states": model.n_states,
        "build_seconds": round(build_s, 2),
        "identification_seconds": round(res.time_s, 2),
        "motion_rms_mm": round(float(np.sqrt(np.mean((u - u.mean(axis=0)) ** 2))), 3),
        "true": {"E_kpa": 12.0, "nu": 0.4, "eta2": 0.05, "k_kpa_per_mm": 0.3},
        "identified": {
            "E_kpa": round(res.params.E_kpa, 3),
            "nu": round(float(res.params.nu), 4),
            "eta2": round(res.params.eta2, 4),
            "k_kpa_per_mm": round(res.params.foundation_stiffness_kpa_per_mm, 4),
        },
        "fixed": sorted(res.fixed),
        "rms_residual_mm": round(res.rms_residual_mm, 4),
        "evaluations": res.iterations,
    }


def main() -> None:
    single_threaded_blas()
    out: dict[str, object] = {"convergence": [], "identification": []}
    for layout, cfg in LAYOUTS:
        out["convergence"].append(_row(layout, cfg, "galerkin"))  # type: ignore[union-attr]
    for layout, cfg in LAYOUTS[:4]:
        out["convergence"].append(_row(layout, cfg, "collocation"))  # type: ignore[union-attr]
    for layout in ("paper", "refined"):
        out["identification"].append(_identification(layout))  # type: ignore[union-attr]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
