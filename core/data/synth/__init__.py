"""The synthetic world: realistic trinocular recordings of a beating heart patch.

The truth comes from physics the tracker's meshless model does not share (the Lame solution
of a pressurised thick-walled sphere with a second-order dynamic lag, a twist and a rocking
shear, optional respiration), driven by a Windkessel pressure waveform; the frames are
ray-cast through the written calibration, distortion included.

Public API::

    SCENARIOS: dict[str, ScenarioConfig]
    write_scenario(out, scenario, seed, *, overwrite=False, progress=None, frame_count=None)
"""

from core.data.synth.config import (
    HeartConfig,
    InstrumentConfig,
    PressureConfig,
    RenderConfig,
    RigConfig,
    ScenarioConfig,
)
from core.data.synth.scenarios import SCENARIOS, resolve_scenario, write_scenario

__all__ = [
    "SCENARIOS",
    "HeartConfig",
    "InstrumentConfig",
    "PressureConfig",
    "RenderConfig",
    "RigConfig",
    "ScenarioConfig",
    "resolve_scenario",
    "write_scenario",
]
