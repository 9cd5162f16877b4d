"""Configuration of the synthetic world: every tunable, with its unit, in frozen dataclasses.

A scenario (:class:`ScenarioConfig`) bundles the pressure waveform, the heart patch and its
motion, the camera rig, the renderer and the optional surgical instrument. The named
scenarios live in :mod:`core.data.synth.scenarios`; derive new ones with
``dataclasses.replace``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from core.errors import ConfigError


def _require(ok: bool, name: str, rule: str, value: object) -> None:
    if not ok:
        raise ConfigError(name, f"must be {rule}, got {value!r}")


@dataclass(frozen=True)
class PressureConfig:
    """The cardiac pressure waveform (a three-element Windkessel driven by ejection flow)."""

    heart_rate_bpm: float = 72.0
    """Mean heart rate, beats per minute."""
    rate_variability: float = 0.035
    """Standard deviation of the beat-to-beat RR interval, relative to the mean (0.035 = 3.5 %)."""
    rate_correlation: float = 0.6
    """AR(1) coefficient of the RR fluctuation from one beat to the next (0..1)."""
    sinus_arrhythmia: float = 0.02
    """Relative RR modulation at the respiratory frequency (respiratory sinus arrhythmia)."""
    sinus_arrhythmia_hz: float = 0.25
    """Frequency of that modulation (the breathing rate), Hz."""
    diastolic_kpa: float = 10.5
    """Typical end-diastolic (minimum) pressure of a beat, kPa."""
    systolic_kpa: float = 16.0
    """Typical systolic (peak) pressure of a beat, kPa."""
    ejection_s: float = 0.30
    """Ejection duration at RR = 1 s, s; it scales with the square root of the RR interval."""
    windkessel_tau_s: float = 1.4
    """Diastolic run-off time constant R*C of the Windkessel, s."""
    characteristic_impedance: float = 0.06
    """Characteristic impedance Zc relative to the peripheral resistance (sharpness of the rise)."""
    backflow: float = 0.2
    """Valve-closure backflow peak relative to the ejection peak (depth of the dicrotic notch)."""
    sensor_noise_kpa: float = 0.04
    """Standard deviation of the white noise on the measured pressure, kPa."""

    def __post_init__(self) -> None:
        _require(20.0 <= self.heart_rate_bpm <= 240.0, "heart_rate_bpm", "in 20..240",
                 self.heart_rate_bpm)
        _require(0.0 <= self.rate_variability < 0.3, "rate_variability", "in [0, 0.3)",
                 self.rate_variability)
        _require(0.0 <= self.rate_correlation < 1.0, "rate_correlation", "in [0, 1)",
                 self.rate_correlation)
        _require(self.systolic_kpa > self.diastolic_kpa, "systolic_kpa",
                 f"above diastolic_kpa ({self.diastolic_kpa})", self.systolic_kpa)
        _require(self.windkessel_tau_s > 0.0, "windkessel_tau_s", "positive",
                 self.windkessel_tau_s)
        _require(self.sensor_noise_kpa >= 0.0, "sensor_noise_kpa", "non-negative",
                 self.sensor_noise_kpa)


@dataclass(frozen=True)
class HeartConfig:
    """The heart patch: a cap of a thick-walled sphere, its markers and its motion."""

    outer_radius_mm: float = 60.0
    """Outer radius b of the wall in the reference (end-diastolic) state, mm."""
    wall_thickness_mm: float = 10.0
    """Wall thickness b - a, mm."""
    youngs_modulus_kpa: float = 104.0
    """Young's modulus E of the wall, kPa (linear elasticity about the reference state)."""
    poisson_ratio: float = 0.45
    """Poisson's ratio of the wall (nearly incompressible tissue)."""
    reference_pressure_kpa: float = 10.5
    """Pressure of the reference (rest) state, kPa; the Lame solution is applied to p - p_ref."""
    natural_frequency_hz: float = 7.0
    """Undamped natural frequency of the second-order radial response, Hz."""
    damping_ratio: float = 0.4
    """Damping ratio of the second-order radial response."""
    shear_frequency_hz: float = 2.5
    """Natural frequency of the (slower) second-order response driving the shear field, Hz."""
    shear_damping_ratio: float = 0.8
    """Damping ratio of the shear response."""
    twist_per_kpa: float = 0.010
    """Twist about the patch axis: rotation angle (rad) per kPa at 90 deg from the apex."""
    shear_per_kpa: float = 0.0072
    """Rocking shear: rotation angle (rad) per kPa about the horizontal shear axis."""
    shear_axis_deg: float = 37.0
    """Direction of the horizontal shear axis, degrees from +x toward +y."""
    shear_gradient: float = 0.6
    """Relative variation of the rocking angle across the patch (makes the shear non-rigid)."""
    respiration_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Peak-to-peak respiratory translation along world x, y, z, mm (zero: no respiration)."""
    respiration_hz: float = 0.25
    """Respiratory frequency, Hz."""
    marker_count: int = 26
    """Number of markers, the late ones included."""
    late_marker_attach_s: tuple[float, ...] = ()
    """Attach times of markers that appear during the recording, s (one per late marker)."""
    marker_diameter_mm: float = 5.0
    """Diameter of a marker disk, mm."""
    marker_region_mm: float = 24.0
    """Markers lie within this geodesic distance from the apex, mm."""
    marker_min_spacing_mm: float = 6.5
    """Smallest allowed distance between two marker centres, mm."""

    def __post_init__(self) -> None:
        _require(0.0 < self.wall_thickness_mm < self.outer_radius_mm, "wall_thickness_mm",
                 f"between 0 and outer_radius_mm ({self.outer_radius_mm})",
                 self.wall_thickness_mm)
        _require(self.youngs_modulus_kpa > 0.0, "youngs_modulus_kpa", "positive",
                 self.youngs_modulus_kpa)
        _require(-1.0 < self.poisson_ratio < 0.5, "poisson_ratio", "in (-1, 0.5)",
                 self.poisson_ratio)
        _require(self.damping_ratio > 0.0 and self.shear_damping_ratio > 0.0,
                 "damping_ratio and shear_damping_ratio", "positive",
                 (self.damping_ratio, self.shear_damping_ratio))
        _require(self.marker_count >= 1, "marker_count", "at least 1", self.marker_count)
        _require(len(self.late_marker_attach_s) <= self.marker_count, "late_marker_attach_s",
                 f"at most marker_count ({self.marker_count}) times",
                 self.late_marker_attach_s)
        _require(self.marker_diameter_mm > 0.0, "marker_diameter_mm", "positive",
                 self.marker_diameter_mm)


@dataclass(frozen=True)
class RigConfig:
    """The camera rig: cameras on a circle around the vertical axis, looking at the apex."""

    camera_count: int = 3
    """Number of cameras (2 or 3)."""
    distance_mm: float = 500.0
    """Distance of each camera centre from the apex, mm."""
    tilt_deg: float = 40.0
    """Angle between each optical axis and the vertical (the patch normal), degrees."""
    azimuth0_deg: float = -90.0
    """Azimuth of the first camera around the vertical axis, degrees; the others follow at 120."""
    width: int = 640
    """Image width, pixels."""
    height: int = 480
    """Image height, pixels."""
    focal_px: float = 4200.0
    """Focal length, pixels (about 0.12 mm per pixel on the surface at 500 mm)."""
    distortion: tuple[float, float, float, float, float] = (-0.35, 0.9, 4e-4, -3e-4, 0.0)
    """OpenCV distortion k1, k2, p1, p2, k3 of a typical camera (ignored for ``"P"``)."""
    pose_jitter_mm: float = 4.0
    """Seeded random displacement of each camera centre, mm (an imperfect real rig)."""
    angle_jitter_deg: float = 0.6
    """Seeded random rotation of each camera about its centre, degrees."""
    calibration: Literal["KRt", "P"] = "KRt"
    """How ``recording.json`` holds the calibration; ``"P"`` means 3x4 matrices, no distortion."""

    def __post_init__(self) -> None:
        _require(self.camera_count in (2, 3), "camera_count", "2 or 3", self.camera_count)
        _require(self.width > 0 and self.height > 0, "width and height", "positive",
                 (self.width, self.height))
        _require(self.focal_px > 0.0, "focal_px", "positive", self.focal_px)
        _require(self.distance_mm > 100.0, "distance_mm", "above 100 mm", self.distance_mm)
        _require(self.calibration in ("KRt", "P"), "calibration", '"KRt" or "P"',
                 self.calibration)


@dataclass(frozen=True)
class RenderConfig:
    """Appearance: lighting, highlights, sensor noise and video encoding."""

    noise_sigma: float = 1.8
    """Standard deviation of the additive sensor noise, grey levels (0..255)."""
    exposure: float = 1.0
    """Overall gain on the rendered radiance."""
    ambient: float = 0.32
    """Ambient share of the diffuse shading."""
    specular_strength: float = 140.0
    """Peak specular intensity, grey levels, before the gloss texture modulates it."""
    shininess: float = 80.0
    """Blinn-Phong exponent of the wet tissue (higher: smaller, sharper highlights)."""
    bump_strength: float = 0.06
    """Normal perturbation of the wet surface ripples, rad (moves the highlights)."""
    bump_beat_gain: float = 1.5
    """How much the ripples grow with the beat (relative, at peak motion)."""
    vignetting: float = 0.18
    """Relative darkening at the image corners."""
    texel_mm: float = 0.12
    """Texture resolution on the surface, mm per texel (about the pixel footprint)."""
    coarse_step_px: int = 8
    """The smooth per-pixel fields are ray-cast every this many pixels and interpolated."""
    video_quality: float = 95.0
    """Passed to RecordingWriter (OpenCV's FFmpeg mp4v writer ignores it; see the module doc)."""

    def __post_init__(self) -> None:
        _require(self.noise_sigma >= 0.0, "noise_sigma", "non-negative", self.noise_sigma)
        _require(self.texel_mm > 0.0, "texel_mm", "positive", self.texel_mm)
        _require(1 <= self.coarse_step_px <= 16, "coarse_step_px", "in 1..16",
                 self.coarse_step_px)
        _require(self.shininess > 0.0, "shininess", "positive", self.shininess)


@dataclass(frozen=True)
class InstrumentConfig:
    """A grey instrument shaft sweeping over the field (absent unless ``enabled``)."""

    enabled: bool = False
    """Whether the instrument appears."""
    radius_mm: float = 4.0
    """Shaft radius, mm."""
    height_mm: float = 28.0
    """Height of the shaft axis above the apex, mm."""
    axis_deg: float = 60.0
    """Horizontal direction from the tip toward the handle, degrees from +x toward +y."""
    axis_rise_deg: float = 15.0
    """Elevation of the shaft toward the handle, degrees."""
    tip_reach_mm: float = 12.0
    """How far the tip lies past the patch axis, mm."""
    sweep_start_s: float = 6.5
    """When the shaft enters the field, s."""
    sweep_end_s: float = 10.5
    """When it has left the field on the other side, s."""
    sweep_half_width_mm: float = 45.0
    """The shaft moves from -this to +this across its own axis, mm."""
    hidden_fraction: float = 0.25
    """A marker counts as hidden in a camera when more than this fraction of its disk is covered."""

    def __post_init__(self) -> None:
        _require(self.radius_mm > 0.0, "radius_mm", "positive", self.radius_mm)
        _require(self.sweep_end_s > self.sweep_start_s, "sweep_end_s",
                 f"after sweep_start_s ({self.sweep_start_s})", self.sweep_end_s)
        _require(0.0 <= self.hidden_fraction < 1.0, "hidden_fraction", "in [0, 1)",
                 self.hidden_fraction)


@dataclass(frozen=True)
class ScenarioConfig:
    """One synthetic recording: timing plus the configuration of every part of the world."""

    name: str
    """Scenario name, written to recording.json."""
    fps: float = 30.0
    """Frame rate, frames per second."""
    duration_s: float = 12.0
    """Recording length, s (``frame_count`` of ``write_scenario`` overrides it)."""
    pressure: PressureConfig = field(default_factory=PressureConfig)
    """The pressure waveform."""
    heart: HeartConfig = field(default_factory=HeartConfig)
    """The heart patch and its motion."""
    rig: RigConfig = field(default_factory=RigConfig)
    """The cameras."""
    render: RenderConfig = field(default_factory=RenderConfig)
    """The renderer."""
    instrument: InstrumentConfig = field(default_factory=InstrumentConfig)
    """The surgical instrument."""

    def __post_init__(self) -> None:
        _require(self.fps > 0.0, "fps", "positive", self.fps)
        _require(self.duration_s > 0.0, "duration_s", "positive", self.duration_s)

    @property
    def frame_count(self) -> int:
        """Frames in a full-length recording."""
        return max(1, round(self.duration_s * self.fps))
