"""benchmarks/load_models.py: loads fed to the pressure-driven tracker, on a short run."""

from __future__ import annotations

import json

import pytest

from tests.benchmark_kit import load_benchmark

lm = load_benchmark("load_models")


def test_a_short_run_reports_every_model_against_the_measured_pressure(capsys) -> None:
    assert lm.main(["--frames", "200", "--occlude", "110:150",
                    "--models", "true,kernel_ecg,kernel_ecg_motion_causal"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["models"]
    assert list(rows) == ["measured", "true", "kernel_ecg", "kernel_ecg_motion_causal"]
    ref = rows["measured"]
    assert ref["ratio_to_measured"] == 1.0 and 0 < ref["bridging_mean_mm"] < 0.2
    # every pressure-fed tracker on the measured one's window, inside the loads' 0:77
    for row in rows.values():
        assert row["tracker_window"] == ref["tracker_window"]
        assert row["tracker_window"][1] <= 77
    assert rows["true"]["load_rms_kpa"] == 0.0
    assert 0.03 < rows["measured"]["load_rms_kpa"] < 0.05  # the sensor's 0.04 kPa noise
    assert 0 < rows["kernel_ecg"]["load_rms_kpa"] < 1.0
    assert "load_rms_kpa" not in rows["kernel_ecg_motion_causal"]  # not in kPa of the truth
    for row in rows.values():
        assert row["ratio_to_measured"] == round(row["bridging_mean_mm"]
                                                 / ref["bridging_mean_mm"], 3)


@pytest.mark.parametrize("argv, match", [
    (["--models", "measured,harmonic"], "unknown model"),
    (["--window", "0:120", "--occlude", "100:180"], "overlaps the occlusion"),
    (["--occlude", "x"], "A:B"),
])
def test_bad_arguments_get_one_usage_line(argv, match, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        lm.main(argv)
    assert e.value.code == 2
    assert match in capsys.readouterr().err
