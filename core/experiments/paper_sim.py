"""The paper's simulation (Section 7.1, Table 1, Fig. 7): physics-based prediction against ARX(9).

A cap of heart wall with 30 landmarks is simulated by the exact physical model (paper layout:
each landmark and its inner-wall twin, 60 nodes, 360 states) driven by a periodic ventricular
pressure with white noise. The z-displacement of one point is predicted one frame ahead by

- the Kalman filter on the same model (physics-based), fusing the noisy 3D measurements of
  all 30 points;
- an ARX model of order 9 with the pressure as exogenous input, fitted by least squares on the
  noisy measurements of that point (the paper's "model-based" row);
- the raw measurement itself, taken as the estimate of the truth at the same frame (the
  paper's "measurements" row).

The error is the mean absolute error of the z-coordinate over all frames after a short
burn-in, with the standard deviation of the absolute error beside it: the paper's
"measurements" row (0.0782 mm for a noise variance of 0.0081 mm^2, i.e. sigma 0.09 mm) only
fits one coordinate, ``sigma sqrt(2/pi) = 0.072`` mm (a 3D norm would be ~0.144 mm), and its
std/mean ratio 0.77 is the half-normal one (0.76). The 3D-norm version is reported as well.

Where the paper is vague or implausible, this module decides as follows (each choice is also
listed, with the numbers of a run, in :attr:`PaperSimResult.assumptions`):

- Who knows which pressure. The true wall is driven by ``p + w`` (``w`` white, 100 kPa^2);
  the filter and the ARX model know only the noise-free periodic ``p``. This is the reading in
  which the filter has work to do: were the filter given ``p + w``, the exact model would
  reproduce the truth and the measurements would be useless. With an exact model, the
  physics-based error floor is the part of the motion the pressure noise of the newest frame
  causes (``|H_z B| sigma_w``); the rest of the noise-driven motion is estimated from the 90
  measured coordinates.
- Units. E = 5 MPa = 5000 kPa. Density: the paper's 100 g/m^3 = 1e-10 kg/mm^3 is ten thousand
  times lighter than water; tissue (1.06e-6 kg/mm^3) is used (at 0.2 Hz the wall is quasi-
  static, so density barely matters). Damping "Ns^2/m^-1" is garbled: eta1 = 0.51 1/s and
  eta2 = 0.32 s are read as the Rayleigh coefficients of ``C = eta1 M + eta2 K``. alpha and
  beta have no units in the paper; they are read in the unit system that E = 5 MPa suggests
  (mm, N, MPa, as finite-element codes use): beta = 0.9 MPa/mm = 900 kPa/mm, so the
  foundation stiffness is beta/alpha = 9 MPa/mm, about 18 E/h for the wall thickness h: the
  cut sides are held about as firmly as the surrounding wall would hold them. Read in kPa/mm
  (9 kPa/mm) the cap would float on its foundation, its static response some 30 times that of
  the wall itself, and the motion would be set by the foundation, not by E.
- Pressure amplitude: 10000 kPa is a hundred times the physiological pressure and would move
  the wall by tens of centimetres; by default the amplitude is chosen so that the observed
  point moves +-2 mm (quasi-statically), and ``p(t) = A + A sin(2 pi f t)`` stays >= 0.
- The model's parameter bounds stop at E = 2000 kPa. The system with ``E, k, rho`` and the
  pressure all divided by one factor ``s`` has the same displacements (every collocation row
  is linear in them; proven in the tests), so the model is built with ``E / s = 1000`` kPa and
  driven by ``p / s``; everything reported is in physical kPa.
- Time step: not given; 1/30 s (the paper's camera rate). Duration 30 s (six periods).

Consequence worth knowing: an ARX model that learnt nothing but the noise-free response to
``p`` would err by the standard deviation ``D`` of the noise-driven motion, while the exact
filter cannot beat the one-frame part ``D sqrt(1 - a^2)``, with ``a = eta2 / (eta2 + dt)`` the
one-step pole of the Kelvin-Voigt lag. So the ARX-to-physics ratio is about
``1 / sqrt(1 - a^2)`` (2.4 at 30 Hz, 4.1 at 100 Hz) plus what the ARX loses to fitting noise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.errors import ConfigError, ModelError, TrackingError
from core.estimation import ArxConfig, KalmanFilter, fit_arx, run_filter
from core.model import PARAM_BOUNDS, HeartModel, MaterialParams
from core.model.validation import LameCase, cap_landmarks

__all__ = [
    "METHOD_LABELS",
    "PAPER_TABLE_1",
    "MethodError",
    "PaperModel",
    "PaperSimConfig",
    "PaperSimResult",
    "build_paper_model",
    "run_paper_simulation",
]

PAPER_TABLE_1: dict[str, tuple[float, float]] = {
    "measurements": (0.0782, 0.0601),
    "arx": (0.0558, 0.0315),
    "physics": (0.0196, 0.0154),
}
"""The paper's Table 1: method -> (error, standard deviation), mm."""

