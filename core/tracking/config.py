"""Configuration of a tracking session: every tunable, with its unit and range, in one place.

The command line (``heart-tracker track``, one option per field, generated from the fields and
their docstrings) and the app take their defaults, units and bounds from here; a value out of
range raises :class:`core.errors.ConfigError` naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from core.config_fields import check_fields, setting
from core.errors import ConfigError

HORIZON_MAX_FRAMES = 60
"""The longest prediction horizon, frames (the command line, the session and the app's slider
all read it here)."""


@dataclass(frozen=True)
class TrackingConfig:
    """Options of :class:`core.tracking.session.TrackingSession`."""

    init_beats: int = setting(2, unit="heartbeats", low=1, high=20)
    """Heartbeats observed by the initialization (the paper: two), found in the pressure
    (without one: in the motion)."""
    init_frames: tuple[int, int] | None = setting(None, unit="frames", low=0)
    """Explicit initialization window [start, stop) in frames; overrides ``init_beats``."""
    min_track_coverage: float = setting(0.9, low=0.0, high=1.0, low_open=True)
    """A measurement track becomes a landmark if it was reconstructed on at least this share
    of the initialization window (reflections may hide a marker for a few frames)."""
    wall_thickness_mm: float = setting(10.0, unit="mm", low=0.0, high=100.0, low_open=True)
    """Thickness of the heart wall below the landmarks, mm (the inner wall carries the
    pressure)."""
    model_layout: Literal["paper", "refined"] = "refined"
    """Model nodes: the paper's (each landmark and its inner-wall twin) or a refined grid."""
    identify_parameters: bool = True
    """Identify the model parameters from the initialization window (else keep the priors)."""
    process_noise_kpa2: float | None = setting(None, unit="kPa^2", low=0.0, high=1e3)
    """Variance of the pressure (input) noise, kPa^2; None: identified from the data."""
    measurement_noise_mm2: float | None = setting(None, unit="mm^2", low=0.0, high=100.0)
    """Variance of one coordinate of a 3D measurement, mm^2; None: identified from the
    residuals of the measurement-based tracks."""
    state_noise_mm2: float | None = setting(None, unit="mm^2", low=0.0, high=100.0)
    """Extra process noise on the displacement states for model mismatch, mm^2 per step;
    None: identified with the process noise."""
    pressure_hold: Literal["mean", "end"] = "mean"
    """The pressure a frame's step is driven by (the model is discretized with the load held
    over the step): ``"mean"``, the mean of the measured pressure at the step's two ends
    (beyond the paper, see :func:`core.tracking.system.step_inputs`); ``"end"``, the
    pressure at its end (the paper's convention)."""
    carrier_motion: bool = True
    """Model the rigid motion of the patch with the whole heart (beyond the paper, see
    core/model/carrier.py); off: the paper's model alone."""
    residual_states: bool = True
    """Model the part of each landmark's motion that the states do not explain as a
    decaying offset (AR(1), identified from the initialization window; beyond the paper,
    see core/tracking/residuals.py); off: that error is white, as in the paper."""
    adapt_carrier_noise: bool = True
    """Learn the size of the carrier's unexplained motion (respiratory drift) while tracking,
    from its filtered modes, where it exceeds what the initialization window showed
    (beyond the paper, see core/tracking/carrier_noise.py); off: the identified noise
    throughout."""
    initial_cov_mm2: float = setting(3.0, unit="mm^2", low=0.0, high=1e4, low_open=True)
    """Initial state covariance (diagonal), mm^2 (the paper's Section 7.2.3: 3 mm^2)."""
    gate_probability: float = setting(0.999, low=0.0, high=1.0, low_open=True,
                                        high_open=True)
    """Probability mass of the Mahalanobis gate of a measurement against its landmark."""
    pixel_sigma_px: float = setting(0.3, unit="px", low=0.0, high=10.0, low_open=True)
    """Standard deviation of a detected marker centre, pixels (for the 3D covariances)."""
    window_sigmas: float = setting(4.0, unit="standard deviations", low=0.5, high=20.0)
    """Search windows around projected predictions extend this many predicted standard
    deviations (plus the marker radius)."""
    horizon: int = setting(0, unit="frames", low=0, high=HORIZON_MAX_FRAMES)
    """Also predict this many frames ahead, with covariance (0: off)."""
    reduced_order: int | None = setting(12, unit="states", low=1, high=1000)
    """Run the filter on a reduced model of this order (None: the full model)."""
    join_after_frames: int = setting(20, unit="frames", low=2, high=10_000)
    """A marker found by the measurement-based tracker beside the landmarks joins the model
    after it was reconstructed on this many frames."""
    join_margin_mm: float = setting(6.0, unit="mm", low=0.0, high=50.0)
    """A marker may join up to this far outside the intervention area of the initialization
    (the model's shape functions extrapolate smoothly over a few mm; farther out, the patch
    would have to be rebuilt)."""
    discovery_every_frames: int = setting(15, unit="frames", low=1, high=10_000)
    """The whole-image search for markers that are not landmarks yet runs every this many
    frames (each candidate is then followed on every frame in a small window)."""
    two_view_fallback: bool = True
    """Reconstruct markers that only two cameras see (flagged, larger covariance)."""
    lost_after_s: float = setting(0.5, unit="s", low=0.0, high=60.0, low_open=True)
    """A landmark counts as lost after this long without an accepted measurement, s (and
    after at least 3 frames); before that it is predicted."""
    residual_refit_s: float = setting(1.0, unit="s", low=0.0, high=600.0, low_open=True)
    """With ``residual_states``: the landmarks' coloured model error is fitted after this
    much tracking and then again every this long, s (at least 30 frames)."""
    residual_window_refits: int = setting(4, unit="refits", low=1, high=1000)
    """With ``residual_states``: each fit uses the last this many refit periods."""
    carrier_noise_checks_per_s: float = setting(6.0, unit="1/s", low=0.0, high=1000.0,
                                                low_open=True)
    """With ``adapt_carrier_noise``: how often per second the carrier's unexplained motion is
    measured again, 1/s (at least 5 frames apart)."""
    carrier_noise_window_s: float = setting(4.0, unit="s", low=0.0, high=600.0, low_open=True)
    """With ``adapt_carrier_noise``: the measured frames it is measured over, s (at least 30
    frames)."""
    beat_refresh_s: float = setting(0.5, unit="s", low=0.0, high=600.0, low_open=True)
    """With a ``horizon``: the beat period of the pressure forecast is found again this often,
    s (the forecast repeats the pressure of one beat earlier)."""
    beat_window_s: float = setting(6.0, unit="s", low=0.0, high=3600.0, low_open=True)
    """With a ``horizon``: the beat period is the median over the last this long, s."""
    beat_fallback_s: float = setting(0.8, unit="s", low=0.1, high=10.0)
    """With a ``horizon``: the beat period assumed while the pressure shows fewer than two
    beats, s."""
    joining_states_kept: int = setting(120, unit="frames", low=1, high=100_000)
    """Filtered states of this many recent frames are kept for a marker that joins (its rest
    position subtracts the model displacement over its measured frames), frames; at least
    ``join_after_frames``."""
    load: Literal["auto", "pressure", "latent"] = "auto"
    """What drives the model: ``"pressure"``, the recording's measured pressure (the
    paper's); ``"latent"``, a heartbeat (and respiration) load estimated with the state from
    the motion alone, where an ECG's R-peaks give its phase (see
    core/tracking/latent_session.py); ``"auto"``, the pressure where the recording has one,
    else the latent load."""

    def __post_init__(self) -> None:
        check_fields(self)  # the type and range of every field, from its setting above
        if self.init_frames is not None:
            a, b = self.init_frames
            if b <= a:
                raise ConfigError("init_frames", f"must be [start, stop) with 0 <= start < "
                                                 f"stop, got {self.init_frames}")
