"""The synthetic recordings' signals: an ECG whose R peaks sit at the pressure's beat onsets,
and recordings written without the pressure column."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import find_peaks

from core.data import load_recording
from core.data.synth import SCENARIOS, write_scenario
from core.data.synth.pressure import simulate_pressure, synthetic_ecg
from core.data.synth.world import build_world


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_ecg_r_peaks_sit_at_the_beat_onsets(name: str) -> None:
    cfg = SCENARIOS[name]
    n = int(round(8.0 * cfg.fps))
    t = np.arange(n) / cfg.fps
    trace = simulate_pressure(cfg.pressure, n / cfg.fps, np.random.default_rng(4))
    ecg = synthetic_ecg(trace, t, cfg.pressure, np.random.default_rng(5))
    assert ecg.shape == (n,) and np.isfinite(ecg).all()
    onsets = trace.beat_onset_s * cfg.fps  # in frames
    peaks, _ = find_peaks(ecg, height=0.45 * ecg.max(), distance=int(0.25 * cfg.fps))
    assert peaks.size >= 8 * cfg.pressure.heart_rate_bpm / 60 - 2
    # every beat away from the ends has its R peak in the frame that holds the onset (or a
    # neighbour, for an onset on a frame edge), and every R peak is a beat's
    for o in onsets[(onsets > 2.5) & (onsets < n - 3.5)]:
        assert np.abs(peaks - o).min() <= 1.0, (o, peaks)
    for p in peaks[(peaks >= 3) & (peaks <= n - 4)]:
        assert np.abs(onsets - p).min() <= 1.0, (p, onsets)
    # plausible amplitudes: R of about a millivolt above everything else, small noise
    assert 0.6 < np.median(ecg[peaks]) < 2.0
    between = np.ones(n, bool)
    for p in peaks:
        between[max(0, p - 2):p + 3] = False
    assert ecg[between].max() < 0.4 * ecg[peaks].min()  # P and T waves stay well below R


def test_world_signals_carry_the_ecg_and_leave_the_other_streams_alone() -> None:
    cfg = SCENARIOS["standard"]
    # the bundled sample was written before the ECG stream existed: the truth is unchanged
    folder = Path(__file__).resolve().parents[2] / "sample_data" / "standard"
    rec = load_recording(folder, check_frames=False)
    w = build_world(cfg, 0, rec.frame_count)
    assert w.signals.ecg_mv is not None and w.signals.has_ecg and w.signals.has_pressure
    np.testing.assert_allclose(rec.signals.pressure_kpa, w.signals.pressure_kpa, atol=1e-6)
    np.testing.assert_allclose(rec.ground_truth.positions, w.ground_truth.positions, atol=1e-9)
    rec.close()


def test_synth_writes_an_ecg_column_and_no_pressure_on_request(tmp_path: Path) -> None:
    with_p = load_recording(write_scenario(tmp_path / "p", "standard", 2, frame_count=3))
    assert with_p.signals.has_pressure and with_p.signals.has_ecg
    assert (with_p.path / "signals.csv").read_text().splitlines()[0] == \
        "frame,time_s,pressure_kpa,ecg_mv"
    r = subprocess.run([sys.executable, "-m", "app.cli", "synth", str(tmp_path / "np"),
                        "--frames", "3", "--seed", "2", "--no-pressure"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    no_p = load_recording(tmp_path / "np")
    assert (no_p.path / "signals.csv").read_text().splitlines()[0] == "frame,time_s,ecg_mv"
    assert not no_p.signals.has_pressure and no_p.metadata["synthetic"]["pressure"] is False
    np.testing.assert_allclose(no_p.signals.ecg_mv, with_p.signals.ecg_mv)
    assert no_p.ground_truth is not None and with_p.ground_truth is not None
    np.testing.assert_array_equal(no_p.ground_truth.extras["pressure_true_kpa"],
                                  with_p.ground_truth.extras["pressure_true_kpa"])
    with_p.close()
    no_p.close()


def test_the_irregular_scenario_s_beats_vary_as_a_living_heart_s() -> None:
    """``irregular``: the RR interval's beat-to-beat spread is 15 % of its mean (against
    3.5 % in ``standard``), with respiration; its mean rate is the others'."""
    spreads = {}
    for name in ("standard", "irregular"):
        cfg = SCENARIOS[name]
        trace = simulate_pressure(cfg.pressure, 300.0, np.random.default_rng(3))
        rr = np.diff(trace.beat_onset_s)
        spreads[name] = float(np.std(rr) / np.mean(rr))
        assert 60.0 / np.mean(rr) == pytest.approx(72.0, rel=0.05)
    assert 0.12 < spreads["irregular"] < 0.18
    assert 0.025 < spreads["standard"] < 0.05
    assert SCENARIOS["irregular"].heart.respiration_mm == SCENARIOS["breathing"].heart \
        .respiration_mm
