"""The carrier's unexplained motion, its size learnt while tracking (beyond the paper).

The carrier's affine modes ``z`` (:mod:`core.model.carrier`) hold what the pressure does not
explain of the patch's rigid motion: respiratory drift above all. They are an AR(1) process
``z_k = phi z_{k-1} + w_k`` whose decay ``phi`` and innovation variance ``q`` the
initialization identifies from its own window. That window is two heartbeats, shorter than a
breath: the pressure responses and the landmarks' constants absorb most of the drift seen in
it, and the stationary variance ``s = q / (1 - phi^2)`` comes out a fraction of the drift that
tracking meets later (on the synthetic ``breathing`` scenario: 0.13 mm standard deviation
against a translation of up to 2 mm within a second of tracking).

The filter then follows the drift with ``z`` while it measures, but its covariance says the
drift is small. When the measurements stop, ``z`` decays towards zero with ``phi`` (the
prediction returns to the model), and the covariance grows only to the small ``s``: the
truth lay outside the 3-sigma ellipsoid on half of the occluded frames.

So the stationary variance of each mode is also measured online, a few times a second: the
mean of ``z^2`` over the last few seconds of measured frames (the filtered modes; ``z`` has
mean zero by construction). Where it exceeds the identified ``s``, the mode's innovation
variance becomes ``q = s_observed (1 - phi^2)``. That keeps ``phi``, and so the way an
occluded prediction returns to the model, and makes its covariance grow to the size of the
motion seen. It never goes below the identified ``q``; a change smaller than a factor (1.5
up, 3 down) is not made, so the filter's stored gains are rarely cleared. Where the
initialization's ``q`` already covers the motion (no respiration), nothing changes.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np


class CarrierNoise:
    """Online per-mode innovation variance of the carrier's affine modes.

    Parameters
    ----------
    identified_mm2 : float, mm^2: the initialization's innovation variance (all modes)
    decay : float: the modes' ``phi`` per frame, in [0, 1)
    n_modes : int
    every : frames between two checks (the first after twice as many)
    window : measured frames the observed variance is taken over (the most recent)
    raise_factor, lower_factor : the smallest change that is made, up and down
    """

    def __init__(self, identified_mm2: float, decay: float, n_modes: int, *, every: int,
                 window: int, raise_factor: float = 1.5, lower_factor: float = 3.0) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"the decay must lie in [0, 1), got {decay}")
        if every < 1 or window < every:
            raise ValueError("every must be >= 1 and window >= every")
        self.identified_mm2 = float(identified_mm2)
        self.decay = float(decay)
        self.noise_mm2 = np.full(n_modes, self.identified_mm2)
        self.every = int(every)
        self.raise_factor = float(raise_factor)
        self.lower_factor = float(lower_factor)
        self.changes = 0
        self.changed_at_frame: int | None = None
        self._squares: deque[np.ndarray] = deque(maxlen=window)
        self._since = 0

    def stationary_mm2(self) -> np.ndarray:
        """(n_modes,) mm^2: each mode's stationary variance under the current noise."""
        return self.noise_mm2 / (1.0 - self.decay**2)

    def observe(self, frame: int, modes_mm: np.ndarray) -> np.ndarray | None:
        """Record the filtered modes of one measured frame.

        Returns
        -------
        (n_modes,) float64 mm^2, the new innovation variances, when they changed (the
        caller gives them to the filter); None otherwise
        """
        self._squares.append(np.square(np.asarray(modes_mm, np.float64)))
        self._since += 1
        if self._since < self.every:
            return None
        self._since = 0
        if len(self._squares) < 2 * self.every:  # too few frames yet for a variance
            return None
        observed = np.mean(np.asarray(self._squares), axis=0)
        target = np.maximum(self.identified_mm2, observed * (1.0 - self.decay**2))
        ratio = target / self.noise_mm2
        if not (np.any(ratio > self.raise_factor) or np.any(ratio < 1.0 / self.lower_factor)):
            return None
        self.noise_mm2 = target
        self.changes += 1
        self.changed_at_frame = int(frame)
        return target.copy()

    def summary(self) -> dict[str, Any]:
        """JSON-ready: the current stationary standard deviation of the translation modes."""
        sd = np.sqrt(self.stationary_mm2())
        return {"identified_std_mm": round(float(np.sqrt(self.identified_mm2
                                                         / (1.0 - self.decay**2))), 4),
                "translation_std_mm": sd[:3].round(4).tolist(),
                "largest_std_mm": round(float(sd.max()), 4),
                "changes": self.changes, "changed_at_frame": self.changed_at_frame}
