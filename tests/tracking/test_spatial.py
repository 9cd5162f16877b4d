"""The neighbours' share of the model error (core/tracking/spatial.py)."""

from __future__ import annotations

import numpy as np
import pytest

from core.tracking.spatial import SpatialResidual, fit_spatial_residual


def _correlated(rng: np.random.Generator, frames: int, points: int) -> np.ndarray:
    """(frames, points, 3) mm: a common motion shared by every point plus each point's own."""
    common = rng.standard_normal((frames, 1, 3)) * [0.05, 0.05, 0.2]
    own = 0.03 * rng.standard_normal((frames, points, 3))
    return common + own


def test_the_fit_is_the_joint_covariance_of_complete_frames() -> None:
    rng = np.random.default_rng(0)
    r = _correlated(rng, 4000, 3)
    r[5, 1] = np.nan  # an incomplete frame is left out
    sp = fit_spatial_residual([7, 8, 9], r)
    assert sp is not None and sp.cov_mm2.shape == (9, 9)
    full = r[np.all(np.isfinite(r.reshape(4000, 9)), axis=1)].reshape(-1, 9)
    assert np.allclose(sp.cov_mm2, np.cov(full.T))
    # z of two points: 0.04 / (0.04 + 0.0009)
    assert sp.correlation()[2, 5] == pytest.approx(0.04 / 0.0409, abs=0.02)


def test_too_few_frames_or_a_single_point_give_none() -> None:
    rng = np.random.default_rng(1)
    assert fit_spatial_residual([0, 1, 2], _correlated(rng, 30, 3)) is None  # < 36 frames
    assert fit_spatial_residual([0], _correlated(rng, 500, 1)) is None
    with pytest.raises(ValueError, match="shape"):
        fit_spatial_residual([0, 1], np.zeros((50, 3, 3)))


def test_an_unseen_point_takes_the_gaussian_conditional_of_the_seen_ones() -> None:
    rng = np.random.default_rng(2)
    A = rng.standard_normal((9, 9))
    C = A @ A.T + 0.1 * np.eye(9)
    sp = SpatialResidual(np.array([4, 5, 6]), C)
    nu = rng.standard_normal((3, 3))
    # the frame's landmarks in another order, with one the fit never saw (id 9)
    ids = np.array([6, 9, 4, 5])
    measured = np.array([True, True, False, True])
    innov = np.vstack([nu[2], [5.0, 5.0, 5.0], nu[0], nu[1]])
    delta, drop = sp.condition(ids, measured, innov)
    o = [3, 4, 5, 6, 7, 8]  # ids 5 and 6
    u = [0, 1, 2]  # id 4
    gain = C[np.ix_(u, o)] @ np.linalg.inv(C[np.ix_(o, o)])
    assert np.allclose(delta[2], gain @ np.concatenate([nu[1], nu[2]]))
    assert np.allclose(drop[2], gain @ C[np.ix_(o, u)])
    assert not delta[[0, 1, 3]].any() and not drop[[0, 1, 3]].any()


def test_nothing_or_everything_measured_changes_nothing() -> None:
    sp = SpatialResidual(np.arange(2), np.eye(6) + 0.5)
    for measured in ([True, True], [False, False]):
        delta, drop = sp.condition([0, 1], measured, np.ones((2, 3)))
        assert not delta.any() and not drop.any()


def test_the_share_predicts_an_unseen_point_better_than_nothing() -> None:
    """On fresh samples of the same correlated motion, the conditional mean of a withheld
    point from the others' values has a third of its error without them."""
    rng = np.random.default_rng(3)
    sp = fit_spatial_residual(np.arange(4), _correlated(rng, 2000, 4))
    assert sp is not None
    test = _correlated(rng, 500, 4)
    err_with, err_without = [], []
    for r in test:
        delta, _ = sp.condition(np.arange(4), [True, True, True, False], r)
        err_with.append(np.linalg.norm(delta[3] - r[3]))
        err_without.append(np.linalg.norm(r[3]))
    assert np.mean(err_with) < 0.4 * np.mean(err_without)
