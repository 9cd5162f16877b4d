import cv2
import numpy as np
import pytest

from core.errors import VisionError
from core.vision import Rig, linear_triangulate
from tests.vision.synthetic import make_rig


def _ideal(rig: Rig, X: np.ndarray) -> list[np.ndarray]:
    return [cam.undistort_to_ideal(cam.project(X)) for cam in rig.cameras]


def test_fundamental_matrices_of_every_ordered_pair() -> None:
    rig = make_rig()
    X = np.random.default_rng(0).normal(0, 20, (30, 3))
    ideal = _ideal(rig, X)
    for i in range(3):
        for j in range(3):
            if i == j:
                continue
            d = rig.epipolar_distance(i, j, ideal[i], ideal[j])
            assert np.abs(np.diag(d)).max() < 1e-6
            assert np.median(d[~np.eye(30, dtype=bool)]) > 1.0  # other pairs are not on it
            # F_ji is the transpose of F_ij (up to scale and sign)
            Fij, Fji = rig.fundamental(i, j), rig.fundamental(j, i)
            assert min(np.abs(Fij - Fji.T).max(), np.abs(Fij + Fji.T).max()) < 1e-9


def test_point_on_a_known_epipolar_line() -> None:
    rig = make_rig()
    cam0, cam1 = rig.cameras[0], rig.cameras[1]
    # points along one viewing ray of camera 0 all lie on one epipolar line in camera 1
    ray = np.array([0.05, -0.02, 1.0])
    Xc = np.outer(np.linspace(200, 400, 7), ray)
    Xw = (Xc - cam0.t) @ cam0.R
    ideal0 = cam0.undistort_to_ideal(cam0.project(Xw))
    assert np.ptp(ideal0, axis=0).max() < 1e-8
    line = rig.epipolar_lines(0, 1, ideal0[:1])[0]
    ideal1 = cam1.undistort_to_ideal(cam1.project(Xw))
    assert np.abs(ideal1 @ line[:2] + line[2]).max() < 1e-7
    # a point moved 3 px along the line's normal lies 3 px from it
    off = ideal1[0] + 3.0 * line[:2]
    assert abs(off @ line[:2] + line[2] - 3.0) < 1e-9


def test_transfer_of_a_pair_into_the_third_view() -> None:
    rig = make_rig()
    X = np.random.default_rng(1).normal(0, 20, (40, 3))
    ideal = _ideal(rig, X)
    for i, j, k in [(0, 1, 2), (1, 2, 0), (0, 2, 1)]:
        pk, parallel = rig.transfer(i, j, k, ideal[i], ideal[j])
        assert np.abs(pk - ideal[k]).max() < 1e-6
        assert not parallel.any()


def test_transfer_near_parallel_lines_uses_triangulation() -> None:
    rig = make_rig()
    c = np.array([cam.center_world for cam in rig.cameras])
    n = np.cross(c[1] - c[0], c[2] - c[0])
    n /= np.linalg.norm(n)
    # points in the plane of the three centres (the trifocal plane), near the rig's centre
    u = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
    v = np.cross(n, u)
    centroid = c.mean(axis=0)
    X = centroid + np.outer([10, -20, 5], u) + np.outer([5, 0, -15], v)
    ideal = _ideal(rig, X)
    pk, parallel = rig.transfer(0, 1, 2, ideal[0], ideal[1])
    assert parallel.all()
    assert np.abs(pk - ideal[2]).max() < 1e-6
    # plain intersection of the (nearly identical) lines would be meaningless there
    li = rig.epipolar_lines(0, 2, ideal[0])
    lj = rig.epipolar_lines(1, 2, ideal[1])
    assert np.abs(np.cross(li, lj)[:, 2]).max() < 1e-6


def test_working_point_and_errors() -> None:
    rig = make_rig()
    assert np.linalg.norm(rig.working_point()) < 1e-6
    with pytest.raises(VisionError, match="2 or 3 cameras"):
        Rig(list(rig.cameras[:1]))
    with pytest.raises(VisionError, match="three different views"):
        rig.transfer(0, 0, 2, np.zeros((1, 2)), np.zeros((1, 2)))


def test_linear_triangulation_matches_opencv_two_views() -> None:
    rig = make_rig(distortion=False)
    X = np.random.default_rng(4).normal(0, 20, (25, 3))
    c0, c1 = rig.cameras[:2]
    x0, x1 = c0.project(X), c1.project(X)
    ref = cv2.triangulatePoints(c0.P, c1.P, x0.T, x1.T)
    ref = (ref[:3] / ref[3]).T
    norm = np.stack([c0.undistort_points(x0), c1.undistort_points(x1)], axis=1)
    mine = linear_triangulate([c0, c1], norm)
    assert np.abs(mine - ref).max() < 1e-7
    assert np.abs(mine - X).max() < 1e-8
