"""The tracking session without a measured pressure: the latent load in the loop.

Where a recording has no pressure (or ``TrackingConfig.load == "latent"``), the
initialization finds the load in the motion and the filter estimates it with the state
(:mod:`core.tracking.latent`):

1. **The window.** Without a pressure to count beats in, the measurement-based tracks of a
   probe (that many beats at the slowest rate searched, 40 bpm) give the beat period
   (:func:`~core.tracking.latent_identify.identify_latent_load`); the window is the first
   ``max(init_beats, 3)`` beats of it (:func:`latent_window`): from the motion alone, two
   beats are too few (on the synthetic standard scenario, 26 frames a beat, two beats gave a
   period of 21 frames, three 25.8). An explicit ``init_frames`` is taken as it is.
2. **The load.** :func:`~core.tracking.latent_identify.identify_latent_load` on the window's
   landmark tracks: the heartbeat (and respiration where the window holds it), and a
   pseudo-load at a nominal 10 kPa pulse that stands in for the pressure in the parameter
   identification (:func:`core.tracking.identify.identify_all`, unchanged). The load's scale
   cannot be told from the stiffness's (only ``E / p`` is identifiable): E absorbs it, only
   the motion has to be right.
3. **Respiration** moves the whole patch: its oscillators enter the carrier's affine modes
   with gains fitted on the window's residual motion
   (:func:`~core.tracking.latent_fit.fit_mode_gains`).
4. **The filter** runs on the augmented system
   (:func:`~core.tracking.latent.augment_system`): constant inputs, constant known offsets;
   after each measurement update the oscillators' rates are tracked
   (:class:`~core.tracking.latent.LatentLoadTracker`, part of the loop's state so that going
   back restores them).
5. **An ECG** (an ``ecg_mv`` column) gives the beat phase from its R-peaks
   (:mod:`core.tracking.ecg`), causally: a frame uses only R-peaks at least
   :data:`ECG_DELAY_S` older (the detector looks ahead). Each frame the heart rate is locked
   to the last RR interval and the heartbeat's phase is turned a share :data:`ECG_WEIGHT` of
   the way to the ECG's phase plus the offset found on the window
   (:func:`~core.tracking.latent_fit.ecg_phase_offset`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from core.data.signals import Signals
from core.errors import IdentificationError, TrackingError
from core.model.carrier import affine_basis
from core.model.state_space import HeartModel
from core.tracking.ecg import ecg_phase, r_peaks
from core.tracking.identify import IdentifiedSystem, positions_over_window
from core.tracking.latent import LatentLoadTracker, LatentSystem, augment_system
from core.tracking.latent_fit import ecg_phase_offset, fit_mode_gains, fit_state_readout
from core.tracking.latent_identify import (
    LatentLoadConfig,
    LatentLoadIdentification,
    identify_latent_load,
)
from core.tracking.spatial import SpatialResidual
from core.tracking.system import step_inputs

__all__ = ["ECG_DELAY_S", "ECG_WEIGHT", "MIN_BEATS", "LatentRun", "build_latent_run",
           "causal_ecg_phase", "ecg_peak_times", "latent_window", "probe_frames",
           "window_beats", "window_ecg_phase"]

SLOWEST_BEAT_S = 1.5
"""The longest beat period searched (40 bpm), s: the probe holds the window's beats of it."""
MIN_BEATS = 3
"""The fewest beats a window without pressure holds."""
ECG_DELAY_S = 0.1
"""A frame uses only R-peaks at least this much older, s (the detector looks ahead)."""
ECG_WEIGHT = 0.01
"""Share of the way the heartbeat's phase turns towards the ECG's on each frame (a time
constant of 100 frames: the R-peaks lie on the signal's samples, each phase is a little
off). On 8 s of the synthetic standard scenario (seed 3, frames 100-179 withheld), weights
0.1 / 0.03 / 0.01 bridged with 0.297 / 0.278 / 0.264 mm and predicted one step with
0.217 / 0.184 / 0.170 mm; without the ECG 0.381 and 0.161 mm."""


