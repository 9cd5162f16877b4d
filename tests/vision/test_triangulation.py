import numpy as np
import pytest

from core.errors import VisionError
from core.vision import linear_triangulate, triangulate
from tests.vision.synthetic import make_rig


@pytest.mark.parametrize("views", [(0, 1), (1, 2), (0, 2), (0, 1, 2)])
def test_noise_free_round_trip_with_distortion(views: tuple[int, ...]) -> None:
    rig = make_rig(distortion=True)
    X = np.random.default_rng(0).normal(0, 25, (60, 3))
    uv = np.full((60, 3, 2), np.nan)
    for v in views:
        uv[:, v] = rig.cameras[v].project(X)
    tri = triangulate(rig.cameras, uv)
    assert np.abs(tri.points_world - X).max() < 1e-9
    assert (tri.n_views == len(views)).all()
    assert np.nanmax(tri.residuals_px) < 1e-8
    assert np.isnan(tri.residuals_px[:, [c for c in range(3) if c not in views]]).all()
    assert tri.in_front.all()


def test_mixed_view_sets_in_one_batch() -> None:
    rig = make_rig()
    X = np.random.default_rng(1).normal(0, 25, (30, 3))
    uv = np.stack([cam.project(X) for cam in rig.cameras], axis=1)
    uv[::3, 2] = np.nan
    uv[1::3, 0] = np.nan
    uv[2, :2] = np.nan  # a single view: no point
    tri = triangulate(rig.cameras, uv)
    ok = np.ones(30, bool)
    ok[2] = False
    assert np.abs(tri.points_world[ok] - X[ok]).max() < 1e-9
    assert np.isnan(tri.points_world[2]).all()


def test_refinement_lowers_the_reprojection_error() -> None:
    rig = make_rig()
    rng = np.random.default_rng(2)
    X = rng.normal(0, 25, (200, 3))
    uv = np.stack([cam.project(X) for cam in rig.cameras], axis=1) + rng.normal(0, 0.5,
                                                                              (200, 3, 2))
    lin = triangulate(rig.cameras, uv, refine=False)
    gn = triangulate(rig.cameras, uv, refine=True)
    assert np.all(gn.rms_px <= lin.rms_px + 1e-9)
    assert gn.rms_px.mean() < lin.rms_px.mean()
    # the residuals are the distances of the reprojections to the measurements
    rep = np.stack([cam.project(gn.points_world) for cam in rig.cameras], axis=1)
    assert np.allclose(np.linalg.norm(rep - uv, axis=2), gn.residuals_px, atol=1e-9)


def test_covariance_matches_monte_carlo() -> None:
    rig = make_rig()
    X = np.array([[3.0, -4.0, 2.0]])
    sigma = 0.4
    clean = np.stack([cam.project(X) for cam in rig.cameras], axis=1)  # (1, 3, 2)
    rng = np.random.default_rng(3)
    n = 4000
    noisy = clean + rng.normal(0, sigma, (n, 3, 2))
    tri = triangulate(rig.cameras, noisy, sigma_px=sigma)
    emp = np.cov(tri.points_world.T)
    pred = triangulate(rig.cameras, clean, sigma_px=sigma).cov[0]
    # sampling error of a covariance from 4000 samples is about 2-3 %
    assert np.abs(emp - pred).max() < 0.1 * np.abs(pred).max()
    assert abs(np.trace(emp) / np.trace(pred) - 1) < 0.08
    # two views give a larger uncertainty than three
    two = clean.copy()
    two[:, 2] = np.nan
    assert np.trace(triangulate(rig.cameras, two, sigma_px=sigma).cov[0]) > np.trace(pred)


def test_triangulation_errors() -> None:
    rig = make_rig()
    with pytest.raises(VisionError, match=r"\(N, 3, 2\)"):
        triangulate(rig.cameras, np.zeros((4, 2, 2)))
    with pytest.raises(VisionError, match="sigma_px"):
        triangulate(rig.cameras, np.zeros((1, 3, 2)), sigma_px=0.0)
    with pytest.raises(VisionError, match="views"):
        linear_triangulate(rig.cameras, np.zeros((1, 2, 2)))


@pytest.mark.parametrize("given_projection", [False, True])
def test_start_from_a_prediction_reaches_the_same_optimum(given_projection: bool) -> None:
    """Tracking starts Gauss-Newton from the predicted point (no undistortion, no linear
    step) and stops at a micrometre: the same least-squares point, residuals and covariance
    as the linear start iterated to convergence, for 3 and 2 views."""
    rig = make_rig(distortion=True)
    rng = np.random.default_rng(5)
    X = rng.normal(0, 25, (80, 3))
    uv = np.stack([cam.project(X) for cam in rig.cameras], axis=1) + rng.normal(0, 0.15,
                                                                              (80, 3, 2))
    uv[::4, 1] = np.nan
    ref = triangulate(rig.cameras, uv, sigma_px=0.15, iterations=8)
    start = X + rng.normal(0, 0.3, X.shape)  # a prediction 0.3 mm off
    proj = rig.stack.project_jacobian(start) if given_projection else None
    got = triangulate(rig.stack, uv, sigma_px=0.15, initial=start, initial_projection=proj,
                      iterations=3, tol_mm=1e-3)
    assert np.abs(got.points_world - ref.points_world).max() < 1e-5
    assert np.nanmax(np.abs(got.residuals_px - ref.residuals_px)) < 1e-4
    assert np.abs(got.cov - ref.cov).max() < 1e-3 * np.abs(ref.cov).max()
    assert (got.n_views == ref.n_views).all()
    with pytest.raises(VisionError, match="refine"):
        triangulate(rig.cameras, uv, initial=start, refine=False)


def test_a_less_precise_view_weighs_less() -> None:
    """Weighted least squares: a view with 10x the pixel noise barely moves the point, and
    the covariance is that of the weighted problem (between two and three equal views)."""
    rig = make_rig(distortion=True)
    X = np.random.default_rng(6).normal(0, 25, (20, 3))
    uv = np.stack([cam.project(X) for cam in rig.cameras], axis=1)
    bad = uv.copy()
    bad[:, 2] += 2.0  # view 2 is off by 2 px in x
    scale = np.ones((20, 3))
    scale[:, 2] = 10.0
    plain = triangulate(rig.cameras, bad, sigma_px=0.2)
    weighted = triangulate(rig.stack, bad, sigma_px=0.2, view_sigma_scale=scale)
    two = triangulate(rig.cameras, np.where(np.arange(3)[None, :, None] == 2, np.nan, bad),
                      sigma_px=0.2)
    err_plain = np.linalg.norm(plain.points_world - X, axis=1)
    err_weighted = np.linalg.norm(weighted.points_world - X, axis=1)
    assert np.all(err_weighted < 0.05 * err_plain + 1e-9)
    tr = lambda t: np.trace(t.cov, axis1=1, axis2=2)  # noqa: E731
    assert np.all(tr(plain) < tr(weighted)) and np.all(tr(weighted) < tr(two))
    # the residuals stay in pixels: view 2 keeps nearly all of its 2 px error
    assert np.all(weighted.residuals_px[:, 2] > 1.9)
