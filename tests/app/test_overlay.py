from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from app.viewer.overlay import (
    STATUS_COLORS_BGR,
    FrameAnnotations,
    GroundTruthAnnotator,
    OverlayLayer,
    draw_overlay,
    landmark_layers,
    project_points,
)
from core.data import CameraCalibration, load_recording

RED = (0, 0, 255)


def _blank(w: int = 640, h: int = 480) -> np.ndarray:
    return np.zeros((h, w, 3), np.uint8)


def test_project_points_is_the_pinhole_model_without_distortion(
        rig: list[CameraCalibration]) -> None:
    cam = rig[0]
    assert cam.dist.size == 0
    rng = np.random.default_rng(3)
    X = rng.uniform(-30, 30, size=(10, 3))
    x = (cam.R @ X.T).T + cam.t
    expected = (cam.K @ (x / x[:, 2:3]).T).T[:, :2]
    np.testing.assert_allclose(project_points(cam, X), expected, atol=1e-9)


def test_project_points_applies_distortion(rig: list[CameraCalibration]) -> None:
    cam = rig[1]
    assert cam.dist.size and cam.dist[0] != 0
    X = np.array([[30.0, 20.0, 0.0]])
    x = cam.R @ X[0] + cam.t
    xn = x[:2] / x[2]
    r2 = xn @ xn
    k1, k2 = cam.dist[:2]
    xd = xn * (1 + k1 * r2 + k2 * r2 * r2)
    expected = cam.K[:2, :2] @ xd + cam.K[:2, 2]
    np.testing.assert_allclose(project_points(cam, X)[0], expected, atol=1e-9)


def test_project_points_gives_nan_for_missing_and_behind(rig: list[CameraCalibration]) -> None:
    cam = rig[0]
    X = np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0, 0.0, 2000.0]])
    px = project_points(cam, X)
    assert np.isfinite(px[0]).all()
    assert np.isnan(px[1]).all() and np.isnan(px[2]).all()


def test_circle_is_drawn_around_the_point_not_on_it() -> None:
    img = _blank()
    out = draw_overlay(img, [OverlayLayer(np.array([[200.0, 150.0]]), RED, "circle",
                                          radius_px=10.0)])
    assert not img.any()  # the input is left alone
    assert out[150, 210, 2] > 100 and out[140, 200, 2] > 100  # on the ring
    assert out[150, 200].max() == 0  # the centre stays clear


def test_cross_marks_the_point() -> None:
    out = draw_overlay(_blank(), [OverlayLayer(np.array([[100.0, 80.0]]), RED, "cross")])
    assert out[80, 100, 2] > 100
    assert out[80 + 5, 100 + 5].max() == 0  # between the arms


def test_non_finite_points_and_empty_layers_draw_nothing() -> None:
    img = _blank()
    assert draw_overlay(img, []) is img
    out = draw_overlay(img, [OverlayLayer(np.array([[np.nan, 3.0]]), RED, labels=("x",))])
    assert not out.any()


def test_ellipse_follows_the_covariance() -> None:
    sx, sy = 12.0, 4.0
    cov = np.array([[[sx**2, 0.0], [0.0, sy**2]]])
    out = draw_overlay(_blank(), [OverlayLayer(np.array([[320.0, 240.0]]), RED, "dot",
                                               covariances_px2=cov, n_sigma=3.0)])
    red = out[..., 2] > 60
    cols = np.flatnonzero(red[240])
    rows = np.flatnonzero(red[:, 320])
    assert cols.max() - 320 == pytest.approx(3 * sx, abs=2.5)  # line thickness
    assert rows.max() - 240 == pytest.approx(3 * sy, abs=2.5)


def test_rotated_ellipse_has_its_long_axis_on_the_diagonal() -> None:
    a = np.radians(45.0)
    Rm = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    cov = Rm @ np.diag([100.0, 4.0]) @ Rm.T
    out = draw_overlay(_blank(), [OverlayLayer(np.array([[320.0, 240.0]]), RED, "dot",
                                               covariances_px2=cov[None], n_sigma=2.0)])
    d = 20.0 / np.sqrt(2)  # 2 sigma = 20 px along the diagonal
    assert out[round(240 + d), round(320 + d), 2] > 60
    assert out[round(240 - d), round(320 + d), 2] == 0  # the short axis is only 4 px


def test_layer_validates_shapes() -> None:
    with pytest.raises(ValueError, match="labels"):
        OverlayLayer(np.zeros((2, 2)), labels=("a",))
    with pytest.raises(ValueError, match="covariances_px2"):
        OverlayLayer(np.zeros((2, 2)), covariances_px2=np.zeros((3, 2, 2)))


def test_merging_annotations_stacks_layers() -> None:
    a = FrameAnnotations(cameras=((OverlayLayer(np.zeros((1, 2))),), ()))
    b = FrameAnnotations(cameras=((), (OverlayLayer(np.ones((1, 2))),)))
    m = a.merged(b)
    assert [len(c) for c in m.cameras] == [1, 1]
    with pytest.raises(ValueError):
        a.merged(FrameAnnotations.empty(3))


def test_ground_truth_lands_on_the_green_disks(small_recording: Path) -> None:
    rec = load_recording(small_recording)
    try:
        k = 7
        ann = GroundTruthAnnotator().annotate(rec, k)
        assert len(ann.cameras) == 3
        np.testing.assert_allclose(ann.landmarks["truth"].positions_mm,
                                   rec.ground_truth.positions[k])
        for c, layers in enumerate(ann.cameras):
            pts = np.vstack([layer.points_px for layer in layers])
            hsv = cv2.cvtColor(rec.image(c, k), cv2.COLOR_BGR2HSV)
            for u, v in pts:
                h, s, _ = hsv[round(v), round(u)]
                assert 35 <= h <= 85 and s > 80, "projected truth is not on a green marker"
    finally:
        rec.close()


def test_landmark_layers_split_by_status_with_their_ellipses() -> None:
    pts = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [np.nan, np.nan]])
    cov = np.stack([np.eye(2) * (i + 1) for i in range(4)])
    layers = landmark_layers(pts, cov, [3, 5, 8, 9], ["tracked", "predicted", "tracked", "lost"])
    by_color = {layer.color_bgr: layer for layer in layers}
    tracked = by_color[STATUS_COLORS_BGR["tracked"]]
    assert tracked.labels == ("3", "8")
    np.testing.assert_array_equal(tracked.points_px, pts[[0, 2]])
    np.testing.assert_array_equal(tracked.covariances_px2, cov[[0, 2]])
    assert by_color[STATUS_COLORS_BGR["predicted"]].labels == ("5",)
    assert by_color[STATUS_COLORS_BGR["lost"]].labels == ("9",)
    with pytest.raises(ValueError, match="unknown"):
        landmark_layers(pts[:1], None, [1], ["gone"])
    with pytest.raises(ValueError, match="one row per landmark"):
        landmark_layers(pts, None, [1], ["lost"])
