"""Board detection, the bundle adjustment's Jacobian, recovering a known rig, and the
calibration's refusals (never seen, too few views, all views parallel)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from core.data.board import BoardSpec
from core.data.calibration import CameraCalibration
from core.data.calibration_frames import CalibrationFrames
from core.data.synth.calibration import board_poses, rig_focus, rig_for_seed
from core.data.synth.rig import project
from core.errors import VisionError
from core.vision import Camera, triangulate
from core.vision.board_detection import BoardView
from core.vision.bundle_adjustment import (
    LensModel,
    Observations,
    RigSolution,
    _project,
    project_observations,
)
from core.vision.rig_calibration import (
    CameraViews,
    RigCalibrationConfig,
    calibrate_rig,
    detect_views,
)
from tests.data.calibration_kit import SEED, SMALL, SMALL_BOARD, SMALL_RIG, shared_small


@pytest.fixture(scope="module")
def small_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return shared_small(tmp_path_factory)


@pytest.fixture(scope="module")
def small_views(small_set: Path) -> list[CameraViews]:
    frames = CalibrationFrames([small_set / f"cam{i}" for i in range(3)])
    views = detect_views(frames, SMALL_BOARD)
    out = [CameraViews(frames.names[c], str(frames.paths[c]), *frames.size(c), views[c])
           for c in range(3)]
    frames.close()
    return out


def volume_rms_mm(true: list[CameraCalibration], est: list[CameraCalibration]) -> float:
    """A 30 x 30 x 10 mm grid at the focus through the true cameras, triangulated with the
    estimate, rigidly aligned: RMS, mm."""
    g = np.linspace(-15, 15, 7)
    X = np.stack(np.meshgrid(g, g, np.linspace(-5, 5, 3), indexing="ij"), -1).reshape(-1, 3)
    X = X + rig_focus(true)
    px = np.stack([Camera.from_calibration(c).project(X) for c in true], axis=1)
    Y = triangulate([Camera.from_calibration(c) for c in est], px).points_world
    ca, cb = Y.mean(0), X.mean(0)
    U, _, Vt = np.linalg.svd((Y - ca).T @ (X - cb))
    R = Vt.T @ np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
    return float(np.sqrt(np.mean(np.sum(((Y - ca) @ R.T + cb - X) ** 2, axis=1))))


def test_detected_corners_lie_where_the_true_cameras_put_them(small_set: Path,
                                                             small_views: list[CameraViews]
                                                             ) -> None:
    meta = json.loads((small_set / "board.json").read_text())
    R = np.array(meta["R_world_board"])
    t = np.array(meta["t_world_board_mm"])
    cams = rig_for_seed(SMALL_RIG, SEED)
    errors = []
    for cam, views in zip(cams, small_views, strict=True):
        assert len(views.views) >= 15  # the board is found in most frames
        for k, v in views.views.items():
            X = SMALL_BOARD.corners_board[v.ids] @ R[k].T + t[k]
            errors.append(v.pixels - project(cam, X))
    e = np.concatenate(errors)
    norm = np.linalg.norm(e, axis=1)
    assert np.median(norm) < 0.15 and np.percentile(norm, 80) < 0.3  # px: subpixel
    assert np.all(np.abs(np.median(e, axis=0)) < 0.03)  # and unbiased


def _random_solution(rng: np.random.Generator, C: int = 3, F: int = 5) -> RigSolution:
    intr = np.column_stack([rng.uniform(3000, 4000, (C, 2)), rng.uniform(300, 340, (C, 2)),
                            rng.normal(0, 0.3, (C, 5))])
    return RigSolution(intr, np.vstack([np.zeros(3), rng.normal(0, 0.5, (C - 1, 3))]),
                       np.vstack([np.zeros(3), rng.normal(0, 50, (C - 1, 3))]),
                       rng.normal(0, 1, (F, 3)), rng.normal(0, 10, (F, 3)) + [0, 0, 500])


def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(0)
    sol = _random_solution(rng)
    n = 60
    obs = Observations(rng.integers(0, 3, n), rng.integers(0, 5, n),
                       np.column_stack([rng.uniform(0, 50, (n, 2)), np.zeros(n)]),
                       np.zeros((n, 2)))
    uv, J = _project(sol, obs, jacobian=True)
    fields = {"intr": [("intrinsics", j) for j in range(9)],
              "cam": [("rvec_cam", j) for j in range(3)] + [("t_cam", j) for j in range(3)],
              "board": [("rvec_board", j) for j in range(3)] + [("t_board", j)
                                                                for j in range(3)]}
    h = 1e-6
    for key, params in fields.items():
        for col, (name, j) in enumerate(params):
            arrays = {f: getattr(sol, f).copy() for f in ("intrinsics", "rvec_cam", "t_cam",
                                                          "rvec_board", "t_board")}
            arrays[name][:, j] += h
            numeric = (project_observations(RigSolution(**arrays), obs) - uv) / h
            analytic = J[key][:, :, col]
            scale = np.abs(analytic).max() + 1e-9
            assert np.abs(numeric - analytic).max() < 1e-4 * scale, (key, name, j)


def _synthetic_views(cams: list[CameraCalibration], board: BoardSpec, R: np.ndarray,
                     t: np.ndarray, rng: np.random.Generator, sigma_px: float
                     ) -> list[CameraViews]:
    """Projected board corners (with noise) wherever they fall inside the image."""
    out = []
    for cam in cams:
        views = {}
        for k in range(len(R)):
            X = board.corners_board @ R[k].T + t[k]
            px = project(cam, X) + rng.normal(0, sigma_px, (board.corner_count, 2))
            inside = ((px[:, 0] > 5) & (px[:, 0] < cam.width - 6) & (px[:, 1] > 5)
                      & (px[:, 1] < cam.height - 6))
            if inside.sum() >= 6:
                ids = np.flatnonzero(inside)
                views[k] = BoardView(ids=ids, pixels=px[inside])
        out.append(CameraViews(cam.name, f"{cam.name}.mp4", cam.width, cam.height, views))
    return out


def test_bundle_adjustment_recovers_a_known_rig() -> None:
    from core.data.synth.calibration import CALIBRATION_SCENARIOS

    cfg = CALIBRATION_SCENARIOS["calibration"]
    rng = np.random.default_rng(5)
    true = rig_for_seed(cfg.rig, 11)
    R, t = board_poses(cfg, rig_focus(true), rng, 40)
    cams = _synthetic_views(true, cfg.board, R, t, rng, sigma_px=0.1)
    cal = calibrate_rig(cams, cfg.board, RigCalibrationConfig(lens=LensModel(
        radial_terms=2, tangential=True)))  # the principal point fixed at the centre
    for est, tr, rep in zip(cal.cameras, true, cal.report["cameras"], strict=True):
        assert est.K[0, 0] == pytest.approx(tr.K[0, 0], rel=5e-3)
        assert rep["reprojection_rms_px"] < 0.2  # the noise is 0.1 px per coordinate
    assert volume_rms_mm(true, list(cal.cameras)) < 0.005
    # the world is camera 0's frame: the others' poses relative to it are the true ones (a
    # rotation absorbs the true principal point's offset from the centre, up to 5 px)
    rel_true = true[1].R @ true[0].R.T
    assert np.allclose(cal.cameras[0].R, np.eye(3)) and np.allclose(cal.cameras[0].t, 0)
    assert np.degrees(np.arccos((np.trace(cal.cameras[1].R.T @ rel_true) - 1) / 2)) < 0.15
    t_rel = true[1].t - rel_true @ true[0].t
    assert np.linalg.norm(cal.cameras[1].t - t_rel) < 0.02 * np.linalg.norm(t_rel)


def test_symmetric_checkerboard_numbering_is_settled_per_view() -> None:
    from core.data.synth.calibration import CALIBRATION_SCENARIOS

    board = BoardSpec(kind="checkerboard", squares_x=7, squares_y=5, square_mm=8.0)
    cfg = CALIBRATION_SCENARIOS["calibration"]
    rng = np.random.default_rng(6)
    true = rig_for_seed(cfg.rig, 2)
    R, t = board_poses(cfg, rig_focus(true), rng, 30)
    cams = _synthetic_views(true, board, R, t, rng, sigma_px=0.1)
    # a checkerboard is seen whole; and a detector may number it from either end
    for cam in cams:
        for k in list(cam.views):
            v = cam.views[k]
            if len(v) < board.corner_count:
                del cam.views[k]
            elif rng.uniform() < 0.5:
                cam.views[k] = BoardView(ids=v.ids, pixels=v.pixels[::-1].copy())
    cal = calibrate_rig(cams, board)
    assert max(c["reprojection_rms_px"] for c in cal.report["cameras"]) < 0.2
    assert volume_rms_mm(true, list(cal.cameras)) < 0.01


def test_calibrating_the_rendered_set(small_set: Path, small_views: list[CameraViews]) -> None:
    cal = calibrate_rig(small_views, SMALL_BOARD)
    true = rig_for_seed(SMALL_RIG, SEED)
    for est, tr, rep in zip(cal.cameras, true, cal.report["cameras"], strict=True):
        assert est.K[0, 0] == pytest.approx(tr.K[0, 0], rel=0.01)
        assert rep["reprojection_rms_px"] < 0.4
        assert rep["frames_used"] >= 15
        assert 0.5 < rep["coverage"] <= 1.0
    assert volume_rms_mm(true, list(cal.cameras)) < 0.02
    tri = cal.report["triangulation"]
    assert tri["frames"] >= 15 and tri["rms_mm"] < 0.1
    assert "cam0" in cal.report["world_frame"]


def _views_of(poses: tuple[np.ndarray, np.ndarray], seed: int = 0) -> list[CameraViews]:
    true = rig_for_seed(SMALL_RIG, SEED)
    return _synthetic_views(true, SMALL_BOARD, *poses, np.random.default_rng(seed), 0.1)


def test_a_camera_that_never_sees_the_board_is_named() -> None:
    rng = np.random.default_rng(1)
    cams = _views_of(board_poses(SMALL, rig_focus(rig_for_seed(SMALL_RIG, SEED)), rng, 12))
    cams[2].views.clear()
    with pytest.raises(VisionError, match=r"^cam2\.mp4: the board was never detected"):
        calibrate_rig(cams, SMALL_BOARD)


def test_too_few_views_are_refused() -> None:
    rng = np.random.default_rng(1)
    cams = _views_of(board_poses(SMALL, rig_focus(rig_for_seed(SMALL_RIG, SEED)), rng, 12))
    for k in sorted(cams[1].views)[5:]:
        del cams[1].views[k]
    with pytest.raises(VisionError, match=r"^cam1\.mp4: the board was found in only 5 frames"):
        calibrate_rig(cams, SMALL_BOARD)


def test_parallel_board_poses_are_degenerate() -> None:
    flat = dataclasses.replace(SMALL, max_tilt_deg=0.0)
    rng = np.random.default_rng(1)
    R, t = board_poses(flat, rig_focus(rig_for_seed(SMALL_RIG, SEED)), rng, 12)
    R[:] = R[0]  # not even turned about the vertical: all parallel
    with pytest.raises(VisionError, match="nearly parallel"):
        calibrate_rig(_views_of((R, t)), SMALL_BOARD, RigCalibrationConfig(min_frames=3))


def test_checkerboard_corners_are_found_to_subpixel() -> None:
    from core.data.synth.calibration import BoardRenderer
    from core.vision.board_detection import BoardDetector

    board = BoardSpec(kind="checkerboard", squares_x=6, squares_y=5, square_mm=8.0)
    cam = rig_for_seed(SMALL_RIG, SEED)[0]
    rng = np.random.default_rng(4)
    R, t = board_poses(dataclasses.replace(SMALL, board=board, volume_mm=(4.0, 4.0, 4.0)),
                       rig_focus(rig_for_seed(SMALL_RIG, SEED)), rng, 3)
    renderer = BoardRenderer(cam, board)
    found = 0
    for k in range(3):
        img = renderer.render(R[k], t[k], gain=0.85, offset=15.0, blur_sigma_px=0.5,
                              noise=rng.normal(0, 1.5, (cam.height, cam.width)).astype(
                                  np.float32))
        view = BoardDetector(board).detect(img)
        if view is None:
            continue
        found += 1
        truth = project(cam, board.corners_board @ R[k].T + t[k])
        e = np.linalg.norm(view.pixels - truth[view.ids], axis=1)
        e_flip = np.linalg.norm(view.pixels - truth[board.corner_count - 1 - view.ids], axis=1)
        assert min(np.median(e), np.median(e_flip)) < 0.15  # either numbering, to subpixel
    assert found >= 2
