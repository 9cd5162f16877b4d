"""The record of a run: per-frame results of every landmark, as the output contract wants them.

Landmarks join and leave during a run, so the history keeps one column per landmark id ever
seen (ids are never reused) and fills NaN where a landmark did not exist. Storage grows with
the frames processed unless a ``max_frames`` bound is given, which keeps only the most recent
frames (the long-run benchmark uses that to show constant memory).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from core.data.estimates import TrackerEstimates


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """One frame of a run, for the landmarks that existed then.

    Attributes
    ----------
    frame : int
    time_s : float, s
    phase : int: 0 initialization, 1 physics-based tracking
    occluded : bool: all measurements withheld on purpose
    landmark_id : (L,) int64
    estimate : (L, 3) float64, mm
    estimate_cov : (L, 3, 3) float64, mm^2
    prediction : (L, 3) float64, mm: for this frame, made at the previous one
    prediction_cov : (L, 3, 3) float64, mm^2
    measurement : (L, 3) float64, mm: accepted measurement, NaN where none
    ahead : (K, L, 3) float64 or None, mm: predictions for the next K frames
    ahead_cov : (K, L, 3, 3) float64 or None, mm^2
    """

    frame: int
    time_s: float
    phase: int
    occluded: bool
    landmark_id: np.ndarray
    estimate: np.ndarray
    estimate_cov: np.ndarray
    prediction: np.ndarray
    prediction_cov: np.ndarray
    measurement: np.ndarray
    ahead: np.ndarray | None = None
    ahead_cov: np.ndarray | None = None


@dataclass
class RunHistory:
    """Frame records in order, with the reference position of every landmark ever seen."""

    max_frames: int | None = None
    references: dict[int, np.ndarray] = field(default_factory=dict)
    _records: deque[FrameRecord] = field(default_factory=deque)

    def __post_init__(self) -> None:
        self._records = deque(maxlen=self.max_frames)

    def append(self, rec: FrameRecord) -> None:
        if self._records and rec.frame <= self._records[-1].frame:
            raise ValueError(f"frame {rec.frame} is not after frame {self._records[-1].frame}")
        self._records.append(rec)

    def truncate(self, after_frame: int) -> None:
        """Forget the records of the frames after ``after_frame`` (a rewound session)."""
        while self._records and self._records[-1].frame > after_frame:
            self._records.pop()

    def set_reference(self, landmark_id: int, reference: np.ndarray) -> None:
        self.references[int(landmark_id)] = np.asarray(reference, np.float64).copy()

    def __len__(self) -> int:
        return len(self._records)

    @property
    def records(self) -> list[FrameRecord]:
        return list(self._records)

    def last(self) -> FrameRecord | None:
        return self._records[-1] if self._records else None

    def at(self, frame: int) -> FrameRecord | None:
        """The record of ``frame``, or None if it was not processed (or no longer kept)."""
        if not self._records:
            return None
        first = self._records[0].frame
        i = frame - first
        if 0 <= i < len(self._records) and self._records[i].frame == frame:
            return self._records[i]
        for r in self._records:  # frames are increasing but may have gaps
            if r.frame == frame:
                return r
        return None

    def landmark_series(self, landmark_id: int) -> dict[str, np.ndarray]:
        """Time series of one landmark for plots: frame (F,), time_s, estimate (F, 3),
        sigma (F, 3) (standard deviations of the estimate), prediction (F, 3), measurement
        (F, 3); NaN on frames where the landmark did not exist."""
        recs = self._records
        F = len(recs)
        out = {
            "frame": np.array([r.frame for r in recs], np.int64),
            "time_s": np.array([r.time_s for r in recs]),
            "estimate": np.full((F, 3), np.nan),
            "sigma": np.full((F, 3), np.nan),
            "prediction": np.full((F, 3), np.nan),
            "measurement": np.full((F, 3), np.nan),
            "phase": np.array([r.phase for r in recs], np.int8),
            "occluded": np.array([r.occluded for r in recs], bool),
        }
        for i, r in enumerate(recs):
            hit = np.flatnonzero(r.landmark_id == landmark_id)
            if hit.size:
                j = int(hit[0])
                out["estimate"][i] = r.estimate[j]
                out["sigma"][i] = np.sqrt(np.clip(np.diagonal(r.estimate_cov[j]), 0, None))
                out["prediction"][i] = r.prediction[j]
                out["measurement"][i] = r.measurement[j]
        return out

    def to_estimates(self, *, frame_count: int | None = None,
                     times_s: np.ndarray | None = None) -> TrackerEstimates:
        """The whole run in the output contract's layout.

        Parameters
        ----------
        frame_count : int or None
            Number of frames of the output (frames never processed stay NaN); by default up
            to the last processed frame.
        times_s : (T,) float64 or None, s
            Times of all frames (for frames without a record).
        """
        recs = list(self._records)
        T = frame_count if frame_count is not None else (recs[-1].frame + 1 if recs else 0)
        ids = np.array(sorted(self.references), np.int64)
        col = {int(j): i for i, j in enumerate(ids)}
        L = ids.size
        K = max((r.ahead.shape[0] for r in recs if r.ahead is not None), default=0)
        est = np.full((T, L, 3), np.nan)
        cov = np.full((T, L, 3, 3), np.nan)
        pred = np.full((T, L, 3), np.nan)
        meas = np.full((T, L, 3), np.nan)
        phase = np.zeros(T, np.int8)
        occl = np.zeros(T, bool)
        time = np.array(times_s[:T], np.float64) if times_s is not None else np.full(T, np.nan)
        ahead = np.full((T, K, L, 3), np.nan) if K else None
        ahead_cov = np.full((T, K, L, 3, 3), np.nan) if K else None
        for r in recs:
            k = r.frame
            if k >= T:
                continue
            cols = np.array([col[int(j)] for j in r.landmark_id], np.int64)
            est[k, cols] = r.estimate
            cov[k, cols] = r.estimate_cov
            pred[k, cols] = r.prediction
            meas[k, cols] = r.measurement
            phase[k] = r.phase
            occl[k] = r.occluded
            time[k] = r.time_s
            if ahead is not None and ahead_cov is not None and r.ahead is not None \
                    and r.ahead_cov is not None:
                ahead[k, : r.ahead.shape[0], cols] = np.swapaxes(r.ahead, 0, 1)
                ahead_cov[k, : r.ahead.shape[0], cols] = np.swapaxes(r.ahead_cov, 0, 1)
        ref = np.array([self.references[int(j)] for j in ids]).reshape(L, 3)
        return TrackerEstimates(time, ids, ref, est, cov, pred, meas, phase, occl, ahead,
                                ahead_cov)
