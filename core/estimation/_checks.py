"""Validation helpers shared by the estimators: shapes, finiteness, positive definiteness.

Every check raises :class:`~core.errors.EstimationError` with a message that names the
argument, the shape it has and the shape it should have.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.errors import EstimationError

FloatArray = NDArray[np.float64]


def as_float_array(value: ArrayLike, name: str, shape: tuple[int | None, ...]) -> FloatArray:
    """Convert to a finite float64 array of the given shape (``None`` = any length).

    Parameters
    ----------
    value : array_like
        The user's value.
    name : str
        The argument's name, for the message.
    shape : tuple of int or None
        The expected shape; ``None`` entries accept any length.

    Returns
    -------
    ndarray, float64
        The value as an array (no copy when already float64).
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise EstimationError(
            f"{name} must be a numeric array, got {type(value).__name__}"
        ) from exc
    if arr.ndim != len(shape) or any(
        want is not None and have != want for have, want in zip(arr.shape, shape, strict=True)
    ):
        want_text = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise EstimationError(f"{name} must have shape {want_text}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise EstimationError(f"{name} contains NaN or infinite values")
    return arr


def check_spd(matrix: FloatArray, name: str) -> FloatArray:
    """Return the lower Cholesky factor of a symmetric positive-definite matrix.

    Parameters
    ----------
    matrix : (n, n) float64
        The matrix to check; it must be symmetric to a relative 1e-8.
    name : str
        The argument's name, for the message.

    Returns
    -------
    (n, n) float64
        The lower-triangular Cholesky factor.
    """
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
        raise EstimationError(f"{name} must be a square matrix, got shape {matrix.shape}")
    scale = max(float(np.max(np.abs(matrix))), np.finfo(float).tiny)
    if np.max(np.abs(matrix - matrix.T)) > 1e-8 * scale:
        raise EstimationError(f"{name} must be symmetric")
    try:
        return np.asarray(np.linalg.cholesky(matrix), dtype=np.float64)
    except np.linalg.LinAlgError as exc:
        raise EstimationError(
            f"{name} is not positive definite (Cholesky failed); check the noise covariances "
            "and the initial covariance"
        ) from exc


def as_covariance(
    value: ArrayLike, name: str, dim: int, *, semidefinite: bool = False
) -> FloatArray:
    """A covariance from a scalar variance (times identity) or a (dim, dim) matrix.

    Parameters
    ----------
    value : float or (dim, dim) array_like
        Variance or covariance matrix.
    name : str
        The argument's name, for the message.
    dim : int
        The dimension.
    semidefinite : bool
        Accept positive semidefinite (for process noise that may be zero).

    Returns
    -------
    (dim, dim) float64
        The symmetric covariance matrix.
    """
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        if not np.isfinite(arr) or arr < 0 or (arr == 0 and not semidefinite):
            raise EstimationError(f"{name} must be a positive variance, got {float(arr)}")
        return float(arr) * np.eye(dim)
    arr = as_float_array(arr, name, (dim, dim))
    arr = 0.5 * (arr + arr.T)
    if semidefinite:
        eig_min = float(np.min(np.linalg.eigvalsh(arr))) if dim else 0.0
        if eig_min < -1e-12 * max(float(np.max(np.abs(arr))), 1.0):
            raise EstimationError(
                f"{name} must be positive semidefinite (min eigenvalue {eig_min:g})"
            )
    else:
        check_spd(arr, name)
    return arr