METHOD_LABELS: dict[str, str] = {
    "measurements": "measurements",
    "arx": "model-based (ARX(9))",
    "physics": "physics-based (Kalman)",
    "open_loop": "physics model, open loop",
}
"""Row labels of :meth:`PaperSimResult.table`, in table order."""

_SCALED_MODULUS_KPA = 1000.0  # E of the equivalent scaled model when E is out of bounds


@dataclass(frozen=True)
class PaperSimConfig:
    """The simulation of the paper's Section 7.1; defaults as the paper (see the module notes)."""

    youngs_modulus_kpa: float = 5000.0
    """Young's modulus E, kPa (the paper: 5 MPa)."""
    poisson_ratio: float = 0.28
    """Poisson's ratio nu, dimensionless."""
    density_kg_mm3: float = 1.06e-6
    """Density, kg/mm^3: tissue (the paper's 100 g/m^3 = 1e-10 kg/mm^3 is implausible)."""
    eta1_per_s: float = 0.51
    """Mass-proportional Rayleigh damping eta1, 1/s."""
    eta2_s: float = 0.32
    """Stiffness-proportional Rayleigh damping eta2 (Kelvin-Voigt retardation time), s."""
    alpha: float = 0.1
    """Weight of the traction term of the Robin condition, dimensionless."""
    beta_kpa_per_mm: float = 900.0
    """Weight of the displacement term of the Robin condition, kPa/mm (the paper's 0.9 read
    in MPa/mm)."""
    pressure_frequency_hz: float = 0.2
    """Frequency of the periodic pressure, Hz."""
    pressure_amplitude_kpa: float | None = None
    """Amplitude A of ``p(t) = A + A sin(2 pi f t)``, kPa; None: chosen so that the observed
    point's static z-displacement swings by ``motion_amplitude_mm`` (the paper's 10000 kPa
    is implausible)."""
    motion_amplitude_mm: float = 2.0
    """Amplitude of the observed point's z-motion that sets the pressure amplitude when
    ``pressure_amplitude_kpa`` is None, mm."""
    pressure_noise_var_kpa2: float = 100.0
    """Variance of the white pressure noise that drives the true wall (and C^w), kPa^2."""
    measurement_noise_var_mm2: float = 0.0081
    """Variance of each measured coordinate's white noise (and of C^v's diagonal), mm^2."""
    initial_cov: float = 0.1
    """Diagonal of the initial state covariance: mm^2 on displacement coefficients,
    (mm/s)^2 on velocities."""
    n_landmarks: int = 30
    """Measured points on the cap (10 on its rim, the rest in a spiral inside)."""
    outer_radius_mm: float = 50.0
    """Radius of the outer (epicardial) sphere of the cap, mm."""
    wall_thickness_mm: float = 10.0
    """Wall thickness, mm (the inner wall carries the pressure)."""
    cap_half_angle_deg: float = 25.0
    """Half opening angle of the cap, degrees."""
    dt_s: float = 1.0 / 30.0
    """Time step (frame period), s; the paper does not give it (its cameras run at 30 Hz)."""
    duration_s: float = 30.0
    """Simulated time, s."""
    burn_in_s: float = 1.0
    """Leading time left out of the errors, s (covers the ARX lag and the filter's start)."""
    arx_order: int = 9
    """Order of the ARX model in outputs and inputs (the paper: 9)."""
    observed_landmark: int | None = None
    """Index of the predicted point; None: the landmark nearest the cap's apex."""

    def __post_init__(self) -> None:
        positive = {
            "youngs_modulus_kpa": self.youngs_modulus_kpa,
            "density_kg_mm3": self.density_kg_mm3,
            "alpha": self.alpha,
            "beta_kpa_per_mm": self.beta_kpa_per_mm,
            "pressure_frequency_hz": self.pressure_frequency_hz,
            "motion_amplitude_mm": self.motion_amplitude_mm,
            "measurement_noise_var_mm2": self.measurement_noise_var_mm2,
            "initial_cov": self.initial_cov,
            "outer_radius_mm": self.outer_radius_mm,
            "wall_thickness_mm": self.wall_thickness_mm,
            "dt_s": self.dt_s,
            "duration_s": self.duration_s,
        }
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(None, f"PaperSimConfig.{name} must be positive, got {value}")
        if not 0 <= self.poisson_ratio < 0.5:
            raise ConfigError(None, f"PaperSimConfig.poisson_ratio must lie in [0, 0.5), got "
                                f"{self.poisson_ratio}")
        if self.pressure_noise_var_kpa2 < 0 or self.eta1_per_s < 0 or self.eta2_s < 0:
            raise ConfigError(None, "PaperSimConfig: noise variance and damping must be >= 0")
        if self.pressure_amplitude_kpa is not None and not self.pressure_amplitude_kpa > 0:
            raise ConfigError(None, "PaperSimConfig.pressure_amplitude_kpa must be positive or "
                                    "None")
        if self.n_landmarks < 7:
            raise ConfigError(None, "PaperSimConfig.n_landmarks must be >= 7 (6 on the rim)")
        if not 0 < self.cap_half_angle_deg < 90:
            raise ConfigError(None, "PaperSimConfig.cap_half_angle_deg must lie in (0, 90)")
        if self.wall_thickness_mm >= self.outer_radius_mm:
            raise ConfigError(None, "PaperSimConfig.wall_thickness_mm must be below the radius")
        if self.arx_order < 1:
            raise ConfigError(None, "PaperSimConfig.arx_order must be >= 1")
        if self.burn_in_steps < self.arx_order or self.burn_in_steps >= self.n_steps - 10:
            raise ConfigError(None,
                f"PaperSimConfig.burn_in_s must cover the ARX lag ({self.arx_order} steps) and "
                f"leave at least 10 steps of the {self.n_steps}"
            )
        obs = self.observed_landmark
        if obs is not None and not 0 <= obs < self.n_landmarks:
            raise ConfigError(None, f"PaperSimConfig.observed_landmark must lie in "
                                f"[0, {self.n_landmarks}), got {self.observed_landmark}")

    @property
    def n_steps(self) -> int:
        """Number of frames ``round(duration_s / dt_s) + 1``."""
        return int(round(self.duration_s / self.dt_s)) + 1

    @property
    def burn_in_steps(self) -> int:
        """Frames left out of the errors."""
        return int(round(self.burn_in_s / self.dt_s))


