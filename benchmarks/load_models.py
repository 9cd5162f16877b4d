"""How far a load model can take tracking without pressure: prints one JSON object.

The latent load (``TrackingConfig(load="latent")``) bridges an occlusion of ``standard``
with about five times the pressure-driven tracker's error. This benchmark splits that gap:
it feeds the pressure-driven tracker, in place of the measured pressure, loads that a
tracker without a pressure catheter could build, each fitted on the initialization window
only, and reports the bridging error each gives. So a model of the load is judged before
it is built into the latent tracker. On one synthetic scenario (default ``standard``,
seed 0; its true pressure and beat onsets are known):

- ``measured``: the recording's pressure (the reference: the pressure-driven tracker, on
  its own first beats; every other pressure-fed tracker is identified on the same frames);
- ``true``: the true pressure, without the sensor's noise;
- ``phase_harmonics``: six harmonics of the beat phase ``(t - t_last) / RR_last`` at the
  true onsets, fitted to the true pressure on the window: the shape a phase-driven latent
  load can have (it stretches every beat with its RR interval);
- ``kernel_true``: the beat template (:mod:`core.tracking.beat_kernel`) at the true onsets,
  fitted to the true pressure on the window;
- ``kernel_ecg``: the same at the ECG's R-peaks (:func:`core.tracking.ecg.r_peaks`, placed
  between samples by :func:`~core.tracking.ecg.subsample_peak_times`);
  ``kernel_ecg_on_sample``: at the R-peaks' samples;
- ``kernel_ecg_motion``: at the R-peaks, fitted to the motion's pseudo-load (the latent
  identification's, :func:`core.tracking.latent_identify.identify_latent_load` on the true
  marker positions over the window): what a tracker without any pressure can fit;
- ``kernel_ecg_motion_causal``: the same, each R-peak known from the frame that holds it on;
  ``kernel_ecg_motion_causal1``: known one frame later (the next beat expected one RR
  interval after the last known one until then); ``kernel_ecg_motion_delayed``: known
  ``ECG_DELAY_S`` (0.1 s) later, as the latent tracker takes its R-peaks (the detector
  looks ahead);
- ``latent``: the latent tracker itself (no pressure at all), for comparison.

Each row: the bridging error (mean 3D error over the withheld frames), its ratio to
``measured``, and for loads fitted to the true pressure the load's RMS error after the
window (kPa). A load fitted to the pseudo-load is in its own units: it is mapped to the
scenario's nominal pulse (diastolic to systolic pressure, 2nd to 98th percentile over the
window), the stiffness absorbs the scale.

Usage::

    python benchmarks/load_models.py [--scenario standard] [--seed 0] [--window 0:77]
                                     [--occlude 100:180] [--models a,b,...] [--frames N]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.blas import single_threaded_blas  # noqa: E402

single_threaded_blas()

from core.data import load_recording  # noqa: E402
from core.data.signals import Signals  # noqa: E402
from core.data.synth import write_scenario  # noqa: E402
from core.data.synth.scenarios import SCENARIOS  # noqa: E402
from core.data.synth.world import build_world  # noqa: E402
from core.errors import HeartTrackerError  # noqa: E402
from core.experiments.tracking_run import run_recording  # noqa: E402
from core.tracking.beat_kernel import beat_kernel_features, fit_beat_kernel  # noqa: E402
from core.tracking.config import TrackingConfig  # noqa: E402
from core.tracking.ecg import r_peaks, subsample_peak_times  # noqa: E402
from core.tracking.latent_identify import identify_latent_load  # noqa: E402
from core.tracking.latent_session import ECG_DELAY_S  # noqa: E402
from core.tracking.occlusion import FrameRange  # noqa: E402

MODELS = ("measured", "true", "phase_harmonics", "kernel_true", "kernel_ecg",
          "kernel_ecg_on_sample", "kernel_ecg_motion", "kernel_ecg_motion_causal",
          "kernel_ecg_motion_causal1", "kernel_ecg_motion_delayed", "latent")
PHASE_HARMONICS = 6


def phase_harmonic_features(time_s: np.ndarray, onsets_s: np.ndarray,
                            harmonics: int = PHASE_HARMONICS) -> np.ndarray:
    """(T, 2H + 1): a constant and H harmonics of ``(t - t_last) / RR_last`` (the last whole
    RR interval before each time; NaN rows before the second onset)."""
    i = np.searchsorted(onsets_s, time_s, side="right") - 1
    ok = i >= 1
    x = np.full(time_s.shape, np.nan)
    x[ok] = (time_s[ok] - onsets_s[i[ok]]) / (onsets_s[i[ok]] - onsets_s[i[ok] - 1])
    cols = [np.ones_like(time_s)]
    for h in range(1, harmonics + 1):
        cols += [np.cos(2 * np.pi * h * x), np.sin(2 * np.pi * h * x)]
    return np.column_stack(cols)


class Scenario:
    """The synthetic recording and its truth: signals, onsets, marker positions."""

    def __init__(self, folder: Path, name: str, seed: int, frame_count: int | None = None
                 ) -> None:
        self.path = write_scenario(folder / name, name, seed=seed, frame_count=frame_count)
        rec = load_recording(self.path)
        try:
            self.signals: Signals = rec.signals
            self.frame_count = rec.frame_count
            self.fps = float(rec.fps)
        finally:
            rec.close()
        world = build_world(SCENARIOS[name], seed, self.frame_count)
        self.cfg = SCENARIOS[name]
        self.time_s = np.asarray(self.signals.time_s, np.float64)
        self.true_kpa = np.asarray(world.ground_truth.extras["pressure_true_kpa"], np.float64)
        self.onsets_s = np.asarray(world.pressure.beat_onset_s, np.float64)
        self.positions_mm = np.asarray(world.ground_truth.positions, np.float64)
        if self.signals.ecg_mv is None:
            raise HeartTrackerError(f"scenario {name}: the recording has no ECG")
        peaks = r_peaks(self.time_s, self.signals.ecg_mv)
        self.peak_sample_s = self.time_s[peaks]
        self.peak_s = subsample_peak_times(self.time_s, self.signals.ecg_mv, peaks)


def build_loads(sc: Scenario, window: FrameRange, models: list[str]
                ) -> dict[str, tuple[np.ndarray, bool]]:
    """Each model's load over every frame (kPa) and whether it is in the true pressure's
    units (fitted to it)."""
    t = sc.time_s
    frames = np.arange(t.size)
    in_window = (frames >= window.start) & (frames < window.stop)
    out: dict[str, tuple[np.ndarray, bool]] = {}

    def fitted(F: np.ndarray, target: np.ndarray, first_onset_s: float) -> np.ndarray:
        # frames before the window's first onset hold earlier beats' unknown curves
        rows = in_window & (t >= first_onset_s) & np.all(np.isfinite(F), axis=1)
        coef = fit_beat_kernel(F, target, rows)
        return np.asarray(F @ coef)

    def first_in(onsets: np.ndarray) -> float:
        inside = onsets[onsets >= t[window.start]]
        return float(inside[0]) if inside.size else float(t[window.start])

    pseudo = None
    if any("motion" in m for m in models):
        ident = identify_latent_load(sc.positions_mm[window.start:window.stop],
                                     1.0 / sc.fps)
        pseudo = np.full(t.size, np.nan)
        pseudo[in_window] = ident.pseudo_load_kpa

    def to_pulse(p: np.ndarray) -> np.ndarray:
        lo, hi = np.percentile(p[in_window], [2.0, 98.0])
        return sc.cfg.pressure.diastolic_kpa + (p - lo) * (
            (sc.cfg.pressure.systolic_kpa - sc.cfg.pressure.diastolic_kpa) / (hi - lo))

    for m in models:
        if m == "measured":
            out[m] = (np.asarray(sc.signals.pressure_kpa, np.float64), True)
        elif m == "true":
            out[m] = (sc.true_kpa.copy(), True)
        elif m == "phase_harmonics":
            F = phase_harmonic_features(t, sc.onsets_s)
            p = fitted(F, sc.true_kpa, first_in(sc.onsets_s))
            # before the second onset there is no phase: the fitted mean
            out[m] = (np.where(np.isfinite(p), p, np.nanmean(p)), True)
        elif m == "kernel_true":
            F = beat_kernel_features(t, sc.onsets_s)
            out[m] = (fitted(F, sc.true_kpa, first_in(sc.onsets_s)), True)
        elif m in ("kernel_ecg", "kernel_ecg_on_sample"):
            peaks = sc.peak_s if m == "kernel_ecg" else sc.peak_sample_s
            F = beat_kernel_features(t, peaks)
            out[m] = (fitted(F, sc.true_kpa, first_in(peaks)), True)
        elif m.startswith("kernel_ecg_motion"):
            assert pseudo is not None
            known = None
            if m == "kernel_ecg_motion_causal":
                known = sc.peak_sample_s
            elif m == "kernel_ecg_motion_causal1":
                known = sc.peak_sample_s + 1.0 / sc.fps
            elif m == "kernel_ecg_motion_delayed":
                known = sc.peak_sample_s + ECG_DELAY_S
            F = beat_kernel_features(t, sc.peak_s, known_s=known)
            out[m] = (to_pulse(fitted(F, pseudo, first_in(sc.peak_s))), False)
        elif m != "latent":
            raise HeartTrackerError(f"unknown load model {m!r}; the models: "
                                    f"{', '.join(MODELS)}")
    return out


def track_with(sc: Scenario, load_kpa: np.ndarray | None, window: FrameRange,
               occlusion: FrameRange, init: tuple[int, int] | None = None) -> dict[str, Any]:
    """The pressure-driven tracker with ``load_kpa`` as its pressure (None: the latent
    tracker without any pressure), identified on frames ``init`` (None: its own first
    beats), which must lie inside ``window``, where the loads were fitted."""
    rec = load_recording(sc.path)
    try:
        if load_kpa is None:
            config = TrackingConfig(load="latent")
        else:
            rec.signals = dataclasses.replace(rec.signals, pressure_kpa=np.round(load_kpa, 6))
            config = TrackingConfig(load="pressure", init_frames=init)
        res = run_recording(rec, config, occlusions=[occlusion])
    finally:
        rec.close()
    assert res.metrics is not None
    lo, hi = res.metrics["initialization"]["window_frames"]
    if load_kpa is not None and hi > window.stop:
        raise HeartTrackerError(f"the tracker identified on frames {lo}:{hi}, past the "
                                f"loads' window {window}: give a longer --window")
    return {"bridging_mean_mm": res.metrics["occlusion_bridging_error_mm"]["mean"],
            "bridging_p95_mm": res.metrics["occlusion_bridging_error_mm"]["p95"],
            "tracker_window": [lo, hi]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="standard", choices=sorted(SCENARIOS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window", default="0:77", metavar="A:B",
                    help="the frames every load is fitted on (default 0:77, the latent "
                         "tracker's window on standard); each tracker identifies itself on "
                         "its own first beats inside it")
    ap.add_argument("--occlude", default="100:180", metavar="A:B")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--frames", type=int, default=None,
                    help="a shorter recording (frames), for a quick run")
    args = ap.parse_args(argv)
    try:
        window = FrameRange.parse(args.window)
        occlusion = FrameRange.parse(args.occlude)
    except HeartTrackerError as e:
        ap.error(str(e))
    if window.stop > occlusion.start:
        ap.error(f"--window {args.window} overlaps the occlusion {args.occlude}")
    # the measured pressure's tracker first: its window (its own first beats) is every
    # pressure-fed tracker's, and its error the ratios' reference
    models = ["measured"] + [m for m in args.models.split(",") if m and m != "measured"]
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        ap.error(f"unknown model(s) {', '.join(unknown)}; the models: {', '.join(MODELS)}")
    out: dict[str, Any] = {"benchmark": "load_models", "scenario": args.scenario,
                           "seed": args.seed, "window": args.window,
                           "occlusion": args.occlude, "models": {}}
    with tempfile.TemporaryDirectory() as tmp:
        try:
            sc = Scenario(Path(tmp), args.scenario, args.seed, args.frames)
        except (HeartTrackerError, ValueError) as e:
            ap.error(str(e))
        if occlusion.stop > sc.frame_count:
            ap.error(f"--occlude {args.occlude} runs past the recording's "
                     f"{sc.frame_count} frames")
        after = np.arange(sc.frame_count) >= window.stop
        loads = build_loads(sc, window, models)
        init = None
        try:
            for m in models:
                load, in_kpa = loads.get(m, (None, False))
                row = track_with(sc, load, window, occlusion, init)
                if m == "measured":
                    init = tuple(row["tracker_window"])
                if load is not None and in_kpa:
                    err = (load - sc.true_kpa)[after]
                    row["load_rms_kpa"] = float(np.sqrt(np.mean(err ** 2)))
                out["models"][m] = row
                print(f"{m}: bridging {row['bridging_mean_mm']:.3f} mm", file=sys.stderr,
                      flush=True)
        except HeartTrackerError as e:
            ap.error(str(e))
        ref = out["models"]["measured"]["bridging_mean_mm"]
        for row in out["models"].values():
            row["ratio_to_measured"] = round(row["bridging_mean_mm"] / ref, 3)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
