"""The tracking loop's compiled geometry against plain numpy."""

import numpy as np
import pytest

from core.estimation._compiled import mahalanobis_sq
from core.vision import geometry_kernels as G


def _spd(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    A = rng.normal(size=(n, d, d))
    return A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(d)


def test_projected_covariances_are_j_p_jt() -> None:
    rng = np.random.default_rng(0)
    J = rng.normal(size=(3, 7, 2, 3))
    P = _spd(rng, 7, 3)
    np.testing.assert_allclose(G.projected_covs(J, P), J @ P[None] @ np.swapaxes(J, 2, 3),
                               rtol=1e-12, atol=1e-12)


def test_gate_view_distances_and_one_to_one_pairs() -> None:
    rng = np.random.default_rng(1)
    S = _spd(rng, 4, 2)
    mu = rng.uniform(0, 100, (4, 2))
    pix = np.vstack([mu[[2, 0]] + 0.01, [[500.0, 500.0]]])
    behind = np.array([False, False, False, True])
    d2, match, unique = G.gate_view(S, mu, pix, behind, 0.09, 9.0)
    Sn = S + 0.09 * np.eye(2)
    e = pix[None] - mu[:, None]
    ref = np.einsum("lni,lij,lnj->ln", e, np.linalg.inv(Sn), e)
    np.testing.assert_allclose(d2[:3], ref[:3], rtol=1e-10)
    assert np.all(np.isinf(d2[3]))
    assert unique and match.tolist() == [1, -1, 0, -1]
    # two pixels inside one landmark's gate: not one to one
    _, _, unique = G.gate_view(S, mu, np.vstack([mu[[0, 0]]]), behind, 0.09, 9.0)
    assert not unique


def test_window_extents() -> None:
    rng = np.random.default_rng(2)
    mu = rng.uniform(0, 100, (3, 5, 2))
    S = np.stack([_spd(rng, 5, 2) for _ in range(3)])
    depth = rng.uniform(50, 200, (3, 5))
    depth[1, 2] = -1.0
    depth[2] = -1.0
    shown, sig, zmin = G.window_extents(mu, S, depth)
    assert np.isnan(shown[1, 2]).all() and np.isnan(shown[2]).all()
    np.testing.assert_array_equal(shown[0], mu[0])
    np.testing.assert_allclose(sig, np.sqrt(np.linalg.eigvalsh(S)[..., -1].max(axis=1)))
    np.testing.assert_allclose(zmin[:2], [depth[0].min(), depth[1][depth[1] > 0].min()])
    assert zmin[2] == np.inf


def test_mahalanobis_by_cholesky_and_a_matrix_that_is_not_positive_definite() -> None:
    rng = np.random.default_rng(3)
    S = _spd(rng, 6, 3)
    e = rng.normal(size=(6, 3))
    d2, ok = mahalanobis_sq(S, e)
    assert ok
    np.testing.assert_allclose(d2, np.einsum("li,lij,lj->l", e, np.linalg.inv(S), e),
                               rtol=1e-10)
    S[4] = np.diag([1.0, -1.0, 1.0])
    assert not mahalanobis_sq(S, e)[1]


@pytest.mark.parametrize("given", [False, True])
def test_gauss_newton_recovers_points_from_noise_free_pixels(given: bool) -> None:
    from tests.vision.synthetic import make_rig

    rig = make_rig()
    stack = rig.stack
    rng = np.random.default_rng(4)
    X = rng.uniform(-20, 20, (9, 3))  # the rig looks at the origin
    uv, J = stack.project_jacobian(X)
    X0 = X + rng.normal(0, 0.3, X.shape)
    w = np.ones(uv.shape[:2])
    w[2, :3] = 0.0  # three points seen by two cameras
    p0, J0 = stack.project_jacobian(X0) if given else (np.zeros((0, 0, 2)),
                                                        np.zeros((0, 0, 2, 3)))
    pts, res, rms, cov, front = G.gauss_newton(stack.R, stack.t, stack.lens_table,
                                               *stack.lens_flags, uv, w, X0, 5, 0.0, p0, J0,
                                               0.3)
    np.testing.assert_allclose(pts, X, atol=1e-7)
    assert np.isnan(res[:3, 2]).all() and np.all(res[np.isfinite(res)] < 1e-6)
    assert front.all() and np.all(np.linalg.eigvalsh(cov) > 0)
    # the covariance is the pixel noise through the normal equations
    JtJ = np.einsum("cn,cnai,cnaj->nij", w, J, J)
    np.testing.assert_allclose(cov, 0.09 * np.linalg.inv(JtJ), rtol=1e-5)
