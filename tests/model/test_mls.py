"""MLS shape functions: consistency, exact reproduction, degenerate supports."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import ModelError
from core.model.mls import VOIGT_PAIRS, shape_functions, support_metrics


def _cloud(rng: np.random.Generator, n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    nodes = rng.uniform([-20, -20, -10], [20, 20, 0], (n, 3)) + np.array([45.0, -30.0, 60.0])
    metrics = support_metrics(np.tile([0.0, 0.0, 1.0], (n, 1)), np.full(n, 12.0), 14.0)
    return nodes, metrics


def _poly(rng: np.random.Generator, order: int):
    """A random polynomial field of the given order with its gradient and Voigt Hessian."""
    g = rng.normal(size=3)
    Q = rng.normal(size=(3, 3))
    Q = Q + Q.T
    T = rng.normal(size=3) if order == 3 else np.zeros(3)  # cubic terms sum_a T_a x_a^3

    def f(x):
        return 0.7 + x @ g + np.einsum("ma,ab,mb->m", x, Q, x) + (x**3) @ T

    def grad(x):
        return g + 2 * x @ Q + 3 * T * x**2

    def hess(x):
        full = 2 * Q[None] + np.einsum("a,ma,ab->mab", 6 * T, x, np.eye(3))
        return np.stack([full[:, a, b] for a, b in VOIGT_PAIRS], axis=1)

    return f, grad, hess


@pytest.mark.parametrize("order", [2, 3])
def test_partition_of_unity_and_polynomial_reproduction(order: int) -> None:
    rng = np.random.default_rng(3)
    nodes, metrics = _cloud(rng)
    centre = np.array([45.0, -30.0, 60.0])
    pts = rng.uniform([-14, -14, -9], [14, 14, -1], (40, 3)) + centre
    sf = shape_functions(pts, nodes, metrics, order=order)
    np.testing.assert_allclose(sf.values.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(sf.gradients.sum(axis=2), 0.0, atol=1e-12)
    np.testing.assert_allclose(sf.hessians.sum(axis=2), 0.0, atol=1e-12)
    f, grad, hess = _poly(rng, order)
    # Local coordinates keep the field's magnitude moderate; the points stay far from 0.
    fn = f(nodes - centre)
    np.testing.assert_allclose(sf.values @ fn, f(pts - centre), atol=1e-10 * np.abs(fn).max())
    np.testing.assert_allclose(np.einsum("man,n->ma", sf.gradients, fn), grad(pts - centre),
                               atol=1e-10 * np.abs(fn).max())
    np.testing.assert_allclose(np.einsum("mkn,n->mk", sf.hessians, fn), hess(pts - centre),
                               atol=1e-10 * np.abs(fn).max())


def test_quadratic_basis_does_not_reproduce_cubics() -> None:
    """Guard against a test that cannot fail: order 2 must miss a cubic's Hessian."""
    rng = np.random.default_rng(4)
    nodes, metrics = _cloud(rng)
    f, _, hess = _poly(rng, 3)
    pts = np.array([[45.0, -30.0, 55.0]])
    sf = shape_functions(pts, nodes, metrics, order=2)
    err = np.abs(np.einsum("mkn,n->mk", sf.hessians, f(nodes - pts[0])) - hess(np.zeros((1, 3))))
    assert err.max() > 1e-3


def test_coplanar_support_raises() -> None:
    rng = np.random.default_rng(5)
    nodes = np.column_stack([rng.uniform(-20, 20, (200, 2)), np.zeros(200)])
    metrics = support_metrics(np.tile([0.0, 0.0, 1.0], (200, 1)), np.full(200, 12.0), 5.0)
    with pytest.raises(ModelError, match="ill-conditioned"):
        shape_functions(np.array([[0.0, 0.0, -1.0]]), nodes, metrics)


def test_too_few_neighbours_raises() -> None:
    rng = np.random.default_rng(6)
    nodes = rng.uniform(-20, 20, (200, 3))
    metrics = support_metrics(np.tile([0.0, 0.0, 1.0], (200, 1)), np.full(200, 3.0), 3.0)
    with pytest.raises(ModelError, match="only .* nodes cover it"):
        shape_functions(np.array([[0.0, 0.0, 0.0]]), nodes, metrics)
