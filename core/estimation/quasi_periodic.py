"""A quasi-periodic load: harmonics of a phase whose rate drifts, with the rate tracked.

Where no pressure is measured, the heartbeat's load is a state of the filter. A heartbeat is
close to periodic, but not quite: its length varies from beat to beat (by +-15 % in a living
heart), its shape drifts slowly, and respiration adds a second, slower rhythm. The model:

- **States.** Each component (the heartbeat; optionally respiration) is a bank of ``H``
  harmonics. Harmonic ``h`` is a phasor ``z_h = x_h + i y_h`` that turns by ``h omega dt`` per
  step, ``[x_h; y_h]_k = R(h omega dt) [x_h; y_h]_{k-1} + w_h``: linear, so the Kalman filter
  carries it. The component's value is ``sum_h x_h = sum_h a_h cos(h phi) + b_h sin(h phi)``
  with ``z_h = (a_h - i b_h) e^{i h phi}``. The process noise ``w_h`` (isotropic, variance
  ``q_h`` per step and coordinate) lets amplitude, shape *and phase* drift: a beat that comes
  early is a phase the measurements turn forwards.
- **Read-out.** ``load = mean + c^T s`` with ``c`` picking the heartbeat's ``x_h``
  (respiration moves the whole patch, not the pressure; it enters the load only when
  asked, :attr:`QuasiPeriodicLoad.respiration_in_load`).
- **The rate is tracked, not found once** (:class:`RateTracker`). Choice: an adaptive-
  frequency update from the phase the filter's measurement update gives the harmonics, the
  integral part of a phase-locked loop (as in a weighted-frequency Fourier linear
  combiner), instead of the rate as an EKF state. Why: the filter's own correction of the
  phasors *is* the phase detector (its proportional part: a beat that comes early is turned
  forwards at once), the oscillator bank stays linear (one Kalman filter, no Jacobians, the
  reduced model and the steady-state gains keep working between rate changes), and a rate
  state would be observable only through a product with the amplitudes, which makes an EKF
  fragile when the beat is weak or occluded. The phase correction ``e_h`` of harmonic ``h``
  (angle of ``z_post conj(z_prior)``) estimates ``h`` times the fundamental's phase error;
  the estimates are averaged with weights ``(h |z_h|)^2`` (their inverse variances), and
  ``f <- f + gain * e / (2 pi dt)``, clipped to the component's physiological range. The
  gain is the loop's integral gain: the rate follows with a time constant of ``1 / gain``
  steps, and an occluded frame (no update, no correction) leaves it where it was.
- **Forecast.** ``k`` steps ahead the load is ``mean + c^T A(f)^i s`` at the current rates
  (:meth:`QuasiPeriodicLoad.forecast`): the filter's own k-step prediction uses the same
  transition, so the two agree.

Units: the load in kPa when it drives the model (any unit when the bank tracks a motion
signal); rates in Hz (cycles per second); ``dt`` in s.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike

from core.errors import EstimationError, IdentificationError
from core.estimation._checks import FloatArray

__all__ = [
    "Oscillator",
    "QuasiPeriodicFilter",
    "QuasiPeriodicLoad",
    "RateTracker",
    "choose_harmonic_count",
    "distinct_harmonics",
    "estimate_period",
    "fit_harmonics",
    "harmonic_design",
    "tune_filter_noise",
]


@dataclass(frozen=True)
class Oscillator:
    """One quasi-periodic component: its harmonics, nominal rate and noise.

    Attributes
    ----------
    n_harmonics : int
        Harmonics ``H`` (the fundamental included), each two states.
    rate_hz : float
        Nominal fundamental frequency, Hz (the transition's rate unless told another).
    min_rate_hz, max_rate_hz : float
        The range the tracked rate is clipped to, Hz.
    noise : (H,) float64
        Process-noise variance per step of each harmonic's two states (load unit^2).
    """

    n_harmonics: int
    rate_hz: float
    min_rate_hz: float
    max_rate_hz: float
    noise: FloatArray = field(default_factory=lambda: np.zeros(1))

    def __post_init__(self) -> None:
        if self.n_harmonics < 1:
            raise EstimationError(f"n_harmonics must be >= 1, got {self.n_harmonics}")
        if not 0 < self.min_rate_hz <= self.rate_hz <= self.max_rate_hz:
            raise EstimationError(
                f"rates must satisfy 0 < min_rate_hz <= rate_hz <= max_rate_hz, got "
                f"{self.min_rate_hz}, {self.rate_hz}, {self.max_rate_hz}")
        q = np.broadcast_to(np.asarray(self.noise, np.float64), (self.n_harmonics,)).copy()
        if np.any(q < 0) or not np.all(np.isfinite(q)):
            raise EstimationError("the oscillator noise must be finite and >= 0")
        object.__setattr__(self, "noise", q)

    @property
    def n_states(self) -> int:
        return 2 * self.n_harmonics

    def transition(self, rate_hz: float, dt_s: float) -> FloatArray:
        """(2H, 2H): the rotations ``R(h 2 pi f dt)``, block diagonal."""
        a = 2.0 * np.pi * float(rate_hz) * dt_s * np.arange(1, self.n_harmonics + 1)
        c, s = np.cos(a), np.sin(a)
        out = np.zeros((self.n_states, self.n_states))
        i = np.arange(0, self.n_states, 2)
        out[i, i] = c
        out[i + 1, i + 1] = c
        out[i, i + 1] = -s
        out[i + 1, i] = s
        return out


@dataclass(frozen=True)
class QuasiPeriodicLoad:
    """The load's state-space model (see the module docstring).

    Attributes
    ----------
    dt_s : float
        Step (frame period), s.
    cardiac : Oscillator
        The heartbeat.
    respiration : Oscillator or None
        The slower respiration component, where identification found it.
    mean_kpa : float
        The load's constant level, kPa.
    respiration_in_load : bool
        Whether respiration also adds to the load read-out (by default it does not: it
        moves the patch, see :func:`core.tracking.latent.augment_system`).
    """

    dt_s: float
    cardiac: Oscillator
    respiration: Oscillator | None = None
    mean_kpa: float = 0.0
    respiration_in_load: bool = False

    def __post_init__(self) -> None:
        if not self.dt_s > 0:
            raise EstimationError(f"dt_s must be > 0, got {self.dt_s}")

    @property
    def components(self) -> tuple[Oscillator, ...]:
        return (self.cardiac,) if self.respiration is None else (self.cardiac,
                                                                 self.respiration)

    @property
    def n_states(self) -> int:
        return sum(c.n_states for c in self.components)

    @property
    def nominal_rates_hz(self) -> FloatArray:
        return np.array([c.rate_hz for c in self.components])

    def component_slice(self, index: int) -> slice:
        """The states of component ``index`` (0 heartbeat, 1 respiration)."""
        start = sum(c.n_states for c in self.components[:index])
        return slice(start, start + self.components[index].n_states)

    def transition(self, rates_hz: ArrayLike | None = None) -> FloatArray:
        """(n, n) transition at the given rates (Hz, one per component; default nominal)."""
        rates = self.nominal_rates_hz if rates_hz is None else np.asarray(rates_hz, float)
        out = np.zeros((self.n_states, self.n_states))
        for i, (comp, f) in enumerate(zip(self.components, rates, strict=True)):
            sl = self.component_slice(i)
            out[sl, sl] = comp.transition(float(f), self.dt_s)
        return out

    def component_readout(self, index: int) -> FloatArray:
        """(n,) the read-out of one component's value (its ``sum_h x_h``)."""
        sl = self.component_slice(index)
        out = np.zeros(self.n_states)
        out[sl] = np.tile([1.0, 0.0], self.components[index].n_harmonics)
        return out

    def readout(self) -> FloatArray:
        """(n,) ``c``: ``load = mean_kpa + c^T s``."""
        c = self.component_readout(0)
        if self.respiration is not None and self.respiration_in_load:
            c = c + self.component_readout(1)
        return c

    def noise_cov(self) -> FloatArray:
        """(n, n) diagonal process-noise covariance of the states per step."""
        return np.diag(np.concatenate([np.repeat(c.noise, 2) for c in self.components]))

    def with_noise(self, cardiac: ArrayLike, respiration: ArrayLike | None = None
                   ) -> QuasiPeriodicLoad:
        """The same model with other noise variances (per harmonic or one for all)."""
        card = replace(self.cardiac, noise=np.asarray(cardiac, np.float64))
        resp = self.respiration
        if resp is not None and respiration is not None:
            resp = replace(resp, noise=np.asarray(respiration, np.float64))
        return replace(self, cardiac=card, respiration=resp)

    def states_from_coefficients(self, coefficients: list[FloatArray],
                                 phases_rad: ArrayLike) -> FloatArray:
        """(n,) states of components with harmonic coefficients at given phases.

        Parameters
        ----------
        coefficients : list of (H, 2) float64
            Per component ``[a_h, b_h]``: value ``sum_h a_h cos(h phi) + b_h sin(h phi)``.
        phases_rad : (C,) float64
            Each component's phase ``phi``, rad.
        """
        s = np.zeros(self.n_states)
        for i, (ab, phi) in enumerate(zip(coefficients, np.atleast_1d(phases_rad),
                                          strict=True)):
            ab = np.asarray(ab, np.float64).reshape(-1, 2)
            h = np.arange(1, ab.shape[0] + 1)
            z = (ab[:, 0] - 1j * ab[:, 1]) * np.exp(1j * h * float(phi))
            sl = self.component_slice(i)
            block = np.zeros(self.components[i].n_states)
            block[0:2 * ab.shape[0]:2], block[1:2 * ab.shape[0]:2] = z.real, z.imag
            s[sl] = block
        return s

    def phasors(self, states: ArrayLike, index: int = 0) -> np.ndarray:
        """(H,) complex: the harmonics' phasors ``z_h`` of one component."""
        s = np.asarray(states, np.float64)[self.component_slice(index)]
        return s[0::2] + 1j * s[1::2]

    def forecast(self, states: ArrayLike, k: int, rates_hz: ArrayLike | None = None
                 ) -> FloatArray:
        """(k,) kPa: the load 1..k steps ahead of ``states`` at the given rates."""
        if k < 1:
            raise EstimationError(f"k must be >= 1, got {k}")
        A = self.transition(rates_hz)
        c = self.readout()
        s = np.asarray(states, np.float64)
        out = np.empty(k)
        for i in range(k):
            s = A @ s
            out[i] = self.mean_kpa + c @ s
        return out


class RateTracker:
    """The rates of a :class:`QuasiPeriodicLoad`'s components, tracked from phase corrections.

    Parameters
    ----------
    load : QuasiPeriodicLoad
        The model (its components' nominal rates start the tracker, their ranges bound it).
    gain : float
        Integral gain per step (0..1): the rate follows a change with a time constant of
        ``1 / gain`` steps. The respiration component uses ``gain`` scaled by its rate's
        ratio to the heartbeat's (the same time constant in cycles).
    min_relative_amplitude : float
        A frame whose fundamental amplitude is below this fraction of its running mean does
        not update the rate (the phase of a vanishing phasor is noise).

    Attributes
    ----------
    rates_hz : (C,) float64
        The current rates, Hz.
    """

    def __init__(self, load: QuasiPeriodicLoad, *, gain: float = 0.04,
                 min_relative_amplitude: float = 0.2) -> None:
        if not 0 <= gain <= 1:
            raise EstimationError(f"gain must lie in [0, 1], got {gain}")
        self.load = load
        self.gain = float(gain)
        self.min_relative_amplitude = float(min_relative_amplitude)
        self.rates_hz = load.nominal_rates_hz.copy()
        self._amplitude = np.full(len(load.components), np.nan)
        self._locked = np.zeros(len(load.components), bool)

    def lock(self, index: int, rate_hz: float) -> None:
        """Set a component's rate from outside (an ECG) and stop tracking it."""
        comp = self.load.components[index]
        self.rates_hz[index] = float(np.clip(rate_hz, comp.min_rate_hz, comp.max_rate_hz))
        self._locked[index] = True

    def unlock(self, index: int) -> None:
        self._locked[index] = False

    def phase_error(self, prior: ArrayLike, posterior: ArrayLike, index: int = 0
                    ) -> tuple[float, float]:
        """The fundamental's phase correction (rad) a measurement update made, and |z_1|."""
        zp = self.load.phasors(prior, index)
        zq = self.load.phasors(posterior, index)
        h = np.arange(1, zp.size + 1)
        e = np.angle(zq * np.conj(zp)) / h
        w = (h * np.abs(zp)) ** 2
        if not w.sum() > 0:
            return 0.0, 0.0
        return float(np.sum(w * e) / w.sum()), float(np.abs(zp[0]))

    #: the largest phase correction (rad per step) one frame may feed into the rate: a
    #: larger one is a jump of the beat (or the filter re-converging), not its rate
    MAX_PHASE_STEP_RAD = 0.3

    def update(self, prior: ArrayLike, posterior: ArrayLike) -> FloatArray:
        """Update the rates from one frame's prior and posterior load states; returns them."""
        f0 = self.load.cardiac.rate_hz
        for i, comp in enumerate(self.load.components):
            if self._locked[i]:
                continue
            e, amp = self.phase_error(prior, posterior, i)
            a = self._amplitude[i]
            self._amplitude[i] = amp if not np.isfinite(a) else 0.98 * a + 0.02 * amp
            if amp < self.min_relative_amplitude * self._amplitude[i]:
                continue
            g = self.gain * (comp.rate_hz / f0 if i else 1.0)
            e = float(np.clip(e, -self.MAX_PHASE_STEP_RAD, self.MAX_PHASE_STEP_RAD))
            f = self.rates_hz[i] + g * e / (2.0 * np.pi * self.load.dt_s)
            self.rates_hz[i] = float(np.clip(f, comp.min_rate_hz, comp.max_rate_hz))
        return self.rates_hz.copy()


class QuasiPeriodicFilter:
    """A Kalman filter of the load model alone, on a measured signal, with the rate tracked.

    The measurement is ``y_k = offset + C s_k + v_k`` (m channels, ``C`` (m, n); by default
    the load's read-out, one channel, offset ``mean_kpa``). It tracks a motion signal in
    identification and serves as the stand-alone predictor of a quasi-periodic signal.

    Parameters
    ----------
    load : QuasiPeriodicLoad
    measurement_var : float
        Variance of ``v`` per channel (signal unit^2).
    states : (n,) float64, optional
        Initial state (default zeros); ``cov`` its covariance (default
        ``measurement_var * I``).
    readout : (m, n) float64, optional
    offset : (m,) float64, optional
    gain : float
        The rate tracker's gain (0 = the nominal rate, fixed).
    """

    def __init__(self, load: QuasiPeriodicLoad, measurement_var: float, *,
                 states: ArrayLike | None = None, cov: ArrayLike | None = None,
                 readout: ArrayLike | None = None, offset: ArrayLike | None = None,
                 gain: float = 0.04) -> None:
        if not measurement_var > 0:
            raise EstimationError(f"measurement_var must be > 0, got {measurement_var}")
        self.load = load
        n = load.n_states
        self.C = (load.readout()[None] if readout is None
                  else np.atleast_2d(np.asarray(readout, np.float64)))
        if self.C.shape[1] != n:
            raise EstimationError(f"readout must have {n} columns, got {self.C.shape}")
        m = self.C.shape[0]
        self.offset = (np.full(m, load.mean_kpa) if offset is None
                       else np.broadcast_to(np.asarray(offset, np.float64), (m,)).copy())
        self.R = np.eye(m) * float(measurement_var)
        self.x = np.zeros(n) if states is None else np.asarray(states, np.float64).copy()
        self.P = (np.eye(n) * float(measurement_var) if cov is None
                  else np.asarray(cov, np.float64).copy())
        self.Q = load.noise_cov()
        self.rates = RateTracker(load, gain=gain)
        self._A = load.transition(self.rates.rates_hz)
        self._A_rates = self.rates.rates_hz.copy()

    def predict(self) -> FloatArray:
        """Time update; returns the predicted measurement (m,)."""
        # x⁻ = A(f) x ; P⁻ = A P Aᵀ + Q
        if not np.array_equal(self.rates.rates_hz, self._A_rates):
            self._A = self.load.transition(self.rates.rates_hz)
            self._A_rates = self.rates.rates_hz.copy()
        self.x = self._A @ self.x
        self.P = self._A @ self.P @ self._A.T + self.Q
        return self.offset + self.C @ self.x

    def update(self, y: ArrayLike | None) -> None:
        """Measurement update with ``y`` (m,), NaN or None = not measured; then the rates."""
        if y is None:
            return
        yv = np.atleast_1d(np.asarray(y, np.float64))
        ok = np.isfinite(yv)
        if not ok.any():
            return
        prior = self.x
        if ok.all() and yv.size == 1:  # one channel: scalar innovation, no solve
            c = self.C[0]
            Pc = self.P @ c
            S = float(c @ Pc) + self.R[0, 0]
            K = Pc / S
            self.x = prior + K * (yv[0] - self.offset[0] - c @ prior)
            # Joseph form, expanded: P - K Pcᵀ - Pc Kᵀ + S K Kᵀ
            self.P = self.P - np.outer(K, Pc) - np.outer(Pc, K) + S * np.outer(K, K)
        else:
            C = self.C[ok]
            Rm = self.R[np.ix_(ok, ok)]
            S = C @ self.P @ C.T + Rm
            K = np.linalg.solve(S, C @ self.P).T
            self.x = prior + K @ (yv[ok] - self.offset[ok] - C @ prior)
            IKC = np.eye(self.x.size) - K @ C
            self.P = IKC @ self.P @ IKC.T + K @ Rm @ K.T
        self.rates.update(prior, self.x)

    def forecast(self, k: int) -> FloatArray:
        """(k, m): the measurement 1..k steps ahead of the current estimate."""
        A = self.load.transition(self.rates.rates_hz)
        s = self.x
        out = np.empty((k, self.C.shape[0]))
        for i in range(k):
            s = A @ s
            out[i] = self.offset + self.C @ s
        return out

    def run(self, signal: ArrayLike, *, horizon: int = 1
            ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Filter a whole signal.

        Parameters
        ----------
        signal : (T,) or (T, m) float64, NaN = not measured
        horizon : int
            Also return the forecast ``horizon`` steps ahead made at every frame.

        Returns
        -------
        onestep : (T, m): the prediction of frame k made at k-1
        ahead : (T, m): the prediction of frame k made at ``k - horizon`` (NaN before)
        rates : (T, C): the rates after each frame, Hz
        """
        y = np.asarray(signal, np.float64)
        y = y[:, None] if y.ndim == 1 else y
        T, m = y.shape
        one = np.empty((T, m))
        ahead = np.full((T, m), np.nan)
        rates = np.empty((T, len(self.load.components)))
        for k in range(T):
            one[k] = self.predict()
            self.update(y[k])
            rates[k] = self.rates.rates_hz
            if k + horizon < T:
                ahead[k + horizon] = self.forecast(horizon)[-1]
        return one, ahead, rates


def harmonic_design(n_frames: int, period_frames: float, n_harmonics: int
                    ) -> FloatArray:
    """(T, 2H): ``[cos(h phi), sin(h phi)]`` columns with ``phi = 2 pi k / period``."""
    phi = 2.0 * np.pi * np.arange(n_frames) / float(period_frames)
    cols = []
    for h in range(1, n_harmonics + 1):
        cols += [np.cos(h * phi), np.sin(h * phi)]
    return np.stack(cols, axis=1)


def distinct_harmonics(period_frames: float, window_frames: int, *, cap: int,
                       cycles: float = 2.0) -> int:
    """The most harmonics ``1..H`` of a period that a window of frames tells apart.

    Sampled once a frame, harmonic ``h`` oscillates at ``h / period`` cycles per frame
    folded into ``[0, 1/2]``: above the frame-rate limit (``h > period / 2``) it is aliased
    but stays a distinct, periodic component of the sampled motion. A sharp beat has such
    harmonics (the phantom's motion: 16 harmonics at 16.8 frames a beat explain what 7
    leave, and its lag-1 anti-correlation). ``H`` is the largest count whose frequencies
    ``+-h / period`` (mod 1) lie pairwise at least ``cycles / window_frames`` apart on the
    frequency circle (so no two harmonics, none with its own mirror image at 0 or 1/2,
    merge over the window), and at most ``cap``.
    """
    P = float(period_frames)
    sep = float(cycles) / max(int(window_frames), 1)
    freqs: list[float] = []
    count = 0
    for h in range(1, int(cap) + 1):
        f = (h / P) % 1.0
        new = [f, (-f) % 1.0]
        pts = freqs + new
        ok = True
        for i, a in enumerate(pts):
            for b in pts[i + 1:]:
                d = abs(a - b)
                if min(d, 1.0 - d) < sep:
                    ok = False
                    break
            if not ok:
                break
        if not ok:
            break
        freqs += new
        count = h
    return max(count, 1)


def choose_harmonic_count(signal: ArrayLike, period_frames: float, max_harmonics: int
                          ) -> int:
    """The harmonic count ``1..max_harmonics`` of a fit at a fixed period by BIC, summed over
    the channels (``n log(RSS / n) + (1 + 2H) log n`` per channel of ``n`` samples).

    Parameters
    ----------
    signal : (T,) or (T, m) float64; channels with a NaN are left out
    """
    y = np.asarray(signal, np.float64)
    y = y[:, None] if y.ndim == 1 else y
    y = y[:, np.isfinite(y).all(axis=0)]
    T, m = y.shape
    if m == 0:
        return 1
    best, best_bic = 1, np.inf
    for h in range(1, int(max_harmonics) + 1):
        if T <= 2 * h + 2:
            break
        D = np.hstack([np.ones((T, 1)), harmonic_design(T, period_frames, h)])
        c, *_ = np.linalg.lstsq(D, y, rcond=None)
        rss = np.maximum(np.sum((y - D @ c) ** 2, axis=0), 1e-300)
        bic = float(np.sum(T * np.log(rss / T)) + m * (1 + 2 * h) * np.log(T))
        if bic < best_bic:
            best, best_bic = h, bic
    return best


def fit_harmonics(signal: ArrayLike, period_frames: float, n_harmonics: int
                  ) -> tuple[FloatArray, FloatArray, float]:
    """Least-squares harmonic fit of a signal at a fixed period.

    Parameters
    ----------
    signal : (T,) or (T, m) float64, NaN = missing (left out of the fit)
    period_frames : float
    n_harmonics : int

    Returns
    -------
    coefficients : (m, H, 2): ``[a_h, b_h]`` per channel (phase 0 at frame 0)
    mean : (m,): the constant
    explained : float: the fraction of the (centred) variance the harmonics explain
    """
    y = np.asarray(signal, np.float64)
    y = y[:, None] if y.ndim == 1 else y
    T, m = y.shape
    D = np.hstack([np.ones((T, 1)), harmonic_design(T, period_frames, n_harmonics)])
    coef = np.zeros((m, 2 * n_harmonics + 1))
    ss_res = ss_tot = 0.0
    full = np.isfinite(y).all(axis=0)
    if full.any() and T > D.shape[1]:  # the complete channels in one solve
        Q, Rr = np.linalg.qr(D)
        c = np.linalg.solve(Rr, Q.T @ y[:, full])
        coef[full] = c.T
        r = y[:, full] - D @ c
        ss_res += float(np.sum(r * r))
        ss_tot += float(np.sum((y[:, full] - y[:, full].mean(axis=0)) ** 2))
    for j in np.flatnonzero(~full):
        ok = np.isfinite(y[:, j])
        if ok.sum() <= D.shape[1]:
            continue
        c, *_ = np.linalg.lstsq(D[ok], y[ok, j], rcond=None)
        coef[j] = c
        r = y[ok, j] - D[ok] @ c
        ss_res += float(r @ r)
        ss_tot += float(np.sum((y[ok, j] - y[ok, j].mean()) ** 2))
    explained = 1.0 - ss_res / ss_tot if ss_tot > 0 else 0.0
    return coef[:, 1:].reshape(m, n_harmonics, 2), coef[:, 0], explained


def _score(y: FloatArray, period: float, n_harmonics: int) -> float:
    return fit_harmonics(y, period, n_harmonics)[2]


def estimate_period(signal: ArrayLike, min_period_frames: float, max_period_frames: float,
                    *, n_harmonics: int = 3) -> tuple[float, float]:
    """The period of a quasi-periodic signal, in frames, and how much of it is periodic.

    The score of a trial period is the fraction of the signal's variance (all channels
    together) that an ``n_harmonics``-harmonic least-squares fit at that period explains: a
    spectral peak that sums the harmonics, robust to a beat shape far from a sine, and, on a
    window of many beats, to beat-to-beat variation of the period (the fit finds the mean
    period). A grid (steps of a quarter cycle of the highest harmonic over the window, at
    most 1 % of the period) is refined by a bounded search. A
    multiple of the period explains at least as much (its harmonics include the true
    ones), so the shortest period within 5 % of the best score is taken.

    Parameters
    ----------
    signal : (T,) or (T, m) float64, NaN = missing
    min_period_frames, max_period_frames : float
        The search range; the window must hold at least two of the longest periods.
    n_harmonics : int

    Returns
    -------
    period_frames : float
    explained : float
        The fraction of the variance the fit at that period explains (0..1).

    Raises
    ------
    IdentificationError
        When the window is shorter than two of the longest periods searched.
    """
    y = np.asarray(signal, np.float64)
    y = y[:, None] if y.ndim == 1 else y
    T = y.shape[0]
    if not 2 <= min_period_frames < max_period_frames:
        raise EstimationError("need 2 <= min_period_frames < max_period_frames")
    if T < 2 * max_period_frames:
        raise IdentificationError(
            f"the window has {T} frames, fewer than two periods of {max_period_frames:.1f} "
            "frames: initialize over a longer window")
    # steps of a quarter cycle of the highest harmonic over the window (at most 1 %): the
    # score's peak narrows with the number of cycles the window holds
    steps = [float(min_period_frames)]
    while steps[-1] < max_period_frames:
        steps.append(steps[-1] * (1 + min(0.01, 0.25 * steps[-1] / (T * n_harmonics))))
    grid = np.array(steps)
    scores = np.array([_score(y, p, n_harmonics) for p in grid])
    best = float(scores.max())
    # local maxima within 5 % of the best; the shortest one
    cand = [i for i in range(grid.size)
            if scores[i] >= 0.95 * best
            and scores[i] >= scores[max(i - 1, 0)] and scores[i] >= scores[min(i + 1,
                                                                              grid.size - 1)]]
    i = cand[0] if cand else int(np.argmax(scores))
    from scipy.optimize import minimize_scalar

    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    res = minimize_scalar(lambda p: -_score(y, p, n_harmonics), bounds=(lo, hi),
                          method="bounded", options={"xatol": 1e-4 * grid[i]})
    p = float(res.x) if -res.fun >= scores[i] else float(grid[i])
    return p, float(max(-res.fun, scores[i]))


def _noise_shape(load: QuasiPeriodicLoad, states: ArrayLike | None, index: int
                 ) -> FloatArray:
    comp = load.components[index]
    if states is None:
        return np.full(comp.n_harmonics, 1.0 / comp.n_harmonics)
    z = load.phasors(states, index)
    w = (np.arange(1, z.size + 1) * np.abs(z)) ** 2
    if not w.max() > 0:
        return np.full(comp.n_harmonics, 1.0 / comp.n_harmonics)
    w = np.maximum(w, 0.01 * w.max())
    return w / w.sum()


def tune_filter_noise(load: QuasiPeriodicLoad, signal: ArrayLike, *,
                      states: ArrayLike | None = None, gain: float = 0.04,
                      relative_q: ArrayLike = (1e-4, 1e-3, 1e-2, 3e-2),
                      relative_r: ArrayLike = (1e-3, 1e-2, 1e-1),
                      burn_in: int = 30) -> tuple[QuasiPeriodicLoad, float, float]:
    """Process and measurement noise of the load by the innovation likelihood on a window.

    A grid over ``q = rq * var * w_h`` and ``r = rr * var`` (``var``: the signal's variance);
    the pair with the largest log-likelihood of the one-step innovations after ``burn_in``
    frames wins. The shape ``w_h`` over the harmonics is that of a phase jitter: a phase
    error ``d`` moves harmonic ``h`` by ``h d |z_h|``, so ``w_h ~ h^2 |z_h|^2`` (from
    ``states``, normalized to sum 1, with a floor of 1 % of the largest; equal without
    states). A harmonic the signal hardly has then gets little noise, and its phase, noise,
    does not steer the rate.

    Returns
    -------
    load : the model with the chosen noise
    measurement_var : float
    log_likelihood : float
    """
    y = np.asarray(signal, np.float64).reshape(-1)
    var = float(np.nanvar(y))
    if not var > 0:
        raise IdentificationError("the signal does not vary: no load can be identified")
    shapes = [_noise_shape(load, states, i) for i in range(len(load.components))]
    best: tuple[float, QuasiPeriodicLoad, float] | None = None
    for rq in np.atleast_1d(relative_q):
        cand = load.with_noise(rq * var * shapes[0],
                               None if load.respiration is None else rq * var * shapes[1])
        for rr in np.atleast_1d(relative_r):
            r = float(rr * var)
            f = QuasiPeriodicFilter(cand, r, states=states, gain=gain,
                                    cov=np.eye(load.n_states) * var)
            ll = 0.0
            for k in range(y.size):
                pred = f.predict()[0]
                if np.isfinite(y[k]):
                    c = f.C[0]
                    s = float(c @ f.P @ c) + r
                    if k >= burn_in:
                        ll += -0.5 * (np.log(2 * np.pi * s) + (y[k] - pred) ** 2 / s)
                f.update(y[k])
            if best is None or ll > best[0]:
                best = (ll, cand, r)
    assert best is not None
    return best[1], best[2], best[0]
