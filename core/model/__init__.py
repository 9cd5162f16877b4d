"""core.model: the physical heart-surface model.

Patch geometry from landmark reference positions, MLS shape functions, weighted
least-squares collocation of linear elastodynamics with Neumann (pressure) and Robin
(elastic foundation) boundaries, the implicit-Euler state space ``(A, B, H)``, validation
against exact elasticity, and parameter identification. Pure numerics: no images, no I/O.
"""

from core.model.collocation import (
    CollocationConfig,
    CollocationSystem,
    ReducedMatrices,
    material_matrix,
)
from core.model.geometry import LayoutConfig, PatchGeometry, SurfaceFit, build_geometry
from core.model.mls import ShapeFunctions, shape_functions, support_metrics
from core.model.params import PARAM_BOUNDS, PARAM_NAMES, MaterialParams
from core.model.state_space import HeartModel

__all__ = [
    "PARAM_BOUNDS",
    "PARAM_NAMES",
    "CollocationConfig",
    "CollocationSystem",
    "HeartModel",
    "LayoutConfig",
    "MaterialParams",
    "PatchGeometry",
    "ReducedMatrices",
    "ShapeFunctions",
    "SurfaceFit",
    "build_geometry",
    "material_matrix",
    "shape_functions",
    "support_metrics",
]
