"""Steady-state gains per visibility pattern, for :class:`core.estimation.KalmanFilter`.

A *pattern* is the sorted tuple of the landmark ids measured in a frame (``()`` = a frame
without measurements). The Riccati recursion of a fixed pattern converges; once the
posterior covariance changes by less than the tolerance between two consecutive frames of
the same pattern, its prior covariance, gain, innovation covariance and posterior covariance
no longer change and are stored here. While the filter sits on a stored steady state (its
covariance *is* the stored matrix) and the next frame has the same pattern, the covariance
recursion is skipped. Any other frame leaves the steady state; the full recursion then runs
until it reaches a stored (or new) steady state again. Stored matrices are read-only.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular

from core.estimation._checks import FloatArray


@dataclass
class GainEntry:
    """A converged visibility pattern: gain and covariances that no longer change."""

    pattern: tuple[int, ...]
    H: FloatArray  # (3m, n)
    P_prior: FloatArray
    P_post: FloatArray
    K: FloatArray  # (n, 3m)
    S: FloatArray  # (3m, 3m)
    L_inv: FloatArray | None  # (3m, 3m) inverse Cholesky factor of S (for the NIS)
    log_det_S: float
    W: FloatArray | None = None  # (3m, n) R⁻¹ H, for the NIS when solved in state space
    Z: FloatArray | None = None  # (n, n) (I + P M)⁻¹ P
    covs_memo: dict[tuple[object, ...], FloatArray] = field(default_factory=dict)


def _frozen(a: FloatArray) -> FloatArray:
    a.flags.writeable = False
    return a


def relative_change(P_new: FloatArray, P_old: FloatArray) -> float:
    """``||P_new - P_old||_F / ||P_new||_F``."""
    scale = float(np.linalg.norm(P_new))
    if scale == 0.0:
        return 0.0 if not np.any(P_old) else np.inf
    return float(np.linalg.norm(P_new - P_old)) / scale


class SteadyStateGains:
    """The store of converged patterns and the detection of convergence.

    Parameters
    ----------
    n : int
        State dimension.
    tolerance : float
        Relative Frobenius change that counts as converged.
    capacity : int
        Patterns kept (least recently used dropped).
    enabled : bool
        False = never store (the full recursion always runs).
    """

    def __init__(self, n: int, tolerance: float, capacity: int, enabled: bool) -> None:
        self.n = n
        self.tolerance = tolerance
        self.capacity = max(int(capacity), 1)
        self.enabled = enabled
        self.current: GainEntry | None = None
        self._entries: OrderedDict[tuple[int, ...], GainEntry] = OrderedDict()
        self._last_pattern: tuple[int, ...] | None = None
        self._last_P_post: FloatArray | None = None

    def __len__(self) -> int:
        return len(self._entries)

    def clear(self) -> None:
        """Forget every stored pattern (noise changed)."""
        self._entries.clear()
        self.leave()

    def leave(self) -> None:
        """Leave the steady state without a convergence candidate (a non-default frame)."""
        self.current = None
        self._last_pattern = None
        self._last_P_post = None

    def resume(self, entry: GainEntry | None) -> None:
        """Continue on ``entry`` (a restored state) if it is still stored, else on none."""
        self._last_pattern = None
        self._last_P_post = None
        if entry is not None and self._entries.get(entry.pattern) is entry:
            self.current = entry
        else:
            self.current = None

    def drop_landmark(self, landmark_id: int) -> None:
        """Remove the patterns that contain a dropped landmark."""
        for pattern in [p for p in self._entries if landmark_id in p]:
            del self._entries[pattern]

    def usable(self, pattern: tuple[int, ...], P: FloatArray) -> GainEntry | None:
        """The entry to use for a frame of ``pattern`` whose prior covariance is ``P``."""
        entry = self.current
        if (
            entry is not None
            and entry.pattern == pattern
            and P is entry.P_prior
            and self._entries.get(pattern) is entry  # not dropped with a landmark
        ):
            return entry
        return None

    def after_frame(
        self,
        pattern: tuple[int, ...],
        P_prior: FloatArray,
        P_post: FloatArray,
        S: FloatArray | None = None,
        K: FloatArray | None = None,
        H: FloatArray | None = None,
        log_det_S: float = 0.0,
        WZ: tuple[FloatArray, FloatArray] | None = None,
    ) -> FloatArray:
        """Bookkeeping after a full-recursion frame; returns the posterior covariance to keep.

        That is the stored steady-state matrix when the recursion has reached it (equal
        within the tolerance), else ``P_post``. ``S``, ``K``, ``H`` are None for a frame
        without measurements (then ``P_post`` is ``P_prior``). ``WZ`` = (R⁻¹ H, F⁻¹ P) of an
        update solved in state space: the stored NIS then needs no factor of S.
        """
        entry = self.current
        if S is None and entry is not None and entry.pattern == pattern:
            return P_post  # steady prediction-only frames: nothing changes
        if not self.enabled:
            return P_post
        known = self._entries.get(pattern)
        if known is not None:
            if relative_change(P_post, known.P_post) < self.tolerance:
                self.current = known
                self._entries.move_to_end(pattern)
                return known.P_post
        elif self._last_pattern == pattern and self._last_P_post is not None:
            if relative_change(P_post, self._last_P_post) < self.tolerance:
                self.current = self._store(pattern, P_prior, P_post, S, K, H, log_det_S, WZ)
                return self.current.P_post
        self.current = None
        self._last_pattern = pattern
        self._last_P_post = P_post
        return P_post

    def _store(
        self,
        pattern: tuple[int, ...],
        P_prior: FloatArray,
        P_post: FloatArray,
        S: FloatArray | None,
        K: FloatArray | None,
        H: FloatArray | None,
        log_det_S: float,
        WZ: tuple[FloatArray, FloatArray] | None,
    ) -> GainEntry:
        if S is None or K is None or H is None:
            empty = np.zeros((0, 0))
            P = _frozen(P_post.copy())
            entry = GainEntry(
                pattern, np.zeros((0, self.n)), P, P, np.zeros((self.n, 0)), empty, None, 0.0
            )
        else:
            L_inv = None
            if WZ is None:
                L = np.linalg.cholesky(S)
                L_inv = _frozen(solve_triangular(L, np.eye(L.shape[0]), lower=True))
            entry = GainEntry(
                pattern,
                _frozen(H.copy()),
                _frozen(P_prior.copy()),
                _frozen(P_post.copy()),
                _frozen(K.copy()),
                _frozen(S.copy()),
                L_inv,
                log_det_S,
                None if WZ is None else _frozen(WZ[0].copy()),
                None if WZ is None else _frozen(WZ[1].copy()),
            )
        self._entries[pattern] = entry
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)
        return entry
