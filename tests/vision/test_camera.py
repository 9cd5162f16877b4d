import cv2
import numpy as np
import pytest

from core.data.recording import CameraCalibration, decompose_projection
from core.errors import VisionError
from core.vision import Camera

DISTS = [
    [],
    [0.1, -0.05, 0.001, -0.002],
    [-0.3, 0.1, 0.001, 0.002, -0.02],
    [-0.3, 0.1, 0.001, 0.002, -0.02, 0.01, 0.002, 0.001],
    [-0.3, 0.1, 0.001, 0.002, -0.02, 0.01, 0.002, 0.001, 0.001, -0.001, 0.002, 0.0005],
    [-0.3, 0.1, 0.001, 0.002, -0.02, 0.01, 0.002, 0.001, 0.001, -0.001, 0.002, 0.0005, 0.01,
     -0.02],
]


def _camera(dist: list[float]) -> tuple[Camera, np.ndarray]:
    rvec = np.array([0.1, -0.2, 0.05])
    R = cv2.Rodrigues(rvec)[0]
    K = np.array([[800.0, 0, 320], [0, 790, 240], [0, 0, 1]])
    return Camera("c", 640, 480, K, np.array(dist), R, np.array([5.0, -3.0, 300.0])), rvec


@pytest.mark.parametrize("dist", DISTS, ids=lambda d: f"{len(d)}coef")
def test_project_matches_opencv(dist: list[float]) -> None:
    cam, rvec = _camera(dist)
    X = np.random.default_rng(0).normal(0, 40, (200, 3))
    ref = cv2.projectPoints(X, rvec, cam.t, cam.K, np.array(dist) if dist else None)[0]
    assert np.abs(cam.project(X) - ref.reshape(-1, 2)).max() < 1e-9


@pytest.mark.parametrize("dist", DISTS, ids=lambda d: f"{len(d)}coef")
def test_jacobian_matches_finite_differences(dist: list[float]) -> None:
    cam, _ = _camera(dist)
    X = np.random.default_rng(1).normal(0, 40, (50, 3))
    uv, J = cam.project_jacobian(X)
    assert np.allclose(uv, cam.project(X), atol=1e-12)
    h = 1e-4
    Jn = np.stack([(cam.project(X + h * e) - cam.project(X - h * e)) / (2 * h)
                   for e in np.eye(3)], axis=-1)
    assert np.abs(J - Jn).max() < 1e-6


@pytest.mark.parametrize("dist", DISTS, ids=lambda d: f"{len(d)}coef")
def test_undistort_round_trip_and_opencv(dist: list[float]) -> None:
    cam, _ = _camera(dist)
    rng = np.random.default_rng(2)
    uv = np.column_stack([rng.uniform(0, 639, 300), rng.uniform(0, 479, 300)])
    xn = cam.undistort_points(uv)
    assert np.abs(cam.normalized_to_pixels(xn) - uv).max() < 1e-8
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, None, None, None, crit)
    assert np.abs(xn - ref.reshape(-1, 2)).max() < 1e-7
    ideal = cam.undistort_to_ideal(uv)
    assert np.allclose(cam.ideal_to_normalized(ideal), xn, atol=1e-12)


def test_from_calibration_and_p_matrix_camera() -> None:
    cam, _ = _camera([])
    cal = CameraCalibration("p", 640, 480, cam.K, np.zeros(0), cam.R, cam.t, "p", source="P")
    K, R, t = decompose_projection(3.7 * cal.P)
    c2 = Camera.from_calibration(CameraCalibration("p", 640, 480, K, np.zeros(0), R, t, "p"))
    X = np.random.default_rng(3).normal(0, 30, (20, 3))
    h = np.hstack([X, np.ones((20, 1))]) @ cal.P.T
    assert np.abs(c2.project(X) - h[:, :2] / h[:, 2:]).max() < 1e-8
    assert np.allclose(c2.center_world, cam.center_world)


def test_bad_camera_input() -> None:
    K = np.eye(3)
    with pytest.raises(VisionError, match="distortion coefficients"):
        Camera("c", 10, 10, K, np.zeros(3), np.eye(3), np.zeros(3))
    with pytest.raises(VisionError, match="not a rotation"):
        Camera("c", 10, 10, K, np.zeros(0), 2 * np.eye(3), np.zeros(3))
    cam = Camera("c", 10, 10, K, np.zeros(0), np.eye(3), np.zeros(3))
    with pytest.raises(VisionError, match=r"\(N, 3\)"):
        cam.project(np.zeros((4, 2)))


@pytest.mark.parametrize("dist", DISTS, ids=lambda d: f"{len(d)}coef")
def test_analytic_jacobian_equals_the_complex_step_derivative(dist: list[float]) -> None:
    """The written-out derivative against the forward model evaluated at complex points (exact
    to rounding), with a skewed K so that every term of the chain is exercised."""
    cam0, _ = _camera(dist)
    K = cam0.K.copy()
    K[0, 1] = 1.5
    cam = Camera("c", 640, 480, K, np.array(dist), cam0.R, cam0.t)
    X = np.random.default_rng(3).normal(0, 40, (40, 3))
    uv, J = cam.project_jacobian(X)
    step = 1e-30
    ref = np.empty_like(J)
    for i in range(3):
        Xc = X.astype(np.complex128)
        Xc[:, i] += 1j * step
        ref[:, :, i] = cam._project_any(Xc).imag / step
    assert np.allclose(uv, cam.project(X), rtol=0, atol=1e-12)
    assert np.abs(J - ref).max() <= 1e-10 * np.abs(ref).max()


def test_camera_stack_equals_each_camera_with_mixed_distortion_models() -> None:
    """All views in one pass: the same pixels, Jacobians and depths as camera by camera,
    also when only some cameras have a rational, thin-prism or tilted-sensor model."""
    from core.vision.camera import CameraStack

    cams = []
    for i, dist in enumerate([DISTS[0], DISTS[2], DISTS[5]]):
        cam, _ = _camera(dist)
        R = cv2.Rodrigues(np.array([0.1, -0.2 + 0.3 * i, 0.05]))[0]
        cams.append(Camera(f"c{i}", 640, 480, cam.K, np.array(dist), R,
                           np.array([5.0 - 20 * i, -3.0, 300.0])))
    stack = CameraStack(cams)
    X = np.random.default_rng(4).normal(0, 40, (30, 3))
    uv, J = stack.project_jacobian(X)
    np.testing.assert_allclose(stack.project(X), uv, rtol=0, atol=1e-12)
    for c, cam in enumerate(cams):
        u1, J1 = cam.project_jacobian(X)
        np.testing.assert_allclose(uv[c], u1, rtol=0, atol=1e-9)
        np.testing.assert_allclose(J[c], J1, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(stack.depth(X)[c], cam.depth(X), rtol=0, atol=1e-12)
