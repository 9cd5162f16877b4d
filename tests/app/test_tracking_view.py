from __future__ import annotations

import numpy as np
import pytest
import viser.transforms as vtf

from app.viewer.overlay import (
    STATUS_COLORS_BGR,
    FrameAnnotations,
    OverlayLayer,
    _ellipse_axes,
    draw_annotations,
    draw_banner,
    draw_overlay,
)
from app.viewer.tracking_view import (
    DETECTION_BGR,
    OCCLUDED_TEXT,
    WINDOW_BGR,
    band_colors,
    displacement_bands,
    ellipsoid_axes,
    idw_displacement,
    landmark_plot,
    landmarks_markdown,
    magnitude_colors,
    metrics_markdown,
    padded_range,
    record_annotations,
    record_states,
    result_annotations,
    summary_markdown,
    tracking_metrics,
)
from core.data import CameraCalibration, GroundTruth
from core.data.estimates import TrackerEstimates
from core.data.evaluation import evaluate, first_frames, landmark_markers
from core.tracking.frame_step import CameraView, StepOutcome
from core.tracking.history import FrameRecord
from core.tracking.session import FrameResult


def _record(frame: int, est: np.ndarray, *, pred: np.ndarray | None = None,
            meas: np.ndarray | None = None, phase: int = 1, occluded: bool = False,
            ids: tuple[int, ...] | None = None) -> FrameRecord:
    L = len(est)
    cov = np.broadcast_to(np.eye(3) * 0.04, (L, 3, 3)).copy()
    return FrameRecord(frame, frame / 30.0, phase, occluded,
                       np.array(ids if ids is not None else range(L), np.int64), est, cov,
                       est if pred is None else pred, cov,
                       est if meas is None else meas)


def _result(blocked: tuple[bool, ...], occluded: bool = False) -> FrameResult:
    est = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    rec = _record(4, est, occluded=occluded)
    views = [CameraView(b, np.array([[100.0, 100.0]]), np.array([[100.0, 101.0],
                                                                  [200.0, 150.0]]),
                        np.stack([np.eye(2) * 4.0] * 2), 20.0) for b in blocked]
    out = StepOutcome(est, np.zeros((2, 3, 3)), np.array([3, 0]), np.full(2, np.nan), views,
                      None, {})
    return FrameResult(rec, ["tracked", "predicted"], np.array([3, 0]), out, {"total": 5.0})


def test_result_annotations_draw_windows_detections_and_states() -> None:
    ann = result_annotations(_result((False, True, False)))
    assert ann.banners == {1: OCCLUDED_TEXT}  # only the blocked camera
    layers = ann.cameras[0]
    styles = {(la.style, la.color_bgr) for la in layers}
    assert ("square", WINDOW_BGR) in styles and ("cross", DETECTION_BGR) in styles
    by_color = {la.color_bgr: la for la in layers}
    assert by_color[STATUS_COLORS_BGR["tracked"]].labels == ("0",)
    assert by_color[STATUS_COLORS_BGR["predicted"]].labels == ("1",)
    np.testing.assert_allclose(by_color[STATUS_COLORS_BGR["predicted"]].covariances_px2,
                               [np.eye(2) * 4.0])
    # no search windows on a blocked camera
    assert all(la.style != "square" for la in ann.cameras[1])
    quiet = result_annotations(_result((False,) * 3), windows=False, detections=False)
    assert all(la.style == "circle" for la in quiet.cameras[0]) and not quiet.banners


def test_a_totally_occluded_frame_is_marked_on_every_camera() -> None:
    ann = result_annotations(_result((True, True, True), occluded=True))
    assert ann.banners == {0: OCCLUDED_TEXT, 1: OCCLUDED_TEXT, 2: OCCLUDED_TEXT}


def test_record_annotations_project_the_estimates(rig: list[CameraCalibration]) -> None:
    est = np.array([[0.0, 0.0, 0.0], [10.0, 5.0, 0.0]])
    meas = est.copy()
    meas[1] = np.nan
    rec = _record(2, est, meas=meas, ids=(4, 7))
    assert record_states(rec) == ["tracked", "predicted"]
    ann = record_annotations(rec, rig)
    cam = rig[0]
    pts = np.vstack([la.points_px for la in ann.cameras[0]])
    x = (cam.K @ ((cam.R @ est.T).T + cam.t).T).T
    np.testing.assert_allclose(np.sort(pts, axis=0), np.sort(x[:, :2] / x[:, 2:], axis=0),
                               atol=1e-6)
    assert not ann.banners
    occl = record_annotations(_record(3, est, occluded=True), rig)
    assert set(occl.banners) == {0, 1, 2}


