"""Occlusion schedules."""

from __future__ import annotations

import pytest

from core.errors import TrackingError
from core.tracking.occlusion import FrameRange, OcclusionSchedule


def test_parse_and_membership() -> None:
    r = FrameRange.parse("10:90")
    assert (r.start, r.stop) == (10, 90) and 10 in r and 89 in r and 90 not in r
    assert str(r) == "10:90"


@pytest.mark.parametrize("text", ["10-90", "a:b", "90:10", "5:5", "-3:4", "1:2:3"])
def test_bad_ranges_are_clear_errors(text: str) -> None:
    with pytest.raises(TrackingError, match="A:B|empty|integers"):
        FrameRange.parse(text)


def test_schedule_kinds() -> None:
    s = OcclusionSchedule()
    s.add_total(FrameRange(10, 20))
    s.add_camera(1, FrameRange(30, 40))
    s.add_landmark(7, FrameRange(50, 60))
    assert s.is_total(15) and not s.is_total(35)
    assert s.camera_blocked(1, 35) and not s.camera_blocked(0, 35) and s.camera_blocked(0, 15)
    assert s.landmark_blocked(7, 55) and not s.landmark_blocked(6, 55)
    assert s.withheld_anything(55) and not s.withheld_anything(25)
    assert s.describe() == "all 10:20, camera 1 30:40, landmark 7 50:60"
    s.clear()
    assert s.describe() == "none"
