"""Markers that are not landmarks yet: found alongside the tracking, joined automatically.

The paper's Section 5.1: markers lost during initialization (a reflection hid them) or
attached later are found by measurement-based tracking running in parallel with the
physics-based tracking, and join the model when their reference position is known.

To keep the per-frame cost of the loop low, the whole-image search runs only every
``discovery_every_frames`` frames: every reconstructed marker farther than a marker diameter
from every landmark's estimate is a candidate. A candidate is then followed on every frame in
small windows around its last position (nearest reconstruction within a third of a marker
diameter, i.e. well inside the spacing of two markers), and joins the model after
``join_after_frames`` measurements. A candidate outside the modelled patch cannot join; its
place is remembered so that it is not proposed again and again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from core.errors import TrackingError
from core.tracking.frame_step import StepOutcome
from core.vision.correspondence import find_correspondences
from core.vision.measurement_tracking import MeasurementTracker

if TYPE_CHECKING:
    from core.tracking.session import TrackingSession


@dataclass
class Candidate:
    """A marker followed before it joins: frames and positions (mm) where it was seen."""

    series: list[tuple[int, np.ndarray]] = field(default_factory=list)
    missed: int = 0

    @property
    def last(self) -> np.ndarray:
        return self.series[-1][1]


class MarkerDiscovery:
    """Finds and follows markers beside the landmarks (see the module docstring)."""

    def __init__(self, session: TrackingSession, init_tracker: MeasurementTracker,
                 first_frame: int) -> None:
        self.session = session
        self.candidates: list[Candidate] = []
        self.rejected: list[np.ndarray] = []
        self.every = max(1, session.config.discovery_every_frames)
        self.need = max(2, session.config.join_after_frames)
        self.first_frame = first_frame
        self._diam = session.recording.markers.diameter_mm
        # tracks of the initialization that did not become landmarks start as candidates
        k0 = first_frame - 1
        for tr in init_tracker.tracks:
            if tr.active and tr.frames and tr.last_frame == k0:
                c = Candidate([(f, np.asarray(p)) for f, p in
                               zip(tr.frames[-self.need:], tr.points[-self.need:], strict=True)])
                if self._far_from_landmarks(c.last):
                    self.candidates.append(c)

    def _far_from_landmarks(self, X: np.ndarray) -> bool:
        rec = self.session.history.last()
        if rec is not None and rec.estimate.size:
            if np.min(np.linalg.norm(rec.estimate - X, axis=1)) < self._diam:
                return False
        for c in self.candidates:
            if np.linalg.norm(c.last - X) < self._diam:
                return False
        return all(np.linalg.norm(r - X) >= self._diam for r in self.rejected)

    def after_frame(self, k: int, outcome: StepOutcome) -> None:
        """Follow the candidates on frame ``k``, scan for new ones, join the ready ones."""
        s = self.session
        if s.occlusions.is_total(k):
            return
        images = None
        if self.candidates:
            images = s.recording.images(k)
            centres = [cam.project(np.array([c.last for c in self.candidates]))
                       for cam in s.rig.cameras]
            for cidx in range(s.rig.size):
                if s.occlusions.camera_blocked(cidx, k):
                    centres[cidx] = np.zeros((0, 2))
            dets = s.detector.detect_windows(images, centres,
                                             s.detector.expected_radius_px(0) * 2.0)
            corr = find_correspondences(s.rig, dets, s.corr_config)
            for c in self.candidates:
                if len(corr):
                    d = np.linalg.norm(corr.points_world - c.last, axis=1)
                    j = int(np.argmin(d))
                    if d[j] < self._diam / 3:
                        c.series.append((k, corr.points_world[j]))
                        c.missed = 0
                        continue
                c.missed += 1
            self.candidates = [c for c in self.candidates if c.missed <= 5]
        if (k - self.first_frame) % self.every == 0:
            if images is None:
                images = s.recording.images(k)
            dets = s.detector.detect(images)
            for cidx in range(s.rig.size):
                if s.occlusions.camera_blocked(cidx, k):
                    dets[cidx] = type(dets[cidx]).empty()
            corr = find_correspondences(s.rig, dets, s.corr_config)
            for X in corr.points_world[corr.n_views == 3]:
                if self._far_from_landmarks(X):
                    self.candidates.append(Candidate([(k, X)]))
        ready = [c for c in self.candidates if len(c.series) >= self.need]
        for c in ready:
            self.candidates.remove(c)
            try:
                s.join_landmark(c.series[-self.need:], source="automatic")
            except TrackingError as e:
                self.rejected.append(c.last)
                s.messages.append(str(e))