def test_square_style_has_the_absolute_half_side() -> None:
    img = np.zeros((480, 1280, 3), np.uint8)  # gain 2: an absolute size must not scale
    out = draw_overlay(img, [OverlayLayer(np.array([[600.0, 240.0]]), (0, 0, 255), "square",
                                          radius_px=30.0, absolute=True)])
    cols = np.flatnonzero(out[240, :, 2] > 60)
    assert cols.min() == pytest.approx(570, abs=1.5) and cols.max() == pytest.approx(630,
                                                                                   abs=1.5)


def test_banner_is_drawn_on_top_and_merges() -> None:
    img = np.full((240, 320, 3), 90, np.uint8)
    out = draw_banner(img, "OCCLUDED")
    assert out[2, 2, 2] > 150 and out[2, 2, 0] < 90  # red band
    np.testing.assert_array_equal(out[120:], img[120:])  # the rest untouched
    assert (out[:30] > 220).all(axis=2).any()  # white text
    a = FrameAnnotations(cameras=((), ()), banners={0: "A"})
    b = FrameAnnotations(cameras=((), ()), banners={0: "B", 1: "C"})
    assert a.merged(b).banners == {0: "A | B", 1: "C"}
    drawn = draw_annotations(img, a.merged(b), 1)
    assert drawn[2, 2, 2] > 150
    np.testing.assert_array_equal(draw_annotations(img, a, 1), img)


