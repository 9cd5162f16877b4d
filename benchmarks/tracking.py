"""The paper's experiment (Section 7.2) on the synthetic laboratory: prints one JSON object.

For the bundled sample and each synthetic scenario: initialization (identified parameters,
noise, time), then physics-based tracking with an 80-frame total occlusion, and

- the occlusion-bridging error (mean 3D error of the prediction over the withheld frames);
- the one-step prediction of the physics-based filter against ARX(9) and holding the last
  measurement (frames with a clean measured history, and the occluded frames);
- consistency (truth inside the 3-sigma ellipsoid), marker recall, false landmarks;
- the time per frame by stage (median, p99) and the initialization time;
- with ``--ablation``: the same run with the paper's model alone (no carrier motion, the
  pressure at a step's end as its load), and with only the pressure at a step's end;
- with ``--load latent``: tracked without the pressure (the latent load estimated from the
  motion, ``TrackingConfig(load="latent")``; the ECG gives its phase); ``--load both``: the
  pressure-driven run, and beside it (``"latent"``) the run without pressure, in the same
  process. The ARX(9) baseline keeps the recording's pressure.
- with ``--init-frames A:B``: both loads identified on frames A..B-1 (default: each its own
  first beats). A respiration is found only in a window of two breaths or more (``breathing``:
  ``--init-frames 0:250 --occlude 260:340``).

Usage::

    python benchmarks/tracking.py [--scenarios standard,hard,...] [--occlude 100:180]
                                  [--ablation] [--load pressure|latent|both]
                                  [--init-frames A:B] [--seed N] [--out results.json]

Scenarios other than the bundled sample are generated (seed 0, or ``--seed``) into a
temporary folder.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.blas import single_threaded_blas  # noqa: E402

single_threaded_blas()

from core.data import load_recording  # noqa: E402
from core.data.synth import write_scenario  # noqa: E402
from core.errors import HeartTrackerError  # noqa: E402
from core.experiments.tracking_run import run_recording  # noqa: E402
from core.tracking.config import TrackingConfig  # noqa: E402
from core.tracking.occlusion import FrameRange  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "standard"
SCENARIOS = ("sample", "standard", "breathing", "hard", "stereo", "fast")


def summarize(metrics: dict[str, Any], init_s: float) -> dict[str, Any]:
    cmp = metrics["one_step_prediction_comparison"]
    ident = metrics["initialization"]
    return {
        "identified_params": ident["params"],
        "identified": ident["identification"].get("identified"),
        "noise": {k: ident[k] for k in ("pixel_sigma_px", "measurement_cov_mm2",
                                        "process_noise_kpa2", "state_noise_mm2",
                                        "affine_noise_mm2")},
        "initialization_s": round(init_s, 3),
        "init_window": ident["window_frames"],
        "landmarks": metrics["landmarks"],
        "true_markers": metrics["true_markers"],
        "marker_recall": metrics["marker_recall"],
        "false_landmarks": metrics["false_landmarks"],
        "occluded_frames": metrics["occluded_frames"],
        "occlusion_bridging_mean_mm": metrics["occlusion_bridging_error_mm"]["mean"],
        "occlusion_bridging_p95_mm": metrics["occlusion_bridging_error_mm"]["p95"],
        "estimate_error_unoccluded_mean_mm": metrics["estimate_error_unoccluded_mm"]["mean"],
        "reconstruction_rms_mm": metrics["reconstruction_error_mm"]["rms"],
        "consistency_3sigma": metrics["consistency_3sigma"],
        "carrier_noise": metrics.get("carrier_noise"),
        "one_step_visible_mean_mm": {k: v["visible_mean_mm"] for k, v in cmp.items()},
        "one_step_visible_rms_mm": {k: v["visible_rms_mm"] for k, v in cmp.items()},
        "one_step_occluded_mean_mm": {k: v["occluded_mean_mm"] for k, v in cmp.items()},
        "time_per_frame_ms": {k: {"median": round(v["median"], 3), "p99": round(v["p99"], 3)}
                              for k, v in metrics["time_per_frame_ms"].items()},
    }


def run_one(path: Path, occlusion: FrameRange, config: TrackingConfig) -> dict[str, Any]:
    rec = load_recording(path)
    try:
        res = run_recording(rec, config, occlusions=[occlusion])
    finally:
        rec.close()
    assert res.metrics is not None
    return summarize(res.metrics, res.init_seconds)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--occlude", default="100:180", help="total occlusion A:B (80 frames)")
    ap.add_argument("--ablation", action="store_true",
                    help="also run the paper's model alone (carrier_motion=False, "
                         "pressure_hold='end') and the pressure held at a step's end")
    ap.add_argument("--load", choices=("pressure", "latent", "both"), default="pressure",
                    help="the load driving the model: the measured pressure, the latent load "
                         "(no pressure), or both runs side by side")
    ap.add_argument("--init-frames", default=None, metavar="A:B",
                    help="the initialization window of both loads, frames A..B-1 (default: "
                         "each load's own first beats)")
    ap.add_argument("--seed", type=int, default=0, help="the synthetic scenarios' seed")
    ap.add_argument("--out", help="also write the JSON to this file")
    args = ap.parse_args(argv)
    try:
        occl = FrameRange.parse(args.occlude)
        w = None if args.init_frames is None else FrameRange.parse(args.init_frames)
    except HeartTrackerError as e:
        ap.error(str(e))
    window = None
    if w is not None:
        if w.stop > occl.start:
            ap.error(f"--init-frames {args.init_frames} overlaps the occlusion {args.occlude}")
        window = (w.start, w.stop)
    out: dict[str, Any] = {"occlusion": str(occl), "init_frames": args.init_frames,
                           "seed": args.seed, "scenarios": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenarios.split(","):
            t0 = time.perf_counter()
            if name == "sample":
                path = SAMPLE
            else:
                path = write_scenario(Path(tmp) / name, name, seed=args.seed)
            synth_s = time.perf_counter() - t0
            if args.load == "latent":
                row = run_one(path, occl, TrackingConfig(load="latent", init_frames=window))
            else:
                row = run_one(path, occl, TrackingConfig(load="pressure", init_frames=window))
                if args.load == "both":
                    row["latent"] = run_one(path, occl, TrackingConfig(load="latent",
                                                                       init_frames=window))
            row["synth_s"] = round(synth_s, 2)
            if args.ablation:
                row["paper_model_only"] = run_one(
                    path, occl, TrackingConfig(carrier_motion=False, pressure_hold="end",
                                               init_frames=window))
                row["pressure_at_step_end"] = run_one(
                    path, occl, TrackingConfig(pressure_hold="end", init_frames=window))
            out["scenarios"][name] = row
            print(f"{name}: bridging {row['occlusion_bridging_mean_mm']:.3f} mm, "
                  f"{row['time_per_frame_ms']['total']['median']:.2f} ms/frame",
                  file=sys.stderr)
            if "latent" in row:
                lat = row["latent"]
                print(f"{name} (latent load): bridging "
                      f"{lat['occlusion_bridging_mean_mm']:.3f} mm, "
                      f"{lat['time_per_frame_ms']['total']['median']:.2f} ms/frame",
                      file=sys.stderr)
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
