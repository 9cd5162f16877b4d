"""What a tracking session's frames look like: overlays, 3D shapes, plot series, metrics.

:class:`SessionAnnotator` is the session's frame annotator; the rest are pure functions of
the session's outputs (:class:`core.tracking.session.FrameResult`,
:class:`core.tracking.history.FrameRecord`); the app's tracking panel
(:mod:`app.viewer.tracking_panel`) sends their results to the browser.

Choices made here (display only; the tracker itself is not affected):

- A frame processed by the physics-based loop is drawn from its ``FrameResult``: search
  windows (squares), detections (crosses), and the landmarks' projected predictions with
  their projected ``n_sigma`` covariance ellipses, coloured by state. A frame of the
  initialization window (replayed from the measurement-based tracks, no camera views) is
  drawn from its record: the estimates projected into each camera, without ellipses.
- The patch surface is coloured by the magnitude of the displacement of the landmarks from
  their reference positions, interpolated to the mesh vertices by inverse-distance
  weighting (power 2): the filter's state lives in a reduced basis the app does not
  evaluate, and the landmarks are where the displacement is actually estimated.
- Truth and errors are core's (:mod:`core.data.evaluation`): landmarks are matched to true
  markers and the errors computed exactly as for ``metrics.json``, over the frames the
  session has processed so far; the Metrics tab shows those figures, the plots the matched
  marker's truth.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from app.viewer.overlay import (
    STATUS_COLORS_BGR,
    FrameAnnotations,
    OverlayLayer,
    landmark_layers,
    project_points,
)
from core.data import CameraCalibration, GroundTruth, Recording
from core.data.estimates import TrackerEstimates
from core.data.evaluation import evaluate_so_far
from core.tracking import FrameRecord, FrameResult, TrackingSession

STATE_COLORS_RGB: dict[str, tuple[int, int, int]] = {
    s: (c[2], c[1], c[0]) for s, c in STATUS_COLORS_BGR.items()
}
"""3D colour of a landmark by tracking state, RGB (the overlay colours)."""

WINDOW_BGR = (230, 230, 230)
DETECTION_BGR = (255, 0, 255)
OCCLUDED_TEXT = "OCCLUDED - prediction only"


def record_states(record: FrameRecord) -> list[str]:
    """States of a stored record's landmarks: measured ("tracked") or not ("predicted")."""
    return ["tracked" if np.isfinite(m[0]) else "predicted" for m in record.measurement]


def result_annotations(
    result: FrameResult,
    *,
    n_sigma: float = 3.0,
    windows: bool = True,
    detections: bool = True,
) -> FrameAnnotations:
    """Camera overlays of a frame processed by the physics-based loop.

    Parameters
    ----------
    result : FrameResult
        The frame; its ``outcome.views`` give each camera's detections and projections.
    n_sigma : float
        Size of the prediction ellipses, standard deviations.
    windows, detections : bool
        Draw the search windows, the detected marker centres.

    Returns
    -------
    FrameAnnotations
        Layers per camera, and a banner on every camera whose image was withheld (all of
        them on a totally occluded frame).
    """
    assert result.outcome is not None
    ids = [int(i) for i in result.record.landmark_id]
    per_cam: list[tuple[OverlayLayer, ...]] = []
    banners: dict[int, str] = {}
    for c, view in enumerate(result.outcome.views):
        layers: list[OverlayLayer] = []
        if windows and not view.blocked and len(view.predicted_px):
            layers.append(OverlayLayer(view.predicted_px, WINDOW_BGR, "square",
                                       radius_px=float(view.window_radius_px), absolute=True))
        if detections and len(view.detections_px):
            layers.append(OverlayLayer(view.detections_px, DETECTION_BGR, "cross",
                                       radius_px=5.0))
        if ids:
            layers.extend(landmark_layers(view.predicted_px, view.predicted_cov_px, ids,
                                          result.states, n_sigma=n_sigma))
        if view.blocked or result.record.occluded:
            banners[c] = OCCLUDED_TEXT
        per_cam.append(tuple(layers))
    return FrameAnnotations(cameras=tuple(per_cam), banners=banners)