@dataclass(frozen=True, eq=False)
class PaperModel:
    """The built model of the simulation, in physical pressure units.

    Attributes
    ----------
    model : HeartModel
        The (possibly scaled) model; its ``B`` takes the pressure divided by ``scale``.
    A : (6n, 6n) float64
        Transition matrix.
    B_per_kpa : (6n, 1) float64
        Input matrix per physical kPa (``model.B / scale``).
    H : (3L, 6n) float64
        Output matrix of the landmarks' displacements, mm, interleaved x, y, z per landmark.
    landmarks_mm : (L, 3) float64, mm, world
        Reference positions of the landmarks (cap apex on +z).
    observed : int
        Index of the predicted landmark.
    scale : float
        ``s``: E, beta, rho and the pressure are divided by it inside ``model``.
    """

    model: HeartModel
    A: NDArray[np.float64]
    B_per_kpa: NDArray[np.float64]
    H: NDArray[np.float64]
    landmarks_mm: NDArray[np.float64]
    observed: int
    scale: float

    def static_state(self, pressure_kpa: float) -> NDArray[np.float64]:
        """Equilibrium state (6n,) under a physical pressure, kPa."""
        return self.model.static_state(pressure_kpa / self.scale)

    @property
    def static_z_per_kpa_mm(self) -> float:
        """Static z-displacement of the observed point per kPa, mm/kPa."""
        return float(self.H[3 * self.observed + 2] @ self.static_state(1.0))


def _model_scale(config: PaperSimConfig) -> float:
    lo, hi = PARAM_BOUNDS["E_kpa"]
    e = config.youngs_modulus_kpa
    return 1.0 if lo <= e <= hi else e / _SCALED_MODULUS_KPA


