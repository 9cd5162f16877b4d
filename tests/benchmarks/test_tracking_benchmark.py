"""The tracking benchmark's options: ``--init-frames`` gives both loads the same window (the
runs themselves are the benchmark's, too long for the suite: stood in for here)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tests.benchmark_kit import load_benchmark

tb = load_benchmark("tracking")


def _fake_runs(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, Any]]:
    seen: list[tuple[str, Any]] = []

    def run_one(path: Path, occlusion: Any, config: Any) -> dict[str, Any]:
        seen.append((str(occlusion), config))
        return {"occlusion_bridging_mean_mm": 0.1,
                "time_per_frame_ms": {"total": {"median": 1.0}}}

    monkeypatch.setattr(tb, "run_one", run_one)
    return seen


def test_both_loads_get_the_window_asked_for(monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    seen = _fake_runs(monkeypatch)
    assert tb.main(["--scenarios", "sample", "--load", "both", "--init-frames", "0:250",
                    "--occlude", "260:340"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["init_frames"] == "0:250" and out["occlusion"] == "260:340"
    assert [(o, c.load, c.init_frames) for o, c in seen] == [
        ("260:340", "pressure", (0, 250)), ("260:340", "latent", (0, 250))]


def test_without_a_window_each_load_finds_its_own(monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    seen = _fake_runs(monkeypatch)
    assert tb.main(["--scenarios", "sample", "--load", "both"]) == 0
    assert json.loads(capsys.readouterr().out)["init_frames"] is None
    assert [c.init_frames for _, c in seen] == [None, None]


def test_a_window_over_the_occlusion_is_refused(monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    seen = _fake_runs(monkeypatch)
    with pytest.raises(SystemExit) as e:
        tb.main(["--scenarios", "sample", "--init-frames", "0:250"])  # occlusion 100:180
    assert e.value.code == 2 and not seen
    assert "overlaps the occlusion 100:180" in capsys.readouterr().err
