"""What the app reads off a PointTrackSession while it runs: the withheld measurements, the
occlusions in the input's point ids, the input's positions, the metrics so far."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.data.tracks import PointTracks, load_tracks
from core.tracking.config import TrackingConfig
from core.tracking.occlusion import FrameRange, PointOcclusion
from core.tracking.tracks_session import PointTrackSession

PHANTOM = Path(__file__).resolve().parents[2] / "sample_data" / "phantom" / "tracks.csv"


@pytest.fixture(scope="module")
def session() -> PointTrackSession:
    """The phantom's first 160 frames as points 10-13, identified on frames 0-99, tracked to
    frame 129."""
    t = load_tracks(PHANTOM, fps=25.0).window(0, 160)
    tracks = PointTracks(t.positions, np.array([10, 11, 12, 13]), t.time_s, t.fps, t.source)
    s = PointTrackSession(tracks, TrackingConfig(init_frames=(0, 100)))
    s.start_initialization()
    s.run(until=129)
    return s


def test_withheld_and_described_in_point_ids(session: PointTrackSession) -> None:
    assert not session.withheld().any() and session.describe_occlusions() == "none"
    again = session.occlude_points(PointOcclusion.parse("13@110:125"))
    assert again == 110 and session.frame == 109
    session.occlude(FrameRange(140, 150))
    w = session.withheld()
    assert w.shape == (160, 4)
    assert w[110:125, 3].all() and not w[110:125, :3].any()
    assert w[140:150].all()
    assert w.sum() == 15 + 4 * 10
    assert session.describe_occlusions() == "all 140:150, point 13 110:125"


def test_input_positions_keep_what_is_withheld(session: PointTrackSession) -> None:
    k = 115
    np.testing.assert_array_equal(session.input_positions(k), session.tracks.positions[k])
    session.run(until=129)
    rec = session.history.at(k)
    assert rec is not None and np.isnan(rec.measurement[3]).all()  # the tracker did not see it
    assert np.isfinite(rec.measurement[:3]).all()


def test_metrics_measure_the_bridge_against_the_withheld_measurements(
        session: PointTrackSession) -> None:
    session.run(until=129)
    m = session.metrics()
    b = m["bridging_error_mm"]
    assert isinstance(b, dict)
    # point 13 on frames 110-124 were withheld and tracked; 140-149 not tracked yet
    assert m["withheld_measurements"] == 15 and b["n"] == 15
    est = session.estimates()
    err = np.linalg.norm(est.estimate[110:125, 3] - session.tracks.positions[110:125, 3],
                         axis=1)
    assert b["mean"] == pytest.approx(float(err.mean()))
    assert b["per_point_mean"] == {"10": None, "11": None, "12": None,
                                   "13": pytest.approx(float(err.mean()))}
    assert b["mean"] < m["bridging_hold_last_mm"]["mean"]  # type: ignore[index]