def build_paper_model(config: PaperSimConfig, *, scale: float | None = None) -> PaperModel:
    """Build the cap, its 30 landmarks and the paper-layout model.

    Parameters
    ----------
    config : PaperSimConfig
    scale : float or None
        Divide E, beta, rho and the pressure by this inside the model (None: 1 when E is
        within the model's bounds, else ``E / 1000 kPa``).

    Raises
    ------
    TrackingError
        The (scaled) parameters lie outside the model's bounds.
    """
    s = _model_scale(config) if scale is None else float(scale)
    case = LameCase(
        inner_radius_mm=config.outer_radius_mm - config.wall_thickness_mm,
        outer_radius_mm=config.outer_radius_mm,
        half_angle_deg=config.cap_half_angle_deg,
    )
    landmarks = cap_landmarks(case, config.n_landmarks)
    try:
        params = MaterialParams(
            E_kpa=config.youngs_modulus_kpa / s,
            nu=config.poisson_ratio,
            rho_kg_mm3=config.density_kg_mm3 / s,
            eta1=config.eta1_per_s,
            eta2=config.eta2_s,
            alpha=config.alpha,
            beta=config.beta_kpa_per_mm / s,
        )
        model = HeartModel.build(
            landmarks,
            normal_hint=np.array([0.0, 0.0, 1.0]),
            wall_thickness_mm=config.wall_thickness_mm,
            layout="paper",
            params=params,
            dt_s=config.dt_s,
        )
    except ModelError as exc:
        raise TrackingError(f"the paper's simulation cannot build its model (scale {s:g}): "
                            f"{exc}") from exc
    observed = (
        int(np.argmin(np.linalg.norm(landmarks[:, :2], axis=1)))
        if config.observed_landmark is None
        else config.observed_landmark
    )
    H = model.output_matrix(landmarks)
    return PaperModel(model, model.A, model.B / s, H, landmarks, observed, s)


@dataclass(frozen=True)
class MethodError:
    """Prediction error of one method against the truth, over the frames after the burn-in.

    Attributes
    ----------
    mean_abs_z_mm, std_abs_z_mm : float
        Mean and standard deviation of ``|z_pred - z_true|``, mm (the paper's Table 1).
    mean_norm_mm, std_norm_mm : float
        The same of the 3D Euclidean norm of the error, mm.
    """

    mean_abs_z_mm: float
    std_abs_z_mm: float
    mean_norm_mm: float
    std_norm_mm: float

    @classmethod
    def of(cls, error_mm: NDArray[np.float64]) -> MethodError:
        """From errors (T, 3), mm."""
        z = np.abs(error_mm[:, 2])
        norm = np.linalg.norm(error_mm, axis=1)
        return cls(float(z.mean()), float(z.std()), float(norm.mean()), float(norm.std()))


