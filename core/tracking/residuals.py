"""Coloured model error: a decaying offset per landmark (beyond the paper).

What the model's states do not explain of a landmark's motion is not white noise. On the
synthetic laboratory the innovations of the filter (measurement minus prediction) have lag-1
autocorrelations of about 0.5 at 90 frames/s and 0.7 under respiration: the error of one
frame's prediction is most of the next one's. Treated as white (the paper's model error, and
this project's ``model_error_mm2``), that part is lost for prediction, and the prediction's
covariance says nothing of how it persists.

Each landmark therefore carries an offset ``d`` (3,) on top of its modelled position, an
AR(1) process per axis::

    d_{k+1} = phi d_k + w_k,    w_k ~ N(0, Q),    Q = s (1 - phi^2)

with ``s`` the stationary variance per axis. The offset is predicted with the landmark and
updated from its innovation with its own share of the gain, ``K_d = P_d S^-1`` (``S`` the
innovation covariance, which includes ``P_d``), before the model's filter sees what is left
(decoupled from the model state, like a late landmark's rest position). During an occlusion
it decays towards zero and its covariance grows to ``s``: the prediction returns to the
model, honestly less certain.

Where the offsets are on, the model's error in the motion of one frame persists too: a
learnt share of each frame's correction (estimate minus prediction) is carried into the next
offset ("momentum", see :meth:`ResidualStates.observe`).

Identification, online from the first second of tracking and again every second on the
last few seconds (the model is fitted on the initialization window, so that window's own
innovations are small and short-lived; what persists shows only on frames the model has not
seen, and under respiration it changes over a run). The innovations of the model alone
(measurement minus the prediction without offsets) are pooled over the landmarks per axis:
for ``nu = d + white`` the autocovariances at lags 1 and 2 are ``phi s`` and ``phi^2 s``, so
``phi = g2 / g1`` and ``s = g1 / phi``. Innovations without persistent structure (``phi``
below ``min_decay``) leave the offsets off until a later fit finds some.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ResidualModel:
    """The AR(1) offset model of every landmark.

    Attributes
    ----------
    decay : float: ``phi`` per frame, in (0, 1)
    stationary_mm2 : (3,) float64, mm^2: stationary variance per axis, ``s``
    """

    decay: float
    stationary_mm2: np.ndarray

    @property
    def noise_mm2(self) -> np.ndarray:
        """(3, 3) float64, mm^2: ``Q``, the driving noise per frame."""
        return np.diag(self.stationary_mm2 * (1.0 - self.decay**2))

    def ahead_cov(self, cov_mm2: np.ndarray, steps: int) -> np.ndarray:
        """Covariance ``steps`` frames after one of ``cov_mm2`` (..., 3, 3) without
        measurements."""
        f = self.decay ** (2 * steps)
        return f * cov_mm2 + (1.0 - f) * np.diag(self.stationary_mm2)

    def summary(self) -> dict[str, Any]:
        return {"decay_per_frame": round(self.decay, 4),
                "stationary_std_mm": np.sqrt(self.stationary_mm2).round(4).tolist()}


def identify_residual_model(innovations_mm: np.ndarray, *, burn_in: int = 10,
                            min_decay: float = 0.3, max_decay: float = 0.995
                            ) -> ResidualModel | None:
    """Fit the offset model to a window of innovations.

    Parameters
    ----------
    innovations_mm : (W, L, 3) float64, mm: measurement minus prediction, NaN where none
    burn_in : frames left out at the start (the filter settling)
    min_decay : a smaller fitted ``phi`` means no persistent error: None is returned
    max_decay : ``phi`` is capped here (a random walk would never return to the model)

    Returns
    -------
    ResidualModel or None
    """
    nu = np.asarray(innovations_mm, np.float64)
    if nu.ndim != 3 or nu.shape[2] != 3:
        raise ValueError(f"innovations must have shape (W, L, 3), got {nu.shape}")
    nu = nu[burn_in:]
    if nu.shape[0] < 8:
        return None

    def autocov(lag: int) -> np.ndarray:
        p = nu[lag:] * nu[:-lag]
        n = np.isfinite(p).sum(axis=(0, 1))
        return np.where(n > 0, np.nansum(p, axis=(0, 1)) / np.maximum(n, 1), np.nan)

    g1, g2 = autocov(1), autocov(2)
    if not (np.all(np.isfinite(g1)) and np.all(np.isfinite(g2))):
        return None
    s1, s2 = float(g1.sum()), float(g2.sum())  # pooled over the axes: one decay
    if s1 <= 0 or s2 <= 0:
        return None
    phi = min(s2 / s1, max_decay)
    if phi < min_decay:
        return None
    stationary = np.clip(g1, 0.0, None) / phi
    if not np.any(stationary > 0):
        return None
    return ResidualModel(float(phi), stationary)


class ResidualStates:
    """The offsets of the current landmarks (id order), their covariances, and the online
    identification of their model.

    Parameters
    ----------
    fit_every : frames between fits (the first after this many tracked frames)
    history : frames of innovations a fit uses (the most recent)
    """

    def __init__(self, fit_every: int, history: int) -> None:
        if fit_every < 8 or history < fit_every:
            raise ValueError("fit_every must be >= 8 and history >= fit_every")
        self.model: ResidualModel | None = None
        self.fit_every = fit_every
        self.fitted_frame: int | None = None
        self.ids = np.zeros(0, np.int64)
        self.mean = np.zeros((0, 3))
        self.cov = np.zeros((0, 3, 3))
        self._innovations: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=history)
        self._since_fit = 0
        # momentum: the share of last frame's correction that recurs (see observe)
        self.momentum = 0.0
        self._correction = np.zeros((0, 3))
        self._ok_prev: tuple[np.ndarray, np.ndarray] | None = None
        self._pairs: list[tuple[float, float]] = []

    def summary(self) -> dict[str, Any] | str:
        if self.model is None:
            return ("learning" if self.fitted_frame is None else
                    f"off (fit at frame {self.fitted_frame}: no persistent model error)")
        return {**self.model.summary(), "momentum": round(self.momentum, 4),
                "fitted_at_frame": self.fitted_frame}

    def sync(self, ids: np.ndarray) -> None:
        """Follow the landmark set: a new landmark starts at zero with the stationary
        covariance, a dropped one is forgotten."""
        if ids.shape == self.ids.shape and np.array_equal(ids, self.ids):
            return
        mean = np.zeros((ids.size, 3))
        corr = np.zeros((ids.size, 3))
        cov = np.broadcast_to(self._stationary(), (ids.size, 3, 3)).copy()
        old = {int(j): i for i, j in enumerate(self.ids)}
        for i, j in enumerate(ids):
            if int(j) in old:
                mean[i] = self.mean[old[int(j)]]
                cov[i] = self.cov[old[int(j)]]
                corr[i] = self._correction[old[int(j)]]
        self.ids, self.mean, self.cov, self._correction = ids.copy(), mean, cov, corr

    def _stationary(self) -> np.ndarray:
        return (np.zeros((3, 3)) if self.model is None
                else np.diag(self.model.stationary_mm2))

    def predict(self) -> None:
        """One frame of the offsets' dynamics: decay, plus the momentum's share of the last
        frame's correction (nothing while no model is identified)."""
        if self.model is None:
            return
        phi = self.model.decay
        self.mean = phi * self.mean + self.momentum * self._correction
        self.cov = phi * phi * self.cov + self.model.noise_mm2

    def observe(self, frame: int, model_innovation: np.ndarray, innovation: np.ndarray,
                correction: np.ndarray) -> None:
        """Record one frame, for the current ids, and refit when it is due.

        Parameters
        ----------
        model_innovation : (L, 3) float64, mm: measurement minus the model's prediction
            without offsets, NaN where none (for the AR(1) fit)
        innovation : (L, 3) float64, mm: measurement minus the full prediction, NaN where none
        correction : (L, 3) float64, mm: estimate minus prediction, this frame's update

        Momentum: where the model's error persists, so does its error in the motion of one
        frame (lag-1 autocorrelation 0.6-0.8 at 90 frames/s and under respiration), and a
        share ``m`` of a frame's correction recurs at the next. ``m`` is adapted at every fit
        by the least-squares coefficient of the innovations on the previous frame's
        corrections since the last fit (what the momentum of now leaves), within [0, 0.9];
        only while the offsets are on (where the innovations show no persistence, the
        coefficient measures the filter's own feedback, not the model's error, and momentum
        was seen to hurt). Only corrections of landmarks measured on two frames in a row
        count (the first one after an occlusion is its drift, not motion).
        """
        nu = np.asarray(innovation, np.float64)
        ok = np.isfinite(nu[:, 0])
        prev = self._correction
        both = ok & np.any(prev != 0, axis=1)
        if both.any():
            self._pairs.append((float(np.sum(nu[both] * prev[both])),
                                float(np.sum(prev[both] ** 2))))
        c = np.where(ok[:, None], np.asarray(correction, np.float64), 0.0)
        self._correction = np.where(self._measured_before(ok)[:, None], c, 0.0)
        self._innovations.append((self.ids.copy(), np.asarray(model_innovation, np.float64)))
        self._since_fit += 1
        if self._since_fit < self.fit_every:
            return
        self._since_fit = 0
        # the pairs since the last fit, all seen with the momentum of now
        num = sum(p[0] for p in self._pairs)
        den = sum(p[1] for p in self._pairs)
        self._pairs.clear()
        if self.model is not None and den > 0:
            self.momentum = float(np.clip(self.momentum + num / den, 0.0, 0.9))
        all_ids = np.unique(np.concatenate([i for i, _ in self._innovations]))
        col = {int(j): c for c, j in enumerate(all_ids)}
        nu = np.full((len(self._innovations), all_ids.size, 3), np.nan)
        for f, (ids, v) in enumerate(self._innovations):
            nu[f, [col[int(j)] for j in ids]] = v
        model = identify_residual_model(nu, burn_in=0)
        self.fitted_frame = frame
        if model is None and self.model is not None:
            self.mean = np.zeros_like(self.mean)
            self.cov = np.zeros_like(self.cov)
            self.momentum = 0.0
        elif model is not None and self.model is None:
            self.cov = np.broadcast_to(np.diag(model.stationary_mm2),
                                       self.cov.shape).copy()
        self.model = model

    def _measured_before(self, ok: np.ndarray) -> np.ndarray:
        """``ok`` and measured on the previous frame too (remembers this frame's ``ok``)."""
        before = self._ok_prev
        self._ok_prev = (self.ids.copy(), ok.copy())
        if before is None:
            return np.zeros_like(ok)
        if np.array_equal(before[0], self.ids):  # the same landmarks (nearly every frame)
            return ok & before[1]
        prev = dict(zip(before[0].tolist(), before[1].tolist(), strict=True))
        return ok & np.array([prev.get(int(j), False) for j in self.ids], bool)

    def update(self, measured: np.ndarray, innovation: np.ndarray,
               innovation_cov: np.ndarray) -> np.ndarray:
        """Take each measured landmark's share of its innovation.

        Parameters
        ----------
        measured : (L,) bool
        innovation : (L, 3) float64, mm: measurement minus prediction (prediction with the
            offset)
        innovation_cov : (L, 3, 3) float64, mm^2: its covariance (including the offset's)

        Returns
        -------
        (L, 3) float64, mm: the change of each offset (zero where not measured)
        """
        delta = np.zeros_like(self.mean)
        j = np.flatnonzero(measured)
        if j.size == 0 or self.model is None:
            return delta
        P = self.cov[j]
        # K = P S^-1 (S and P symmetric): solve S K^T = P
        K = np.swapaxes(np.linalg.solve(innovation_cov[j], P), 1, 2)
        delta[j] = np.einsum("lij,lj->li", K, innovation[j])
        self.mean = self.mean + delta
        # Joseph form, (I - K) P (I - K)^T + K O K^T with O = S - P the rest of the innovation
        # covariance: positive semidefinite even when P dwarfs O (a poor model, a long
        # occlusion), where P - K P loses it to rounding
        IK = np.eye(3) - K
        O = innovation_cov[j] - P
        P = IK @ P @ np.swapaxes(IK, 1, 2) + K @ O @ np.swapaxes(K, 1, 2)
        self.cov[j] = 0.5 * (P + np.swapaxes(P, 1, 2))
        return delta
