"""Tracking 3D point tracks (:class:`core.data.tracks.PointTracks`) instead of a recording.

Other rigs and the literature share heart motion as the 3D positions of a few surface points
per frame. :class:`PointTrackSession` tracks them with the same loop as a recording
(:func:`core.tracking.loop.track_frame`, the same state, rewind and occlusions); only the
measurements differ: no cameras, each landmark is one of the input's points and its
measurement on a frame is the input's position (NaN: not measured, or withheld by an
occlusion). There is no pressure, so the model is driven by the latent load
(:mod:`core.tracking.latent_session`).

- **Landmarks** are the input's points, in the input's order; ``estimates()`` gives them the
  input's point ids as ``landmark_id``. No marker joins later (there are no images to find
  one in).
- **The model** is built on the points' rest positions (their mean over the initialization
  window) as for a recording's markers, with one difference: the intervention area is their
  convex hull grown by :data:`HULL_GROWTH` around their centre (:func:`grown_hull`), so that
  every point lies inside the patch. On a recording the outer markers lie on the hull's
  border, where the Robin boundary holds the wall; with as few as four points (the
  phantom) every point is such a corner: the patch would be a flat quad whose corners
  hardly move, and the moving least squares fit at a corner has too few nodes around it (it
  failed to build on some of the phantom's windows). Grown, the patch is a larger quad with
  the four points inside it, its finite elements spread over it. Where the model cannot
  be built even on that (three points close together and one far off: a sliver of a
  hull), the patch is round, around the points (:func:`build_point_model`; the report's
  ``patch`` says which). What the model's states do
  not explain of each point's motion, its periodic part, is read off the load's
  oscillators (``build_latent_run(readout=True)``). The carrier motion (the patch moving
  with the whole heart, twelve affine modes) needs :data:`MIN_CARRIER_POINTS` points; with
  fewer it is left out. The outward normal, which a rig takes from where its cameras are,
  is the points' plane normal turned towards the origin of the coordinates (where a camera
  frame has its camera); a point set centred on the origin takes +z.
- **Neighbours**: what the model and the oscillators leave unexplained is shared between
  the points (on the phantom their z innovations correlate with 0.7-0.8), so a point that is
  not measured takes its share of the measured ones' innovations on the same frame, learnt
  as the points' joint innovation covariance over the replayed window
  (:mod:`core.tracking.spatial`).
- **The measurement noise** (no images, so no reprojection residuals) is each coordinate's
  variance around its smoothed course over the window, the rig's noise floor
  (:func:`core.tracking.identify.pressure_noise_variance`, the same estimator), unless
  ``measurement_noise_mm2`` is set; the filter's covariance adds the model's error, scaled,
  on a long window, by what predicts the window's second half best
  (:meth:`PointTrackSession._begin_with_best_scale`).
- **The window**: ``init_frames`` where given, else the first beats found in the motion
  (:func:`core.tracking.latent_session.latent_window`); every point must be measured on
  ``min_track_coverage`` of it (:func:`core.data.tracks.check_window`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np

from core.data.estimates import TrackerEstimates
from core.data.tracks import PointTracks, check_window
from core.errors import ModelError, TrackingError
from core.model.state_space import HeartModel
from core.tracking.config import TrackingConfig
from core.tracking.history import RunHistory
from core.tracking.identify import identify_all, pressure_noise_variance
from core.tracking.initialization import (
    InitializationReport,
    ProgressCallback,
    TrackCollection,
    elapsed,
)
from core.tracking.latent_session import (
    build_latent_run,
    identify_in,
    latent_window,
    probe_frames,
)
from core.tracking.loop import LoopContext
from core.tracking.occlusion import FrameRange, PointOcclusion
from core.tracking.session import TrackingSession
from core.tracking.spatial import fit_spatial_residual
from core.tracking.system import step_inputs

__all__ = ["HULL_GROWTH", "MIN_CARRIER_POINTS", "PointTrackSession", "build_point_model",
           "grown_hull", "normal_hint_from_points", "round_patch", "run_tracks", "tracks_metrics",
           "tracks_noise_mm2"]

HULL_GROWTH = 0.25
"""The patch of point tracks is the hull of the points grown by this share of their distance
from the centre (see the module docstring)."""

MIN_CARRIER_POINTS = 6
"""Fewest points for the carrier motion's affine modes (core.model.carrier.fit_carrier)."""


