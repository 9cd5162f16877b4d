"""Moving-least-squares (MLS) shape functions with first and second derivatives.

The displacement field of the model is ``u(x) = Phi(x) c`` (eq. 4 of the paper). This module
computes the scalar MLS shape functions ``phi_i(x)`` of the nodes ``x_i`` and their first and
second derivatives at many evaluation points at once; the vector-valued ``Phi`` is
``phi(x) (x) I_3`` (see :func:`core.model.collocation`).

Choices (the paper only cites a textbook for its MLS functions):

- Basis: complete quadratic in 3D, ten terms
  ``[1, X, Y, Z, X^2, Y^2, Z^2, YZ, XZ, XY]`` with ``X = (x - x_bar) / h`` (second-order
  terms in Voigt order). ``x_bar`` is the evaluation point and ``h`` a local length, both
  held *fixed* while differentiating: MLS shape functions do not depend on an affine change of
  the basis, so this changes nothing but the rounding. Without it, shell coordinates of
  ~50 mm lose about six digits in the Navier operator of a quadratic field.
- Weight: the quartic spline ``W(s) = 1 - 6 s^2 + 8 s^3 - 3 s^4`` (``s <= 1``), C2 at the
  rim, with an anisotropic support per node: ``s_i(x)^2 = d^T M_i d``, ``d = x - x_i``,
  ``M_i = (I - n n^T) / r_t^2 + n n^T / r_n^2``. A wall of 10 mm is thin compared with the
  patch: a support must span the whole thickness (``r_n`` > wall thickness) while staying
  local along the surface (``r_t`` from the in-plane node spacing). An isotropic support is
  ``r_t = r_n``.
- Degenerate supports raise :class:`~core.errors.ModelError`: fewer than ten nodes cover a
  point, or the scaled moment matrix is ill-conditioned (nodes nearly coplanar, e.g. a single
  layer through the thickness). A quadratic MLS fit on such a support is not unique, and
  solving it anyway returns a plausible-looking but wrong field.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.errors import ModelError

__all__ = [
    "N_BASIS",
    "VOIGT_PAIRS",
    "ShapeFunctions",
    "basis_size",
    "quartic_spline",
    "shape_functions",
    "support_metrics",
]

N_BASIS = 10
"""Number of terms of the complete quadratic basis in 3D."""

VOIGT_PAIRS: tuple[tuple[int, int], ...] = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))
"""Index pairs of the six second derivatives, Voigt order xx, yy, zz, yz, xz, xy."""

_MAX_CONDITION = 1e10
_CHUNK = 256


@dataclass(frozen=True)
class ShapeFunctions:
    """MLS shape functions of ``n`` nodes at ``m`` evaluation points.

    Attributes
    ----------
    values : (m, n) float64
        ``phi_i(x_p)``, dimensionless.
    gradients : (m, 3, n) float64, 1/mm
        ``d phi_i / d x_a`` at ``x_p``.
    hessians : (m, 6, n) float64, 1/mm^2
        Second derivatives in Voigt order xx, yy, zz, yz, xz, xy.
    condition : (m,) float64
        Condition number of the scaled moment matrix at each point (diagnostic).
    """

    values: NDArray[np.float64]
    gradients: NDArray[np.float64]
    hessians: NDArray[np.float64]
    condition: NDArray[np.float64]

    def hessians_full(self) -> NDArray[np.float64]:
        """Second derivatives as symmetric matrices, shape (m, 3, 3, n), 1/mm^2."""
        m, _, n = self.hessians.shape
        full = np.empty((m, 3, 3, n))
        for k, (a, b) in enumerate(VOIGT_PAIRS):
            full[:, a, b] = self.hessians[:, k]
            full[:, b, a] = self.hessians[:, k]
        return full


def quartic_spline(
    s: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Quartic spline weight and the two functions its derivatives need.

    Parameters
    ----------
    s : (...) float64
        Normalized distance, >= 0.

    Returns
    -------
    w : (...) float64
        ``W(s)``, zero for ``s >= 1``.
    g : (...) float64
        ``W'(s) / s = -12 (1 - s)^2`` (smooth at ``s = 0``).
    g1 : (...) float64
        ``g'(s) / s = 24 (1 - s) / s``, set to 0 where ``s`` is 0 (it multiplies a term of
        order ``s^2`` there).
    """
    inside = s < 1.0
    one_minus = np.where(inside, 1.0 - s, 0.0)
    w = np.where(inside, 1.0 - 6.0 * s**2 + 8.0 * s**3 - 3.0 * s**4, 0.0)
    g = -12.0 * one_minus**2
    with np.errstate(divide="ignore", invalid="ignore"):
        g1 = np.where(s > 1e-12, 24.0 * one_minus / s, 0.0)
    return w, g, g1