def record_annotations(record: FrameRecord, cameras: Sequence[CameraCalibration],
                       states: Sequence[str] | None = None) -> FrameAnnotations:
    """Camera overlays of a stored frame without camera views: projected estimates."""
    ids = [int(i) for i in record.landmark_id]
    st = list(states) if states is not None else record_states(record)
    per_cam = tuple(landmark_layers(project_points(cam, record.estimate), None, ids, st)
                    if ids else () for cam in cameras)
    banners = {c: OCCLUDED_TEXT for c in range(len(cameras))} if record.occluded else {}
    return FrameAnnotations(cameras=per_cam, banners=banners)


# ---------------------------------------------------------------------- 3D


def ellipsoid_axes(covariances_mm2: np.ndarray, n_sigma: float = 3.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Orientation and half axes of the ``n_sigma`` ellipsoids of 3x3 covariances.

    Parameters
    ----------
    covariances_mm2 : (L, 3, 3) float64, mm^2
        Covariances (symmetrized; negative eigenvalues clipped to 0).
    n_sigma : float
        Size in standard deviations.

    Returns
    -------
    wxyz : (L, 4) float64
        Rotation of a unit sphere's axes onto the principal axes (scalar first).
    half_axes_mm : (L, 3) float64, mm
        ``n_sigma * sqrt(eigenvalue)`` along the rotated x, y, z axes.
    """
    import viser.transforms as vtf

    cov = np.asarray(covariances_mm2, np.float64).reshape(-1, 3, 3)
    w, v = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    det = np.linalg.det(v)
    v[:, :, 2] *= np.where(det < 0, -1.0, 1.0)[:, None]  # proper rotations
    wxyz = np.asarray(vtf.SO3.from_matrix(v).wxyz).reshape(-1, 4)  # batched over L
    return wxyz, n_sigma * np.sqrt(np.clip(w, 0.0, None))


def idw_displacement(targets_mm: np.ndarray, points_mm: np.ndarray,
                     displacement_mm: np.ndarray, power: float = 2.0) -> np.ndarray:
    """Inverse-distance-weighted interpolation of point displacements.

    Parameters
    ----------
    targets_mm : (V, 3) float64, mm
        Where to interpolate (e.g. mesh vertices).
    points_mm : (L, 3) float64, mm
        Where the displacement is known; rows with a non-finite displacement are ignored.
    displacement_mm : (L, 3) float64, mm
        The known displacements.
    power : float
        Weight ``1 / d^power``.

    Returns
    -------
    (V, 3) float64, mm
        Interpolated displacements; exact at a target that coincides with a point; zeros
        when no point has a finite displacement.
    """
    tgt = np.asarray(targets_mm, np.float64).reshape(-1, 3)
    pts = np.asarray(points_mm, np.float64).reshape(-1, 3)
    disp = np.asarray(displacement_mm, np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(disp), axis=1) & np.all(np.isfinite(pts), axis=1)
    if not ok.any():
        return np.zeros_like(tgt)
    pts, disp = pts[ok], disp[ok]
    d = np.linalg.norm(tgt[:, None, :] - pts[None, :, :], axis=2)
    w = 1.0 / np.maximum(d, 1e-9) ** power
    return (w @ disp) / w.sum(axis=1, keepdims=True)


def magnitude_colors(values: np.ndarray, vmax: float) -> np.ndarray:
    """(N, 3) uint8 RGB colours (viridis) of ``values`` on the scale ``0 .. vmax``."""
    v = np.asarray(values, np.float64).reshape(-1)
    t = np.clip(np.nan_to_num(v / max(vmax, 1e-9)), 0.0, 1.0)
    lut = cv2.applyColorMap(np.round(t * 255).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)
    return lut.reshape(-1, 3)[:, ::-1].copy()


def band_colors(n_bands: int) -> np.ndarray:
    """(n_bands, 3) uint8 RGB: the colour of each band of :func:`displacement_bands` (the
    scale's colour at the band's middle)."""
    return magnitude_colors((np.arange(n_bands) + 0.5) / n_bands, 1.0)


def displacement_bands(vertices_mm: np.ndarray, faces: np.ndarray, magnitude_mm: np.ndarray,
                       vmax_mm: float, n_bands: int
                       ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split a mesh into bands of its faces' displacement, each a mesh of its own.

    A face belongs to band ``floor(n_bands * m / vmax_mm)`` (clipped to the last band), ``m``
    the mean magnitude of its vertices. Each band keeps only the vertices its faces use.
    A browser draws the bands as meshes of one colour each (:func:`band_colors`) whose
    vertices it updates in place, where a mesh with per-vertex colours would be a new model
    to parse and a new material every frame.

    Parameters
    ----------
    vertices_mm : (V, 3) float64, mm
    faces : (F, 3) int
    magnitude_mm : (V,) float64, mm: the displacement's magnitude at each vertex
    vmax_mm : float, mm: the top of the colour scale
    n_bands : int

    Returns
    -------
    list of n_bands (vertices (n, 3) float32, faces (m, 3) uint32); empty arrays for a band
    without faces
    """
    verts = np.asarray(vertices_mm, np.float64).reshape(-1, 3)
    tri = np.asarray(faces, np.int64).reshape(-1, 3)
    mag = np.nan_to_num(np.asarray(magnitude_mm, np.float64).reshape(-1))
    face_mag = mag[tri].mean(axis=1)
    band = np.clip((face_mag * (n_bands / max(vmax_mm, 1e-9))).astype(np.int64), 0,
                   n_bands - 1)
    out = []
    for b in range(n_bands):
        sel = tri[band == b]
        used, local = np.unique(sel, return_inverse=True)
        out.append((verts[used].astype(np.float32),
                    local.reshape(-1, 3).astype(np.uint32)))
    return out


# ---------------------------------------------------------------------- truth, plots, metrics


@dataclass(frozen=True, eq=False)
class LandmarkPlot:
    """One landmark's series for the plots, over the frames processed so far.

    Attributes
    ----------
    time_s : (F,) float64, s
    measurement, estimate, lower, upper : (F, 3) float64, mm
        Accepted measurement (NaN where none), estimate, and estimate -/+ ``n_sigma`` sigma.
    truth : (F, 3) float64 or None, mm
    error_mm : (F,) float64 or None, mm: |estimate - truth|
    occluded : (F,) bool: every measurement of the frame was withheld
    """

    time_s: np.ndarray
    measurement: np.ndarray
    estimate: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    truth: np.ndarray | None
    error_mm: np.ndarray | None
    occluded: np.ndarray


def landmark_plot(series: dict[str, np.ndarray], truth_mm: np.ndarray | None,
                  n_sigma: float = 3.0) -> LandmarkPlot:
    """Plot series from ``RunHistory.landmark_series`` and the matched marker's truth.

    Parameters
    ----------
    series : dict
        ``frame`` (F,), ``time_s`` (F,), ``estimate`` and ``sigma`` and ``measurement``
        (F, 3) mm, ``occluded`` (F,).
    truth_mm : (T, 3) float64 or None, mm
        The matched marker's true positions over all frames of the recording.
    """
    est = np.asarray(series["estimate"], np.float64).reshape(-1, 3)
    sig = np.asarray(series["sigma"], np.float64).reshape(-1, 3)
    truth = err = None
    if truth_mm is not None:
        truth = np.asarray(truth_mm, np.float64)[np.asarray(series["frame"], np.int64)]
        err = np.linalg.norm(est - truth, axis=1)
    return LandmarkPlot(np.asarray(series["time_s"], np.float64),
                        np.asarray(series["measurement"], np.float64).reshape(-1, 3), est,
                        est - n_sigma * sig, est + n_sigma * sig, truth, err,
                        np.asarray(series["occluded"], bool))


def padded_range(*arrays: np.ndarray | None, pad: float = 0.08, floor: float = 1e-3
                 ) -> tuple[float, float]:
    """A y range holding every finite value of ``arrays``, padded (``(0, 1)`` if none)."""
    vals = [np.asarray(a, np.float64).ravel() for a in arrays if a is not None]
    v = np.concatenate(vals) if vals else np.zeros(0)
    v = v[np.isfinite(v)]
    if not v.size:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    d = pad * max(hi - lo, floor)
    return lo - d, hi + d


def tracking_metrics(estimates: TrackerEstimates, truth: GroundTruth | None,
                     processed_frames: int, timings_total_ms: Sequence[float]
                     ) -> dict[str, float | int]:
    """The Metrics tab's figures: core's evaluation of the frames processed so far.

    Parameters
    ----------
    estimates : TrackerEstimates
        The run so far (``TrackingSession.estimates()``).
    truth : GroundTruth or None
        The recording's ground truth.
    processed_frames : int
        Frames ``0 .. processed_frames - 1`` were processed (the session's frame + 1).
    timings_total_ms : sequence of float, ms
        ``timings_ms["total"]`` of the frames processed by the loop.

    Returns
    -------
    dict
        ``frames`` (frames of the physics-based loop), ``occluded_frames``, ``median_ms``;
        with truth also, from :func:`core.data.evaluation.evaluate_so_far` (the figures of
        ``metrics.json``): ``matched_landmarks``, ``false_landmarks``, ``estimate_mean_mm``,
        ``estimate_rms_mm``, ``prediction_mean_mm``, ``prediction_rms_mm``,
        ``bridging_mean_mm``, ``bridging_rms_mm`` (NaN where there is nothing to measure)
        and ``consistency_3sigma``.
    """
    phase = estimates.phase[:processed_frames] == 1
    out: dict[str, float | int] = {
        "frames": int(phase.sum()),
        "occluded_frames": int((phase & estimates.occluded[:processed_frames]).sum()),
        "median_ms": float(np.median(timings_total_ms)) if len(timings_total_ms)
        else float("nan"),
    }
    if truth is None:
        return out
    m = evaluate_so_far(estimates, truth, processed_frames)
    out["matched_landmarks"] = int(m["matched_landmarks"])
    out["false_landmarks"] = int(m["false_landmarks"])
    for key, name in (("estimate", "estimate_error_mm"),
                      ("prediction", "one_step_prediction_error_mm"),
                      ("bridging", "occlusion_bridging_error_mm")):
        out[f"{key}_mean_mm"] = float(m[name]["mean"])
        out[f"{key}_rms_mm"] = float(m[name]["rms"])
    out["consistency_3sigma"] = float(m["consistency_3sigma"])
    return out


CATCH_UP_REPORT = 10
"""A jump forward of more frames than this reports its progress every so many frames."""


class SessionAnnotator:
    """Frame annotator of a tracking session; steps the session up to the frame shown.

    ``annotate`` may be called more than once per frame: each frame is stepped once, and
    the results (with their camera views) are kept for every frame processed here.
    ``windows`` and ``detections`` are checkboxes (anything with a boolean ``value``) that
    say whether to draw the search windows and the detections; default: detections only.
    """

    def __init__(self, session: TrackingSession, windows: Any = None,
                 detections: Any = None) -> None:
        self.session = session
        self._windows = windows
        self._detections = detections
        self.results: dict[int, FrameResult] = {}
        self.timings_ms: list[float] = []
        self._lock = threading.Lock()
        self.progress: Callable[[int, int], None] | None = None

    def advance_to(self, k: int) -> None:
        """Step the session until it has processed frame ``k`` (or the recording ends).

        A long catch-up (a jump forward) tells :attr:`progress` ``(frame, target)`` every
        ``CATCH_UP_REPORT`` frames.
        """
        s = self.session
        long_jump = k - s.frame > CATCH_UP_REPORT
        while s.state == "tracking" and s.frame < k and not s.finished:
            if long_jump and self.progress is not None and s.frame % CATCH_UP_REPORT == 0:
                self.progress(s.frame + 1, k)
            res = s.step()
            with self._lock:
                self.results[res.frame] = res
                self.timings_ms.append(float(res.timings_ms.get("total", np.nan)))

    def forget_from(self, k: int) -> None:
        """Drop the results of frames ``k`` and later (the session was rewound)."""
        with self._lock:
            for f in [f for f in self.results if f >= k]:
                del self.results[f]

    def result(self, k: int) -> FrameResult | None:
        with self._lock:
            return self.results.get(k)

    def annotate(self, recording: Recording, k: int) -> FrameAnnotations:
        s = self.session
        empty = FrameAnnotations.empty(recording.camera_count)
        if recording is not s.recording or s.state != "tracking":
            return empty
        self.advance_to(k)
        res = self.result(k)
        if res is not None and res.outcome is not None and res.outcome.views:
            return result_annotations(
                res, windows=bool(self._windows is not None and self._windows.value),
                detections=bool(self._detections is None or self._detections.value))
        rec = s.history.at(k)
        if rec is None:
            return empty
        return record_annotations(rec, recording.cameras, record_states(rec))


# ---------------------------------------------------------------------- markdown


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return "n/a" if not np.isfinite(v) else f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def summary_markdown(summary: dict[str, Any]) -> str:
    """The identified values of an initialization (``InitializationReport.summary()``)."""
    params = summary.get("params", {})
    ident = summary.get("identification", {})
    identified = set(ident.get("identified", ())) if isinstance(ident, dict) else set()
    lines = ["**Identified model** (window frames "
             f"{_fmt(summary.get('window_frames', '?'))}, "
             f"{summary.get('landmarks', '?')} landmarks)", "",
             "| parameter | value | |", "|---|---|---|"]
    for name, value in params.items():
        lines.append(f"| {name} | {_fmt(value)} | {'identified' if name in identified else ''} |")
    lines += ["", "| noise | value |", "|---|---|",
              f"| pixel sigma (px) | {_fmt(summary.get('pixel_sigma_px'))} |",
              f"| measurement (mm²) | {_fmt(summary.get('measurement_cov_mm2'))} |",
              f"| process (kPa²) | {_fmt(summary.get('process_noise_kpa2'))} |",
              f"| state (mm²) | {_fmt(summary.get('state_noise_mm2'))} |",
              f"| affine (mm²) | {_fmt(summary.get('affine_noise_mm2'))} |"]
    if isinstance(ident, dict) and "residual_rms_mm" in ident:
        lines.append(f"| fit residual RMS (mm) | {_fmt(ident['residual_rms_mm'])} |")
    return "\n".join(lines)


def landmarks_markdown(rows: list[dict[str, Any]]) -> str:
    """The landmark list as a markdown table (id, source, state)."""
    if not rows:
        return "No landmarks."
    out = [f"{len(rows)} landmarks", "", "| id | source | state |", "|---|---|---|"]
    out += [f"| {r['id']} | {r['source']} | {r['state']} |" for r in rows]
    return "\n".join(out)


def metrics_markdown(m: dict[str, float | int], init_seconds: float | None,
                     residual_offsets: dict[str, Any] | str | None = None,
                     carrier_noise: dict[str, Any] | None = None) -> str:
    """The metrics table (:func:`tracking_metrics`), the state of the landmarks' coloured
    model error (``ResidualStates.summary()``) and the carrier's learnt motion size
    (``CarrierNoise.summary()``) when there are."""
    lines = ["| metric | value |", "|---|---|",
             f"| tracked frames | {m['frames']} ({m['occluded_frames']} occluded) |",
             f"| time per frame (median) | {_fmt(float(m['median_ms']))} ms |"]
    if init_seconds is not None:
        lines.append(f"| initialization | {init_seconds:.1f} s |")
    if "estimate_rms_mm" in m:
        lines.append(f"| landmarks matched to truth | {m['matched_landmarks']} "
                     f"({m['false_landmarks']} false) |")
        for key, label in (("estimate", "estimate error"),
                           ("prediction", "one-step prediction error"),
                           ("bridging", "occlusion-bridging error")):
            lines.append(f"| {label} (mean / RMS) | {_fmt(float(m[f'{key}_mean_mm']))} / "
                         f"{_fmt(float(m[f'{key}_rms_mm']))} mm |")
        lines.append(f"| consistency (3 sigma) | {_fmt(float(m['consistency_3sigma']))} |")
    else:
        lines.append("| errors | no ground truth in this recording |")
    if isinstance(residual_offsets, dict):
        mom = residual_offsets.get("momentum")
        lines.append(f"| model-error offsets | decay {_fmt(residual_offsets['decay_per_frame'])}"
                     f"/frame, std {_fmt(residual_offsets['stationary_std_mm'])} mm"
                     + (f", momentum {_fmt(float(mom))}" if mom is not None else "")
                     + f" (fit at frame {residual_offsets['fitted_at_frame']}) |")
    elif residual_offsets is not None:
        lines.append(f"| model-error offsets | {residual_offsets} |")
    if carrier_noise is not None:
        if carrier_noise["changes"]:
            lines.append(f"| carrier motion (learnt) | translation std "
                         f"{_fmt(carrier_noise['translation_std_mm'])} mm (identified "
                         f"{_fmt(carrier_noise['identified_std_mm'])}; frame "
                         f"{carrier_noise['changed_at_frame']}) |")
        else:
            lines.append(f"| carrier motion | as identified (std "
                         f"{_fmt(carrier_noise['identified_std_mm'])} mm) |")
    return "\n".join(lines)