MEASUREMENT_SCALES = (1.0, 0.3, 0.1, 0.03)
"""Candidate scales of the identified measurement covariance of point tracks
(:meth:`PointTrackSession._begin_with_best_scale`)."""
MIN_SCALE_WINDOW_FRAMES = 200
"""The scale is chosen on windows of at least this many frames only (half of them judged):
on the phantom's default window (50 frames) the 25 judged chose 0.03, and the one-step error
of the frames after it rose from 0.236 to 0.299 mm."""


def normal_hint_from_points(points_mm: np.ndarray) -> np.ndarray:
    """(3,) unit vector: the points' plane normal (least-variance axis), towards the origin
    of the coordinates (+z where the points' centre is at the origin)."""
    P = np.asarray(points_mm, np.float64).reshape(-1, 3)
    c = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - c, full_matrices=True)
    n = Vt[-1]
    towards = -c if np.linalg.norm(c) > 1e-9 else np.array([0.0, 0.0, 1.0])
    return n if n @ towards >= 0 else -n


def grown_hull(points_mm: np.ndarray, growth: float | None = None) -> np.ndarray:
    """(L, 3) mm: the points moved away from their centre by ``growth`` (default
    :data:`HULL_GROWTH`) of their distance: the patch built on them holds every point
    inside."""
    g = HULL_GROWTH if growth is None else float(growth)
    c = points_mm.mean(axis=0)
    return c + (1.0 + g) * (points_mm - c)


ROUND_PATCH_VERTICES = 12
"""Vertices of the round patch (:func:`round_patch`)."""


def round_patch(points_mm: np.ndarray, growth: float | None = None) -> np.ndarray:
    """(V + L, 3) mm: a regular polygon on the points' plane around their centre, of radius
    ``1 + growth`` times the farthest point's distance in that plane, and the points
    themselves (for the surface fit): a patch that is as wide every way, whatever the
    points' layout."""
    g = HULL_GROWTH if growth is None else float(growth)
    P = np.asarray(points_mm, np.float64).reshape(-1, 3)
    c = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - c, full_matrices=True)
    plane = Vt[:2]
    q = (P - c) @ plane.T
    radius = (1.0 + g) * float(np.sqrt((q**2).sum(axis=1)).max())
    th = 2.0 * np.pi * np.arange(ROUND_PATCH_VERTICES) / ROUND_PATCH_VERTICES
    ring = c + radius * (np.cos(th)[:, None] * plane[0] + np.sin(th)[:, None] * plane[1])
    return np.vstack([ring, P])


def build_point_model(refs: np.ndarray, cfg: TrackingConfig, dt_s: float, where: object
                      ) -> tuple[HeartModel, str]:
    """The model on the points' patch: their grown hull (:func:`grown_hull`), or where the
    model cannot be built on it, a round patch around them (:func:`round_patch`). Three
    points close together and one far off make the hull a sliver a few node columns wide,
    over which the moving least squares fit has nodes in a line and fails; the round patch
    is as wide every way.

    Returns
    -------
    the model, and which patch ("hull" or "round")

    Raises
    ------
    TrackingError
        The model fails on both patches.
    """
    normal = normal_hint_from_points(refs)
    kw = dict(normal_hint=normal, wall_thickness_mm=cfg.wall_thickness_mm,
              layout=cfg.model_layout, dt_s=dt_s)
    try:
        return HeartModel.build(grown_hull(refs), **kw), "hull"
    except ModelError as first:
        try:
            return HeartModel.build(round_patch(refs), **kw), "round"
        except ModelError as e:
            raise TrackingError(
                f"{where}: no model could be built on the points' patch ({first}; on a round "
                f"patch around them: {e}); check that the points are distinct surface "
                "points") from None


def tracks_noise_mm2(Y: np.ndarray) -> float:
    """Variance of one coordinate of a measured point, mm^2: the mean over the coordinates
    of their variance around the smoothed course (NaN-free stretches only)."""
    T, L, _ = Y.shape
    out = []
    for j in range(L):
        for c in range(3):
            y = Y[:, j, c]
            ok = np.isfinite(y)
            if ok.sum() >= 8:
                out.append(pressure_noise_variance(np.interp(np.arange(T), np.flatnonzero(ok),
                                                             y[ok])))
    return float(max(np.mean(out), 1e-6)) if out else 0.01