@dataclass(frozen=True, eq=False)
class LatentRun:
    """What the loop reads to run on the latent load (never changes once made).

    Attributes
    ----------
    system : LatentSystem: the augmented system the filter runs on
    identification : LatentLoadIdentification: the load found in the window's motion
    inputs : (p,) float64: the constant input vector
    known_lags : (K,) float64, kPa: the constant part of the carrier's lag responses
    ecg_phase_rad : (T,) float64 or None: each frame's causal ECG beat phase (NaN: none)
    ecg_rate_hz : (T,) float64 or None: each frame's causal heart rate from the ECG
    ecg_offset_rad : float: the heartbeat's phase minus the ECG's, over the window
    readout_mm : (L, 3, n_load) float64 or None: each initial landmark's motion that the
        model leaves unexplained, read off the load's oscillators (mm per state unit)
    spatial : SpatialResidual or None: the landmarks' joint innovations over the replayed
        window (:mod:`core.tracking.spatial`): an unseen landmark's share of its measured
        neighbours' innovations (point tracks, :mod:`core.tracking.tracks_session`)
    """

    system: LatentSystem
    identification: LatentLoadIdentification
    inputs: np.ndarray
    known_lags: np.ndarray
    ecg_phase_rad: np.ndarray | None
    ecg_rate_hz: np.ndarray | None
    ecg_offset_rad: float
    readout_mm: np.ndarray | None = None
    spatial: SpatialResidual | None = None

    def landmark_rows(self, j: int, reference_mm: np.ndarray) -> np.ndarray:
        """(3, n) rows of H of initial landmark ``j``: the system's, plus its read-out."""
        rows = self.system.rows(reference_mm[None])
        if self.readout_mm is not None:
            rows = rows.copy()
            rows[:, self.system.load_slice] += self.readout_mm[j]
        return rows

    @property
    def has_ecg(self) -> bool:
        return self.ecg_phase_rad is not None

    def initial_state(self) -> np.ndarray:
        """(n,) the state at the window's first frame (static under the load there)."""
        return self.system.initial_state(self.identification.states[0])

    def initial_cov(self, cov_mm2: float) -> np.ndarray:
        """(n, n) diagonal prior: ``cov_mm2`` on the model's states, the pseudo-load's
        variance on the oscillators."""
        d = np.full(self.system.n_states, float(cov_mm2))
        var = float(np.var(self.identification.pseudo_load_kpa))
        d[self.system.load_slice] = max(var, 1e-6)
        return np.diag(d)

    def tracker(self) -> LatentLoadTracker:
        """The rates' tracker at the window's start (the load's mean rates)."""
        load = self.system.load
        return LatentLoadTracker(self.system, load.nominal_rates_hz,
                                 gain=LatentLoadConfig().rate_gain)

    def summary(self) -> dict[str, Any]:
        """JSON-ready: what the load identification found."""
        ident = self.identification
        return {"beat_period_frames": float(ident.period_frames),
                "respiration_period_frames": (None if ident.respiration_period_frames is None
                                              else float(ident.respiration_period_frames)),
                "respiration_on_carrier": self.system.respiration_gains is not None,
                "ecg": self.has_ecg,
                "ecg_phase_offset_rad": self.ecg_offset_rad if self.has_ecg else None,
                **{k: v for k, v in ident.report.items()
                   if isinstance(v, (int, float, str, bool))}}


def window_beats(init_beats: int) -> int:
    """Beats of the initialization window without pressure."""
    return max(int(init_beats), MIN_BEATS)


def probe_frames(init_beats: int, dt_s: float, frame_count: int) -> int:
    """Frames tracked to find the beat period: the window's beats at 40 bpm."""
    return int(min(frame_count, np.ceil(window_beats(init_beats) * SLOWEST_BEAT_S / dt_s)))


def latent_window(probe_mm: np.ndarray, dt_s: float, init_beats: int, path: object
                  ) -> tuple[tuple[int, int], LatentLoadIdentification]:
    """The initialization window ``[0, b)``: the probe's first :func:`window_beats` beats.

    Parameters
    ----------
    probe_mm : (P, L, 3) float64, mm: the probe's landmark tracks (NaN where missed)
    path : the recording's path (for the message)

    Returns
    -------
    (0, b), and the identification on the probe (the period it found).
    """
    ident = identify_in(probe_mm, dt_s, path)
    b = int(round(window_beats(init_beats) * ident.period_frames))
    return (0, int(min(max(b, 8), probe_mm.shape[0]))), ident


def identify_in(Y: np.ndarray, dt_s: float, path: object) -> LatentLoadIdentification:
    """:func:`identify_latent_load`, its failure as one line naming the recording."""
    try:
        return identify_latent_load(Y, dt_s)
    except IdentificationError as e:
        raise TrackingError(f"{path}: the heartbeat could not be found in the motion of the "
                            f"initialization window ({e}); give a longer window "
                            "(--init-beats or --init-frames)") from None


