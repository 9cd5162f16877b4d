"""The linear Kalman filter: pure predict/update steps, and a filter over changing landmarks.

The system is

    x_{k+1} = A x_k + B (u_k + w_k),   w_k ~ N(0, Cw)      (process noise through the input)
    y_k     = H x_k + v_k,             v_k ~ N(0, R)

so that the process-noise covariance of the state is ``Q = B Cw B^T``; an optional state noise
``q`` (mm^2) is added on selected states (``Q += q diag(mask)``, the displacement part of the
heart state) to absorb model mismatch: without it a model that is only driven by one scalar
input trusts its own response shape completely and cannot follow motion outside it.

Choices made here (the paper gives only the textbook equations):

- Joseph form, evaluated in O(n^2 m): ``(I - K H) P (I - K H)^T + K R K^T`` is expanded to
  ``P - K (P H^T)^T - (P H^T) K^T + (K S) K^T``; the two are the same matrix for *any* K,
  so the form keeps its first-order insensitivity to errors in K, without the two n^3
  products of the factored form. The result is symmetrized. S is factored by Cholesky (no
  explicit inverse); a non-positive-definite S raises :class:`EstimationError`. When the
  measurements far outnumber the states (``3 m > 2 n``: a reduced model), the same update is
  solved in state space through ``I + P Hᵀ R⁻¹ H`` (see ``update_core_information``).
- Measurements come per landmark: landmark ``j`` owns three rows of H (x, y, z in mm). A
  frame measures any subset; a frame without measurements is prediction only.
- Steady-state gains: with a spectral radius of A near 0.25 the Riccati recursion converges
  in a few tens of steps, so for each visibility pattern (the set of landmarks measured) the
  filter detects convergence of the posterior covariance (relative Frobenius change below
  ``FilterConfig.convergence_tol`` between two consecutive frames of the same pattern), stores
  the gain and the covariances, and from then on skips the covariance recursion while the
  pattern stays the same. A different pattern (or an occlusion) falls back to the full
  recursion, which runs until the covariance reaches a stored steady state again.
- Optionally the filter runs on a reduced model (:mod:`core.estimation.reduced`): the state
  is projected on k states at construction, landmark rows are projected when added, and the
  state is lifted back in :attr:`KalmanFilter.x` and :attr:`KalmanFilter.P`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from core.errors import ConfigError, EstimationError
from core.estimation._checks import FloatArray, as_covariance, as_float_array, check_spd
from core.estimation._gain_cache import GainEntry, SteadyStateGains
from core.estimation._steps import (
    LOG_2PI,
    UpdateResult,
    as_input,
    as_input_matrix,
    predict,
    predict_core,
    predict_cov_core,
    update,
    update_core,
    update_core_information,
)

__all__ = ["FilterConfig", "FilterSnapshot", "KalmanFilter", "UpdateResult", "predict", "update"]

if TYPE_CHECKING:
    from core.estimation.reduced import ReducedModel

# --------------------------------------------------------------------------------------------
# The filter over changing landmarks
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FilterConfig:
    """Options of :class:`KalmanFilter`.

    The noise itself is not an option: it lives in the filter (``process_cov``,
    ``measurement_cov``, ``state_noise_mm2``, and Q and R made of them), set at construction
    and changed with :meth:`KalmanFilter.set_noise`.

    Attributes
    ----------
    cache_gains : bool
        Use stored steady-state gains per visibility pattern once the covariance converged.
    convergence_tol : float
        Relative Frobenius change of the posterior covariance between two consecutive frames
        of one pattern below which the recursion counts as converged.
    max_cached_patterns : int
        How many visibility patterns keep a stored gain (least recently used are dropped);
        each costs two n x n matrices.
    """

    cache_gains: bool = True
    convergence_tol: float = 1e-10
    max_cached_patterns: int = 16

    def __post_init__(self) -> None:
        if not 0 < self.convergence_tol < 1:
            raise ConfigError("convergence_tol", f"must lie in (0, 1), got {self.convergence_tol}")
        if self.max_cached_patterns < 1:
            raise ConfigError("max_cached_patterns", "must be >= 1")


@dataclass(frozen=True)
class FilterSnapshot:
    """A :class:`KalmanFilter`'s state at one moment, in its own coordinates (opaque)."""

    x: FloatArray
    P: FloatArray
    x_prior: FloatArray
    P_prior: FloatArray
    phase: str
    entry: GainEntry | None


