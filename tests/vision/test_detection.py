import cv2
import numpy as np
import pytest

from core.data.recording import MarkerSpec
from core.errors import VisionError
from core.vision import Camera, DetectorConfig, MarkerDetector
from tests.vision.synthetic import make_rig, marker_field, render


def _backproject(cam: Camera, px: np.ndarray, depth_mm: float) -> np.ndarray:
    xn = cam.undistort_points(np.asarray(px, float).reshape(1, 2))[0]
    Xc = depth_mm * np.array([xn[0], xn[1], 1.0])
    return cam.R.T @ (Xc - cam.t)


def _match(found: np.ndarray, true: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(found[:, None] - true[None], axis=2)
    return d.min(axis=1)


@pytest.fixture(scope="module")
def scene() -> tuple:
    rig = make_rig()
    X = marker_field(26, seed=0)
    imgs = [render(c, X, noise=2.0, seed=i) for i, c in enumerate(rig.cameras)]
    return rig, X, imgs


def test_whole_image_finds_every_marker_to_subpixel(scene: tuple) -> None:
    rig, X, imgs = scene
    det = MarkerDetector(rig)
    out = det.detect(imgs)
    for cam, d in zip(rig.cameras, out, strict=True):
        assert len(d) == 26
        err = _match(d.centers_px, cam.project(X))
        assert np.sqrt(np.mean(err**2)) < 0.15
        assert err.max() < 0.3
        assert np.all((d.quality > 0.5) & (d.quality <= 1.0))
        assert not d.partial.any()
        assert (d.window == -1).all()


def test_size_criterion_from_the_calibration() -> None:
    rig = make_rig()
    det = MarkerDetector(rig)
    cam = rig.cameras[0]
    z = cam.depth(np.zeros((1, 3)))[0]
    assert det.expected_radius_px(0) == pytest.approx(2.5 * cam.focal_px / z)
    # twice the distance: half the radius
    far = MarkerDetector(make_rig(distance_mm=2 * 300.0))
    assert far.expected_radius_px(0) == pytest.approx(0.5 * det.expected_radius_px(0))
    with pytest.raises(VisionError, match="behind"):
        MarkerDetector(rig, working_point=cam.center_world - 10 * cam.optical_axis_world)


def test_blobs_of_the_wrong_size_are_rejected() -> None:
    rig = make_rig()
    cam = rig.cameras[0]
    det = MarkerDetector(rig)
    r = det.expected_radius_px(0)
    img = render(cam, np.zeros((0, 3)))
    cv2.circle(img, (150, 150), int(3 * r), (40, 180, 60), -1)       # far too big
    cv2.circle(img, (400, 300), max(1, int(0.2 * r)), (40, 180, 60), -1)  # a speck
    cv2.circle(img, (300, 100), int(round(r)), (40, 180, 60), -1)    # a marker
    blank = render(cam, np.zeros((0, 3)))
    d = det.detect([img, blank, blank])[0]
    assert len(d) == 1
    assert np.allclose(d.centers_px[0], (300, 100), atol=0.05)


def test_no_markers_at_all() -> None:
    rig = make_rig()
    det = MarkerDetector(rig)
    blank = [render(c, np.zeros((0, 3)), noise=2.0) for c in rig.cameras]
    assert all(len(d) == 0 for d in det.detect(blank))
    assert all(len(d) == 0 for d in det.detect_windows(blank, [np.array([[320.0, 240.0]])] * 3,
                                                          20))
    assert all(len(d) == 0 for d in det.detect_windows(blank, [np.zeros((0, 2))] * 3, 20))


def test_wrong_images_raise_clear_errors(scene: tuple) -> None:
    rig, _, imgs = scene
    det = MarkerDetector(rig)
    with pytest.raises(VisionError, match="expected 3 images"):
        det.detect(imgs[:2])
    with pytest.raises(VisionError, match="dtype must be uint8"):
        det.detect([imgs[0].astype(np.float32), imgs[1], imgs[2]])
    with pytest.raises(VisionError, match=r"\(H, W, 3\)"):
        det.detect([imgs[0][..., 0], imgs[1], imgs[2]])
    with pytest.raises(VisionError, match="calibration says 640x480"):
        det.detect([imgs[0][:240], imgs[1], imgs[2]])
    with pytest.raises(VisionError, match="radius_px"):
        det.detect_windows(imgs, [np.zeros((1, 2))] * 3, 0.0)


@pytest.mark.parametrize("f_px, distance_mm, reduction", [(800.0, 300.0, "area"),
                                                          (4200.0, 500.0, "area"),
                                                          (4200.0, 500.0, "subsample")])
def test_windowed_equals_whole_image(f_px: float, distance_mm: float, reduction: str) -> None:
    rig = make_rig(f_px=f_px, distance_mm=distance_mm)
    spread, spacing = (30.0, 8.0) if f_px < 1000 else (15.0, 7.0)
    X = marker_field(12, seed=5, spread_mm=spread, spacing_mm=spacing)
    normals = np.tile([0.0, 0.0, 1.0], (12, 1))
    imgs = [render(c, X, normals, noise=2.0, seed=i, ss=4) for i, c in enumerate(rig.cameras)]
    det = MarkerDetector(rig, config=DetectorConfig(reduction=reduction))  # type: ignore[arg-type]
    assert det.scale == (1 if f_px < 1000 else 3)
    whole = det.detect(imgs)
    rng = np.random.default_rng(1)
    r = det.expected_radius_px(0)
    centres = [c.project(X) + rng.uniform(-0.3 * r, 0.3 * r, (12, 2)) for c in rig.cameras]
    win = det.detect_windows(imgs, centres, 2.5 * r)
    for a, b, ctr in zip(whole, win, centres, strict=True):
        assert len(a) == len(b) == 12
        order = np.argmin(np.linalg.norm(a.centers_px[:, None] - b.centers_px[None], axis=2), 1)
        assert np.abs(a.centers_px - b.centers_px[order]).max() < 1e-9
        assert np.allclose(a.quality, b.quality[order], atol=1e-9)
        assert np.allclose(a.area_px, b.area_px[order])
        # each detection names the window it came from
        assert np.all(np.linalg.norm(b.centers_px - ctr[b.window], axis=1) < 0.5 * r * 1.5)


def test_overlapping_windows_report_a_marker_once(scene: tuple) -> None:
    rig, X, imgs = scene
    det = MarkerDetector(rig)
    p = [c.project(X[:3]) for c in rig.cameras]
    centres = [np.vstack([q, q + 2.0, q - 1.5]) for q in p]
    out = det.detect_windows(imgs, centres, 20)
    assert [len(d) for d in out] == [3, 3, 3]


def _single_marker(px: tuple[float, float], *, highlight: tuple | None = None,
                   f_px: float = 800.0) -> tuple:
    rig = make_rig(f_px=f_px)
    cam = rig.cameras[0]
    z = cam.depth(np.zeros((1, 3)))[0]
    X = _backproject(cam, np.array(px), z)[None]
    hl = None if highlight is None else [highlight]
    img = render(cam, X, highlights=hl)
    blank = render(rig.cameras[1], np.zeros((0, 3)))
    truth = cam.project(X)[0]
    return rig, img, blank, truth


def _naive_centroid(img: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    m = cv2.inRange(hsv, np.array(MarkerSpec().hsv_min), np.array(MarkerSpec().hsv_max))
    ys, xs = np.nonzero(m)
    return np.array([xs.mean(), ys.mean()])


def test_marker_half_covered_by_a_highlight() -> None:
    rig, img0, blank, truth = _single_marker((300.0, 200.0))
    det = MarkerDetector(rig)
    r = det.expected_radius_px(0)
    clean = det.detect([img0, blank, blank])[0]
    hl = (truth + np.array([r, 0.0]), 0.6 * r)  # covers the right edge
    rig, img, blank, truth = _single_marker((300.0, 200.0), highlight=hl)
    d = det.detect([img, blank, blank])[0]
    assert len(d) == 1 and d.partial[0]
    naive = _naive_centroid(img)
    assert np.linalg.norm(naive - truth) > 0.5  # the plain centroid is pulled away
    assert np.linalg.norm(d.centers_px[0] - truth) < 0.25
    assert d.quality[0] < clean.quality[0]


def test_highlight_inside_a_marker_is_filled() -> None:
    rig, img0, blank, truth = _single_marker((300.0, 200.0))
    det = MarkerDetector(rig)
    r = det.expected_radius_px(0)
    hl = (truth + np.array([0.35 * r, -0.3 * r]), 0.3 * r)
    rig, img, blank, truth = _single_marker((300.0, 200.0), highlight=hl)
    d = det.detect([img, blank, blank])[0]
    assert len(d) == 1 and not d.partial[0]
    assert np.linalg.norm(_naive_centroid(img) - truth) > 0.2
    assert np.linalg.norm(d.centers_px[0] - truth) < 0.1


def test_marker_mostly_covered_is_rejected() -> None:
    rig, img0, blank, truth = _single_marker((300.0, 200.0))
    det = MarkerDetector(rig)
    r = det.expected_radius_px(0)
    hl = (truth + np.array([0.5 * r, 0.0]), 1.05 * r)
    rig, img, blank, truth = _single_marker((300.0, 200.0), highlight=hl)
    assert len(det.detect([img, blank, blank])[0]) == 0


def test_marker_at_the_image_border() -> None:
    rig, _, blank, _ = _single_marker((300.0, 200.0))
    det = MarkerDetector(rig)
    r = det.expected_radius_px(0)
    rig, img, blank, truth = _single_marker((0.35 * r, 240.0))
    d = det.detect([img, blank, blank])[0]
    assert len(d) == 1 and d.partial[0]
    assert np.linalg.norm(_naive_centroid(img) - truth) > 1.0
    assert np.linalg.norm(d.centers_px[0] - truth) < 0.3
    # the windowed mode gives the same answer there
    w = det.detect_windows([img, blank, blank], [truth[None], np.zeros((0, 2)),
                                                 np.zeros((0, 2))], 2.5 * r)[0]
    assert len(w) == 1 and np.allclose(w.centers_px, d.centers_px, atol=1e-9)
    # a marker cut by more than half is not reported
    rig, img, blank, truth = _single_marker((-0.3 * r, 240.0))
    assert len(det.detect([img, blank, blank])[0]) == 0


def test_hue_range_wrapping_round_red() -> None:
    rig = make_rig()
    cam = rig.cameras[0]
    spec = MarkerSpec(hsv_min=(170, 80, 60), hsv_max=(10, 255, 255))
    det = MarkerDetector(rig, spec, DetectorConfig())
    r = int(round(det.expected_radius_px(0)))
    img = np.full((480, 640, 3), (200, 120, 40), np.uint8)  # bluish background
    blank = img.copy()
    cv2.circle(img, (200, 200), r, (20, 20, 220), -1)   # hue ~ 0
    cv2.circle(img, (400, 200), r, (60, 10, 220), -1)   # hue ~ 172
    d = det.detect([img, blank, blank])[0]
    assert len(d) == 2
    assert cam is rig.cameras[0]


def test_batched_circle_fit_recovers_arcs_and_flags_degenerate_sets() -> None:
    from core.vision.kernels import fit_circles

    rng = np.random.default_rng(4)
    sets, truth = [], []
    for k in range(5):
        cx, cy, r = rng.uniform(5, 20), rng.uniform(5, 20), rng.uniform(4, 9)
        th = rng.uniform(0, 1.5 * np.pi) + np.linspace(0, (0.4 + 0.1 * k) * 2 * np.pi, 30 + k)
        sets.append(np.column_stack([cx + r * np.cos(th), cy + r * np.sin(th)])
                    + rng.normal(0, 0.02, (30 + k, 2)))
        truth.append((cx, cy, r))
    sets.append(np.column_stack([np.arange(8.0), 2 * np.arange(8.0)]))  # collinear
    starts = np.cumsum([0] + [len(p) for p in sets])
    got = fit_circles(np.concatenate(sets), starts, np.arange(len(sets)))
    np.testing.assert_allclose(got[:5], truth, atol=0.05)
    assert np.isnan(got[5]).all()
