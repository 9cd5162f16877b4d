"""The carrier's unexplained motion, learnt while tracking (core/tracking/carrier_noise.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.data import load_recording
from core.data.evaluation import CHI2_3SIGMA_3DOF, match_landmarks, truth_for_landmarks
from core.data.synth import write_scenario
from core.data.synth.config import HeartConfig, ScenarioConfig
from core.tracking.carrier_noise import CarrierNoise
from core.tracking.config import TrackingConfig
from core.tracking.occlusion import FrameRange
from core.tracking.session import TrackingSession


def test_the_noise_follows_the_observed_variance_above_the_identified_one() -> None:
    phi = 0.9
    cn = CarrierNoise(1e-4, phi, 12, every=5, window=20)
    assert np.allclose(cn.stationary_mm2(), 1e-4 / (1 - phi**2))
    rng = np.random.default_rng(0)
    # modes within the identified size (without respiration, the filtered modes stay
    # well below it): no change, ever
    small = rng.normal(0.0, 0.5 * np.sqrt(1e-4 / (1 - phi**2)), (40, 12))
    assert all(cn.observe(k, z) is None for k, z in enumerate(small))
    assert cn.changes == 0
    # one mode drifts to 2 mm: only a check (every 5th frame) changes the noise, and then
    # that mode's stationary variance is the mean square of the recent frames
    z = np.zeros(12)
    z[1] = 2.0
    out = [cn.observe(40 + k, z) for k in range(5)]
    assert all(o is None for o in out[:4]) and out[4] is not None
    window = np.concatenate([small[-15:, 1] ** 2, np.full(5, 4.0)])
    assert cn.stationary_mm2()[1] == pytest.approx(window.mean())
    assert cn.noise_mm2[0] == 1e-4  # never below the identified variance
    assert cn.changed_at_frame == 44 and cn.changes == 1
    # the window fills with the drift: the variance goes there (in steps of over 1.5x)
    for k in range(20):
        cn.observe(45 + k, z)
    assert cn.stationary_mm2()[1] == pytest.approx(4.0)
    n = cn.changes
    # a rise by a fifth is not made (the filter keeps its gains), a large fall is
    assert all(cn.observe(65 + k, 1.1 * z) is None for k in range(20))
    assert cn.stationary_mm2()[1] == pytest.approx(4.0)
    for k in range(20):
        cn.observe(85 + k, np.zeros(12))
    assert cn.noise_mm2[1] == 1e-4 and cn.changes > n  # back to the identified floor
    summary = cn.summary()
    assert summary["changes"] == cn.changes and len(summary["translation_std_mm"]) == 3
    with pytest.raises(ValueError):
        CarrierNoise(1e-4, 1.0, 12, every=5, window=20)
    with pytest.raises(ValueError):
        CarrierNoise(1e-4, 0.5, 12, every=5, window=2)


BREATHING = ScenarioConfig(name="short_breathing", duration_s=6.0,
                           heart=HeartConfig(respiration_mm=(1.5, 3.0, 2.0)))
OCCLUSION = FrameRange(100, 150)


@pytest.fixture(scope="module")
def breathing_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scenario(tmp_path_factory.mktemp("breathing") / "rec", BREATHING, seed=0)


def _occluded_consistency(path: Path, config: TrackingConfig
                          ) -> tuple[float, TrackingSession, int]:
    """Share of the occluded landmark-frames inside the 3-sigma ellipsoid, the session, and
    the carrier noise's changes before the occlusion."""
    rec = load_recording(path)
    s = TrackingSession(rec, config)
    s.occlusions.add_total(OCCLUSION)
    s.start_initialization()
    assert s.first_tracked_frame < OCCLUSION.start - 10
    s.run(until=OCCLUSION.start - 1)
    before = s.carrier_noise.changes if s.carrier_noise is not None else 0
    s.run(until=OCCLUSION.stop + 5)
    est = s.estimates()
    assert rec.ground_truth is not None
    truth = truth_for_landmarks(est, rec.ground_truth, match_landmarks(est, rec.ground_truth))
    k = slice(OCCLUSION.start, OCCLUSION.stop)
    d = est.estimate[k] - truth[k]
    m2 = np.einsum("tli,tli->tl", d, np.linalg.solve(est.estimate_cov[k], d[..., None])[..., 0])
    return float(np.mean(m2[np.isfinite(m2)] <= CHI2_3SIGMA_3DOF)), s, before


def test_respiration_met_early_in_tracking_is_inside_the_occluded_covariance(
        breathing_dir: Path) -> None:
    """Under respiration the initialization's window (two beats) shows little of the drift.
    Learnt while tracking, the carrier's noise makes the covariance of an occlusion that
    starts under a second into tracking hold the truth; with the identified noise alone it
    does on about half the landmark-frames."""
    inside, s, changes = _occluded_consistency(breathing_dir, TrackingConfig())
    cn = s.carrier_noise
    assert cn is not None and changes >= 1
    assert max(cn.summary()["translation_std_mm"]) > 3 * cn.summary()["identified_std_mm"]
    assert inside >= 0.95
    assert "carrier_noise" in s.report.identification
    inside_off, s_off, _ = _occluded_consistency(breathing_dir,
                                              TrackingConfig(adapt_carrier_noise=False))
    assert s_off.carrier_noise is None
    assert inside_off < 0.8


def test_rewind_replays_the_learnt_noise(breathing_dir: Path) -> None:
    """Going back to before the noise changed tracks the same frames again exactly."""
    rec = load_recording(breathing_dir)
    s = TrackingSession(rec, TrackingConfig())
    s.start_initialization()
    f0 = s.first_tracked_frame
    s.run(until=f0 + 70)
    cn = s.carrier_noise
    assert cn is not None and cn.changes >= 1 and cn.changed_at_frame is not None
    plain = s.estimates().estimate.copy()
    noise = s.affine_noise_mm2.copy()
    s.rewind(f0 + 3)
    assert s.carrier_noise is not None and s.carrier_noise.changes < cn.changes
    s.run(until=f0 + 70)
    np.testing.assert_allclose(s.estimates().estimate, plain, rtol=0, atol=1e-9,
                               equal_nan=True)
    np.testing.assert_allclose(s.affine_noise_mm2, noise, rtol=1e-8)
