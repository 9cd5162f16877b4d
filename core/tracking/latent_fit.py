"""Fits around the latent load: read-outs, gains, the load refined through a model, and
where the ECG's R-peak lies in the load's cycle.

All by linear least squares on an initialization window (no pressure): a landmark's
frequency response read off the oscillators (:func:`fit_state_readout`), gains of outputs on
a load's responses (:func:`fit_response_gains`, :func:`select_responses`), mode gains of a
residual on some states (:func:`fit_mode_gains`, respiration moving the patch), the
pseudo-load refined through a model's responses (:func:`refine_pseudo_load`), and the ECG
phase offset (:func:`ecg_phase_offset`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.errors import TrackingError
from core.estimation.quasi_periodic import QuasiPeriodicLoad
from core.model.carrier import PressureResponses

__all__ = [
    "ecg_phase_offset",
    "fit_mode_gains",
    "fit_response_gains",
    "fit_state_readout",
    "refine_pseudo_load",
    "select_responses",
]

FloatArray = NDArray[np.float64]


def ecg_phase_offset(load_states: ArrayLike, load: QuasiPeriodicLoad,
                     ecg_phase_rad: ArrayLike) -> float:
    """Where in the load's cycle the R-peak lies: the circular mean over a window of the
    fundamental's phase minus the ECG's beat phase (rad). During tracking the heartbeat's
    phase to align to (:meth:`LatentLoadTracker.align_phase`) is the ECG's phase plus it.

    Parameters
    ----------
    load_states : (T, n) float64: the oscillators over the window (the identification's)
    ecg_phase_rad : (T,) float64: :func:`core.tracking.ecg.ecg_phase` (NaN where unknown)
    """
    S = np.asarray(load_states, np.float64)
    ph = np.asarray(ecg_phase_rad, np.float64)
    z1 = np.array([load.phasors(s, 0)[0] for s in S])
    ok = np.isfinite(ph) & (np.abs(z1) > 0)
    if not ok.any():
        raise TrackingError("no frame of the window has both an ECG phase and a heartbeat")
    d = np.exp(1j * (np.angle(z1[ok]) - ph[ok]))
    return float(np.angle(np.mean(d)))


def fit_response_gains(outputs: ArrayLike, load_kpa: ArrayLike, responses: PressureResponses
                       ) -> tuple[FloatArray, FloatArray, float]:
    """Gains of outputs on a load's responses, by least squares with a constant.

    Parameters
    ----------
    outputs : (T, m) float64 (NaN = missed)
    load_kpa : (T,) float64, kPa
    responses : PressureResponses

    Returns
    -------
    gains : (m, K) per kPa of each response
    constants : (m,)
    rms : float, the residual's RMS
    """
    y = np.asarray(outputs, np.float64)
    y = y[:, None] if y.ndim == 1 else y
    S = responses.simulate(np.asarray(load_kpa, np.float64))
    return _affine_lstsq(y, S)


def fit_state_readout(outputs: ArrayLike, states: ArrayLike) -> tuple[FloatArray, FloatArray,
                                                                      float]:
    """Rows reading outputs directly off states (e.g. the load's oscillators), least squares.

    A linear time-invariant response to a quasi-periodic load is, in steady state, its
    frequency response at each harmonic: harmonic ``h``'s phasor ``z_h`` becomes
    ``G(i h omega) z_h``, whose real part ``Re(G) x_h - Im(G) y_h`` is linear in the states.
    So a model whose transients die within a step (the heart patch at camera rate, see
    :mod:`core.model.state_space`) reads its output off the oscillators with two gains per
    harmonic and output: the tracked counterpart of a harmonic fit, with the phase and rate
    of the load.

    Parameters
    ----------
    outputs : (T, m) float64 (NaN = missed)
    states : (T, q) float64

    Returns
    -------
    gains : (m, q), constants : (m,), rms : float
    """
    y = np.asarray(outputs, np.float64)
    y = y[:, None] if y.ndim == 1 else y
    return _affine_lstsq(y, np.asarray(states, np.float64))


def _affine_lstsq(y: FloatArray, X: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Per output column of ``y`` (T, m; NaN = missed), least squares ``y_j ~ X g_j + c_j``
    on its measured rows: gains (m, q), constants (m,) and the RMS residual over all."""
    D = np.hstack([X, np.ones((X.shape[0], 1))])
    G = np.zeros((y.shape[1], X.shape[1]))
    c = np.zeros(y.shape[1])
    sq, cnt = 0.0, 0
    for j in range(y.shape[1]):
        ok = np.isfinite(y[:, j])
        g, *_ = np.linalg.lstsq(D[ok], y[ok, j], rcond=None)
        G[j], c[j] = g[:-1], g[-1]
        r = y[ok, j] - D[ok] @ g
        sq += float(r @ r)
        cnt += int(ok.sum())
    return G, c, float(np.sqrt(sq / max(cnt, 1)))


def fit_mode_gains(residual_mm: ArrayLike, states: ArrayLike, basis: ArrayLike
                   ) -> FloatArray:
    """Mode gains of a residual motion on some states, by least squares.

    Parameters
    ----------
    residual_mm : (T, L, 3) float64, mm (NaN = missed): the motion left to explain
    states : (T, q) float64: e.g. the respiration oscillators over the window
    basis : (L, 3, M) float64: displacement of the landmarks per mode (e.g. affine)

    Returns
    -------
    (M, q) float64: modes (mm) per state unit
    """
    R = np.asarray(residual_mm, np.float64)
    Z = np.asarray(states, np.float64)
    Bm = np.asarray(basis, np.float64)
    ok = np.isfinite(R).all(axis=2)  # (T, L)
    Rc = np.where(ok[..., None], R, 0.0)
    Rc = Rc - (Rc.sum(0) / np.maximum(ok.sum(0), 1)[:, None])[None] * ok[..., None]
    D = np.einsum("lcm,tq->tlcmq", Bm, Z)[ok].reshape(-1, Bm.shape[2] * Z.shape[1])
    g, *_ = np.linalg.lstsq(D, Rc[ok].reshape(-1), rcond=None)
    return g.reshape(Bm.shape[2], Z.shape[1])


def select_responses(outputs: ArrayLike, load_kpa: ArrayLike, dt_s: float, *,
                     n_responses: int = 4,
                     candidates: tuple[tuple[float | str, ...], ...] | None = None
                     ) -> tuple[PressureResponses, FloatArray, FloatArray, float]:
    """Forward selection of load responses for outputs (as the carrier chooses its own).

    Each step adds the candidate (:data:`core.model.carrier.DEFAULT_RESPONSES` by default)
    that lowers the least-squares residual of :func:`fit_response_gains` most.

    Returns
    -------
    responses, gains (m, K), constants (m,), rms
    """
    from core.model.carrier import DEFAULT_RESPONSES

    cands = DEFAULT_RESPONSES if candidates is None else candidates
    chosen: list[tuple[float | str, ...]] = []
    best: tuple[float, PressureResponses, FloatArray, FloatArray] | None = None
    for _ in range(n_responses):
        step: tuple[float, PressureResponses, FloatArray, FloatArray] | None = None
        pick: tuple[float | str, ...] | None = None
        for sp in cands:
            if sp in chosen:
                continue
            resp = PressureResponses.build((*chosen, sp), dt_s)
            G, c, rms = fit_response_gains(outputs, load_kpa, resp)
            if step is None or rms < step[0]:
                step, pick = (rms, resp, G, c), sp
        assert step is not None and pick is not None
        chosen.append(pick)
        best = step
    assert best is not None
    return best[1], best[2], best[3], best[0]


def _impulse_matrices(responses: PressureResponses, T: int) -> list[FloatArray]:
    """Per response, the (T, T) map from a load series to the response series (starting
    at rest under the first load, as :meth:`PressureResponses.simulate`)."""
    Ad, Bd, Cd = responses.Ad, responses.Bd, responses.Cd
    m = Ad.shape[0]
    h = np.empty((Cd.shape[0], T))
    tail = np.empty((Cd.shape[0], T))
    z = Bd.copy()
    rest = np.linalg.solve(np.eye(m) - Ad, Bd)  # sum_i Ad^i Bd
    zt = Ad @ rest  # sum_{i > 0} Ad^i Bd
    for i in range(T):
        h[:, i] = Cd @ z
        tail[:, i] = Cd @ zt
        z = Ad @ z
        zt = Ad @ zt
    out = []
    idx = np.arange(T)
    lag = idx[:, None] - idx[None, :]
    for k in range(Cd.shape[0]):
        M = np.where(lag >= 0, h[k][np.clip(lag, 0, T - 1)], 0.0)
        M[:, 0] += tail[k]
        out.append(M)
    return out


def refine_pseudo_load(outputs: ArrayLike, load_kpa: ArrayLike, responses: PressureResponses,
                       *, iterations: int = 6, smoothing: float = 1e-3,
                       pulse_kpa: float = 10.0
                       ) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """The load that drives the model's responses to the measured outputs: the pseudo-load
    refined through the model.

    The first pseudo-load is a motion component, i.e. already the model's *response*; fed
    to the model again it is filtered twice. Alternating least squares undoes that: with
    the gains ``G`` fixed, the load series solves ``min sum_j |y_j - c_j - M_j p|^2 + lambda
    |D^2 p|^2`` (``M_j = sum_k G_jk Conv_k`` the responses' convolution matrices, ``D^2`` the
    second difference, ``lambda`` = ``smoothing`` times the mean diagonal of the normal
    matrix); with the load fixed, ``G`` and ``c`` by least squares
    (:func:`fit_response_gains`). Each round the load is rescaled to the pulse convention
    (2nd percentile 0, 98th ``pulse_kpa``; the scale goes into ``G``).

    Parameters
    ----------
    outputs : (T, m) float64 (NaN = missed)
    load_kpa : (T,) float64: the starting pseudo-load
    responses : PressureResponses: the model's responses (e.g. :func:`select_responses`)

    Returns
    -------
    load_kpa : (T,), gains : (m, K), constants : (m,), rms : float (the residual's RMS)
    """
    y = np.asarray(outputs, np.float64)
    y = y[:, None] if y.ndim == 1 else y
    p = np.asarray(load_kpa, np.float64).copy()
    T, m = y.shape
    conv = _impulse_matrices(responses, T)
    K = len(conv)
    ok = np.isfinite(y)
    cross = [[conv[a].T @ conv[b] for b in range(K)] for a in range(K)]
    D2 = np.diff(np.eye(T), 2, axis=0)
    DtD = D2.T @ D2
    G, c, rms = fit_response_gains(y, p, responses)
    for _ in range(iterations):
        if ok.all():
            N = sum(sum(G[j, a] * G[j, b] * cross[a][b] for a in range(K) for b in range(K))
                    for j in range(m))
            rhs = sum(sum(G[j, a] * conv[a] for a in range(K)).T @ (y[:, j] - c[j])
                      for j in range(m))
        else:
            N = np.zeros((T, T))
            rhs = np.zeros(T)
            for j in range(m):
                Mj = sum(G[j, a] * conv[a] for a in range(K))[ok[:, j]]
                N += Mj.T @ Mj
                rhs += Mj.T @ (y[ok[:, j], j] - c[j])
        lam = smoothing * float(np.trace(N)) / T
        p_new = np.linalg.solve(N + lam * DtD, rhs)
        lo, hi = np.percentile(p_new, 2), np.percentile(p_new, 98)
        if not hi > lo:
            break
        p_new = pulse_kpa * (p_new - lo) / (hi - lo)
        if np.corrcoef(p_new, p)[0, 1] < 0:
            p_new = pulse_kpa - p_new
        p = p_new
        G, c, rms = fit_response_gains(y, p, responses)
    return p, G, c, rms
