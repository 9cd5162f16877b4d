"""The latent-against-pressure timing benchmark: both loads stepped interleaved over the same
frames, every stage timed, one JSON object out."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from core.data.synth import write_scenario
from core.data.synth.config import ScenarioConfig
from tests.benchmark_kit import load_benchmark

lt = load_benchmark("load_timing")


@pytest.mark.slow
def test_both_loads_are_timed_over_the_same_frames(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    rec = write_scenario(tmp_path / "rec", ScenarioConfig(name="short", duration_s=4.0), seed=3)
    assert lt.main(["--recording", str(rec)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "load_timing" and out["runs"] == 1
    frames = out["frames_per_run"]
    assert 0 < frames < 120  # from the later window's end to the recording's
    for load in ("pressure", "latent"):
        t = out["median_ms"][load]
        assert {"detect", "update", "total"} <= set(t) and t["total"] > 0
    assert out["ratio_total"] == pytest.approx(
        out["median_ms"]["latent"]["total"] / out["median_ms"]["pressure"]["total"], rel=2e-3)
    assert out["per_run_ratio"] == [out["ratio_total"]]  # one run: its own ratio
