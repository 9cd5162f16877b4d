"""The compiled detector kernels against the OpenCV operations they stand for."""

import cv2
import numpy as np
import pytest

from core.vision import kernels as K

MARKER_LO, MARKER_HI = np.array([[35, 80, 60]]), np.array([[85, 255, 255]])
HL_LO, HL_HI = np.array([0, 0, 180]), np.array([179, 79, 255])


@pytest.mark.parametrize("s", [2, 3, 4, 5, 6])
def test_mean_table_rounds_every_block_sum_as_area_resize(s: int) -> None:
    table = K.mean_table(s)
    assert table.shape == (255 * s * s + 1,)
    # blocks with random sums, many of them ties for even factors
    rng = np.random.default_rng(s)
    img = rng.integers(0, 256, size=(8 * s, 40 * s, 3), dtype=np.uint8)
    img[: 4 * s] = rng.integers(100, 102, size=(4 * s, 40 * s, 3), dtype=np.uint8)
    ref = cv2.resize(img, (40, 8), interpolation=cv2.INTER_AREA)
    sums = img.reshape(8, s, 40, s, 3).astype(np.int64).sum(axis=(1, 3))
    np.testing.assert_array_equal(table[sums], ref)


def _windows(rng: np.random.Generator, shape: tuple[int, int], s: int, n: int, size: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cam = rng.integers(0, 3, n)
    cam.sort()
    ox = rng.integers(0, shape[1] // s - size + 1, n)
    oy = rng.integers(0, shape[0] // s - size + 1, n)
    return cam, ox, oy


@pytest.mark.parametrize("s", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("area", [True, False])
def test_reduced_windows_are_the_pixels_of_the_reduced_images(s: int, area: bool) -> None:
    rng = np.random.default_rng(10 * s + area)
    shape = (60 * s, 80 * s)
    images = tuple(rng.integers(0, 256, size=shape + (3,), dtype=np.uint8) for _ in range(3))
    sx, sy, n = 9, 7, 11
    cam, ox, oy = _windows(rng, shape, s, n, max(sx, sy))
    out = K.reduce_windows(images, cam, ox, oy, sx, sy, sx + 3, s, area, K.mean_table(s))
    assert out.shape == (sy, n * (sx + 3), 3)
    for w in range(n):
        img = images[cam[w]]
        if area:
            red = cv2.resize(img, (shape[1] // s, shape[0] // s), interpolation=cv2.INTER_AREA)
        else:
            red = img[s // 2::s, s // 2::s]
        np.testing.assert_array_equal(
            out[:, w * (sx + 3):w * (sx + 3) + sx], red[oy[w]:oy[w] + sy, ox[w]:ox[w] + sx])
        assert not out[:, w * (sx + 3) + sx:(w + 1) * (sx + 3)].any()


def _stacked(rng: np.random.Generator, n_win: int, sx: int, sy: int, p_marker: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pitch = sx + 1
    marker = rng.random((sy, n_win * pitch)) < p_marker
    light = ~marker & (rng.random(marker.shape) < 0.2)
    hsv = np.zeros(marker.shape + (3,), np.uint8)
    hsv[marker] = (60, 200, 200)
    hsv[light] = (10, 20, 220)
    hsv[~marker & ~light] = (120, 150, 100)
    # the period's spare column is garbage: the kernel must ignore it
    hsv.reshape(sy, n_win, pitch, 3)[:, :, sx] = (60, 200, 200)
    for a in (marker, light):
        a.reshape(sy, n_win, pitch)[:, :, sx] = False
    return hsv, marker, light


@pytest.mark.parametrize("seed", range(12))
def test_labels_and_blob_sums_are_those_of_opencv(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_win, sx, sy = int(rng.integers(1, 6)), int(rng.integers(1, 30)), int(rng.integers(1, 30))
    pitch = sx + 1
    hsv, marker, light = _stacked(rng, n_win, sx, sy, rng.uniform(0.05, 0.8))
    bits = K.range_bits(MARKER_LO, MARKER_HI, HL_LO, HL_HI)
    lab, hl, st = K.label_windows(hsv, n_win, sx, pitch, bits)
    mask = np.where(marker, 255, 0).astype(np.uint8)
    n, ref = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
    np.testing.assert_array_equal(lab, ref)  # the same labels, numbered the same way
    np.testing.assert_array_equal(hl, np.where(light, 255, 0))
    assert st.shape == (n, K.N_STATS)
    ys, xs = np.indices(ref.shape)
    xl, lbl = xs % pitch, ref.ravel()
    for col, weights in ((K.ST_COUNT, None), (K.ST_SX, xl), (K.ST_SY, ys),
                         (K.ST_SXX, xl * xl), (K.ST_SYY, ys * ys), (K.ST_SXY, xl * ys)):
        w = None if weights is None else weights.ravel()
        np.testing.assert_array_equal(st[1:, col], np.bincount(lbl, w, minlength=n)[1:])
    np.testing.assert_array_equal(st[1:, K.ST_WIN],
                                  np.bincount(lbl, xs.ravel() // pitch, n)[1:]
                                  // np.maximum(st[1:, K.ST_COUNT], 1))
    lab3 = ref.reshape(sy, n_win, pitch)
    for col, edge in ((K.ST_LEFT, lab3[:, :, 0]), (K.ST_RIGHT, lab3[:, :, sx - 1]),
                      (K.ST_TOP, lab3[0, :, :sx]), (K.ST_BOTTOM, lab3[sy - 1, :, :sx])):
        touches = np.zeros(n, bool)
        touches[edge.ravel()] = True
        np.testing.assert_array_equal(st[1:, col] > 0, touches[1:])
    near = cv2.dilate(np.where(light, 255, 0).astype(np.uint8), np.ones((3, 3), np.uint8))
    by_light = np.zeros(n, bool)
    by_light[ref[(near > 0) & marker]] = True
    np.testing.assert_array_equal(st[1:, K.ST_HL] > 0, by_light[1:])


def test_range_bits_follow_inrange_including_a_wrapped_hue() -> None:
    lo = np.array([[170, 80, 60], [0, 80, 60]])
    hi = np.array([[179, 255, 255], [10, 255, 255]])
    bits = K.range_bits(lo, hi, HL_LO, HL_HI)
    rng = np.random.default_rng(3)
    hsv = np.column_stack([rng.integers(0, 180, 20000), rng.integers(0, 256, 20000),
                           rng.integers(0, 256, 20000)]).astype(np.uint8).reshape(1, -1, 3)
    m = bits[0, hsv[..., 0]] & bits[1, hsv[..., 1]] & bits[2, hsv[..., 2]]
    ref = cv2.inRange(hsv, lo[0], hi[0]) | cv2.inRange(hsv, lo[1], hi[1])
    np.testing.assert_array_equal((m & 127) > 0, ref > 0)
    np.testing.assert_array_equal(m >= 128, cv2.inRange(hsv, HL_LO, HL_HI) > 0)
    with pytest.raises(ValueError, match="at most 7"):
        K.range_bits(np.zeros((8, 3)), np.ones((8, 3)), HL_LO, HL_HI)


def test_ellipse_fit_is_opencvs_on_pixel_arcs() -> None:
    rng = np.random.default_rng(5)
    sets = []
    for _ in range(400):
        cx, cy = rng.uniform(5, 20, 2)
        a = rng.uniform(3, 10)
        b = a * rng.uniform(0.5, 1.0)
        th = rng.uniform(0, np.pi)
        t = rng.uniform(0, 2 * np.pi) + np.linspace(0, rng.uniform(0.5, 1.0) * 2 * np.pi,
                                                    int(rng.integers(12, 60)))
        x = cx + a * np.cos(t) * np.cos(th) - b * np.sin(t) * np.sin(th)
        y = cy + a * np.cos(t) * np.sin(th) + b * np.sin(t) * np.cos(th)
        sets.append(np.round(np.column_stack([x, y])))  # boundary pixel centres
    sets.append(np.array([[4.0, 0], [0, 2], [-4, 0], [0, -2], [2.8284, 1.4142],
                          [-2.8284, -1.4142]]))  # axis-aligned
    starts = np.cumsum([0] + [len(s) for s in sets])
    got = K.fit_ellipses(np.concatenate(sets), starts, np.arange(len(sets)))
    np.testing.assert_allclose(got[-1], [0, 0, 4, 8, 90], atol=1e-2)  # minor axis along y
    for s, g in zip(sets, got, strict=True):
        (ex, ey), (w, h), ang = cv2.fitEllipse(s.astype(np.float32).reshape(-1, 1, 2))
        # OpenCV returns floats: its rounding is all that differs
        np.testing.assert_allclose(g[:4], [ex, ey, w, h], rtol=0, atol=2e-5)
        if abs(w - h) > 1e-3:  # (a circle's angle is arbitrary)
            d = abs(g[4] - ang) % 180
            assert min(d, 180 - d) < 1e-3
    # too few points, and a degenerate set (OpenCV would jitter it at random): no fit
    line = np.column_stack([np.arange(8.0), 2 * np.arange(8.0)])
    bad = K.fit_ellipses(np.vstack([np.zeros((5, 2)), line]), np.array([0, 5, 13]),
                         np.array([0, 1]))
    assert np.isnan(bad).all()
