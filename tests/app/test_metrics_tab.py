"""The Metrics tab shows the figures of ``metrics.json``: the same run, the same numbers.

A session is stepped the way the app steps it (its frame annotator, as playback asks for
frames), with a total occlusion; the tab's figures, halfway and at the end, are compared
with the evaluation that ``heart-tracker track`` writes to ``metrics.json`` for a run over
the same recording with the same occlusion.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from app.viewer.tracking_view import SessionAnnotator, metrics_markdown, tracking_metrics
from core.data import load_recording
from core.data.evaluation import evaluate_so_far
from core.experiments.tracking_run import run_recording
from core.tracking import FrameRange, TrackingConfig, TrackingSession

FAST = TrackingConfig(init_frames=(0, 20), identify_parameters=False, state_noise_mm2=0.01,
                      carrier_motion=False)
OCCLUSION = FrameRange(40, 52)

# tab key -> (metrics.json key, statistic)
FIGURES = {
    "estimate_mean_mm": ("estimate_error_mm", "mean"),
    "estimate_rms_mm": ("estimate_error_mm", "rms"),
    "prediction_mean_mm": ("one_step_prediction_error_mm", "mean"),
    "prediction_rms_mm": ("one_step_prediction_error_mm", "rms"),
    "bridging_mean_mm": ("occlusion_bridging_error_mm", "mean"),
    "bridging_rms_mm": ("occlusion_bridging_error_mm", "rms"),
}


def _same(tab: dict[str, Any], metrics: dict[str, Any]) -> None:
    assert tab["frames"] == metrics["tracking_frames"]
    assert tab["occluded_frames"] == metrics["occluded_frames"]
    assert tab["matched_landmarks"] == metrics["matched_landmarks"]
    assert tab["false_landmarks"] == metrics["false_landmarks"]
    assert tab["consistency_3sigma"] == metrics["consistency_3sigma"]
    for key, (name, stat) in FIGURES.items():
        assert tab[key] == metrics[name][stat], key


@pytest.mark.slow
def test_the_tabs_figures_are_those_of_metrics_json(standard_recording: Path) -> None:
    rec = load_recording(standard_recording)
    try:
        run = run_recording(rec, FAST, occlusions=[OCCLUSION])
        assert run.metrics is not None
        written = json.loads(json.dumps(run.metrics))  # as metrics.json holds it
        gt = rec.ground_truth
        assert gt is not None

        session = TrackingSession(rec, FAST)
        session.occlusions.add_total(OCCLUSION)
        session.start_initialization()
        annotator = SessionAnnotator(session)
        half = OCCLUSION.stop + 5
        annotator.advance_to(half)
        tab = tracking_metrics(session.estimates(), gt, session.frame + 1, annotator.timings_ms)
        # halfway: the figures of the command line's run over the same frames
        _same(tab, evaluate_so_far(run.estimates, gt, half + 1))
        assert tab["occluded_frames"] == OCCLUSION.stop - OCCLUSION.start
        assert tab["bridging_rms_mm"] > 0

        annotator.advance_to(rec.frame_count - 1)
        assert session.finished
        tab = tracking_metrics(session.estimates(), gt, session.frame + 1, annotator.timings_ms)
        _same(tab, written)
        md = metrics_markdown(tab, None)
        for name in ("estimate_error_mm", "one_step_prediction_error_mm",
                     "occlusion_bridging_error_mm"):
            mean, rms = written[name]["mean"], written[name]["rms"]
            assert f"| {mean:.4g} / {rms:.4g} mm |" in md
    finally:
        rec.close()