class KalmanFilter:
    """Kalman filter for a landmark-measured linear system with a known input.

    Parameters
    ----------
    A : (n, n) float64
        Transition matrix.
    B : (n, p) or (n,) float64
        Input matrix (input e.g. pressure in kPa).
    process_cov : float or (p, p) float64
        Covariance Cw of the input noise (kPa^2); ``Q = B Cw Bᵀ``.
    measurement_cov : float or (3, 3) float64
        Covariance of one landmark's 3D measurement (mm^2), used when an update gives none.
    x0 : (n,) float64
        Initial state mean (the prior of the first frame).
    P0 : (n, n) float64
        Initial state covariance, positive definite.
    landmark_rows : mapping of int to (3, n) float64, optional
        Initial landmarks: id -> its three rows of H (x, y, z).
    state_noise_mask : (n,) bool, optional
        States that get the extra state noise ``state_noise_mm2``; all when omitted.
    state_noise_mm2 : float
        Extra process noise ``q`` (mm^2 per step) added to the diagonal of Q on the states in
        ``state_noise_mask`` (the displacement part): covers model mismatch. 0 = off.
    config : FilterConfig
        Options.
    reduction : ReducedModel, optional
        Run on this reduced model of (A, B) instead; arguments stay in full coordinates.

    Attributes
    ----------
    A, Q : (k, k) float64
        Transition and process-noise covariance in the filter's own coordinates (k = n
        without a reduction).
    R : (3, 3) float64
        Covariance of one landmark's 3D measurement, mm^2 (``measurement_cov``).
    process_cov : (p, p) float64
        Covariance Cw of the input noise (kPa^2 for a pressure input).
    state_noise_mm2 : float
        The extra state noise q, mm^2 per step.

    The noise has this one home: whoever needs R or Q (a gate, a display) reads it here;
    :meth:`set_noise` changes it.
    last_update : UpdateResult or None
        Diagnostics of the last measurement update (posterior, innovation, S, gain, NIS).
    used_cached_gain : bool
        Whether the last update used a stored steady-state gain.
    cached_steps, full_steps : int
        Updates done with a stored gain / with the full recursion.

    Notes
    -----
    One frame is ``predict(u)`` (returns the predicted landmark positions, the paper's
    one-step prediction), then optionally :func:`landmark_covs` for the gate, then
    ``update(y, ids)``; a frame without ``update`` is prediction only. Covariances returned
    while on a stored steady state are read-only arrays shared with the store.
    """

    def __init__(
        self,
        A: ArrayLike,
        B: ArrayLike,
        process_cov: ArrayLike | float,
        measurement_cov: ArrayLike | float,
        x0: ArrayLike,
        P0: ArrayLike,
        *,
        landmark_rows: Mapping[int, ArrayLike] | None = None,
        state_noise_mask: ArrayLike | None = None,
        state_noise_mm2: float = 0.0,
        config: FilterConfig = FilterConfig(),
        reduction: ReducedModel | None = None,
    ) -> None:
        x0_arr = np.asarray(x0, dtype=np.float64)
        if x0_arr.ndim != 1:
            raise EstimationError(f"x0 must be a 1-D state vector, got shape {x0_arr.shape}")
        n = x0_arr.size
        x0_arr = as_float_array(x0_arr, "x0", (n,))
        A_full = as_float_array(A, "A", (n, n))
        B_full = as_input_matrix(B, n)
        p = B_full.shape[1]
        P0_arr = as_float_array(P0, "P0", (n, n))
        check_spd(P0_arr, "P0")
        if state_noise_mask is None:
            mask = np.ones(n, dtype=bool)
        else:
            mask = np.asarray(state_noise_mask, dtype=bool)
            if mask.shape != (n,):
                raise EstimationError(f"state_noise_mask must have shape ({n},), got {mask.shape}")
        self.config = config
        self.n_full = n
        self.n_inputs = p
        self._reduction = reduction
        self._mask = mask
        if reduction is None:
            self._A, self._B = A_full, B_full
            self._x, self._P = x0_arr.copy(), P0_arr.copy()
        else:
            if reduction.V.shape[0] != n:
                raise EstimationError(
                    f"reduction was built for {reduction.V.shape[0]} states, the system has {n}"
                )
            self._A, self._B = reduction.A, reduction.B
            self._x, self._P = reduction.reduce_state(x0_arr, P0_arr)
        self.n = self._A.shape[0]
        self.A = self._A
        # the mean's transition: the covariance's (``_A``) unless a subclass moves it alone
        # (:meth:`core.estimation.varying.VaryingKalmanFilter.set_transition`)
        self._A_mean = self._A
        self._set_noise_matrices(process_cov, measurement_cov, state_noise_mm2)
        # landmarks
        self._ids: list[int] = []
        self._index: dict[int, int] = {}
        self._H = np.zeros((0, 3, self.n))
        self._dropped: set[int] = set()
        self._version = 0
        # the phase: "prior" (predicted, not yet updated) or "posterior"
        self._phase = "prior"
        self._gains = SteadyStateGains(
            self.n, config.convergence_tol, config.max_cached_patterns, config.cache_gains
        )
        self._x_prior: FloatArray = self._x
        self._P_prior: FloatArray = self._P
        self.last_update: UpdateResult | None = None
        self.used_cached_gain = False
        self.cached_steps = 0
        self.full_steps = 0
        for landmark_id, rows in (landmark_rows or {}).items():
            self.add_landmark(landmark_id, rows)

    # ---- configuration ----------------------------------------------------------------------

    def _set_noise_matrices(
        self,
        process_cov: ArrayLike | float,
        measurement_cov: ArrayLike | float,
        state_noise_mm2: float,
    ) -> None:
        """Check the noise and make Q and R of it; nothing changes when a check fails."""
        q = float(state_noise_mm2)
        if not (np.isfinite(q) and q >= 0):
            raise EstimationError(f"state_noise_mm2 must be a finite variance >= 0, got {q}")
        Cw = as_covariance(process_cov, "process_cov", self.n_inputs, semidefinite=True)
        R = as_covariance(measurement_cov, "measurement_cov", 3)
        # Q = B Cw Bᵀ (+ q diag(mask)), precomputed once
        Q = self._B @ Cw @ self._B.T
        if q > 0:
            if self._reduction is None:
                Q[np.diag_indices(self.n)] += q * self._mask
            else:
                W = self._reduction.W
                Q += q * (W.T * self._mask) @ W
        R_inv = np.asarray(np.linalg.inv(R), dtype=np.float64)
        log_det_R = float(np.linalg.slogdet(R)[1])
        if not (np.all(np.isfinite(Q)) and np.all(np.isfinite(R_inv)) and np.isfinite(log_det_R)):
            raise EstimationError("the noise covariances overflow or underflow float64; give "
                                  "variances of a plausible size")
        self.process_cov = Cw
        self.measurement_cov = R
        self.state_noise_mm2 = q
        self.Q = 0.5 * (Q + Q.T)
        self._R_memo: dict[int, FloatArray] = {}
        self._R_block_inv = R_inv
        self._log_det_R_block = log_det_R

    @property
    def R(self) -> FloatArray:
        """(3, 3) float64, mm^2: one landmark's measurement covariance (read-only view)."""
        view = self.measurement_cov.view()
        view.setflags(write=False)
        return view

    def _block_R(self, m: int) -> FloatArray:
        """(3m, 3m) block-diagonal measurement covariance of m landmarks (memoized)."""
        if m not in self._R_memo:
            self._R_memo[m] = np.asarray(np.kron(np.eye(m), self.measurement_cov), np.float64)
        return self._R_memo[m]

    def set_noise(
        self,
        process_cov: ArrayLike | float | None = None,
        measurement_cov: ArrayLike | float | None = None,
        state_noise_mm2: float | None = None,
    ) -> None:
        """Change the noise: input (kPa^2), measurement (mm^2), state noise q (mm^2).

        None keeps a value. Stored steady-state gains are cleared. All or nothing: a value
        that fails its check raises :class:`EstimationError` and the noise stays as it was.
        """
        self._set_noise_matrices(
            self.process_cov if process_cov is None else process_cov,
            self.measurement_cov if measurement_cov is None else measurement_cov,
            self.state_noise_mm2 if state_noise_mm2 is None else state_noise_mm2,
        )
        self._clear_cache()

    def _clear_cache(self) -> None:
        self._gains.clear()

    @property
    def landmark_ids(self) -> list[int]:
        """Ids of the current landmarks, in the order of :meth:`landmark_means`."""
        return list(self._ids)

    def add_landmark(self, landmark_id: int, rows: ArrayLike) -> None:
        """Add a landmark with its three rows of H.

        Parameters
        ----------
        landmark_id : int
            A new id (ids are never reused, also not after :meth:`drop_landmark`).
        rows : (3, n) float64
            The landmark's rows of H (x, y, z), in full state coordinates.
        """
        landmark_id = int(landmark_id)
        if landmark_id in self._index or landmark_id in self._dropped:
            raise EstimationError(
                f"landmark id {landmark_id} is already used; ids are never reused"
            )
        rows_arr = as_float_array(rows, f"rows of landmark {landmark_id}", (3, self.n_full))
        if self._reduction is not None:
            rows_arr = self._reduction.reduce_rows(rows_arr)
        self._index[landmark_id] = len(self._ids)
        self._ids.append(landmark_id)
        self._H = np.concatenate([self._H, rows_arr[None]], axis=0)
        self._version += 1

    def drop_landmark(self, landmark_id: int) -> None:
        """Remove a landmark; its id cannot be used again."""
        if landmark_id not in self._index:
            raise EstimationError(f"no landmark with id {landmark_id}")
        i = self._index.pop(landmark_id)
        self._ids.pop(i)
        self._H = np.delete(self._H, i, axis=0)
        self._index = {lid: j for j, lid in enumerate(self._ids)}
        self._dropped.add(landmark_id)
        self._version += 1
        self._gains.drop_landmark(landmark_id)

    # ---- state -------------------------------------------------------------------------------

    @property
    def x(self) -> FloatArray:
        """(n,) float64: current state mean (prior after predict, posterior after update)."""
        return self._x if self._reduction is None else self._reduction.V @ self._x

    @property
    def P(self) -> FloatArray:
        """(n, n) float64: current state covariance (singular when run on a reduced model)."""
        if self._reduction is None:
            return self._P
        V = self._reduction.V
        return V @ self._P @ V.T

    @property
    def x_prior(self) -> FloatArray:
        """(n,) float64: the last prediction's state mean (kept after the update)."""
        return self._x_prior if self._reduction is None else self._reduction.V @ self._x_prior

    @property
    def P_prior(self) -> FloatArray:
        """(n, n) float64: the last prediction's state covariance."""
        if self._reduction is None:
            return self._P_prior
        V = self._reduction.V
        return V @ self._P_prior @ V.T

    @property
    def x_internal(self) -> FloatArray:
        """(k,) float64: the state in the filter's own coordinates (reduced if reduced)."""
        return self._x

    @property
    def P_internal(self) -> FloatArray:
        """(k, k) float64: the covariance in the filter's own coordinates."""
        return self._P

    @property
    def phase(self) -> str:
        """``"prior"`` after :meth:`predict` (or at the start), ``"posterior"`` after update."""
        return self._phase

    def snapshot(self) -> FilterSnapshot:
        """The filter's state (mean, covariance, phase), to :meth:`restore` later (seek).

        Cheap: arrays are shared, never copied (the filter never changes them in place).
        """
        return FilterSnapshot(
            self._x, self._P, self._x_prior, self._P_prior, self._phase, self._gains.current
        )

    def restore(self, snapshot: FilterSnapshot) -> None:
        """Go back to a :meth:`snapshot` of this filter (landmarks stay as they are now).

        A stored steady state it was on is resumed only if it is still stored (not after
        :meth:`set_noise`); otherwise the full recursion continues from its covariance.
        """
        if snapshot.x.shape != self._x.shape:
            raise EstimationError("the snapshot belongs to a filter with another state size")
        self._x, self._P = snapshot.x, snapshot.P
        self._x_prior, self._P_prior = snapshot.x_prior, snapshot.P_prior
        self._phase = snapshot.phase
        self._gains.resume(snapshot.entry)

    def reset(self, x0: ArrayLike, P0: ArrayLike) -> None:
        """Start again from a new prior (full coordinates); landmarks and stored gains stay.

        Parameters
        ----------
        x0 : (n,) float64
            State mean, the prior of the next frame.
        P0 : (n, n) float64
            State covariance, positive definite.
        """
        x0_arr = as_float_array(x0, "x0", (self.n_full,))
        P0_arr = as_float_array(P0, "P0", (self.n_full, self.n_full))
        check_spd(P0_arr, "P0")
        if self._reduction is None:
            self._x, self._P = x0_arr.copy(), P0_arr.copy()
        else:
            self._x, self._P = self._reduction.reduce_state(x0_arr, P0_arr)
        self._x_prior, self._P_prior = self._x, self._P
        self._phase = "prior"
        self._gains.resume(None)

    # ---- steps -------------------------------------------------------------------------------

    def predict(self, u: ArrayLike | float = 0.0) -> FloatArray:
        """Time update to the next frame, driven by the known input.

        A frame without an :meth:`update` counts as a frame without measurements (occlusion):
        its estimate is its prediction.

        Parameters
        ----------
        u : float or (p,) float64
            Input over the step (e.g. pressure, kPa).

        Returns
        -------
        (L, 3) float64, mm
            Predicted positions of all landmarks for the new frame (before its update), in
            :attr:`landmark_ids` order: the one-step prediction made at the previous frame.
        """
        if self._phase == "prior":  # the last frame had no measurements
            self._P = self._gains.after_frame((), self._P, self._P)
            self._phase = "posterior"
        Bu = self._B @ as_input(u, self.n_inputs)
        entry = self._gains.current
        if entry is not None:
            # steady state: x⁻ = A x + B u, P⁻ stored
            self._x = self._A_mean @ self._x + Bu
            self._P = entry.P_prior
        elif self._A_mean is self._A:
            self._x, self._P = predict_core(self._x, self._P, self._A, Bu, self.Q)
        else:
            self._P = predict_cov_core(self._P, self._A, self.Q)
            self._x = self._A_mean @ self._x + Bu
        self._phase = "prior"
        self._x_prior, self._P_prior = self._x, self._P
        return self.landmark_means()

    def update(
        self,
        y_measured: ArrayLike,
        landmark_ids: Sequence[int] | ArrayLike,
        measurement_cov: ArrayLike | None = None,
    ) -> UpdateResult | None:
        """Measurement update with the landmarks measured in this frame.

        Parameters
        ----------
        y_measured : (m, 3) float64, mm
            Measured 3D positions, row i for ``landmark_ids[i]``.
        landmark_ids : (m,) int
            Which landmarks were measured (distinct, registered ids). m = 0 = no update.
        measurement_cov : (m, 3, 3) float64, mm^2, optional
            Per-measurement covariances; default ``measurement_cov`` of the filter (stored
            steady-state gains are only used with the default).

        Returns
        -------
        UpdateResult or None
            Diagnostics of the update; None when nothing was measured.
        """
        if self._phase != "prior":
            raise EstimationError(
                "update called twice without predict: pass all measurements of a frame "
                "in one update"
            )
        ids = np.asarray(landmark_ids, dtype=np.int64).reshape(-1)
        m = ids.size
        y = as_float_array(y_measured, "y_measured", (m, 3))
        if m == 0:
            return None
        order = None if m == 1 or bool(np.all(ids[1:] > ids[:-1])) else np.argsort(ids)
        ids_sorted = ids if order is None else ids[order]
        pattern = tuple(ids_sorted.tolist())
        y_vec = (y if order is None else y[order]).reshape(-1)
        # a stored pattern was checked (current, distinct landmarks) when it was stored
        entry = self._gains.usable(pattern, self._P) if measurement_cov is None else None
        if entry is not None:
            result = self._cached_update(entry, y_vec)
            self.used_cached_gain = True
            self.cached_steps += 1
        else:
            if np.any(ids_sorted[1:] == ids_sorted[:-1]):
                raise EstimationError("landmark_ids contains the same landmark twice")
            try:
                rows_idx = np.array([self._index[i] for i in pattern], dtype=np.int64)
            except KeyError as exc:
                raise EstimationError(
                    f"landmark id {exc.args[0]} is not a current landmark"
                ) from exc
            H = self._H[rows_idx].reshape(3 * m, self.n)
            if measurement_cov is None:
                R = self._block_R(m)
            else:
                R_blocks = as_float_array(measurement_cov, "measurement_cov", (m, 3, 3))
                if order is not None:
                    R_blocks = R_blocks[order]
                R = np.zeros((3 * m, 3 * m))
                for i in range(m):
                    R[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = R_blocks[i]
                R = 0.5 * (R + R.T)
            P_prior = self._P
            WZ = None
            if measurement_cov is None and 3 * m > 2 * self.n:
                # many more measurements than states (a reduced model): solve in state space
                result, W, Z = update_core_information(
                    self._x, P_prior, y_vec, H, R, self._R_block_inv, m * self._log_det_R_block
                )
                WZ = (W, Z)
            else:
                result = update_core(self._x, P_prior, y_vec, H, R)
            self.used_cached_gain = False
            self.full_steps += 1
            if measurement_cov is None:
                log_det_S = -2.0 * result.log_likelihood - result.nis - 3 * m * LOG_2PI
                P_post = self._gains.after_frame(
                    pattern, P_prior, result.P, result.S, result.gain, H, log_det_S, WZ
                )
                if P_post is not result.P:
                    result = UpdateResult(
                        result.x,
                        P_post,
                        result.innovation,
                        result.S,
                        result.gain,
                        result.log_likelihood,
                        result.nis,
                    )
            else:
                self._gains.leave()
        self._x = result.x
        self._P = result.P
        self._phase = "posterior"
        self.last_update = result
        return result

    def step(
        self, u: ArrayLike | float, y_measured: ArrayLike, landmark_ids: Sequence[int] | ArrayLike
    ) -> UpdateResult | None:
        """:meth:`predict` with ``u`` and :meth:`update` with the frame's measurements."""
        self.predict(u)
        return self.update(y_measured, landmark_ids)

    def _cached_update(self, entry: GainEntry, y_vec: FloatArray) -> UpdateResult:
        # r = y - H x⁻ ; x⁺ = x⁻ + K r  (K, P⁺ stored at convergence)
        r = y_vec - entry.H @ self._x
        x_post = self._x + entry.K @ r
        if entry.L_inv is not None:
            z = entry.L_inv @ r
            nis = float(z @ z)
        else:  # NIS = rᵀ R⁻¹ r - bᵀ Z b with b = Wᵀ r (see update_core_information)
            assert entry.W is not None and entry.Z is not None
            b = entry.W.T @ r
            r3 = r.reshape(-1, 3)
            nis = float(np.einsum("bi,ij,bj->", r3, self._R_block_inv, r3) - b @ (entry.Z @ b))
        log_likelihood = -0.5 * (nis + entry.log_det_S + r.size * LOG_2PI)
        return UpdateResult(x_post, entry.P_post, r, entry.S, entry.K, log_likelihood, nis)

    # ---- landmarks ----------------------------------------------------------------------------

    def _ids_to_rows(self, ids: Sequence[int] | None) -> FloatArray:
        if ids is None:
            return self._H
        try:
            return self._H[[self._index[int(i)] for i in ids]]
        except KeyError as exc:
            raise EstimationError(f"landmark id {exc.args[0]} is not a current landmark") from exc

    def landmark_means(self, ids: Sequence[int] | None = None) -> FloatArray:
        """(L, 3) float64, mm: current mean position of landmarks (all, or ``ids``)."""
        H = self._ids_to_rows(ids)
        return (H.reshape(-1, self.n) @ self._x).reshape(-1, 3)

    def landmark_covs(self, ids: Sequence[int] | None = None) -> FloatArray:
        """(L, 3, 3) float64, mm^2: current 3x3 position covariance of landmarks."""
        entry = self._gains.current
        if (
            ids is None
            and entry is not None
            and (self._P is entry.P_prior or self._P is entry.P_post)
        ):
            key = ("prior" if self._P is entry.P_prior else "post", self._version)
            covs = entry.covs_memo.get(key)
            if covs is None:
                covs = _project_covs(self._H, self._P)
                if len(entry.covs_memo) > 4:
                    entry.covs_memo.clear()
                entry.covs_memo[key] = covs
            return covs
        return _project_covs(self._ids_to_rows(ids), self._P)

    def predict_ahead(
        self, k: int, u_future: ArrayLike, *, project: bool = False
    ) -> tuple[FloatArray, FloatArray]:
        """Predict the next ``k`` frames from the current estimate, without changing it.

        Parameters
        ----------
        k : int
            Horizon (frames), >= 1.
        u_future : (k, p) or (k,) float64
            Inputs of the k steps; ``u_future[i]`` drives the step to frame ``i + 1``.
        project : bool
            Return landmark positions instead of states.

        Returns
        -------
        means : (k, n) float64, or (k, L, 3) mm when ``project``
        covs : (k, n, n) float64, or (k, L, 3, 3) mm^2 when ``project``
            States are in full coordinates (lifted when running on a reduced model).
        """
        if k < 1:
            raise EstimationError(f"k must be >= 1, got {k}")
        u_arr = np.asarray(u_future, dtype=np.float64)
        if u_arr.ndim == 1 and self.n_inputs == 1:
            u_arr = u_arr[:, None]
        u_arr = as_float_array(u_arr, "u_future", (k, self.n_inputs))
        x, P = self._x, self._P
        # on a stored steady state the covariances ahead are the same every frame: they are
        # computed once from the stored posterior and kept with its entry
        entry = self._gains.current
        memo = project and entry is not None and P is entry.P_post
        key = ("ahead", k, self._version)
        known = entry.covs_memo.get(key) if memo and entry is not None else None
        means, covs = [], []
        for i in range(k):
            if known is None:
                P = predict_cov_core(P, self._A, self.Q)
            x = self._A_mean @ x + self._B @ u_arr[i]
            if project:
                means.append((self._H.reshape(-1, self.n) @ x).reshape(-1, 3))
                if known is None:
                    covs.append(_project_covs(self._H, P))
            elif self._reduction is None:
                means.append(x)
                covs.append(P)
            else:
                V = self._reduction.V
                means.append(V @ x)
                covs.append(V @ P @ V.T)
        if known is None:
            known = np.stack(covs)
            if memo and entry is not None:
                known.flags.writeable = False
                if len(entry.covs_memo) > 4:
                    entry.covs_memo.clear()
                entry.covs_memo[key] = known
        return np.stack(means), known


def _project_covs(H: FloatArray, P: FloatArray) -> FloatArray:
    """(L, 3, 3): H_j P H_jᵀ for every landmark's (3, n) rows H_j."""
    L, _, n = H.shape
    HP = (H.reshape(-1, n) @ P).reshape(L, 3, n)
    covs = np.einsum("lin,ljn->lij", HP, H)
    return 0.5 * (covs + covs.transpose(0, 2, 1))