def ecg_peak_times(signals: Signals) -> np.ndarray | None:
    """(B,) s: the ECG's R-peak times; None without an ECG (or with fewer than two)."""
    if not signals.has_ecg or signals.ecg_mv is None:
        return None
    t = np.asarray(signals.time_s, np.float64)
    try:
        peaks = r_peaks(t, signals.ecg_mv)
    except TrackingError:
        return None
    return t[peaks] if peaks.size >= 2 else None


def causal_ecg_phase(time_s: np.ndarray, peak_times_s: np.ndarray,
                     delay_s: float = ECG_DELAY_S) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's ECG beat phase (rad) and heart rate (Hz) from R-peaks at least
    ``delay_s`` older: the phase at ``t - delay`` advanced by ``delay`` at that rate
    (NaN before two such R-peaks)."""
    t = np.asarray(time_s, np.float64)
    phase, rate = ecg_phase(t - delay_s, peak_times_s)
    return phase + 2.0 * np.pi * delay_s * rate, rate


def window_ecg_phase(time_s: np.ndarray, peak_times_s: np.ndarray) -> np.ndarray:
    """The beat phase over the initialization window, from the R-peaks on either side (the
    window is seen whole): ``2 pi`` per RR interval, NaN outside the R-peaks."""
    tp = np.asarray(peak_times_s, np.float64)
    return np.interp(time_s, tp, 2.0 * np.pi * np.arange(tp.size), left=np.nan,
                     right=np.nan)


def build_latent_run(ident_load: LatentLoadIdentification, ident: IdentifiedSystem,
                     model: HeartModel, Y: np.ndarray, window: tuple[int, int],
                     signals: Signals | None, hold: str, *, readout: bool = False
                     ) -> LatentRun:
    """The augmented system and what the loop needs of it (steps 3.-5. of the module).

    Parameters
    ----------
    ident_load : the load found on the window
    ident : the model identified with the pseudo-load as its pressure
    model : the identified model
    Y : (W, L, 3) float64, mm: the window's landmark tracks
    window : (a, b) frames
    signals : the recording's (for an ECG); None: no signals (point tracks)
    hold : the session's ``pressure_hold``
    readout : bool
        Read each landmark's motion that the model leaves unexplained off the load's
        oscillators (:func:`~core.tracking.latent_fit.fit_state_readout` on the window's
        residual): the periodic part of the model error, with the load's phase and rate.
    """
    load = ident_load.load
    system = ident.system
    carrier = system.carrier
    gains = None
    if carrier is not None and load.respiration is not None:
        u = step_inputs(ident_load.pseudo_load_kpa, hold)
        refs = np.nanmean(Y, axis=0)
        resid = Y - positions_over_window(model, carrier, u, refs) - ident.rest_mm[None]
        sl = load.component_slice(1)
        Z = ident_load.states[:, sl]
        basis = affine_basis(refs, carrier.centre_mm, carrier.scale_mm)
        gains = fit_mode_gains(resid, Z, basis)
    latent = augment_system(system, load, hold=hold, respiration_gains=gains)
    readout_mm = None
    if readout:
        u = step_inputs(ident_load.pseudo_load_kpa, hold)
        refs = np.nanmean(Y, axis=0)
        resid = Y - positions_over_window(model, carrier, u, refs) - ident.rest_mm[None]
        W, L, _ = resid.shape
        G, _, _ = fit_state_readout(resid.reshape(W, 3 * L), ident_load.states)
        readout_mm = G.reshape(L, 3, -1)
    peaks = None if signals is None else ecg_peak_times(signals)
    ecg = None
    offset = 0.0
    if peaks is not None and signals is not None:
        a, b = window
        t = np.asarray(signals.time_s, np.float64)
        ph = window_ecg_phase(t[a:b], peaks)
        if np.isfinite(ph).sum() >= 3:  # else too few R-peaks to place them in the cycle
            offset = ecg_phase_offset(ident_load.states, load, ph)
            ecg = causal_ecg_phase(t, peaks)
    return LatentRun(latent, ident_load, latent.inputs(), latent.known_lag_outputs(),
                     None if ecg is None else ecg[0], None if ecg is None else ecg[1],
                     float(offset), readout_mm)