def test_ellipsoid_axes_rebuild_the_covariance() -> None:
    rng = np.random.default_rng(4)
    A = rng.normal(size=(5, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3)
    wxyz, axes = ellipsoid_axes(cov, n_sigma=3.0)
    for q, s, c in zip(wxyz, axes, cov, strict=True):
        R = vtf.SO3(q).as_matrix()
        np.testing.assert_allclose(R @ np.diag((s / 3.0) ** 2) @ R.T, c, atol=1e-9)


def test_idw_is_exact_at_the_points_and_keeps_a_constant_field() -> None:
    rng = np.random.default_rng(5)
    pts = rng.uniform(-20, 20, size=(6, 3))
    disp = rng.normal(size=(6, 3))
    np.testing.assert_allclose(idw_displacement(pts, pts, disp), disp, atol=1e-9)
    targets = rng.uniform(-20, 20, size=(10, 3))
    const = np.tile([0.5, -1.0, 2.0], (6, 1))
    np.testing.assert_allclose(idw_displacement(targets, pts, const), np.tile(const[0], (10, 1)))
    some_nan = disp.copy()
    some_nan[0] = np.nan
    assert np.isfinite(idw_displacement(targets, pts, some_nan)).all()
    np.testing.assert_array_equal(idw_displacement(targets, pts, np.full((6, 3), np.nan)), 0.0)


def test_ellipse_axes_of_many_covariances_at_once() -> None:
    """The batched 2x2 ellipses: major then minor half axis, the major's angle, NaN where
    the covariance is unknown."""
    rng = np.random.default_rng(8)
    A = rng.normal(size=(6, 2, 2))
    cov = A @ np.swapaxes(A, 1, 2) + 0.05 * np.eye(2)
    cov[4] = np.nan
    axes, angle = _ellipse_axes(cov, 3.0)
    assert axes.shape == (6, 2) and angle.shape == (6,)
    assert np.isnan(axes[4]).all()
    for i in (0, 1, 2, 3, 5):
        t = np.radians(angle[i])
        major = np.array([np.cos(t), np.sin(t)])
        minor = np.array([-major[1], major[0]])
        assert axes[i, 0] >= axes[i, 1]
        R = np.column_stack([major, minor])
        np.testing.assert_allclose(R @ np.diag((axes[i] / 3.0) ** 2) @ R.T, cov[i],
                                   atol=1e-9)


def test_displacement_bands_split_the_faces_by_their_displacement() -> None:
    """Every face lands in exactly one band, the one of its mean vertex magnitude on the
    scale (clipped at the top), with its own vertices only."""
    rng = np.random.default_rng(9)
    verts = rng.uniform(-10, 10, size=(30, 3))
    faces = np.array([rng.choice(30, 3, replace=False) for _ in range(40)])
    mag = rng.uniform(0, 3.0, size=30)  # some above the scale's top
    bands = displacement_bands(verts, faces, mag, 2.0, 4)
    assert len(bands) == 4
    seen = []
    for b, (v, f) in enumerate(bands):
        assert v.dtype == np.float32 and f.dtype == np.uint32
        assert f.size == 0 or f.max() < len(v)
        for tri in v[f]:  # back to the original faces through their vertex positions
            idx = [int(np.flatnonzero(np.all(np.isclose(verts, p, atol=1e-5), axis=1))[0])
                   for p in tri]
            m = mag[idx].mean()
            assert b == min(int(m * 4 / 2.0), 3)
            seen.append(tuple(sorted(idx)))
        assert len(np.unique(f)) == len(v)  # no vertex it does not use
    assert sorted(seen) == sorted(tuple(sorted(t)) for t in faces.tolist())
    empty = displacement_bands(verts, faces, np.zeros(30), 2.0, 4)
    assert len(empty[0][1]) == 40 and all(len(f) == 0 for _, f in empty[1:])
    c = band_colors(4)
    assert c.shape == (4, 3) and len({tuple(x) for x in c.tolist()}) == 4


def test_magnitude_colors_span_the_scale() -> None:
    c = magnitude_colors(np.array([0.0, 1.0, 2.0, 5.0, np.nan]), vmax=2.0)
    assert c.shape == (5, 3) and c.dtype == np.uint8
    np.testing.assert_array_equal(c[2], c[3])  # clipped at vmax
    assert not np.array_equal(c[0], c[2])
    assert c[2, 1] > c[0, 1]  # viridis: dark purple to bright yellow


def test_landmark_plot_band_and_error() -> None:
    series = {"frame": np.array([0, 1, 2]), "time_s": np.array([0.0, 0.1, 0.2]),
              "estimate": np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]),
              "sigma": np.full((3, 3), 0.5), "measurement": np.full((3, 3), np.nan),
              "occluded": np.array([False, True, False])}
    truth = np.array([[0.0, 0, 0], [1, 3, 4], [2, 0, 0], [9, 9, 9]])
    lp = landmark_plot(series, truth, n_sigma=3.0)
    np.testing.assert_allclose(lp.upper - lp.lower, 3.0)
    np.testing.assert_allclose(lp.error_mm, [0.0, 5.0, 0.0])
    assert landmark_plot(series, None).error_mm is None
    assert padded_range(np.array([np.nan, 1.0, 3.0]), pad=0.5) == (0.0, 4.0)
    assert padded_range(np.full(2, np.nan)) == (0.0, 1.0)


def _estimates(truth: np.ndarray) -> TrackerEstimates:
    """A run over ``truth`` (T=5 frames, 2 markers) whose landmark 7 follows marker 1 and
    landmark 3 marker 0: frame 0 initialization, 1..3 tracking (2 occluded: the estimate is
    the prediction), frame 4 not processed yet but holding garbage that must not count."""
    T = truth.shape[0]
    off = np.array([0.3, 0.0, 0.0])
    tr = truth[:, ::-1]  # landmark column j follows marker 1 - j
    est = tr + off
    pred = tr + 2 * off
    meas = tr.copy()
    est[2] = pred[2] = tr[2] + 4 * off
    meas[2] = np.nan
    phase = np.array([0, 1, 1, 1, 1], np.int8)
    occl = np.array([False, False, True, False, False])
    est[4] = pred[4] = meas[4] = tr[4] + 50.0
    cov = np.broadcast_to(np.eye(3) * 0.04, (T, 2, 3, 3)).copy()
    return TrackerEstimates(np.arange(T) / 30.0, np.array([3, 7], np.int64), tr[0], est, cov,
                            pred, meas, phase, occl)


