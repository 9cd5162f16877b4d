"""The settings a running session accepts live, and their bounds: one place for both.

The app's widgets take their limits from :data:`LIVE_BOUNDS` and the session checks every
value against them (:func:`check_live`) before anything changes, so a value outside them is
refused with one line and the last good value stays. The bounds are generous, but finite:
a variance of 1e300 or 1e-300 is accepted by float64 and then breaks the next frame
(covariance ellipses that overflow, gates that accept nothing).

- process noise, kPa^2: the variance of the pressure (input) noise; a pulse is about 5 kPa,
  so a standard deviation of 10 kPa is already larger than the signal;
- measurement scale, 1: a factor on the identified 3x3 measurement covariance (its shape,
  i.e. which axis is noisier, stays as identified);
- state noise, mm^2 per step: the model-mismatch noise of the displacement states (the
  identification searches 1e-9..1);
- horizon, frames: how far ahead the session predicts, with covariance;
- occlusion frames: how many frames one "occlude the next frames" action withholds.

A variance may be exactly 0 (off) where the filter allows it; otherwise it lies inside
``[low, high]``: the lower bound keeps it out of float64's subnormal range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from core.errors import TrackingError
from core.tracking.config import HORIZON_MAX_FRAMES

LiveSetting = Literal["process_noise_kpa2", "measurement_scale", "state_noise_mm2",
                      "horizon_frames", "occlusion_frames"]


@dataclass(frozen=True)
class LiveBound:
    """The accepted values of one live setting.

    Attributes
    ----------
    label : str: what a person calls it, with the unit (for messages and widgets)
    low, high : float: the inclusive bounds
    zero_allowed : bool: exactly 0 is accepted too (a noise switched off)
    integer : bool: only whole numbers
    """

    label: str
    low: float
    high: float
    zero_allowed: bool = False
    integer: bool = False

    def check(self, value: float) -> float:
        """``value`` as a float if it is accepted; else :class:`TrackingError` (one line)."""
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise TrackingError(f"{self.label} must be a number, got {value!r}") from None
        ok = math.isfinite(v) and (self.low <= v <= self.high or (self.zero_allowed
                                                                  and v == 0.0))
        if ok and self.integer and v != round(v):
            raise TrackingError(f"{self.label} must be a whole number, got {v:g}")
        if not ok:
            zero = "0 or " if self.zero_allowed else ""
            raise TrackingError(f"{self.label} must be {zero}between {self.low:g} and "
                                f"{self.high:g}, got {v:g}; the previous value stays")
        return v


LIVE_BOUNDS: dict[LiveSetting, LiveBound] = {
    "process_noise_kpa2": LiveBound("process noise (kPa²)", 1e-12, 100.0, zero_allowed=True),
    "measurement_scale": LiveBound("measurement noise scale (× identified)", 1e-3, 1e3),
    "state_noise_mm2": LiveBound("state noise (mm²)", 1e-12, 100.0, zero_allowed=True),
    "horizon_frames": LiveBound("prediction horizon (frames)", 0, HORIZON_MAX_FRAMES,
                                integer=True),
    "occlusion_frames": LiveBound("occluded frames", 1, 1_000_000, integer=True),
}
"""Every live setting's bounds (see the module docstring)."""


def check_live(name: LiveSetting, value: float) -> float:
    """Check one live setting against :data:`LIVE_BOUNDS`; its value as a float.

    Raises
    ------
    TrackingError
        The value is not a number, not finite, or outside the setting's bounds.
    """
    return LIVE_BOUNDS[name].check(value)
