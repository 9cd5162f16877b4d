"""The landmark registry's bookkeeping (core/tracking/landmarks.py)."""

from __future__ import annotations

import numpy as np

from core.tracking.landmarks import Landmark, LandmarkRegistry


def _registry(n: int) -> LandmarkRegistry:
    reg = LandmarkRegistry()
    for _ in range(n):
        j = reg.new_id()
        reg.add(Landmark(j, np.zeros(3), np.zeros(3), np.zeros((3, 4)), np.zeros((3, 0)),
                         "initialization", 0))
    return reg


def test_marking_measured_landmarks_sets_their_states() -> None:
    reg = _registry(4)
    reg.drop(1)
    ids = reg.ids
    assert ids.tolist() == [0, 2, 3]
    assert reg.states(ids, 5, lost_after=10) == ["lost"] * 3  # never measured
    reg.mark_measured(ids[[0, 2]], 5)
    assert [reg[j].last_measured for j in (0, 2, 3)] == [5, -1, 5]
    assert reg.states(ids, 5, lost_after=10) == ["tracked", "lost", "tracked"]
    assert reg.states(ids, 12, lost_after=10) == ["predicted", "lost", "predicted"]
    assert reg.states(ids, 16, lost_after=10) == ["lost", "lost", "lost"]
    # the per-landmark answer is the same
    assert [reg[j].state(12, 10) for j in ids.tolist()] == reg.states(ids, 12, 10)
    reg.mark_measured(np.zeros(0, np.int64), 20)  # nothing measured: nothing changes
    assert reg[0].last_measured == 5
