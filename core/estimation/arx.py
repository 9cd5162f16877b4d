"""ARX models with the pressure as exogenous input: the paper's comparison method.

One model per output coordinate (each landmark's x, y and z separately), fitted by linear
least squares on the equation error:

    y_k = sum_{i=1}^{na} a_i y_{k-i} + sum_{i=0}^{nb-1} b_i u_{k-d-i} + c

with ``na = nb = order`` (9 in the paper), input delay ``d = 1`` by default (the pressure of
frame k-1 drives frame k, as in the state-space model) and an intercept c (a landmark moves
about a non-zero mean position). Frames whose regressor or target contains NaN (occlusion)
are left out of the fit. Predictions:

- one step: ``y_k`` from the measured ``y_{k-1} .. y_{k-na}`` and the inputs;
- k steps: the recursion fed with its own predictions once measurements end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from core.errors import EstimationError, IdentificationError
from core.estimation._checks import FloatArray


@dataclass(frozen=True)
class ArxConfig:
    """Structure of an ARX model.

    Attributes
    ----------
    order : int
        Number of past outputs ``na`` (the paper: 9).
    input_order : int or None
        Number of input taps ``nb``; None = ``order``.
    input_delay : int
        Delay ``d`` of the first input tap, in frames (>= 0).
    intercept : bool
        Fit a constant term.
    """

    order: int = 9
    input_order: int | None = None
    input_delay: int = 1
    intercept: bool = True


@dataclass(frozen=True)
class ArxModel:
    """A fitted ARX model for d output coordinates and p inputs.

    Attributes
    ----------
    a : (d, na) float64
        Output coefficients, ``a[:, i]`` multiplies ``y_{k-1-i}``.
    b : (d, nb, p) float64
        Input coefficients, ``b[:, i]`` multiplies ``u_{k-d-i}``.
    c : (d,) float64
        Intercepts (zero without one).
    config : ArxConfig
        The structure.
    rank : (d,) int64
        Rank of each least-squares problem (below the parameter count = not identifiable
        from these data; the minimum-norm solution is kept).
    """

    a: FloatArray
    b: FloatArray
    c: FloatArray
    config: ArxConfig
    rank: np.ndarray

    @property
    def lag(self) -> int:
        """Frames of history a prediction needs."""
        nb = self.b.shape[1]
        return max(self.a.shape[1], self.config.input_delay + nb - 1, 1)

    def _step(self, y_hist: FloatArray, u_hist: FloatArray, k: int) -> FloatArray:
        """Prediction of frame k from arrays that hold frames < k (outputs) and <= k (inputs)."""
        na, nb, d = self.a.shape[1], self.b.shape[1], self.config.input_delay
        past_y = y_hist[k - na : k][::-1]  # (na, d): y_{k-1} .. y_{k-na}
        past_u = u_hist[k - d - nb + 1 : k - d + 1][::-1]  # (nb, p): u_{k-d} .. u_{k-d-nb+1}
        return (
            np.einsum("ci,ic->c", self.a, past_y) + np.einsum("cip,ip->c", self.b, past_u) + self.c
        )

    def predict_at(self, outputs: FloatArray, inputs: FloatArray, k: int) -> FloatArray:
        """Prediction (d,) of frame ``k`` from ``outputs`` (N, d) of frames < k (no NaN in
        the last :attr:`lag` of them) and ``inputs`` (N, p) up to frame k.

        For a recursion that feeds its own predictions back where measurements are missing.
        """
        if k < self.lag:
            raise EstimationError(f"frame {k}: the prediction needs {self.lag} past frames")
        return self._step(outputs, inputs, k)

    def predict_one_step(self, outputs: ArrayLike, inputs: ArrayLike) -> FloatArray:
        """One-step predictions from measured history.

        Parameters
        ----------
        outputs : (N, d) float64
            Measured outputs (NaN = missing).
        inputs : (N, p) or (N,) float64
            Inputs.

        Returns
        -------
        (N, d) float64
            Row k predicts frame k from frames < k; NaN where the history is too short or
            contains missing values.
        """
        y, u = _as_data(outputs, inputs, self.a.shape[0], self.b.shape[2])
        N = y.shape[0]
        pred = np.full_like(y, np.nan)
        for k in range(self.lag, N):
            pred[k] = self._step(y, u, k)
        return pred

    def predict_ahead(
        self, past_outputs: ArrayLike, past_inputs: ArrayLike, future_inputs: ArrayLike
    ) -> FloatArray:
        """k-step prediction: the recursion fed with its own predictions.

        Parameters
        ----------
        past_outputs : (N, d) float64
            The last measured outputs (N >= :attr:`lag`), no NaN.
        past_inputs : (N, p) or (N,) float64
            Inputs of the same frames.
        future_inputs : (k, p) or (k,) float64
            Inputs of the k frames to predict.

        Returns
        -------
        (k, d) float64
            Predictions of the next k frames.
        """
        y, u = _as_data(past_outputs, past_inputs, self.a.shape[0], self.b.shape[2])
        if y.shape[0] < self.lag or np.any(np.isnan(y[-self.lag :])):
            raise EstimationError(f"past_outputs needs {self.lag} complete frames")
        u_future = np.asarray(future_inputs, dtype=np.float64).reshape(-1, self.b.shape[2])
        y_all = np.concatenate([y, np.zeros((u_future.shape[0], y.shape[1]))])
        u_all = np.concatenate([u, u_future])
        N = y.shape[0]
        for k in range(N, y_all.shape[0]):
            y_all[k] = self._step(y_all, u_all, k)
        return y_all[N:]


def _as_data(
    outputs: ArrayLike, inputs: ArrayLike, d: int | None = None, p: int | None = None
) -> tuple[FloatArray, FloatArray]:
    y = np.asarray(outputs, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    u = np.asarray(inputs, dtype=np.float64)
    if u.ndim == 1:
        u = u[:, None]
    if y.ndim != 2 or u.ndim != 2 or u.shape[0] != y.shape[0]:
        raise EstimationError(
            f"outputs (N, d) and inputs (N, p) must have the same N, got {y.shape} and {u.shape}"
        )
    if d is not None and y.shape[1] != d:
        raise EstimationError(f"outputs must have {d} columns, got {y.shape[1]}")
    if p is not None and u.shape[1] != p:
        raise EstimationError(f"inputs must have {p} columns, got {u.shape[1]}")
    if not np.all(np.isfinite(u)):
        raise EstimationError("inputs contain NaN or infinite values")
    return y, u


def fit_arx(outputs: ArrayLike, inputs: ArrayLike, config: ArxConfig = ArxConfig()) -> ArxModel:
    """Fit one ARX model per output coordinate by least squares.

    Parameters
    ----------
    outputs : (N, d) or (N,) float64
        Measured outputs, e.g. landmark coordinates in mm (NaN = missing).
    inputs : (N, p) or (N,) float64
        Exogenous input, e.g. pressure in kPa.
    config : ArxConfig
        Model structure.

    Returns
    -------
    ArxModel
    """
    if config.order < 1 or config.input_delay < 0:
        raise EstimationError("ArxConfig needs order >= 1 and input_delay >= 0")
    y, u = _as_data(outputs, inputs)
    N, d = y.shape
    p = u.shape[1]
    na = config.order
    nb = config.order if config.input_order is None else config.input_order
    if nb < 0:
        raise EstimationError("ArxConfig.input_order must be >= 0")
    lag = max(na, config.input_delay + nb - 1, 1)
    rows = np.arange(lag, N)
    n_params = na + nb * p + int(config.intercept)
    # input part of the regressor, shared by every coordinate: (rows, nb * p)
    u_reg = (
        np.concatenate([u[rows - config.input_delay - i] for i in range(nb)], axis=1)
        if nb
        else np.zeros((rows.size, 0))
    )
    const = np.ones((rows.size, 1)) if config.intercept else np.zeros((rows.size, 0))
    a = np.zeros((d, na))
    b = np.zeros((d, nb, p))
    c = np.zeros(d)
    rank = np.zeros(d, dtype=np.int64)
    for j in range(d):
        y_reg = np.stack([y[rows - 1 - i, j] for i in range(na)], axis=1)
        X = np.concatenate([y_reg, u_reg, const], axis=1)
        target = y[rows, j]
        ok = np.all(np.isfinite(X), axis=1) & np.isfinite(target)
        if ok.sum() < n_params:
            raise IdentificationError(
                f"output {j}: {ok.sum()} complete frames for {n_params} ARX parameters; "
                "record longer or lower the order"
            )
        theta, _, rank[j], _ = np.linalg.lstsq(X[ok], target[ok], rcond=None)
        a[j] = theta[:na]
        b[j] = theta[na : na + nb * p].reshape(nb, p)
        if config.intercept:
            c[j] = theta[-1]
    return ArxModel(a, b, c, config, rank)
