"""A longer run (the short recording in a loop): bounded memory, a valid covariance."""

from __future__ import annotations

import numpy as np

from core.data import Recording
from core.data.looped import LoopedRecording
from core.tracking.session import TrackingSession


def test_looped_run_keeps_memory_bounded_and_the_covariance_spd(
        short_recording: Recording) -> None:
    rec = LoopedRecording(short_recording, 3)
    s = TrackingSession(rec, history_frames=50)  # type: ignore[arg-type]
    s.start_initialization()
    s.run()
    assert s.frame == rec.frame_count - 1
    assert len(s.history) == 50
    assert len(s._loop.state_means) <= 120
    assert s.kf is not None
    P = s.kf.P_internal  # the filter's own (reduced) covariance; the lifted one has low rank
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    np.linalg.cholesky(P)  # positive definite
    assert np.linalg.eigvalsh(P).min() > 0
    # still on the markers in the last loop: every landmark measured on the last frame
    last = s.history.last()
    assert last is not None and np.isfinite(last.measurement).all()
    gt = rec.ground_truth
    assert gt is not None
    d = np.linalg.norm(last.estimate[:, None] - gt.positions[s.frame][None], axis=2)
    assert np.nanmin(d, axis=1).max() < 0.1
