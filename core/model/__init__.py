"""core.model: the physical heart-surface model.

Patch geometry from landmark reference positions (:mod:`~core.model.geometry`), MLS shape
functions (:mod:`~core.model.mls`), the weak form of linear elastodynamics on the MLS space
(:mod:`~core.model.galerkin`, default) or the paper's least-squares collocation
(:mod:`~core.model.collocation`), the implicit-Euler state space ``(A, B, H)``
(:mod:`~core.model.state_space`), validation against exact elasticity
(:mod:`~core.model.validation`) and parameter identification
(:mod:`~core.model.identification`). Pure numerics: no images, no I/O.
"""

from core.model.collocation import (
    CollocationConfig,
    CollocationSystem,
    ReducedMatrices,
    material_matrix,
)
from core.model.galerkin import GalerkinConfig, GalerkinSystem
from core.model.geometry import LayoutConfig, PatchGeometry, SurfaceFit, build_geometry
from core.model.identification import (
    IdentificationConfig,
    IdentificationResult,
    identify_parameters,
)
from core.model.mls import ShapeFunctions, shape_functions, support_metrics
from core.model.params import PARAM_BOUNDS, PARAM_NAMES, MaterialParams
from core.model.reduction import ReducedHeartModel, reduce_model, response_basis
from core.model.state_space import HeartModel, discretize

__all__ = [
    "PARAM_BOUNDS",
    "PARAM_NAMES",
    "CollocationConfig",
    "CollocationSystem",
    "GalerkinConfig",
    "GalerkinSystem",
    "HeartModel",
    "IdentificationConfig",
    "IdentificationResult",
    "LayoutConfig",
    "MaterialParams",
    "PatchGeometry",
    "ReducedHeartModel",
    "ReducedMatrices",
    "ShapeFunctions",
    "SurfaceFit",
    "build_geometry",
    "discretize",
    "identify_parameters",
    "material_matrix",
    "reduce_model",
    "response_basis",
    "shape_functions",
    "support_metrics",
]
