"""The landmark registry of a session: stable ids, reference positions, offsets, status.

A landmark ``j`` is a material point of the heart surface with reference position ``x_j``
(mm, world). The model gives the displacement of that point from the unloaded rest state,
``u_j = H_j xi`` with ``H_j = [0 Phi(x_j)]`` (eq. 4: only H changes when a landmark joins or
leaves). Its position is ``r_j + H_j xi``, where the rest position ``r_j`` is what the
identification (for the landmarks of the initialization) or the joining procedure (for
later ones) determines: the mean measured position minus the mean model displacement over
the frames it was observed.

Ids are stable for the whole session and a dropped id is never reused.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

LandmarkSource = Literal["initialization", "automatic", "user"]
LandmarkState = Literal["tracked", "predicted", "lost"]

# the attributes a registry stacks for the tracking loop, and a count of their assignments
# (in any landmark: a stack made at an older count is made again)
_STACKED = frozenset({"rest_mm", "rest_cov_mm2", "extra_error_mm2", "pressure_rows"})
_assignments = [0]


@dataclass
class Landmark:
    """One landmark.

    Attributes
    ----------
    id : int
    reference_mm : (3,) float64, mm, world: reference position (mean over its first frames)
    rest_mm : (3,) float64, mm, world: position with zero model displacement
    rows : (3, n) float64: its rows of H
    pressure_rows : (3, K) float64: its known displacement per lagged pressure (mm/kPa;
        the carrier's pressure-driven part, K = 0 without a carrier)
    source : where it came from
    joined_frame : int: first frame it was part of the model
    last_measured : int: last frame with an accepted measurement (-1 never)
    rest_cov_mm2 : (3, 3) float64, mm^2: uncertainty of the rest position. Zero for the
        landmarks of the initialization (identified over whole beats); a landmark that joins
        later starts with the scatter of its first frames and refines its rest position with
        every accepted measurement (a three-state filter of its own, see the session)
    extra_error_mm2 : (3, 3) float64, mm^2: model error of this landmark beyond the model's
        common one (a landmark on the patch's edge, evaluated a little inside it, moves a
        little differently from its evaluation point: the scatter of its first frames). Its
        rest position then follows a random walk of that size per frame, so that measured it
        follows its marker, and unmeasured its uncertainty grows honestly
    """

    id: int
    reference_mm: np.ndarray
    rest_mm: np.ndarray
    rows: np.ndarray
    pressure_rows: np.ndarray
    source: LandmarkSource
    joined_frame: int
    last_measured: int = -1
    rest_cov_mm2: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    extra_error_mm2: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    def __setattr__(self, name: str, value: object) -> None:
        object.__setattr__(self, name, value)
        if name in _STACKED:
            _assignments[0] += 1

    def state(self, frame: int, lost_after: int) -> LandmarkState:
        """"tracked" if measured on ``frame``, "lost" if not for ``lost_after`` frames."""
        if self.last_measured == frame:
            return "tracked"
        if self.last_measured < 0 or frame - self.last_measured > lost_after:
            return "lost"
        return "predicted"


class LandmarkRegistry:
    """Current landmarks in id order, and the id counter (ids never reused)."""

    def __init__(self) -> None:
        self._items: dict[int, Landmark] = {}
        self._next_id = 0
        self.dropped: list[int] = []
        # per attribute: the stack (read-only) and when it was made (the count of stacked
        # attributes' assignments, and of this registry's additions and drops); a landmark's
        # arrays are replaced, never changed in place
        self._stacks: dict[str, tuple[tuple[int, int], np.ndarray]] = {}
        self._membership = 0

    def new_id(self) -> int:
        j = self._next_id
        self._next_id += 1
        return j

    @property
    def next_id(self) -> int:
        return self._next_id

    def reserve_ids(self, next_id: int) -> None:
        """Never hand out an id below ``next_id`` (ids used before a rewind stay used)."""
        self._next_id = max(self._next_id, int(next_id))

    def add(self, lm: Landmark) -> None:
        if lm.id in self._items or lm.id in self.dropped:
            raise ValueError(f"landmark id {lm.id} was used before")
        self._items[lm.id] = lm
        self._membership += 1
        self._next_id = max(self._next_id, lm.id + 1)

    def mark_measured(self, ids: np.ndarray, frame: int) -> None:
        """Record that landmarks ``ids`` were measured on ``frame`` (``last_measured``)."""
        items = self._items
        for j in ids.tolist():  # not a stacked attribute: no assignment to count
            object.__setattr__(items[j], "last_measured", frame)

    def states(self, ids: np.ndarray, frame: int, lost_after: int) -> list[LandmarkState]:
        """:meth:`Landmark.state` of landmarks ``ids`` on ``frame``, in their order."""
        items = self._items
        return [items[j].state(frame, lost_after) for j in ids.tolist()]

    def drop(self, landmark_id: int) -> Landmark:
        lm = self._items.pop(landmark_id)
        self._membership += 1
        self.dropped.append(landmark_id)
        return lm

    def __contains__(self, landmark_id: object) -> bool:
        return landmark_id in self._items

    def __getitem__(self, landmark_id: int) -> Landmark:
        return self._items[landmark_id]

    def __len__(self) -> int:
        return len(self._items)

    @property
    def ids(self) -> np.ndarray:
        """(L,) int64 current ids, increasing (the filter's landmark order)."""
        return np.array(sorted(self._items), np.int64)

    def all(self) -> list[Landmark]:
        return [self._items[j] for j in sorted(self._items)]

    def _stacked(self, attr: str, shape: tuple[int, ...]) -> np.ndarray:
        """The attribute ``attr`` of every landmark in id order, stacked (read-only; made
        again only when some landmark's array was replaced: the tracking loop asks for
        these several times a frame)."""
        when = (_assignments[0], self._membership)
        hit = self._stacks.get(attr)
        if hit is not None and hit[0] == when:
            return hit[1]
        arrays = [getattr(self._items[j], attr) for j in sorted(self._items)]
        out = np.array(arrays, np.float64).reshape((len(arrays), *shape))
        out.setflags(write=False)
        self._stacks[attr] = (when, out)
        return out

    def rest_positions(self) -> np.ndarray:
        """(L, 3) float64, mm: rest positions in id order (read-only)."""
        return self._stacked("rest_mm", (3,))

    def rest_covs(self) -> np.ndarray:
        """(L, 3, 3) float64, mm^2: rest-position uncertainties in id order (read-only)."""
        return self._stacked("rest_cov_mm2", (3, 3))

    def rest_time_update(self) -> None:
        """One frame of the rest positions' random walk (landmarks with an own error)."""
        extra = self._stacked("extra_error_mm2", (3, 3))
        if not extra.any():
            return
        for lm in self._items.values():
            if lm.extra_error_mm2.any():
                lm.rest_cov_mm2 = lm.rest_cov_mm2 + lm.extra_error_mm2

    def offsets(self, lags_kpa: np.ndarray) -> np.ndarray:
        """(L, 3) float64, mm: rest positions plus the known pressure-driven displacement."""
        if not self._items:
            return np.zeros((0, 3))
        rest = self.rest_positions()
        if lags_kpa.size == 0:
            return rest.copy()
        prow = self._stacked("pressure_rows", (3, lags_kpa.size))  # (L, 3, K)
        return rest + prow @ lags_kpa
