"""Tracking-mode correspondence of predicted landmarks."""

from __future__ import annotations

import numpy as np

from core.data import CameraCalibration
from core.vision.camera import Camera
from core.vision.gated import measure_landmarks
from core.vision.rig import Rig


def _rig() -> Rig:
    cams = []
    for i in range(3):
        ang = 2 * np.pi * i / 3
        c = np.array([300 * np.cos(ang), 300 * np.sin(ang), 400.0])
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        K = np.array([[4000.0, 0, 320], [0, 4000.0, 240], [0, 0, 1]])
        cams.append(Camera.from_calibration(CameraCalibration(
            f"cam{i}", 640, 480, K, np.array([-0.1, 0.05, 0, 0, 0]), R, -R @ c, "x.mp4")))
    return Rig(cams)


def test_close_markers_are_not_swapped_and_are_reconstructed_exactly() -> None:
    rig = _rig()
    rng = np.random.default_rng(0)
    truth = rng.uniform(-15, 15, (12, 3)) * np.array([1, 1, 0.1])
    truth[1] = truth[0] + [3.0, 0, 0]  # two markers 3 mm apart
    dets = [cam.project(truth)[rng.permutation(12)] for cam in rig.cameras]
    predicted = truth + rng.normal(scale=0.3, size=truth.shape)
    cov = np.broadcast_to(np.eye(3) * 0.3**2, (12, 3, 3))
    m = measure_landmarks(rig, dets, predicted, cov, sigma_px=0.1)
    assert np.all(m.n_views == 3)
    np.testing.assert_allclose(m.points_world, truth, atol=1e-6)


def test_a_wrong_view_falls_back_to_the_other_two() -> None:
    rig = _rig()
    truth = np.array([[0.0, 0.0, 0.0], [10.0, 5.0, 1.0]])
    dets = [cam.project(truth) for cam in rig.cameras]
    dets[2][0] += [6.0, 0.0]  # a highlight shifted marker 0 in camera 2 by 6 px
    cov = np.broadcast_to(np.eye(3) * 0.2**2, (2, 3, 3))
    m = measure_landmarks(rig, dets, truth, cov, sigma_px=0.2, gate_probability=0.99999)
    assert m.n_views[1] == 3
    assert m.n_views[0] == 2 and m.pixel_index[0, 2] == -1
    np.testing.assert_allclose(m.points_world[0], truth[0], atol=1e-6)
    # without the two-view fallback it is dropped, never kept wrong
    m3 = measure_landmarks(rig, dets, truth, cov, sigma_px=0.2, gate_probability=0.99999,
                           two_view=False)
    assert m3.n_views[0] == 0 and np.isnan(m3.points_world[0]).all()


def test_nothing_in_the_gates_gives_nothing() -> None:
    rig = _rig()
    truth = np.zeros((1, 3))
    far = [cam.project(truth) + 80.0 for cam in rig.cameras]
    m = measure_landmarks(rig, far, truth, np.eye(3)[None] * 0.01)
    assert m.n_views[0] == 0
    m0 = measure_landmarks(rig, [np.zeros((0, 2))] * 3, truth, np.eye(3)[None] * 0.01)
    assert m0.n_views[0] == 0
