"""benchmarks/load_models.py: loads fed to the pressure-driven tracker, on a short run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.benchmark_kit import load_benchmark

lm = load_benchmark("load_models")


def test_a_short_run_reports_every_model_against_the_measured_pressure(capsys) -> None:
    assert lm.main(["--frames", "140", "--occlude", "100:130",
                    "--models", "kernel_ecg_motion_causal"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["models"]
    assert list(rows) == ["measured", "kernel_ecg_motion_causal"]
    ref = rows["measured"]
    assert ref["ratio_to_measured"] == 1.0 and 0 < ref["bridging_mean_mm"] < 0.2
    # every pressure-fed tracker on the measured one's window, inside the loads' 0:77
    for row in rows.values():
        assert row["tracker_window"] == ref["tracker_window"]
        assert row["tracker_window"][1] <= 77
    assert 0.03 < rows["measured"]["load_rms_kpa"] < 0.05  # the sensor's 0.04 kPa noise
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


def test_every_load_is_built_from_the_window_only(tmp_path) -> None:
    from core.tracking.occlusion import FrameRange

    sc = lm.Scenario(tmp_path, "standard", 0, 140)
    window = FrameRange.parse("0:77")
    names = [m for m in lm.MODELS if m != "latent"]
    loads = lm.build_loads(sc, window, names)
    assert list(loads) == names
    after = slice(77, None)
    for name, (load, in_kpa) in loads.items():
        assert load.shape == (140,) and np.all(np.isfinite(load)), name
        assert in_kpa == ("motion" not in name), name
        if in_kpa and name != "measured":
            rms = float(np.sqrt(np.mean((load - sc.true_kpa)[after] ** 2)))
            assert rms < 0.5, (name, rms)  # a 5.5 kPa pulse, forecast after the window
    np.testing.assert_array_equal(loads["true"][0], sc.true_kpa)
    # the causal forms differ from the offline one only after a beat not yet known
    off, causal = loads["kernel_ecg_motion"][0], loads["kernel_ecg_motion_causal1"][0]
    assert not np.allclose(off, causal)
    # a load fitted to the motion lies on the nominal pulse over the window
    lo, hi = np.percentile(off[:77], [2.0, 98.0])
    assert abs(lo - 10.5) < 1e-9 and abs(hi - 16.0) < 1e-9
    # the window only: changing the truth after it changes no load fitted on it
    sc.true_kpa[77:] += 5.0
    again = lm.build_loads(sc, window, ["kernel_true"])
    np.testing.assert_allclose(again["kernel_true"][0], loads["kernel_true"][0])