def support_metrics(
    normals: NDArray[np.float64],
    radius_tangent_mm: NDArray[np.float64],
    radius_normal_mm: NDArray[np.float64] | float,
) -> NDArray[np.float64]:
    """Metric tensors ``M_i`` of anisotropic (or isotropic) node supports.

    Parameters
    ----------
    normals : (n, 3) float64
        Unit direction of the normal axis of each support (the wall normal).
    radius_tangent_mm : (n,) float64, mm
        Support radius along the surface.
    radius_normal_mm : (n,) float64 or float, mm
        Support radius through the wall.

    Returns
    -------
    (n, 3, 3) float64, 1/mm^2
    """
    normals = np.asarray(normals, dtype=float)
    rt = np.asarray(radius_tangent_mm, dtype=float).reshape(-1)
    rn = np.broadcast_to(np.asarray(radius_normal_mm, dtype=float), rt.shape)
    if np.any(rt <= 0) or np.any(rn <= 0):
        raise ModelError("MLS support radii must be positive")
    nn = normals[:, :, None] * normals[:, None, :]
    eye = np.eye(3)[None]
    return (eye - nn) / rt[:, None, None] ** 2 + nn / rn[:, None, None] ** 2


def _basis(xi: NDArray[np.float64], order: int = 2) -> NDArray[np.float64]:
    """Quadratic (10) or cubic (20) basis at scaled offsets ``xi`` (..., 3)."""
    x, y, z = xi[..., 0], xi[..., 1], xi[..., 2]
    one = np.ones_like(x)
    terms = [one, x, y, z, x * x, y * y, z * z, y * z, x * z, x * y]
    if order == 3:
        terms += [x**3, y**3, z**3, x * x * y, x * x * z, y * y * x, y * y * z, z * z * x,
                  z * z * y, x * y * z]
    return np.stack(terms, axis=-1)


def basis_size(order: int) -> int:
    """Number of basis terms of a complete polynomial basis of ``order`` (2 or 3) in 3D."""
    if order not in (2, 3):
        raise ModelError(f"MLS basis order must be 2 or 3, got {order}")
    return 10 if order == 2 else 20


def _basis_derivatives(
    h: NDArray[np.float64], nb: int
) -> tuple[NDArray, NDArray, NDArray]:
    """Basis value, gradient and Voigt Hessian at ``xi = 0`` for scales ``h`` (m,).

    Cubic terms vanish with their first and second derivatives at ``xi = 0``.
    """
    m = h.shape[0]
    p = np.zeros((m, nb))
    p[:, 0] = 1.0
    dp = np.zeros((m, 3, nb))
    for a in range(3):
        dp[:, a, 1 + a] = 1.0 / h
    d2p = np.zeros((m, 6, nb))
    for k in range(3):
        d2p[:, k, 4 + k] = 2.0 / h**2
    for k in range(3, 6):
        d2p[:, k, 4 + k] = 1.0 / h**2
    return p, dp, d2p


def shape_functions(
    points_mm: NDArray[np.float64],
    nodes_mm: NDArray[np.float64],
    metrics: NDArray[np.float64],
    *,
    order: int = 2,
    max_condition: float = _MAX_CONDITION,
) -> ShapeFunctions:
    """MLS shape functions and their first and second derivatives at evaluation points.

    Parameters
    ----------
    points_mm : (m, 3) float64, mm
        Evaluation points (same frame as the nodes).
    nodes_mm : (n, 3) float64, mm
        Node positions.
    metrics : (n, 3, 3) float64, 1/mm^2
        Support metric of each node (see :func:`support_metrics`).
    order : int
        Polynomial order of the basis: 2 (10 terms, the paper's usual choice) or 3 (20
        terms; needs at least four node layers through the wall).
    max_condition : float
        Largest accepted condition number of the scaled moment matrix.

    Returns
    -------
    ShapeFunctions

    Raises
    ------
    ModelError
        If a point is covered by fewer than ten supports or its moment matrix is
        ill-conditioned (degenerate support).
    """
    points = np.atleast_2d(np.asarray(points_mm, dtype=float))
    nodes = np.asarray(nodes_mm, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or nodes.ndim != 2 or nodes.shape[1] != 3:
        raise ModelError("points_mm and nodes_mm must have shape (m, 3) and (n, 3)")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(nodes))):
        raise ModelError("MLS points and nodes must be finite")
    nb = basis_size(order)
    m, n = points.shape[0], nodes.shape[0]
    values = np.empty((m, n))
    grads = np.empty((m, 3, n))
    hess = np.empty((m, 6, n))
    cond = np.empty(m)
    for start in range(0, m, _CHUNK):
        sl = slice(start, min(start + _CHUNK, m))
        v, g, hh, c = _chunk(points[sl], nodes, metrics, max_condition, start, order, nb)
        values[sl], grads[sl], hess[sl], cond[sl] = v, g, hh, c
    return ShapeFunctions(values=values, gradients=grads, hessians=hess, condition=cond)