def test_metrics_are_cores_evaluation_of_the_frames_so_far() -> None:
    truth = np.zeros((5, 2, 3))
    truth[:, 1, 0] = 10.0
    est, gt = _estimates(truth), GroundTruth(truth)
    m = tracking_metrics(est, gt, 4, [4.0, 6.0, 100.0])
    assert m["frames"] == 3 and m["occluded_frames"] == 1
    assert m["median_ms"] == pytest.approx(6.0)
    assert m["matched_landmarks"] == 2 and m["false_landmarks"] == 0
    assert m["estimate_rms_mm"] == pytest.approx(np.sqrt((0.3**2 * 2 + 1.2**2) / 3))
    assert m["estimate_mean_mm"] == pytest.approx((0.3 * 2 + 1.2) / 3)
    assert m["prediction_rms_mm"] == pytest.approx(np.sqrt((0.6**2 * 2 + 1.2**2) / 3))
    assert m["bridging_mean_mm"] == pytest.approx(1.2) == m["bridging_rms_mm"]
    assert m["consistency_3sigma"] == pytest.approx(2 / 3)  # 1.2 mm lies outside 3 x 0.2 mm
    # every figure is the one core's evaluation gives for the same frames
    core = evaluate(*first_frames(est, gt, 4))
    assert (m["estimate_mean_mm"], m["prediction_rms_mm"], m["bridging_rms_mm"]) == (
        core["estimate_error_mm"]["mean"], core["one_step_prediction_error_mm"]["rms"],
        core["occlusion_bridging_error_mm"]["rms"])
    assert landmark_markers(*first_frames(est, gt, 4)) == {3: 1, 7: 0}
    # the frame not processed yet would count if it were
    assert tracking_metrics(est, gt, 5, [])["matched_landmarks"] == 0
    no_truth = tracking_metrics(est, None, 4, [])
    assert "estimate_rms_mm" not in no_truth and np.isnan(no_truth["median_ms"])
    assert no_truth["frames"] == 3
    md = metrics_markdown(m, 2.5)
    assert "| occlusion-bridging error (mean / RMS) | 1.2 / 1.2 mm |" in md and "2.5 s" in md
    assert "| landmarks matched to truth | 2 (0 false) |" in md
    assert "no ground truth" in metrics_markdown(no_truth, None)
    fitted = {"decay_per_frame": 0.9, "stationary_std_mm": [0.1, 0.2, 0.3], "fitted_at_frame": 80}
    assert "decay 0.9/frame, std 0.1, 0.2, 0.3 mm (fit at frame 80)" in metrics_markdown(
        m, 2.5, fitted)
    assert "| model-error offsets | learning |" in metrics_markdown(m, 2.5, "learning")
    assert ", momentum 0.45 (fit" in metrics_markdown(m, 2.5, {**fitted, "momentum": 0.45})
    learnt = {"identified_std_mm": 0.13, "translation_std_mm": [0.7, 1.4, 0.9],
              "largest_std_mm": 1.4, "changes": 3, "changed_at_frame": 101}
    assert ("| carrier motion (learnt) | translation std 0.7, 1.4, 0.9 mm (identified 0.13; "
            "frame 101) |") in metrics_markdown(m, 2.5, None, learnt)
    assert "| carrier motion | as identified (std 0.13 mm) |" in metrics_markdown(
        m, 2.5, None, {**learnt, "changes": 0})


def test_markdown_tables_carry_the_values() -> None:
    md = landmarks_markdown([{"id": 3, "source": "user", "state": "lost"}])
    assert "| 3 | user | lost |" in md
    s = summary_markdown({"window_frames": [0, 20], "landmarks": 4,
                          "params": {"E_kpa": 123.456, "nu": 0.45},
                          "identification": {"identified": ["E_kpa"], "residual_rms_mm": 0.05},
                          "pixel_sigma_px": 0.3, "measurement_cov_mm2": [0.01, 0.01, 0.02],
                          "process_noise_kpa2": 0.1, "state_noise_mm2": 0.001,
                          "affine_noise_mm2": 0.0})
    assert "| E_kpa | 123.5 | identified |" in s and "| nu | 0.45 |  |" in s
    assert "0.01, 0.01, 0.02" in s and "0.05" in s
