"""The bounds of the live settings: one place, one line per refusal."""

from __future__ import annotations

import pytest

from core.errors import TrackingError
from core.tracking.live import LIVE_BOUNDS, LiveBound, check_live


@pytest.mark.parametrize(("name", "value"), [
    ("process_noise_kpa2", 0.0), ("process_noise_kpa2", 0.04), ("process_noise_kpa2", 100.0),
    ("measurement_scale", 1.0), ("measurement_scale", 1e-3), ("state_noise_mm2", 1e-9),
    ("state_noise_mm2", 0.0), ("horizon_frames", 0), ("horizon_frames", 60.0),
    ("occlusion_frames", 80),
])
def test_plausible_values_pass(name: str, value: float) -> None:
    assert check_live(name, value) == float(value)  # type: ignore[arg-type]


@pytest.mark.parametrize(("name", "value", "match"), [
    ("process_noise_kpa2", 1e300, "between 1e-12 and 100"),
    ("process_noise_kpa2", 1e-300, "0 or between"),
    ("process_noise_kpa2", -1.0, "process noise"),
    ("measurement_scale", 0.0, r"measurement noise scale \(× identified\) must be between"),
    ("measurement_scale", 1e-300, "got 1e-300"),
    ("state_noise_mm2", float("inf"), "got inf"),
    ("state_noise_mm2", float("nan"), "got nan"),
    ("horizon_frames", 61, "horizon"),
    ("horizon_frames", 2.5, "whole number"),
    ("occlusion_frames", 0, "occluded frames"),
    ("occlusion_frames", "many", "must be a number"),
])
def test_implausible_values_are_refused_in_one_line(name: str, value: object,
                                                    match: str) -> None:
    with pytest.raises(TrackingError, match=match) as e:
        check_live(name, value)  # type: ignore[arg-type]
    assert "\n" not in str(e.value)


def test_every_bound_is_finite_and_ordered() -> None:
    for b in LIVE_BOUNDS.values():
        assert isinstance(b, LiveBound)
        assert 0 <= b.low < b.high < float("inf")