@dataclass(frozen=True, eq=False)
class PaperSimResult:
    """Outcome of :func:`run_paper_simulation` (N frames; displacements of the observed point).

    Attributes
    ----------
    config : PaperSimConfig
    seed : int
    time_s : (N,) float64, s
    pressure_kpa : (N,) float64, kPa
        The noise-free periodic pressure known to the estimators.
    true_pressure_kpa : (N,) float64, kPa
        The noisy pressure that drove the true wall.
    truth_mm, measured_mm, arx_mm, physics_mm, open_loop_mm : (N, 3) float64, mm
        Displacement of the observed point from the rest state: true, measured, predicted by
        ARX (NaN before its lag) and by the filter one frame ahead, and the model's response
        to the noise-free pressure without measurements.
    errors : dict of str to MethodError
        Keys ``measurements``, ``arx``, ``physics``, ``open_loop``.
    pressure_amplitude_kpa : float
    model_scale : float
    spectral_radius : float
        Of the model's A.
    static_z_per_kpa_mm : float
        Static z-displacement of the observed point per kPa, mm/kPa.
    one_step_pole : float
        ``eta2 / (eta2 + dt)``, the Kelvin-Voigt lag's per-frame factor.
    physics_predicted_std_z_mm : float
        Standard deviation of the observed z the filter expects for its one-step prediction
        (its steady-state prior covariance), mm.
    observed_point_mm : (3,) float64, mm, world
    observed_index : int
    """

    config: PaperSimConfig
    seed: int
    time_s: NDArray[np.float64]
    pressure_kpa: NDArray[np.float64]
    true_pressure_kpa: NDArray[np.float64]
    truth_mm: NDArray[np.float64]
    measured_mm: NDArray[np.float64]
    arx_mm: NDArray[np.float64]
    physics_mm: NDArray[np.float64]
    open_loop_mm: NDArray[np.float64]
    errors: dict[str, MethodError]
    pressure_amplitude_kpa: float
    model_scale: float
    spectral_radius: float
    static_z_per_kpa_mm: float
    one_step_pole: float
    physics_predicted_std_z_mm: float
    observed_point_mm: NDArray[np.float64]
    observed_index: int
    n_states: int

    @property
    def ratio_arx_to_physics(self) -> float:
        """Mean absolute z-error of ARX over that of the physics-based prediction."""
        return self.errors["arx"].mean_abs_z_mm / self.errors["physics"].mean_abs_z_mm

    @property
    def assumptions(self) -> list[str]:
        """Every ambiguous value of the paper's Section 7.1 and the choice made."""
        c = self.config
        sw = float(np.sqrt(c.pressure_noise_var_kpa2))
        sv = float(np.sqrt(c.measurement_noise_var_mm2))
        out = [
            f"E = {c.youngs_modulus_kpa:g} kPa (the paper: 5 MPa). The model's bounds stop at "
            f"{PARAM_BOUNDS['E_kpa'][1]:g} kPa, so it is built with E, beta, rho and the pressure "
            f"divided by s = {self.model_scale:g} (identical displacements); all pressures "
            "reported are physical.",
            f"Density {c.density_kg_mm3:g} kg/mm^3 (tissue). The paper's 100 g/m^3 = 1e-10 "
            "kg/mm^3 is 10^4 times lighter than water; at 0.2 Hz the wall is quasi-static and "
            "density hardly matters.",
            f"Damping: the paper's units 'Ns^2/m^-1' are garbled; read as Rayleigh coefficients "
            f"of C = eta1 M + eta2 K: eta1 = {c.eta1_per_s:g} 1/s, eta2 = {c.eta2_s:g} s "
            f"(Kelvin-Voigt lag; per-frame pole {self.one_step_pole:.3f}).",
            f"Robin sides alpha N sigma + beta u = 0 with alpha = {c.alpha:g} and beta = "
            f"{c.beta_kpa_per_mm:g} kPa/mm: the paper's unitless 0.9 read in MPa/mm (the mm-N-MPa "
            f"units that E = 5 MPa suggests); foundation stiffness "
            f"{c.beta_kpa_per_mm / c.alpha:g} kPa/mm = "
            f"{c.beta_kpa_per_mm / c.alpha * c.wall_thickness_mm / c.youngs_modulus_kpa:.3g} E/h. "
            "Read in kPa/mm, the cap would float on a foundation 1000 times softer.",
            f"Pressure p(t) = A + A sin(2 pi {c.pressure_frequency_hz:g} Hz t) with A = "
            f"{self.pressure_amplitude_kpa:.1f} kPa, chosen so that the observed point's static "
            f"z swings by +-{self.pressure_amplitude_kpa * self.static_z_per_kpa_mm:.2f} mm; the "
            f"paper's 10000 kPa would swing it by +-{1e4 * self.static_z_per_kpa_mm:.0f} mm. "
            f"A/E = {self.pressure_amplitude_kpa / c.youngs_modulus_kpa:.2g}, the order of a "
            "physiological 16 kPa over a myocardial modulus of ~100 kPa.",
            f"Pressure noise: the true wall is driven by p + w, w white, variance "
            f"{c.pressure_noise_var_kpa2:g} kPa^2 (sigma {sw:g} kPa) per frame; the filter "
            "and the ARX model know only the noise-free p, and the filter's C^w is that "
            "variance. (Given p + w, the exact model would need no measurements.)",
            f"Measurements: all {c.n_landmarks} points, x, y and z each with white noise of "
            f"variance {c.measurement_noise_var_mm2:g} mm^2 (sigma {sv:g} mm); C^v = that "
            "times I.",
            f"Time step {c.dt_s:.4g} s (not given; the paper's cameras run at 30 Hz), "
            f"{c.duration_s:g} s simulated, the first {c.burn_in_s:g} s left out of the errors.",
            f"Initial state: the filter starts at the static state of p(0) with covariance "
            f"{c.initial_cov:g} I ({self.n_states} states; mm^2 on displacements, (mm/s)^2 on "
            "velocities); the truth starts at the static state of p(0) + w(0).",
            f"Geometry: spherical cap, outer radius {c.outer_radius_mm:g} mm, wall "
            f"{c.wall_thickness_mm:g} mm, half angle {c.cap_half_angle_deg:g} deg; "
            f"{c.n_landmarks} landmarks (rim ring and inner spiral), the paper's layout (each "
            f"landmark and its inner-wall twin). Predicted point: landmark "
            f"{self.observed_index} (nearest the apex).",
            f"ARX: order {c.arx_order} in outputs and pressure, the pressure of the predicted "
            "frame included (as the filter has it), an intercept, one model per coordinate, "
            "fitted by least squares on the same noisy measurements it predicts (in-sample, "
            "in its favour).",
            "Error: mean absolute z-error and the standard deviation of the absolute error "
            f"(sigma sqrt(2/pi) = {sv * np.sqrt(2 / np.pi):.4f} mm matches the paper's "
            "0.0782 mm for one coordinate); the paper's 'second norm' is reported as the "
            "3D-norm columns.",
            f"Bound: the ARX model can always fall back on the noise-free response to p, whose "
            f"error is the noise-driven motion; the exact filter cannot beat its one-frame part. "
            f"With the per-frame pole a = {self.one_step_pole:.3f} their ratio is about "
            f"1/sqrt(1 - a^2) = {1 / np.sqrt(1 - self.one_step_pole**2):.2f}, plus the ARX "
            "model's fitting noise.",
        ]
        return out

    def table(self) -> str:
        """A readable table of the errors beside the paper's."""
        head = (f"{'method':<28}{'z error mm':>12}{'std mm':>10}{'paper mm':>10}"
                f"{'paper std':>11}{'3D norm mm':>12}{'std mm':>10}")
        lines = [
            "Paper Section 7.1 / Table 1: one-step prediction of one point's z-displacement",
            head,
            "-" * len(head),
        ]
        for key, label in METHOD_LABELS.items():
            e = self.errors[key]
            paper = PAPER_TABLE_1.get(key)
            pm, ps = (f"{paper[0]:.4f}", f"{paper[1]:.4f}") if paper else ("-", "-")
            lines.append(
                f"{label:<28}{e.mean_abs_z_mm:>12.4f}{e.std_abs_z_mm:>10.4f}{pm:>10}{ps:>11}"
                f"{e.mean_norm_mm:>12.4f}{e.std_norm_mm:>10.4f}"
            )
        c = self.config
        lines += [
            "",
            f"ARX / physics-based: {self.ratio_arx_to_physics:.2f}x (paper: "
            f"{PAPER_TABLE_1['arx'][0] / PAPER_TABLE_1['physics'][0]:.2f}x); seed {self.seed}, "
            f"{c.n_steps} frames at {1 / c.dt_s:.3g} Hz, {self.n_states} states, pressure "
            f"amplitude {self.pressure_amplitude_kpa:.1f} kPa",
            f"The filter expects a z error of {self.physics_predicted_std_z_mm:.4f} mm (std), "
            f"i.e. {self.physics_predicted_std_z_mm * np.sqrt(2 / np.pi):.4f} mm mean absolute.",
        ]
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        """Everything but the time series, as JSON-ready builtins."""
        methods = {}
        for key, e in self.errors.items():
            entry: dict[str, Any] = {"label": METHOD_LABELS[key], **asdict(e)}
            paper = PAPER_TABLE_1.get(key)
            entry["paper_mean_mm"] = paper[0] if paper else None
            entry["paper_std_mm"] = paper[1] if paper else None
            methods[key] = entry
        c = self.config
        return {
            "config": asdict(c),
            "seed": self.seed,
            "methods": methods,
            "ratio_arx_to_physics": self.ratio_arx_to_physics,
            "paper_ratio_arx_to_physics": PAPER_TABLE_1["arx"][0] / PAPER_TABLE_1["physics"][0],
            "pressure_amplitude_kpa": self.pressure_amplitude_kpa,
            "model_scale": self.model_scale,
            "spectral_radius": self.spectral_radius,
            "static_z_per_kpa_mm": self.static_z_per_kpa_mm,
            "one_step_pole": self.one_step_pole,
            "physics_predicted_std_z_mm": self.physics_predicted_std_z_mm,
            "observed_index": self.observed_index,
            "observed_point_mm": [float(v) for v in self.observed_point_mm],
            "n_states": self.n_states,
            "n_steps": c.n_steps,
            "burn_in_steps": c.burn_in_steps,
            "truth_z_range_mm": [float(self.truth_mm[:, 2].min()),
                                 float(self.truth_mm[:, 2].max())],
            "assumptions": self.assumptions,
        }


