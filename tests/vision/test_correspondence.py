import numpy as np
import pytest

from core.errors import VisionError
from core.vision import Camera, CorrespondenceConfig, Rig, find_correspondences
from tests.vision.synthetic import make_rig, marker_field


def _views(rig: Rig, X: np.ndarray, rng: np.random.Generator, sigma: float = 0.0,
           shuffle: bool = True) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Projected points per camera (shuffled) and, per camera, marker -> detection index."""
    pix, where = [], []
    for cam in rig.cameras:
        uv = cam.project(X) + rng.normal(0, sigma, (X.shape[0], 2))
        perm = rng.permutation(X.shape[0]) if shuffle else np.arange(X.shape[0])
        pix.append(uv[perm])
        inv = np.empty_like(perm)
        inv[perm] = np.arange(perm.size)
        where.append(inv)
    return pix, where


def _check_unique(corr, n_cameras: int) -> None:
    for c in range(n_cameras):
        used = corr.pixel_index[:, c][corr.pixel_index[:, c] >= 0]
        assert used.size == np.unique(used).size


def test_noise_free_frame_gives_every_triplet() -> None:
    rig = make_rig()
    X = marker_field(26, seed=1)
    rng = np.random.default_rng(0)
    pix, where = _views(rig, X, rng)
    corr = find_correspondences(rig, pix)
    assert len(corr) == 26 and (corr.n_views == 3).all()
    d = np.linalg.norm(corr.points_world[:, None] - X[None], axis=2)
    m = d.argmin(axis=1)
    assert d.min(axis=1).max() < 1e-8
    for c in range(3):
        assert np.array_equal(corr.pixel_index[:, c], where[c][m])
    assert (corr.landmark == -1).all()
    assert np.all(corr.c1_mm < 1e-6)
    _check_unique(corr, 3)


def test_noisy_frame_is_accurate_and_consistent() -> None:
    rig = make_rig()
    X = marker_field(26, seed=2)
    pix, _ = _views(rig, X, np.random.default_rng(1), sigma=0.15)
    corr = find_correspondences(rig, pix)
    assert len(corr) == 26
    err = np.linalg.norm(corr.points_world[:, None] - X[None], axis=2).min(axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.1
    # the covariance describes the error (chi-square 3 dof, 99.9 % -> 16.3)
    m = np.linalg.norm(corr.points_world[:, None] - X[None], axis=2).argmin(axis=1)
    e = corr.points_world - X[m]
    m2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(corr.cov), e)
    assert np.mean(m2) < 6.0 and m2.max() < 25.0


def test_conflicting_candidate_is_settled_by_c1() -> None:
    rig = make_rig()
    X = marker_field(6, seed=3)
    pix, where = _views(rig, X, np.random.default_rng(2), shuffle=False)
    # a spurious point in view 2 next to marker 0's true image: both make a C2 candidate
    # with marker 0's points of views 0 and 1, sharing them
    spurious = pix[2][0] + np.array([1.2, 0.0])
    pix[2] = np.vstack([pix[2], spurious])
    cfg = CorrespondenceConfig(two_view=False)
    corr = find_correspondences(rig, pix, cfg)
    assert len(corr) == 6
    row = np.flatnonzero(corr.pixel_index[:, 0] == 0)[0]
    assert corr.pixel_index[row, 2] == 0  # the true point, not the spurious one (index 6)
    assert 6 not in corr.pixel_index[:, 2]
    _check_unique(corr, 3)
    # put the spurious point first in the list: the outcome is the same
    pix[2] = np.vstack([spurious, pix[2][:6]])
    corr2 = find_correspondences(rig, pix, cfg)
    row = np.flatnonzero(corr2.pixel_index[:, 0] == 0)[0]
    assert corr2.pixel_index[row, 2] == 1


def test_prediction_gate_keeps_and_labels_only_predicted_markers() -> None:
    rig = make_rig()
    X = marker_field(20, seed=4)
    rng = np.random.default_rng(3)
    pix, _ = _views(rig, X, rng, sigma=0.1)
    sel = np.array([3, 7, 11, 15])
    pred = X[sel] + rng.normal(0, 0.3, (4, 3))
    cov = np.repeat((0.5**2 * np.eye(3))[None], 4, axis=0)
    corr = find_correspondences(rig, pix, predicted=pred, predicted_cov=cov)
    assert len(corr) == 4
    for n in range(4):
        lm = corr.landmark[n]
        assert np.linalg.norm(corr.points_world[n] - X[sel[lm]]) < 0.2
    assert sorted(corr.landmark.tolist()) == [0, 1, 2, 3]
    # a prediction far from every marker (in its own uncertainty) finds nothing
    far = find_correspondences(rig, pix, predicted=X[:1] + [0, 0, 8.0],
                               predicted_cov=np.eye(3)[None] * 0.25)
    assert len(far) == 0
    # with keep_unassociated the others come too, unlabelled
    both = find_correspondences(rig, pix, CorrespondenceConfig(keep_unassociated=True),
                                predicted=pred, predicted_cov=cov)
    assert len(both) == 20 and (both.landmark >= 0).sum() == 4
    with pytest.raises(VisionError, match="predicted_cov"):
        find_correspondences(rig, pix, predicted=pred)


def test_two_view_fallback_with_prediction() -> None:
    rig = make_rig()
    X = marker_field(12, seed=5)
    pix, where = _views(rig, X, np.random.default_rng(4), sigma=0.1)
    hidden = 5
    pix[2] = np.delete(pix[2], where[2][hidden], axis=0)
    cov = np.repeat((0.5**2 * np.eye(3))[None], 12, axis=0)
    corr = find_correspondences(rig, pix, predicted=X, predicted_cov=cov)
    assert len(corr) == 12
    two = np.flatnonzero(corr.n_views == 2)
    assert two.size == 1 and corr.landmark[two[0]] == hidden
    assert corr.pixel_index[two[0], 2] == -1
    assert np.linalg.norm(corr.points_world[two[0]] - X[hidden]) < 0.2
    three = np.flatnonzero(corr.n_views == 3)
    assert np.trace(corr.cov[two[0]]) > np.trace(corr.cov[three]).max()
    # without a prediction the third camera should have seen it: no point
    plain = find_correspondences(rig, pix)
    assert len(plain) == 11 and (plain.n_views == 3).all()


def test_two_view_fallback_outside_the_third_image() -> None:
    rig = make_rig()
    c2 = rig.cameras[2]
    K = c2.K.copy()
    K[0, 2] += 2000.0  # the third camera now looks beside the markers
    rig2 = Rig([rig.cameras[0], rig.cameras[1],
                Camera(c2.name, c2.width, c2.height, K, c2.dist, c2.R, c2.t)])
    X = marker_field(10, seed=6)
    pix, _ = _views(rig2, X, np.random.default_rng(5), sigma=0.05)
    pix[2] = np.zeros((0, 2))
    corr = find_correspondences(rig2, pix)
    assert len(corr) == 10 and (corr.n_views == 2).all()
    err = np.linalg.norm(corr.points_world[:, None] - X[None], axis=2).min(axis=1)
    assert err.max() < 0.2


def test_clutter_creates_no_false_points() -> None:
    rig = make_rig()
    X = marker_field(26, seed=7)
    rng = np.random.default_rng(6)
    pix, _ = _views(rig, X, rng, sigma=0.1)
    for c in range(3):
        clutter = np.column_stack([rng.uniform(0, 640, 15), rng.uniform(0, 480, 15)])
        pix[c] = np.vstack([pix[c], clutter])
    corr = find_correspondences(rig, pix)
    err = np.linalg.norm(corr.points_world[:, None] - X[None], axis=2).min(axis=1)
    assert err.max() < 0.2
    assert len(corr) >= 25
    _check_unique(corr, 3)


def test_two_camera_rig() -> None:
    rig3 = make_rig()
    rig = Rig(list(rig3.cameras[:2]))
    X = marker_field(8, seed=8)
    pix, _ = _views(rig, X, np.random.default_rng(7))
    corr = find_correspondences(rig, pix)
    err = np.linalg.norm(corr.points_world[:, None] - X[None], axis=2).min(axis=1)
    assert len(corr) >= 6 and err.max() < 1e-6 and (corr.n_views == 2).all()


def test_empty_and_bad_input() -> None:
    rig = make_rig()
    empty = find_correspondences(rig, [np.zeros((0, 2))] * 3)
    assert len(empty) == 0 and empty.pixel_index.shape == (0, 3)
    with pytest.raises(VisionError, match="3 cameras"):
        find_correspondences(rig, [np.zeros((0, 2))] * 2)
    with pytest.raises(VisionError, match="non-finite"):
        find_correspondences(rig, [np.full((1, 2), np.nan)] * 3)
