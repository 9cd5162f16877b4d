"""The latent load identified from measured 3D motion alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.data.tracks import load_tracks
from core.errors import IdentificationError
from core.tracking.latent_identify import LatentLoadConfig, identify_latent_load

PHANTOM = Path(__file__).resolve().parents[2] / "sample_data" / "phantom" / "tracks.csv"
DT = 1.0 / 30.0


def phantom_training() -> np.ndarray:
    """(600, 4, 3) mm: the phantom's training frames 0-599 (never a test frame)."""
    return np.asarray(load_tracks(PHANTOM, fps=30.0).positions[:600], np.float64)


def synthetic_motion(rng: np.random.Generator, n: int, *, beat_s: float = 0.8,
                     jitter: float = 0.15, resp_period_s: float | None = 4.0,
                     landmarks: int = 8) -> tuple[np.ndarray, float]:
    """Landmarks moving with a heartbeat (beats +-jitter) and, optionally, a respiration of
    the same size in another direction; noise 0.05 mm; 10 % of the samples missing.

    Returns the positions (n, L, 3) mm and the true mean beat period in frames.
    """
    bounds = [0.0]
    while bounds[-1] < n * DT + 3:
        bounds.append(bounds[-1] + beat_s * (1 + jitter * rng.uniform(-1, 1)))
    b_arr = np.array(bounds)
    t = np.arange(n) * DT
    b = np.searchsorted(b_arr, t, side="right") - 1
    phase = 2 * np.pi * (b + (t - b_arr[b]) / (b_arr[b + 1] - b_arr[b]))
    beat = np.cos(phase) + 0.5 * np.sin(2 * phase) + 0.25 * np.cos(3 * phase + 0.4)
    dirs = rng.standard_normal((landmarks, 3))
    Y = 20 * rng.standard_normal((landmarks, 3))[None] + beat[:, None, None] * dirs[None]
    if resp_period_s is not None:
        rdir = rng.standard_normal((landmarks, 3))
        size = np.ptp(beat) / 2
        Y = Y + size * np.sin(2 * np.pi * t / resp_period_s)[:, None, None] * rdir[None]
    Y = Y + 0.05 * rng.standard_normal(Y.shape)
    Y[rng.random((n, landmarks)) < 0.1] = np.nan
    period = 2 * np.pi * (n - 1) / (phase[-1] - phase[0])
    return Y, period


def test_phantom_period_within_two_percent() -> None:
    ident = identify_latent_load(phantom_training(), 1.0 / 25.0)
    assert abs(ident.period_frames / 16.8 - 1) < 0.02
    assert ident.load.respiration is None  # the phantom does not breathe
    # the frame rate assumed changes the physiological bounds, not the period found
    other = identify_latent_load(phantom_training(), 1.0 / 30.0)
    assert abs(other.period_frames / ident.period_frames - 1) < 1e-3


def test_phantom_sharp_beat_gets_its_aliased_harmonics_locked_to_one_phase() -> None:
    """The phantom's beat is sharp: BIC finds harmonics above the frame-rate limit (16.8
    frames a beat: 8 below it), and their read-out is fitted on states locked to one phase
    (each weak harmonic's own filtered phasor is noise); a beat that varies by +-15 % keeps
    the frame-rate limit's count and the filtered states."""
    ident = identify_latent_load(phantom_training(), 1.0 / 25.0)
    assert ident.report["harmonics"] > 16.8 / 2
    assert ident.load.cardiac.n_harmonics == ident.report["harmonics"]
    assert ident.report["window_states"] == "locked"
    # locked: every harmonic turns with the fundamental's phase at the fixed period
    z = np.array([ident.load.phasors(s) for s in ident.states[:40]])
    turn = np.angle(z[1:] * np.conj(z[:-1]))
    h = np.arange(1, z.shape[1] + 1)
    expected = np.angle(np.exp(2j * np.pi * h / ident.period_frames))
    assert np.allclose(turn, expected[None], atol=1e-9)
    few = identify_latent_load(phantom_training(), 1.0 / 25.0,
                               LatentLoadConfig(max_harmonics=8))
    assert few.report["harmonics"] <= 8
    Y, _ = synthetic_motion(np.random.default_rng(0), 450, resp_period_s=None)
    varying = identify_latent_load(Y, DT)
    assert varying.report["harmonics"] == 8
    assert varying.report["window_states"] == "filtered"


@pytest.mark.parametrize("seed", [0, 1])
def test_synthetic_period_and_respiration(seed: int) -> None:
    rng = np.random.default_rng(seed)
    Y, period = synthetic_motion(rng, 600)
    ident = identify_latent_load(Y, DT)
    assert abs(ident.period_frames / period - 1) < 0.02
    assert ident.load.respiration is not None
    assert abs(ident.respiration_period_frames * DT / 4.0 - 1) < 0.05
    assert ident.states.shape == (600, ident.load.n_states)
    assert ident.respiration_mm is not None


def test_no_respiration_is_found_where_there_is_none() -> None:
    Y, period = synthetic_motion(np.random.default_rng(7), 600, resp_period_s=None)
    ident = identify_latent_load(Y, DT)
    assert ident.load.respiration is None
    assert abs(ident.period_frames / period - 1) < 0.02


def test_pseudo_load_scale_sign_and_shape() -> None:
    """0 to the nominal pulse (2nd to 98th percentile), systolic peak upwards, and the
    oscillator bank at the window's end reproduces the pseudo-load."""
    rng = np.random.default_rng(3)
    Y, _ = synthetic_motion(rng, 600, resp_period_s=None, jitter=0.0)
    ident = identify_latent_load(Y, DT, LatentLoadConfig(pulse_kpa=8.0))
    p = ident.pseudo_load_kpa
    assert np.isclose(np.percentile(p, 2), 0.0, atol=1e-9)
    assert np.isclose(np.percentile(p, 98), 8.0)
    assert p.max() - np.median(p) > np.median(p) - p.min()
    load = ident.load
    model = load.mean_kpa + ident.states @ load.readout()
    assert np.sqrt(np.mean((model[100:] - p[100:]) ** 2)) < 0.1 * np.std(p)
    # the sign does not depend on the sign of the motion
    flipped = identify_latent_load(-Y, DT, LatentLoadConfig(pulse_kpa=8.0))
    assert np.corrcoef(flipped.pseudo_load_kpa, p)[0, 1] > 0.99


def test_a_window_too_short_is_refused_with_a_message() -> None:
    Y, _ = synthetic_motion(np.random.default_rng(0), 20, resp_period_s=None)
    with pytest.raises(IdentificationError, match="lengthen"):
        identify_latent_load(Y, DT)


def test_still_landmarks_are_refused() -> None:
    with pytest.raises(IdentificationError, match="do not move"):
        identify_latent_load(np.ones((300, 5, 3)), DT)


def test_bad_shape_is_refused() -> None:
    with pytest.raises(IdentificationError, match=r"\(T, L, 3\)"):
        identify_latent_load(np.zeros((300, 5)), DT)
