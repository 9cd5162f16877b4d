"""The simplest predictor: hold the last measurement.

The one-step prediction of frame k is the last measured value before frame k (frame k-1 when
it was measured, else the latest earlier one): the error of this baseline is what a
prediction model has to beat.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from core.errors import EstimationError
from core.estimation._checks import FloatArray


def hold_last_prediction(measurements: ArrayLike) -> FloatArray:
    """One-step predictions that hold the last measured value.

    Parameters
    ----------
    measurements : (N, ...) float64
        Measurements per frame, e.g. (N, L, 3) landmark positions in mm; NaN = not measured.
        Entries are held independently.

    Returns
    -------
    (N, ...) float64
        Row k is the last measured value before frame k; NaN before the first measurement.
    """
    y = np.asarray(measurements, dtype=np.float64)
    if y.ndim < 1 or y.shape[0] == 0:
        raise EstimationError(f"measurements must have shape (N, ...) with N >= 1, got {y.shape}")
    flat = y.reshape(y.shape[0], -1)
    N = flat.shape[0]
    measured = np.isfinite(flat)
    # index of the last measured frame up to k, per entry (-1 = none yet)
    idx = np.where(measured, np.arange(N)[:, None], -1)
    np.maximum.accumulate(idx, axis=0, out=idx)
    pred = np.full_like(flat, np.nan)
    held = idx[:-1]
    cols = np.broadcast_to(np.arange(flat.shape[1]), held.shape)
    valid = held >= 0
    pred[1:][valid] = flat[held[valid], cols[valid]]
    return pred.reshape(y.shape)


def hold_last_ahead(last_measurement: ArrayLike, k: int) -> FloatArray:
    """k-step prediction of the hold baseline: the last measurement repeated.

    Parameters
    ----------
    last_measurement : (...) float64
        The last measured value(s).
    k : int
        Horizon in frames (>= 1).

    Returns
    -------
    (k, ...) float64
    """
    if k < 1:
        raise EstimationError(f"k must be >= 1, got {k}")
    last = np.asarray(last_measurement, dtype=np.float64)
    return np.broadcast_to(last, (k, *last.shape)).copy()
