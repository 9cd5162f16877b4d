"""Physical parameters of the heart-wall model: ``theta = [E, nu, rho, eta1, eta2, alpha, beta]``.

Units follow the project: mm, s, kg, so stress is in kPa (1 kg/(mm s^2) = 1 kPa).

``alpha`` and ``beta`` weight the two terms of the homogeneous Robin condition
``alpha N sigma + beta u = 0`` (elastic foundation, ``R = I``). Only their ratio, the
foundation stiffness ``k = beta / alpha`` (kPa/mm), enters the solution: the model always uses
the Robin rows normalized as ``N sigma + k u = 0``, so that their least-squares weight does not
depend on ``alpha``. Identification therefore fixes ``alpha`` and estimates ``beta``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from core.errors import ModelError

__all__ = ["PARAM_BOUNDS", "PARAM_NAMES", "MaterialParams"]

PARAM_NAMES: tuple[str, ...] = ("E_kpa", "nu", "rho_kg_mm3", "eta1", "eta2", "alpha", "beta")
"""Parameter names in the paper's order of ``theta``."""

PARAM_BOUNDS: dict[str, tuple[float, float]] = {
    "E_kpa": (1.0, 2000.0),
    "nu": (0.0, 0.49),
    "rho_kg_mm3": (1e-7, 1e-5),
    "eta1": (0.0, 100.0),
    "eta2": (0.0, 1.0),
    "alpha": (1e-3, 1e3),
    "beta": (1e-2, 1e3),
}
"""Physical bounds (inclusive) of every parameter, in the units of :class:`MaterialParams`.

``nu`` stops at 0.49: at 0.5 the material is incompressible and the Lame constant ``lambda``
is infinite (a displacement formulation locks).
"""


@dataclass(frozen=True)
class MaterialParams:
    """Material and boundary parameters of the model.

    Attributes
    ----------
    E_kpa : float
        Young's modulus, kPa (myocardium: tens of kPa).
    nu : float
        Poisson's ratio, dimensionless, in [0, 0.49].
    rho_kg_mm3 : float
        Density, kg/mm^3 (tissue: 1.06e-6).
    eta1 : float
        Mass-proportional Rayleigh damping, 1/s.
    eta2 : float
        Stiffness-proportional Rayleigh damping (Kelvin-Voigt retardation time), s.
    alpha : float
        Weight of the traction term of the Robin condition, dimensionless.
    beta : float
        Weight of the displacement term of the Robin condition, kPa/mm; ``beta / alpha`` is
        the stiffness of the elastic foundation on the patch's sides.
    """

    E_kpa: float = 30.0
    nu: float = 0.45
    rho_kg_mm3: float = 1.06e-6
    eta1: float = 0.0
    eta2: float = 0.02
    alpha: float = 1.0
    beta: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = PARAM_BOUNDS[f.name]
            if not np.isfinite(value) or value < lo or value > hi:
                raise ModelError(
                    f"MaterialParams.{f.name} = {value} is outside its physical bounds "
                    f"[{lo}, {hi}]"
                )

    @property
    def foundation_stiffness_kpa_per_mm(self) -> float:
        """``k = beta / alpha``, kPa/mm: the only identifiable Robin combination."""
        return self.beta / self.alpha

    @property
    def lame_lambda_kpa(self) -> float:
        """First Lame constant, kPa."""
        return self.E_kpa * self.nu / ((1.0 + self.nu) * (1.0 - 2.0 * self.nu))

    @property
    def shear_modulus_kpa(self) -> float:
        """Second Lame constant (shear modulus), kPa."""
        return self.E_kpa / (2.0 * (1.0 + self.nu))

    def as_array(self) -> np.ndarray:
        """``theta`` as a (7,) float64 array in :data:`PARAM_NAMES` order."""
        return np.array([getattr(self, n) for n in PARAM_NAMES], dtype=float)

    @classmethod
    def from_array(cls, theta: np.ndarray) -> MaterialParams:
        """Inverse of :meth:`as_array`."""
        values = np.asarray(theta, dtype=float).reshape(-1)
        if values.shape != (len(PARAM_NAMES),):
            raise ModelError(f"theta must have {len(PARAM_NAMES)} entries, got {values.shape}")
        return cls(**{n: float(v) for n, v in zip(PARAM_NAMES, values, strict=True)})

    def replace(self, **changes: float) -> MaterialParams:
        """A copy with some fields changed (validated)."""
        return replace(self, **changes)