class PointTrackSession(TrackingSession):
    """Physics-based tracking of 3D point tracks (the module docstring says how).

    Parameters
    ----------
    tracks : PointTracks
        The input (see :func:`core.data.tracks.load_tracks`).
    config : TrackingConfig
        ``load`` must be "auto" or "latent" (the input has no pressure).
    history_frames : int or None
        As :class:`~core.tracking.session.TrackingSession`.

    Raises
    ------
    TrackingError
        ``load="pressure"``.
    """

    def __init__(self, tracks: PointTracks, config: TrackingConfig | None = None, *,
                 history_frames: int | None = None) -> None:
        self.tracks = tracks
        self.config = cfg = config or TrackingConfig()
        where = tracks.source if tracks.source is not None else "the point tracks"
        if cfg.load == "pressure":
            raise TrackingError(f"{where}: point tracks have no pressure signal; track them "
                                "with the load 'latent' or 'auto' (--load latent)")
        self.load = "latent"
        self.recording = None  # type: ignore[assignment]
        self.rig = None  # type: ignore[assignment]
        self.detector = None  # type: ignore[assignment]
        self.corr_config = None  # type: ignore[assignment]
        self.time_s = np.asarray(tracks.time_s, np.float64)
        self.dt_s = 1.0 / float(tracks.fps)
        self.forecast = None
        T = tracks.frame_count
        self.pressure_kpa = np.full(T, np.nan)
        self.input_kpa = np.zeros(T)
        self.latent = None
        # the measurements the loop reads (landmark j = the input's point j); writable, so
        # that an online caller can give each frame's as it comes (:meth:`give`)
        self._positions = np.array(tracks.positions, np.float64)
        self._init_common(history_frames)

    @property
    def frame_count(self) -> int:
        return self.tracks.frame_count

    @property
    def point_ids(self) -> np.ndarray:
        """(L,) int64: the input's point ids, in landmark order."""
        return np.asarray(self.tracks.point_id, np.int64)

    def _where(self) -> object:
        return self.tracks.source if self.tracks.source is not None else "the point tracks"

    def _initialize(self, progress: ProgressCallback | None) -> InitializationReport:
        cfg = self.config
        t0 = time.perf_counter()
        T = self.frame_count
        where = self._where()
        load_ident = None
        if cfg.init_frames is not None:
            a, b = cfg.init_frames
            if b > T:
                raise TrackingError(f"{where}: the initialization window {a}:{b} ends after "
                                    f"the last frame ({T - 1})")
        else:
            probe = probe_frames(cfg.init_beats, self.dt_s, T)
            (a, b), load_ident = latent_window(self._positions[:probe], self.dt_s,
                                               cfg.init_beats, where)
            if b < probe:
                load_ident = None
        check_window(self.tracks, a, b, cfg.min_track_coverage)
        Y = self._positions[a:b].copy()
        refs = np.nanmean(Y, axis=0)
        timings: dict[str, float] = {}
        t1 = time.perf_counter()
        model, patch = build_point_model(refs, cfg, self.dt_s, where)
        timings["model"] = elapsed(t1)
        if progress is not None:
            progress(0.3, "identifying the model parameters")
        if load_ident is None:
            load_ident = identify_in(Y, self.dt_s, where)
        inputs = step_inputs(load_ident.pseudo_load_kpa, cfg.pressure_hold)
        icfg = cfg if cfg.measurement_noise_mm2 is not None else dataclasses.replace(
            cfg, measurement_noise_mm2=tracks_noise_mm2(Y))
        if refs.shape[0] < MIN_CARRIER_POINTS and cfg.carrier_motion:
            icfg = dataclasses.replace(icfg, carrier_motion=False)
        # no images: no reprojection residuals, no triangulation covariances
        col = TrackCollection(tracker=None, frames=range(a, b))  # type: ignore[arg-type]
        ident = identify_all(model, inputs, Y, col, icfg, None)  # type: ignore[arg-type]
        timings.update(ident.timings_s)
        self.model = ident.model
        self._affine_identified_mm2 = ident.affine_noise_mm2
        self.system = ident.system
        self.latent = build_latent_run(load_ident, ident, ident.model, Y, (a, b), None,
                                       cfg.pressure_hold, readout=True)
        ident.report["latent_load"] = self.latent.summary()
        ident.report["patch"] = patch
        self._context = LoopContext(None, None, None, None, self._measure_cfg, ident.system,
                                    self.input_kpa, self.time_s, None, self.occlusions,
                                    self.history, self._lost_after, self.latent,
                                    self._positions)
        L = refs.shape[0]
        report = InitializationReport(
            window=(a, b), track_ids=self.point_ids.copy(), references_mm=refs,
            rest_mm=ident.rest_mm, measurements_mm=Y,
            measurement_views=np.where(np.isfinite(Y[..., 0]), 3, 0).astype(np.int64),
            rejected_tracks=0, params=ident.model.params, identification=ident.report,
            pixel_sigma_px=float("nan"), measurement_cov_mm2=ident.measurement_cov_mm2,
            process_noise_kpa2=ident.process_noise_kpa2, state_noise_mm2=ident.state_noise_mm2,
            affine_noise_mm2=ident.affine_noise_mm2, timings_s=timings,
        )
        assert report.references_mm.shape == (L, 3)
        if cfg.measurement_noise_mm2 is None and b - a >= MIN_SCALE_WINDOW_FRAMES:
            report = self._begin_with_best_scale(report, t0)
        else:
            self._begin_tracking(report, t0, None)
        self._learn_neighbours(a, b)
        if progress is not None:
            progress(1.0, "tracking")
        return report

    def _begin_with_best_scale(self, report: InitializationReport, t0: float
                               ) -> InitializationReport:
        """Begin tracking with the measurement covariance scaled by the one of
        :data:`MEASUREMENT_SCALES` whose filter predicts the window's second half best, one
        step ahead (each replayed from the window's start on a fresh loop state; the best
        replay is kept, not run again). Returns the report begun with.

        On windows of :data:`MIN_SCALE_WINDOW_FRAMES` frames or more. The identified
        covariance holds the model's error before the load's read-out, which
        then explains most of it: the filter would lean on its oscillators more than the
        motion warrants (how much more depends on how regular the beat is). Identified on
        frames 0-599, the phantom's point 3 took 0.1 (one-step error 0.058 -> 0.055 mm,
        bridge 0.057 -> 0.054 mm).
        """
        a, b = report.window
        Y = self._positions[a:b]
        half = (b - a) // 2
        errors: list[float] = []
        best: tuple[float, tuple[object, ...]] | None = None
        for scale in MEASUREMENT_SCALES:
            self._fresh_loop()
            trial = dataclasses.replace(report,
                                        measurement_cov_mm2=report.measurement_cov_mm2 * scale)
            self._begin_tracking(trial, t0, None)
            est = self.history.to_estimates(frame_count=self.frame_count, times_s=self.time_s)
            e = np.linalg.norm(est.prediction[a + half:b] - Y[half:], axis=2)
            errors.append(float(np.nanmean(e)) if np.isfinite(e).any() else np.inf)
            if best is None or errors[-1] < best[0]:
                best = (errors[-1], (self._loop, self.history, self._context, self.report,
                                     self._initial_snapshot))
        assert best is not None and self.report is not None
        (self._loop, self.history, self._context, self.report,
         self._initial_snapshot) = best[1]  # type: ignore[assignment]
        chosen = MEASUREMENT_SCALES[int(np.argmin(errors))]
        self.report.identification["measurement_scale"] = {
            "chosen": chosen,
            "window_one_step_mm": dict(zip(map(str, MEASUREMENT_SCALES),
                                           (round(x, 5) for x in errors), strict=True))}
        return self.report

    def _fresh_loop(self) -> None:
        """An empty loop state and history (a trial replay of the window is forgotten)."""
        self.history = RunHistory(max_frames=self.history.max_frames)
        self._loop = self._empty_loop_state()
        self._snapshots.clear()
        assert self._context is not None
        self._context = dataclasses.replace(self._context, history=self.history)

    def _learn_neighbours(self, a: int, b: int) -> None:
        """The points' joint innovations over the replayed window (after its first tenth,
        the filter settling): what a measured point's innovation tells of an unseen one's
        (:mod:`core.tracking.spatial`), from the next frame on."""
        assert self.latent is not None and self._context is not None
        est = self.history.to_estimates(frame_count=self.frame_count, times_s=self.time_s)
        innovations = self._positions[a:b] - est.prediction[a:b]
        spatial = fit_spatial_residual(np.arange(self._positions.shape[1]),
                                       innovations[(b - a) // 10:])
        self.latent = dataclasses.replace(self.latent, spatial=spatial)
        self._context = dataclasses.replace(self._context, latent=self.latent)

    # ------------------------------------------------------------------ the input online

    def give(self, k: int, positions_mm: np.ndarray) -> None:
        """Set frame ``k``'s measured positions (L, 3) mm, NaN where not measured, before it
        is tracked (for a caller that receives the frames one by one)."""
        with self._lock:
            if k <= self.frame:
                raise TrackingError(f"frame {k} is tracked already (up to {self.frame})")
            self._positions[k] = np.asarray(positions_mm, np.float64).reshape(-1, 3)

    # ------------------------------------------------------------------ occlusions

    def occlude(self, frames: FrameRange, cameras: Sequence[int] = ()) -> int | None:
        if cameras:
            raise TrackingError("point tracks have no cameras: occlude all points, or some "
                                "with occlude_points")
        return super().occlude(frames)

    def occlude_points(self, occlusion: PointOcclusion) -> int | None:
        """Withhold some points (the input's ids) over a frame range; frames tracked already
        are tracked again (as :meth:`occlude`)."""
        with self._lock:
            self.tracks.require_points(occlusion.point_ids,
                                       what=f"the point occlusion {occlusion}")
            self._require_tracking()
            frames = occlusion.frames
            again = self._go_back_for(frames)
            for pid in occlusion.point_ids:
                self.occlusions.add_landmark(self.tracks.column_of(pid), frames)
            return again

    def withheld(self) -> np.ndarray:
        """(T, L) bool: the (frame, point) measurements the occlusions set now withhold
        (every point on a total occlusion's frames, some on a point occlusion's)."""
        with self._lock:
            T, L = self.frame_count, self.tracks.point_count
            out = np.zeros((T, L), bool)
            for r in self.occlusions.total:
                out[r.start:min(r.stop, T)] = True
            for j, ranges in self.occlusions.landmarks.items():
                if 0 <= j < L:
                    for r in ranges:
                        out[r.start:min(r.stop, T), j] = True
            return out

    def describe_occlusions(self) -> str:
        """The occlusions set now, in the input's point ids: ``"all 100:180, point 3
        600:700"`` (``"none"``)."""
        with self._lock:
            parts = [f"all {r}" for r in self.occlusions.total]
            parts += [f"point {int(self.tracks.point_id[j])} {r}"
                      for j, rs in sorted(self.occlusions.landmarks.items()) for r in rs]
            return ", ".join(parts) if parts else "none"

    def input_positions(self, k: int) -> np.ndarray:
        """(L, 3) float64, mm: the input's positions of frame ``k`` (withheld ones too; NaN
        where the input has none), in landmark order."""
        with self._lock:
            return self._positions[int(k)].copy()

    def metrics(self) -> dict[str, object]:
        """:func:`tracks_metrics` of the frames tracked so far, against the input's own
        measurements, with the occlusions set now (the bridging error is the estimate's on
        the withheld measurements)."""
        with self._lock:
            tracks = dataclasses.replace(self.tracks, positions=self._positions)
            return tracks_metrics(self.estimates(), tracks, self.withheld())

    # ------------------------------------------------------------------ no images

    def add_landmark_from_pixel(self, camera: int, pixel_xy: object, *,
                                frame: int | None = None, source: str = "user") -> int:
        raise TrackingError("point tracks have no images: their landmarks are the input's "
                            "points")

    def add_landmark_from_point(self, point_mm: np.ndarray, *, source: str = "user") -> int:
        raise TrackingError("point tracks have no images: their landmarks are the input's "
                            "points")

    # ------------------------------------------------------------------ outputs

    def estimates(self) -> TrackerEstimates:
        """The run so far, ``landmark_id`` the input's point ids."""
        with self._lock:
            est = self.history.to_estimates(frame_count=self.frame_count, times_s=self.time_s)
            return dataclasses.replace(est, landmark_id=self.point_ids[est.landmark_id])


# ---------------------------------------------------------------------------- a whole run


def _stats(err: np.ndarray) -> dict[str, float | int | None]:
    e = err[np.isfinite(err)]
    if not e.size:
        return {"n": 0, "mean": None, "rms": None, "p95": None}
    return {"n": int(e.size), "mean": float(e.mean()), "rms": float(np.sqrt(np.mean(e**2))),
            "p95": float(np.percentile(e, 95))}


def tracks_metrics(est: TrackerEstimates, tracks: PointTracks, withheld: np.ndarray
                   ) -> dict[str, object]:
    """Errors against the input's own measurements (mm, 3D).

    Parameters
    ----------
    est : the run's estimates (``landmark_id`` = the input's point ids, in its order)
    tracks : the input
    withheld : (T, M) bool: the (frame, point) measurements the run did not see

    Returns
    -------
    dict, JSON-ready: ``bridging_error_mm`` (the estimate on withheld, measured entries;
    overall and per point), ``one_step_prediction_error_mm`` (the tracker's one-step
    prediction on the tracked frames' seen measurements) beside ``hold_last`` (the last
    seen measurement) on the same entries.
    """
    Y = np.asarray(tracks.positions, np.float64)
    measured = tracks.measured
    tracked = (est.phase == 1)[:, None]
    hidden = withheld & measured & tracked
    seen = measured & ~withheld & tracked
    bridge = np.linalg.norm(est.estimate - Y, axis=2)
    pred = np.linalg.norm(est.prediction - Y, axis=2)
    # hold: the last measurement the tracker saw before each frame
    shown = np.where((measured & ~withheld)[..., None], Y, np.nan)
    hold = np.full_like(Y, np.nan)
    last = np.full(Y.shape[1:], np.nan)
    for k in range(Y.shape[0]):
        hold[k] = last
        ok = np.isfinite(shown[k, :, 0])
        last[ok] = shown[k, ok]
    held = np.linalg.norm(hold - Y, axis=2)
    ids = [int(i) for i in tracks.point_id]
    return {
        "withheld_measurements": int(hidden.sum()),
        "bridging_error_mm": {**_stats(bridge[hidden]),
                              "per_point_mean": {str(i): _stats(bridge[:, j][hidden[:, j]])
                                                 ["mean"] for j, i in enumerate(ids)}},
        "bridging_hold_last_mm": _stats(held[hidden]),
        "one_step_prediction_error_mm": {
            "physics_based": {**_stats(pred[seen]),
                              "per_point_mean": {str(i): _stats(pred[:, j][seen[:, j]])
                                                 ["mean"] for j, i in enumerate(ids)}},
            "hold_last": _stats(held[seen]),
        },
    }


def run_tracks(tracks: PointTracks, config: TrackingConfig | None = None, *,
               occlusions: Sequence[FrameRange] = (),
               point_occlusions: Sequence[PointOcclusion] = (),
               progress: object = None) -> tuple[TrackerEstimates, InitializationReport,
                                                 dict[str, object]]:
    """Initialize on point tracks, track to the end with the given occlusions, evaluate
    against the input's own measurements (:func:`tracks_metrics`).

    Raises
    ------
    TrackingError, RecordingError
        An occlusion outside the frames or naming an unknown point, a window with a point
        measured too rarely, ...
    """
    T = tracks.frame_count
    for r in [*occlusions, *(p.frames for p in point_occlusions)]:
        if r.stop > T:
            raise TrackingError(f"occlusion {r}: the tracks have {T} frames (0..{T - 1})")
    for p in point_occlusions:
        tracks.require_points(p.point_ids, what=f"--occlude-points {p}")
    session = PointTrackSession(tracks, config)
    for r in occlusions:
        session.occlusions.add_total(r)
    for p in point_occlusions:
        for pid in p.point_ids:
            session.occlusions.add_landmark(tracks.column_of(pid), p.frames)
    t0 = time.perf_counter()
    report = session.start_initialization()
    init_s = time.perf_counter() - t0
    totals: list[float] = []
    first = session.frame
    while not session.finished:
        res = session.step()
        totals.append(res.timings_ms.get("total", float("nan")))
        if callable(progress):
            progress(session.frame - first, T - 1 - first)
    est = session.estimates()
    withheld = np.zeros((T, tracks.point_count), bool)
    for r in occlusions:
        withheld[r.start:r.stop] = True
    for p in point_occlusions:
        for pid in p.point_ids:
            withheld[p.frames.start:p.frames.stop, tracks.column_of(pid)] = True
    metrics = tracks_metrics(est, tracks, withheld)
    metrics["initialization"] = report.summary()
    metrics["initialization_s"] = init_s
    metrics["time_per_frame_ms"] = {
        "median": float(np.median(totals)) if totals else None,
        "p99": float(np.percentile(totals, 99)) if totals else None}
    metrics["occlusions"] = [str(r) for r in occlusions] + [str(p) for p in point_occlusions]
    return est, report, metrics