def run_paper_simulation(config: PaperSimConfig | None = None, seed: int = 0) -> PaperSimResult:
    """Simulate the paper's Section 7.1 and score the three predictors.

    Parameters
    ----------
    config : PaperSimConfig or None
        Default :class:`PaperSimConfig()`.
    seed : int
        Seed of the pressure and measurement noise.

    Returns
    -------
    PaperSimResult
    """
    config = config or PaperSimConfig()
    pm = build_paper_model(config)
    N, L, obs = config.n_steps, config.n_landmarks, pm.observed
    gz = pm.static_z_per_kpa_mm
    if config.pressure_amplitude_kpa is not None:
        amplitude = config.pressure_amplitude_kpa
    elif abs(gz) > 1e-12:
        amplitude = config.motion_amplitude_mm / abs(gz)
    else:
        raise TrackingError("the observed point does not move under pressure; choose another "
                            "observed_landmark or give pressure_amplitude_kpa")
    rng = np.random.default_rng(seed)
    t = np.asarray(np.arange(N) * config.dt_s, dtype=np.float64)
    p = amplitude + amplitude * np.sin(2 * np.pi * config.pressure_frequency_hz * t)
    p_true = p + rng.normal(0.0, np.sqrt(config.pressure_noise_var_kpa2), N)
    # truth: xi_k = A xi_{k-1} + B (p_k + w_k), from the static state of the noisy p_0
    states = pm.model.simulate(p_true / pm.scale)
    y_true = states @ pm.H.T  # (N, 3L)
    y_meas = y_true + rng.normal(0.0, np.sqrt(config.measurement_noise_var_mm2), y_true.shape)

    kf = KalmanFilter(
        pm.A,
        pm.B_per_kpa,
        config.pressure_noise_var_kpa2,
        config.measurement_noise_var_mm2 * np.eye(3),
        pm.static_state(float(p[0])),
        config.initial_cov * np.eye(pm.A.shape[0]),
        landmark_rows={j: pm.H[3 * j : 3 * j + 3] for j in range(L)},
    )
    # run_filter's inputs[k] drives frame k -> k+1; the model's p_k drives frame k-1 -> k
    run = run_filter(kf, p[1:], y_meas.reshape(N, L, 3))
    rows = slice(3 * obs, 3 * obs + 3)
    h_z = pm.H[3 * obs + 2]
    predicted_std = float(np.sqrt(h_z @ kf.P_prior @ h_z))  # the last frame's prior
    physics = run.predicted_landmarks[:, obs, :]
    open_loop = pm.model.simulate(p / pm.scale) @ pm.H[rows].T
    arx_model = fit_arx(y_meas[:, rows], p, ArxConfig(order=config.arx_order, input_delay=0))
    arx = arx_model.predict_one_step(y_meas[:, rows], p)
    truth, measured = y_true[:, rows], y_meas[:, rows]

    k0 = config.burn_in_steps
    predictions = {"measurements": measured, "arx": arx, "physics": physics,
                   "open_loop": open_loop}
    errors = {key: MethodError.of(pred[k0:] - truth[k0:]) for key, pred in predictions.items()}
    return PaperSimResult(
        config=config,
        seed=int(seed),
        time_s=t,
        pressure_kpa=p,
        true_pressure_kpa=p_true,
        truth_mm=truth,
        measured_mm=measured,
        arx_mm=arx,
        physics_mm=physics,
        open_loop_mm=open_loop,
        errors=errors,
        pressure_amplitude_kpa=float(amplitude),
        model_scale=pm.scale,
        spectral_radius=pm.model.spectral_radius(),
        static_z_per_kpa_mm=gz,
        one_step_pole=config.eta2_s / (config.eta2_s + config.dt_s),
        physics_predicted_std_z_mm=predicted_std,
        observed_point_mm=pm.landmarks_mm[obs].copy(),
        observed_index=obs,
        n_states=pm.A.shape[0],
    )
