"""Measurement-based tracking for the initialization (the paper's Section 5.1).

The images of the markers are followed from frame to frame under the assumption that they
move little between two frames. Each track's next 3D position is predicted (last position,
plus the last velocity when ``constant_velocity``) with an isotropic uncertainty that grows
with the number of frames since it was last seen; the prediction is projected into every
view, which makes a nearest-neighbour gate *in each camera image* (the projected 2x2
covariance), and the correspondence analysis confirms the 2D associations: a track is
continued only by a correspondence whose 2D points lie in its gates in every view it uses,
with each 2D point used once. Markers lost for a few frames (a reflection, a passing
instrument) keep their track: the gate widens while the track is missed, and a track that
no gated correspondence continued is re-associated with the nearest unclaimed
reconstruction in 3D inside its (chi-square, 3 dof) region. A track missed for more than
``max_missed`` frames ends; a triplet that no track claims starts a new track. Track ids
are never reused.

Markers that one camera cannot see for a long time (a lasting highlight) would never start a
track from triplets alone. With ``two_view_tracks`` a mutually unique two-view point that no
track claims starts a *tentative* track; it is confirmed once measured in
``confirm_frames`` consecutive frames (or at once by a triplet) and dropped at its first
miss before that. Only confirmed tracks are reported, so a chance epipolar coincidence,
which does not persist, makes no track.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from core.data.recording import Recording
from core.errors import VisionError
from core.vision.correspondence import (
    CorrespondenceConfig,
    Correspondences,
    _chi2_quantile,
    find_correspondences,
)
from core.vision.detection import Detections, MarkerDetector
from core.vision.rig import Rig


@dataclass(frozen=True)
class MeasurementTrackerConfig:
    """Tunables of the measurement-based tracker.

    Attributes
    ----------
    motion_sigma_mm : float
        Standard deviation of a marker's unexplained motion from one frame to the next, mm.
    growth_sigma_mm : float
        Further standard deviation per missed frame, mm.
    max_missed : int
        A track not seen for more than this many frames ends.
    constant_velocity : bool
        Predict with the last velocity (else: the last position).
    gate_probability : float
        Probability mass of a track's 3D region for re-association (chi-square, 3 dof).
    min_views_new : int
        A confirmed track starts at once from a correspondence over this many views.
    two_view_tracks : bool
        Let unclaimed two-view points start tentative tracks.
    confirm_frames : int
        Consecutive measured frames that confirm a tentative track.
    correspondence : CorrespondenceConfig
        The correspondence analysis (``keep_unassociated`` is forced on).
    """

    motion_sigma_mm: float = 1.0
    growth_sigma_mm: float = 1.0
    max_missed: int = 8
    constant_velocity: bool = True
    gate_probability: float = 0.999
    min_views_new: int = 3
    two_view_tracks: bool = True
    confirm_frames: int = 5
    correspondence: CorrespondenceConfig = field(default_factory=CorrespondenceConfig)


@dataclass(eq=False)
class Track:
    """One marker followed over frames.

    Attributes
    ----------
    id : int
        Stable id, never reused.
    frames : list of int
        Frames where the track was measured.
    points : list of (3,) float64, mm, world frame
        Its measured positions at those frames.
    n_views : list of int
        Views of each measurement.
    missed : int
        Frames since it was last measured.
    active : bool
        False once it has been missed for more than ``max_missed`` frames.
    confirmed : bool
        False while a track started from two-view points is tentative.
    """

    id: int
    frames: list[int] = field(default_factory=list)
    points: list[np.ndarray] = field(default_factory=list)
    n_views: list[int] = field(default_factory=list)
    missed: int = 0
    active: bool = True
    confirmed: bool = True

    @property
    def first_frame(self) -> int:
        return self.frames[0]

    @property
    def last_frame(self) -> int:
        return self.frames[-1]

    @property
    def positions(self) -> np.ndarray:
        """(F, 3) float64, mm: positions from first to last frame, NaN where missed."""
        out = np.full((self.last_frame - self.first_frame + 1, 3), np.nan)
        out[np.array(self.frames) - self.first_frame] = np.array(self.points)
        return out

    @property
    def mean_position(self) -> np.ndarray:
        """(3,) float64, mm: mean of the measured positions (a reference position)."""
        return np.mean(np.array(self.points), axis=0)

    def predict(self, frame: int, constant_velocity: bool) -> np.ndarray:
        """(3,) float64, mm: predicted position at ``frame``."""
        last = self.points[-1]
        if constant_velocity and len(self.frames) >= 2:
            dt = self.frames[-1] - self.frames[-2]
            if dt > 0:
                v = (self.points[-1] - self.points[-2]) / dt
                return last + v * (frame - self.frames[-1])
        return last.copy()


class MeasurementTracker:
    """Nearest-neighbour tracking of the markers, confirmed by the correspondence analysis.

    Parameters
    ----------
    rig : Rig
    config : MeasurementTrackerConfig
    """

    def __init__(self, rig: Rig, config: MeasurementTrackerConfig | None = None) -> None:
        self.rig = rig
        self.config = config or MeasurementTrackerConfig()
        self._corr_cfg = replace(
            self.config.correspondence, keep_unassociated=True,
            two_view_unpredicted="unique" if self.config.two_view_tracks else "outside_third")
        self._tracks: list[Track] = []
        self._next_id: int = 0
        self._last_frame: int | None = None
        self._seen: list[Track] = []
        self.last_correspondences: Correspondences | None = None

    @property
    def tracks(self) -> list[Track]:
        """Every confirmed track, the ended ones included."""
        return [t for t in self._tracks if t.confirmed]

    @property
    def active_tracks(self) -> list[Track]:
        """Tracks still followed, tentative ones included."""
        return [t for t in self._tracks if t.active]

    def last_measurements(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points of confirmed tracks measured in the last frame.

        Returns
        -------
        points_world : (N, 3) float64, mm
        n_views : (N,) int64
        track_id : (N,) int64
        """
        seen = [t for t in self._seen if t.confirmed]
        if not seen:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
        return (np.array([t.points[-1] for t in seen]),
                np.array([t.n_views[-1] for t in seen], np.int64),
                np.array([t.id for t in seen], np.int64))

    def update(self, frame_index: int,
               detections_per_camera: Sequence[Detections | np.ndarray]) -> list[Track]:
        """Process one frame.

        Parameters
        ----------
        frame_index : int
            Increasing frame number.
        detections_per_camera : sequence of C Detections or (n_c, 2) float64 arrays, px

        Returns
        -------
        list of Track: the tracks measured in this frame.
        """
        cfg = self.config
        if self._last_frame is not None and frame_index <= self._last_frame:
            raise VisionError(f"frame {frame_index} does not follow frame {self._last_frame}")
        alive = self.active_tracks
        if alive:
            pred = np.array([t.predict(frame_index, cfg.constant_velocity) for t in alive])
            gap = np.array([frame_index - t.last_frame for t in alive], np.float64)
            var = cfg.motion_sigma_mm**2 * gap**2 + cfg.growth_sigma_mm**2 * (gap - 1) ** 2
            var = np.maximum(var, cfg.motion_sigma_mm**2)
            cov = var[:, None, None] * np.eye(3)
            corr = find_correspondences(self.rig, detections_per_camera, self._corr_cfg,
                                        predicted=pred, predicted_cov=cov)
        else:
            pred = np.zeros((0, 3))
            cov = np.zeros((0, 3, 3))
            corr = find_correspondences(self.rig, detections_per_camera, self._corr_cfg)
        self.last_correspondences = corr
        claimed = np.zeros(len(alive), bool)
        owner = np.full(len(corr), -1)
        for n, lm in enumerate(corr.landmark):
            if lm >= 0:
                owner[n] = lm
                claimed[lm] = True
        # re-associate unclaimed tracks with unclaimed reconstructions by 3D nearest neighbour
        free = np.flatnonzero(owner < 0)
        if free.size and (~claimed).any():
            g = _chi2_quantile(cfg.gate_probability, 3)
            cand: list[tuple[float, int, int]] = []
            for t_idx in np.flatnonzero(~claimed):
                ti = int(t_idx)
                S = cov[ti] + corr.cov[free]
                d = corr.points_world[free] - pred[ti]
                m2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(S), d)
                for k in np.flatnonzero(m2 <= g):
                    cand.append((float(m2[k]), ti, int(free[k])))
            for _, t_i, n_i in sorted(cand):
                if claimed[t_i] or owner[n_i] >= 0:
                    continue
                claimed[t_i] = True
                owner[n_i] = t_i
        seen: list[Track] = []
        for n in range(len(corr)):
            if owner[n] >= 0:
                tr = alive[owner[n]]
            elif corr.n_views[n] >= cfg.min_views_new or cfg.two_view_tracks:
                tr = Track(id=-1, confirmed=bool(corr.n_views[n] >= cfg.min_views_new))
                self._tracks.append(tr)
            else:
                continue
            tr.frames.append(frame_index)
            tr.points.append(corr.points_world[n].copy())
            tr.n_views.append(int(corr.n_views[n]))
            tr.missed = 0
            if not tr.confirmed and (corr.n_views[n] >= cfg.min_views_new
                                     or _consecutive(tr.frames) >= cfg.confirm_frames):
                tr.confirmed = True
            if tr.confirmed and tr.id < 0:
                tr.id = int(self._next_id)
                self._next_id += 1
            seen.append(tr)
        for t_j, tr in enumerate(alive):
            if not claimed[t_j]:
                tr.missed = frame_index - tr.last_frame
                if tr.missed > cfg.max_missed or not tr.confirmed:
                    tr.active = False
        self._tracks = [t for t in self._tracks if t.active or t.confirmed]
        self._last_frame = frame_index
        self._seen = seen
        return [t for t in seen if t.confirmed]


def _consecutive(frames: list[int]) -> int:
    """Length of the run of consecutive frames at the end of ``frames``."""
    n = 1
    while n < len(frames) and frames[-n - 1] == frames[-n] - 1:
        n += 1
    return n


def track_recording(recording: Recording, frames: Iterable[int] | None = None, *,
                    detector: MarkerDetector | None = None,
                    config: MeasurementTrackerConfig | None = None) -> MeasurementTracker:
    """Whole-image detection and measurement-based tracking over frames of a recording.

    Parameters
    ----------
    recording : Recording
    frames : iterable of int or None
        Increasing frame indices; all frames when None.
    detector : MarkerDetector or None
        Built from the recording's cameras and marker spec when None.
    config : MeasurementTrackerConfig or None

    Returns
    -------
    MeasurementTracker with its ``tracks``.
    """
    rig = detector.rig if detector is not None else Rig(list(recording.cameras))
    det = detector or MarkerDetector(rig, recording.markers)
    tracker = MeasurementTracker(rig, config)
    for k in range(recording.frame_count) if frames is None else frames:
        tracker.update(int(k), det.detect(recording.images(int(k))))
    return tracker