def _chunk(
    points: NDArray[np.float64],
    nodes: NDArray[np.float64],
    metrics: NDArray[np.float64],
    max_condition: float,
    offset: int,
    order: int,
    nb: int,
) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    d = points[:, None, :] - nodes[None, :, :]  # (m, n, 3), x - x_i
    md = np.einsum("nab,mnb->mna", metrics, d)  # M_i d
    s = np.sqrt(np.maximum(np.einsum("mna,mna->mn", d, md), 0.0))
    w, g, g1 = quartic_spline(s)
    covered = w > 0.0
    count = covered.sum(axis=1)
    if np.any(count < nb):
        bad = int(np.argmax(count < nb))
        raise ModelError(
            f"MLS support degenerate at evaluation point {offset + bad} "
            f"{np.round(points[bad], 3).tolist()} mm: only {int(count[bad])} nodes cover it, "
            f"a basis of order {order} needs at least {nb}; enlarge the supports or add nodes"
        )
    g = np.where(covered, g, 0.0)
    g1 = np.where(covered, g1, 0.0)
    dw = g[:, :, None] * md  # (m, n, 3): g(s) M d
    d2w = np.empty((points.shape[0], nodes.shape[0], 6))
    for k, (a, b) in enumerate(VOIGT_PAIRS):
        d2w[:, :, k] = g * metrics[None, :, a, b] + g1 * md[:, :, a] * md[:, :, b]

    # Local scale: the weighted RMS distance of the covering nodes.
    dist2 = np.einsum("mna,mna->mn", d, d)
    h = np.sqrt(np.sum(w * dist2, axis=1) / np.sum(w, axis=1))
    h = np.maximum(h, 1e-9)
    pn = _basis(-d / h[:, None, None], order)  # basis at the nodes, (m, n, nb)

    # moment matrices as batched products (three-operand einsums are slow loops)
    pnT = np.swapaxes(pn, 1, 2)  # (m, nb, n)
    amat = (pnT * w[:, None, :]) @ pn
    eig = np.linalg.eigvalsh(amat)
    cond = eig[:, -1] / np.maximum(eig[:, 0], 1e-300)
    if np.any(cond > max_condition) or np.any(eig[:, 0] <= 0):
        bad = int(np.argmax(cond))
        raise ModelError(
            f"MLS moment matrix ill-conditioned (cond {cond[bad]:.2e}) at evaluation point "
            f"{offset + bad} {np.round(points[bad], 3).tolist()} mm: its supporting nodes are "
            "(nearly) coplanar or collinear, so a quadratic field is not determined there; "
            "use more node layers through the wall or larger supports"
        )
    da = np.stack([(pnT * dw[:, None, :, a]) @ pn for a in range(3)], axis=1)
    d2a = np.stack([(pnT * d2w[:, None, :, j]) @ pn for j in range(6)], axis=1)
    ainv = np.linalg.inv(amat)
    p0, dp0, d2p0 = _basis_derivatives(h, nb)

    gam = np.einsum("mkl,ml->mk", ainv, p0)
    dgam = np.einsum("mkl,mal->mak", ainv, dp0 - np.einsum("makl,ml->mak", da, gam))
    rhs2 = d2p0 - np.einsum("mjkl,ml->mjk", d2a, gam)
    for k, (a, b) in enumerate(VOIGT_PAIRS):
        rhs2[:, k] -= np.einsum("mkl,ml->mk", da[:, a], dgam[:, b])
        rhs2[:, k] -= np.einsum("mkl,ml->mk", da[:, b], dgam[:, a])
    d2gam = np.einsum("mkl,mjl->mjk", ainv, rhs2)

    gp = np.einsum("mk,mnk->mn", gam, pn)  # gamma . p_i
    dgp = np.einsum("mak,mnk->man", dgam, pn)
    d2gp = np.einsum("mjk,mnk->mjn", d2gam, pn)
    values = w * gp
    grads = dgp * w[:, None, :] + gp[:, None, :] * np.transpose(dw, (0, 2, 1))
    hess = np.empty((points.shape[0], 6, nodes.shape[0]))
    for k, (a, b) in enumerate(VOIGT_PAIRS):
        hess[:, k] = (
            w * d2gp[:, k]
            + dw[:, :, b] * dgp[:, a]
            + dw[:, :, a] * dgp[:, b]
            + d2w[:, :, k] * gp
        )
    return values, grads, hess, cond
