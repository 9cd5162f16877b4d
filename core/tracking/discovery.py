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

The discovery only proposes: :meth:`MarkerDiscovery.after_frame` returns the candidates that
are ready, and the session joins them (:mod:`core.tracking.joining`), telling the discovery
which of them could not join (:meth:`MarkerDiscovery.reject`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.data.recording import Recording
from core.tracking.occlusion import OcclusionSchedule
from core.vision.correspondence import CorrespondenceConfig, find_correspondences
from core.vision.detection import MarkerDetector
from core.vision.measurement_tracking import MeasurementTracker
from core.vision.rig import Rig


@dataclass
class Candidate:
    """A marker followed before it joins: frames and positions (mm) where it was seen."""

    series: list[tuple[int, np.ndarray]] = field(default_factory=list)
    missed: int = 0

    @property
    def last(self) -> np.ndarray:
        return self.series[-1][1]


class MarkerDiscovery:
    """Finds and follows markers beside the landmarks (see the module docstring).

    Parameters
    ----------
    recording : Recording
        Where the images come from.
    rig, detector, corr_config
        The cameras, the marker detector and the correspondence settings of the session.
    occlusions : OcclusionSchedule
        The session's simulated occlusions (read on every frame; they change live).
    init_tracker : MeasurementTracker
        The initialization's tracker: its tracks that did not become landmarks start as
        candidates.
    first_frame : int
        The first frame after the initialization window.
    landmark_estimates_mm : (L, 3) float64, mm, world
        The landmarks' estimates on the frame before ``first_frame``.
    every : int
        Frames between two whole-image searches.
    join_after : int
        Measurements a candidate needs to be ready.
    """

    def __init__(self, recording: Recording, rig: Rig, detector: MarkerDetector,
                 corr_config: CorrespondenceConfig, occlusions: OcclusionSchedule,
                 init_tracker: MeasurementTracker, first_frame: int,
                 landmark_estimates_mm: np.ndarray, *, every: int, join_after: int) -> None:
        self.recording = recording
        self.rig = rig
        self.detector = detector
        self.corr_config = corr_config
        self.occlusions = occlusions
        self.candidates: list[Candidate] = []
        self.rejected: list[np.ndarray] = []
        self.every = max(1, every)
        self.need = max(2, join_after)
        self.first_frame = first_frame
        self._diam = recording.markers.diameter_mm
        # tracks of the initialization that did not become landmarks start as candidates
        k0 = first_frame - 1
        for tr in init_tracker.tracks:
            if tr.active and tr.frames and tr.last_frame == k0:
                c = Candidate([(f, np.asarray(p)) for f, p in
                               zip(tr.frames[-self.need:], tr.points[-self.need:], strict=True)])
                if self._far_from_landmarks(c.last, landmark_estimates_mm):
                    self.candidates.append(c)

    def _far_from_landmarks(self, X: np.ndarray, estimates_mm: np.ndarray) -> bool:
        if estimates_mm.size:
            if np.min(np.linalg.norm(estimates_mm - X, axis=1)) < self._diam:
                return False
        for c in self.candidates:
            if np.linalg.norm(c.last - X) < self._diam:
                return False
        return all(np.linalg.norm(r - X) >= self._diam for r in self.rejected)

    def after_frame(self, k: int, landmark_estimates_mm: np.ndarray) -> list[Candidate]:
        """Follow the candidates on frame ``k`` and scan for new ones.

        Parameters
        ----------
        k : int
            The frame just tracked.
        landmark_estimates_mm : (L, 3) float64, mm, world
            The landmarks' estimates on frame ``k`` (a marker near one is no candidate).

        Returns
        -------
        list of Candidate
            The candidates measured often enough to join, oldest first. They stay listed
            until the caller takes each (:meth:`take`) and tries it.
        """
        occ = self.occlusions
        if occ.is_total(k):
            return []
        images = None
        if self.candidates:
            images = self.recording.images(k)
            centres = [cam.project(np.array([c.last for c in self.candidates]))
                       for cam in self.rig.cameras]
            for cidx in range(self.rig.size):
                if occ.camera_blocked(cidx, k):
                    centres[cidx] = np.zeros((0, 2))
            dets = self.detector.detect_windows(images, centres,
                                                self.detector.expected_radius_px(0) * 2.0)
            corr = find_correspondences(self.rig, dets, self.corr_config)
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
                images = self.recording.images(k)
            dets = self.detector.detect(images)
            for cidx in range(self.rig.size):
                if occ.camera_blocked(cidx, k):
                    dets[cidx] = type(dets[cidx]).empty()
            corr = find_correspondences(self.rig, dets, self.corr_config)
            for X in corr.points_world[corr.n_views == 3]:
                if self._far_from_landmarks(X, landmark_estimates_mm):
                    self.candidates.append(Candidate([(k, X)]))
        return [c for c in self.candidates if len(c.series) >= self.need]

    def take(self, candidate: Candidate) -> list[tuple[int, np.ndarray]]:
        """Stop following a ready candidate; its last ``join_after`` measurements."""
        self.candidates.remove(candidate)
        return candidate.series[-self.need:]

    def reject(self, candidate: Candidate) -> None:
        """A candidate that could not join: its place is not proposed again."""
        self.rejected.append(candidate.last)
