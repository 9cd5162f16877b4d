"""Patch geometry of the heart-wall model from landmark reference positions.

The model body (Fig. 5/6 of the paper) is a piece of heart wall under the intervention area:

- outer surface: a sphere (or plane) fitted to the landmark reference positions, its outward
  normal towards the cameras (oriented with a hint vector); traction-free;
- intervention area: the convex hull of the landmarks in the tangent plane of the fitted
  surface; its sides are the ruled surface swept by the surface normals along the hull
  border; landmarks on the hull border carry the Robin condition (paper, Sec. 5.2);
- inner wall: the parallel surface one wall thickness below (a concentric sphere); Neumann,
  loaded by the ventricular pressure;
- collocation points for the PDE inside the wall (and on its surfaces).

Choices where the paper is vague:

- Surface fit: the sphere ``z = kappa/2 |q|^2 + a x + b y + d`` in a principal-axes frame is
  linear in its coefficients and degrades gracefully to a plane (``kappa -> 0``) for a nearly
  flat patch, where a centre-radius fit is ill-posed. A sphere is exact for the validation
  against Lame's solution; a general quadric would fit a saddle, which a heart is not.
- Node layout: ``"paper"`` gives each landmark (projected on the fitted surface) plus its
  inner-wall twin, i.e. 2 L nodes and 12 L states, as in the paper. That layout has only two
  node layers through the wall, so the through-wall second derivative of a quadratic MLS fit
  is only determined by the curvature of the layers: on a flat patch it is singular and
  :func:`core.model.mls.shape_functions` raises. ``"refined"`` (default of the model) puts
  ``n_layers`` layers (default 4) of a triangular node grid over the hull (about
  ``target_columns`` per layer, plus nodes along the hull border), independently of the
  landmarks. The paper does not say how many nodes it used beyond the landmarks; with the
  paper layout the model is about 5 % off Lame's solution, with the default refined layout
  below 1 % (``benchmarks/model.py``).
- A landmark enters the model only through ``H = [0 Phi(x_ref)]``, so every point inside the
  patch (tangent coordinates inside the hull, depth within the wall, both with a small
  tolerance) can be observed without rebuilding.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, Delaunay, QhullError, cKDTree

from core.errors import ModelError
from core.model.mls import support_metrics

__all__ = [
    "LayoutConfig",
    "PatchGeometry",
    "SurfaceFit",
    "build_geometry",
    "fit_surface",
]

_FLAT_CURVATURE = 1e-7  # 1/mm: below this the fitted sphere is treated as a plane


@dataclass(frozen=True)
class LayoutConfig:
    """Placement of the model nodes and of the MLS supports.

    Attributes
    ----------
    n_layers : int
        Node layers through the wall, outer and inner surface included (refined layout).
    basis_order : int
        Order of the MLS basis, 2 or 3 (refined layout only; the paper layout, two layers,
        always uses 2). A cubic basis needs ``n_layers >= 4``.
    spacing_mm : float or None
        Node spacing along the surface (refined layout); None: from ``target_columns``.
    target_columns : int
        Nodes per layer aimed at when ``spacing_mm`` is None.
    support_neighbours : int
        A node's support along the surface reaches ``support_factor`` times the distance to
        its ``ceil(support_neighbours / n_layers)``-th nearest node column, so that about this
        many nodes cover a point.
    support_factor : float
        See ``support_neighbours``.
    paper_support_neighbours, paper_support_factor : int, float
        The same for the paper layout: with only two layers, larger supports are needed
        (Lame cap, 30 landmarks: 9 % error with the refined-layout values, 5 % with these;
        3 % with 60 and 2.0, at the price of a ten times worse conditioned K).
    normal_support_factor : float
        Support radius through the wall, in node-layer spacings (> 2, so that a support
        at the outer or inner surface reaches two more layers, as a quadratic needs). With
        two layers (paper layout) the support spans the whole wall; with more it does not:
        a support spanning the whole wall makes the field a global quadratic through the
        thickness, and then the tractions on both faces (pressure below, none above) cannot
        both be met and the bending response comes out wrong, even in sign.
    """

    n_layers: int = 4
    basis_order: int = 2
    spacing_mm: float | None = None
    target_columns: int = 30
    support_neighbours: int = 50
    support_factor: float = 1.3
    normal_support_factor: float = 3.2
    paper_support_neighbours: int = 50
    paper_support_factor: float = 1.6


@dataclass(frozen=True)
class SurfaceFit:
    """A sphere (or plane, ``curvature_per_mm == 0``) fitted to the outer surface.

    Local frame: origin on the surface, ``z`` along the outward normal there. The surface is
    ``z(s) = -kappa |s|^2 / (1 + sqrt(1 - kappa^2 |s|^2))`` over tangent coordinates ``s``;
    ``kappa > 0`` is convex towards the cameras (centre of the sphere inside the heart).

    Attributes
    ----------
    origin_world : (3,) float64, mm
    axes_world : (3, 3) float64
        Rows are the local x, y (tangent) and z (outward normal) axes in world coordinates.
    curvature_per_mm : float
        Signed curvature ``kappa = +-1/R``.
    rms_residual_mm : float
        RMS distance of the fitted points from the surface.
    """

    origin_world: NDArray[np.float64]
    axes_world: NDArray[np.float64]
    curvature_per_mm: float
    rms_residual_mm: float

    @property
    def radius_mm(self) -> float:
        """Sphere radius in mm (inf for a plane)."""
        k = abs(self.curvature_per_mm)
        return float("inf") if k == 0.0 else 1.0 / k

    def to_local(self, points_world: NDArray[np.float64]) -> NDArray[np.float64]:
        """World (N, 3) mm -> local (N, 3) mm."""
        return (np.asarray(points_world, dtype=float) - self.origin_world) @ self.axes_world.T

    def to_world(self, points_local: NDArray[np.float64]) -> NDArray[np.float64]:
        """Local (N, 3) mm -> world (N, 3) mm."""
        return np.asarray(points_local, dtype=float) @ self.axes_world + self.origin_world

    def height(self, tangent_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Local ``z`` of the surface over tangent coordinates (N, 2) mm -> (N,) mm."""
        k = self.curvature_per_mm
        r2 = np.sum(np.asarray(tangent_mm, dtype=float) ** 2, axis=-1)
        arg = 1.0 - k * k * r2
        if np.any(arg <= 0.0):
            raise ModelError("a point lies beyond the rim of the fitted sphere")
        return -k * r2 / (1.0 + np.sqrt(arg))

    def surface_points(self, tangent_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Surface points in world coordinates, (N, 2) mm -> (N, 3) mm."""
        s = np.asarray(tangent_mm, dtype=float)
        local = np.column_stack([s, self.height(s)])
        return self.to_world(local)

    def normals_local(self, tangent_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Outward unit normals in local coordinates at tangent coordinates (N, 2) mm."""
        s = np.asarray(tangent_mm, dtype=float)
        k = self.curvature_per_mm
        z = self.height(s)
        n = np.column_stack([k * s, k * z + 1.0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def normals(self, tangent_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Outward unit normals in world coordinates, (N, 2) mm -> (N, 3)."""
        return self.normals_local(tangent_mm) @ self.axes_world

    def project(
        self, points_world: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Shell coordinates of world points.

        Parameters
        ----------
        points_world : (N, 3) float64, mm

        Returns
        -------
        tangent_mm : (N, 2) float64, mm
            Tangent coordinates of the foot point on the surface (along the normal).
        depth_mm : (N,) float64, mm
            Depth below the outer surface (positive inside the wall).
        """
        q = self.to_local(np.atleast_2d(points_world))
        k = self.curvature_per_mm
        if k == 0.0:
            return q[:, :2].copy(), -q[:, 2]
        centre = np.array([0.0, 0.0, -1.0 / k])
        v = q - centre
        rad = np.linalg.norm(v, axis=1)
        if np.any(rad == 0.0):
            raise ModelError("a point lies at the centre of the fitted sphere")
        foot = centre + v / rad[:, None] / abs(k)
        depth = (1.0 / abs(k) - rad) * np.sign(k)
        return foot[:, :2], depth


def fit_surface(
    points_world: NDArray[np.float64], normal_hint: NDArray[np.float64]
) -> SurfaceFit:
    """Fit a sphere (plane for few or flat points) to landmark reference positions.

    Parameters
    ----------
    points_world : (L, 3) float64, mm
        Landmark reference positions, L >= 3 and not collinear.
    normal_hint : (3,) float64
        A direction roughly along the outward normal (towards the cameras).

    Returns
    -------
    SurfaceFit

    Raises
    ------
    ModelError
        Too few, collinear or non-finite points; a fit that is not a patch of a smooth wall.
    """
    pts = np.asarray(points_world, dtype=float)
    hint = np.asarray(normal_hint, dtype=float).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ModelError(f"reference positions must have shape (L, 3), got {pts.shape}")
    if pts.shape[0] < 3 or not np.all(np.isfinite(pts)):
        raise ModelError("need at least 3 finite landmark reference positions")
    if hint.shape != (3,) or not np.all(np.isfinite(hint)) or np.linalg.norm(hint) == 0:
        raise ModelError("normal_hint must be a finite, non-zero 3-vector")
    centroid = pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(pts - centroid, full_matrices=False)
    diameter = float(np.ptp((pts - centroid) @ vt[0]))
    if sv.shape[0] < 2 or sv[1] <= 1e-6 * max(sv[0], 1e-12):
        raise ModelError("landmark reference positions are collinear: no patch to model")
    e3 = vt[2] if vt.shape[0] > 2 else np.cross(vt[0], vt[1])
    if e3 @ hint < 0:
        e3 = -e3
    e1 = vt[0] - (vt[0] @ e3) * e3
    e1 /= np.linalg.norm(e1)
    axes = np.vstack([e1, np.cross(e3, e1), e3])
    q = (pts - centroid) @ axes.T
    plane = SurfaceFit(centroid, axes, 0.0, float(np.sqrt(np.mean(q[:, 2] ** 2))))
    if pts.shape[0] < 6:
        return plane
    design = np.column_stack([0.5 * np.sum(q**2, axis=1), q[:, 0], q[:, 1], np.ones(len(q))])
    coef, *_ = np.linalg.lstsq(design, q[:, 2], rcond=None)
    kp, a, b, d = coef
    if abs(kp) < _FLAT_CURVATURE:
        return plane
    centre = np.array([-a / kp, -b / kp, 1.0 / kp])
    r2 = centre @ centre - 2.0 * d / kp
    if r2 <= 0:
        return plane
    radius = float(np.sqrt(r2))
    if radius < 0.5 * diameter:
        raise ModelError(
            f"the landmarks fit a sphere of radius {radius:.1f} mm, less than half the patch "
            f"diameter ({diameter:.1f} mm): they do not look like a patch of the heart wall"
        )
    sigma = 1.0 if centre[2] < 0 else -1.0
    v = -centre
    foot = centre + v / np.linalg.norm(v) * radius
    n3 = sigma * (foot - centre) / radius
    if n3 @ np.array([0.0, 0.0, 1.0]) < 0:
        n3 = -n3
    f1 = np.array([1.0, 0.0, 0.0]) - n3[0] * n3
    f1 /= np.linalg.norm(f1)
    rot = np.vstack([f1, np.cross(n3, f1), n3])  # rows in PCA-local coordinates
    axes_new = rot @ axes
    origin_new = centroid + foot @ axes
    fit = SurfaceFit(origin_new, axes_new, sigma / radius, 0.0)
    _, depth = fit.project(pts)
    return SurfaceFit(origin_new, axes_new, sigma / radius, float(np.sqrt(np.mean(depth**2))))


@dataclass(frozen=True)
class PatchGeometry:
    """Nodes, boundary labels and collocation points of the model body.

    Attributes
    ----------
    surface : SurfaceFit
    wall_thickness_mm : float
    layout : {"paper", "refined"}
    hull_tangent_mm : (V, 2) float64, mm
        Convex hull of the landmarks in tangent coordinates, counter-clockwise.
    reference_positions_mm : (L, 3) float64, mm, world
        The landmark reference positions the patch was built from.
    border_landmarks : (B,) int
        Indices of the landmarks on the hull border (the Robin boundary).
    nodes_mm : (n, 3) float64, mm, world
    node_tangent_mm : (n, 2) float64, mm
    node_depth_mm : (n,) float64, mm
        Depth of each node below the outer surface (0 outer, thickness inner).
    node_normals : (n, 3) float64
        Outward normal of the outer surface above each node (world).
    is_outer, is_inner, is_side : (n,) bool
        Boundary labels: traction-free outer surface, pressure-loaded inner wall, Robin side.
        Edge nodes carry two labels.
    side_normals : (n, 3) float64
        Outward normal of the side surface at side nodes (zero elsewhere).
    pde_points_mm : (q, 3) float64, mm, world
        Points where the PDE is collocated (the nodes first, then extra points in the wall).
    support_metrics : (n, 3, 3) float64, 1/mm^2
        MLS support of each node.
    basis_order : int
        Order of the MLS basis (2 or 3).
    mesh : trimesh.Trimesh
        The intervention area on the outer surface (world, mm), normals outward.
    """

    surface: SurfaceFit
    wall_thickness_mm: float
    layout: str
    hull_tangent_mm: NDArray[np.float64]
    reference_positions_mm: NDArray[np.float64]
    border_landmarks: NDArray[np.int64]
    nodes_mm: NDArray[np.float64]
    node_tangent_mm: NDArray[np.float64]
    node_depth_mm: NDArray[np.float64]
    node_normals: NDArray[np.float64]
    is_outer: NDArray[np.bool_]
    is_inner: NDArray[np.bool_]
    is_side: NDArray[np.bool_]
    side_normals: NDArray[np.float64]
    pde_points_mm: NDArray[np.float64]
    support_metrics: NDArray[np.float64]
    basis_order: int
    mesh: trimesh.Trimesh = field(repr=False)

    @property
    def n_nodes(self) -> int:
        """Number of model nodes."""
        return int(self.nodes_mm.shape[0])

    def contains(
        self, points_world: NDArray[np.float64], *, tolerance_mm: float = 2.0
    ) -> NDArray[np.bool_]:
        """Whether points lie inside the patch (within ``tolerance_mm``).

        Parameters
        ----------
        points_world : (N, 3) float64, mm
        tolerance_mm : float
            Allowed distance outside the hull (along the surface) and above the outer
            surface or below the inner wall.

        Returns
        -------
        (N,) bool
        """
        tangent, depth = self.surface.project(np.atleast_2d(points_world))
        inside_hull = _hull_distance(self.hull_tangent_mm, tangent) <= tolerance_mm
        inside_wall = (depth >= -tolerance_mm) & (depth <= self.wall_thickness_mm + tolerance_mm)
        return inside_hull & inside_wall


def _hull_edges(hull: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """Edge start points and outward unit normals of a CCW polygon."""
    start = hull
    edge = np.roll(hull, -1, axis=0) - hull
    normal = np.column_stack([edge[:, 1], -edge[:, 0]])
    return start, normal / np.linalg.norm(normal, axis=1, keepdims=True)


def _hull_distance(hull: NDArray[np.float64], pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Largest signed distance to the hull's edge lines (<= 0 inside), (N,) mm."""
    start, normal = _hull_edges(hull)
    return np.max(np.einsum("ea,nea->ne", normal, pts[:, None, :] - start[None]), axis=1)


def _border_normals(
    hull: NDArray[np.float64], pts: NDArray[np.float64], tol: float
) -> NDArray[np.float64]:
    """Outward 2D normals of the hull at border points (mean of the touching edges)."""
    start, normal = _hull_edges(hull)
    dist = np.einsum("ea,nea->ne", normal, pts[:, None, :] - start[None])
    active = dist >= -tol
    out = active.astype(float) @ normal
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(norm > 0, norm, 1.0)


def _lattice(hull: NDArray[np.float64], spacing: float) -> NDArray[np.float64]:
    """Triangular lattice strictly inside the hull plus points along its border."""
    lo, hi = hull.min(axis=0), hull.max(axis=0)
    dy = spacing * np.sqrt(3.0) / 2.0
    rows = np.arange(lo[1] - dy, hi[1] + dy, dy)
    pts = []
    for i, y in enumerate(rows):
        xs = np.arange(lo[0] - spacing, hi[0] + spacing, spacing) + (0.5 * spacing) * (i % 2)
        pts.append(np.column_stack([xs, np.full_like(xs, y)]))
    grid = np.vstack(pts)
    grid = grid[_hull_distance(hull, grid) <= -0.5 * spacing]
    border = []
    nxt = np.roll(hull, -1, axis=0)
    for p0, p1 in zip(hull, nxt, strict=True):
        k = max(1, int(np.ceil(np.linalg.norm(p1 - p0) / spacing)))
        t = np.arange(k)[:, None] / k
        border.append(p0 + t * (p1 - p0))
    return np.vstack([np.vstack(border), grid])


def _oriented_mesh(
    surface: SurfaceFit, columns: NDArray[np.float64], tri: NDArray[np.int64]
) -> trimesh.Trimesh:
    a, b, c = columns[tri[:, 0]], columns[tri[:, 1]], columns[tri[:, 2]]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    faces = np.where(area2[:, None] < 0, tri[:, ::-1], tri)
    faces = faces[np.abs(area2) > 1e-12 * np.max(np.abs(area2))]
    return trimesh.Trimesh(surface.surface_points(columns), faces, process=False)


def build_geometry(
    reference_positions_mm: NDArray[np.float64],
    *,
    normal_hint: NDArray[np.float64],
    wall_thickness_mm: float = 10.0,
    layout: Literal["paper", "refined"] = "refined",
    config: LayoutConfig | None = None,
) -> PatchGeometry:
    """Build the model body from landmark reference positions.

    Parameters
    ----------
    reference_positions_mm : (L, 3) float64, mm, world
        Landmark reference positions (means over the initialization window), L >= 3.
    normal_hint : (3,) float64
        Roughly the outward normal (towards the cameras).
    wall_thickness_mm : float
        Distance from the outer surface to the inner wall, mm.
    layout : {"paper", "refined"}
        ``"paper"``: each landmark and its inner-wall twin; ``"refined"``: a node grid of
        ``config.n_layers`` layers over the hull.
    config : LayoutConfig or None

    Returns
    -------
    PatchGeometry

    Raises
    ------
    ModelError
        Degenerate landmarks (collinear, coincident), a wall thicker than the sphere radius,
        or an unknown layout.
    """
    cfg = config or LayoutConfig()
    if not np.isfinite(wall_thickness_mm) or wall_thickness_mm <= 0:
        raise ModelError(f"wall_thickness_mm must be positive, got {wall_thickness_mm}")
    if layout not in ("paper", "refined"):
        raise ModelError(f"layout must be 'paper' or 'refined', got {layout!r}")
    if cfg.n_layers < 2 or cfg.normal_support_factor <= 2.0:
        raise ModelError("LayoutConfig needs n_layers >= 2 and normal_support_factor > 2")
    ref = np.asarray(reference_positions_mm, dtype=float)
    surface = fit_surface(ref, normal_hint)
    if surface.curvature_per_mm > 0 and surface.radius_mm <= 1.5 * wall_thickness_mm:
        raise ModelError(
            f"the fitted surface radius ({surface.radius_mm:.1f} mm) is not much larger than "
            f"the wall thickness ({wall_thickness_mm} mm): the inner wall degenerates"
        )
    tangent_lm, _ = surface.project(ref)
    try:
        hull_idx = ConvexHull(tangent_lm).vertices
    except QhullError as exc:
        raise ModelError(f"the landmarks span no area in the tangent plane: {exc}") from exc
    hull = tangent_lm[hull_idx]
    extent = float(np.max(np.ptp(tangent_lm, axis=0)))
    tol = 1e-3 * extent
    on_border = _hull_distance(hull, tangent_lm) >= -tol
    border_landmarks = np.flatnonzero(on_border)

    if layout == "paper":
        if len(cKDTree(tangent_lm).query_pairs(1e-6 * extent)) > 0:
            raise ModelError("two landmarks coincide: the paper layout needs distinct ones")
        columns = tangent_lm
        col_border = on_border
        depths = np.array([0.0, wall_thickness_mm])
    else:
        area = ConvexHull(hull).volume
        spacing = cfg.spacing_mm or float(np.sqrt(area / cfg.target_columns))
        columns = _lattice(hull, spacing)
        col_border = _hull_distance(hull, columns) >= -tol
        depths = np.linspace(0.0, wall_thickness_mm, cfg.n_layers)

    n_col, n_lay = columns.shape[0], depths.shape[0]
    col_normals = surface.normals(columns)
    col_surface = surface.surface_points(columns)
    col_side2d = _border_normals(hull, columns, tol)
    side_dir = col_side2d @ surface.axes_world[:2]
    side_dir -= np.sum(side_dir * col_normals, axis=1, keepdims=True) * col_normals
    norm = np.linalg.norm(side_dir, axis=1, keepdims=True)
    side_dir = np.where(col_border[:, None], side_dir / np.where(norm > 0, norm, 1.0), 0.0)

    # Nodes: layer-major (all columns of layer 0 first).
    col_idx = np.tile(np.arange(n_col), n_lay)
    depth = np.repeat(depths, n_col)
    nodes = col_surface[col_idx] - depth[:, None] * col_normals[col_idx]
    is_outer = depth == 0.0
    is_inner = depth == depths[-1]
    is_side = col_border[col_idx]

    # Supports: tangential radius from the column spacing, normal radius spanning the wall.
    layer_spacing = wall_thickness_mm / (n_lay - 1)
    layers_covered = min(n_lay, int(np.floor(cfg.normal_support_factor)) + 1)
    paper = layout == "paper"
    neighbours = cfg.paper_support_neighbours if paper else cfg.support_neighbours
    factor = cfg.paper_support_factor if paper else cfg.support_factor
    k = min(n_col - 1, max(6, int(np.ceil(neighbours / layers_covered))))
    dist, _ = cKDTree(columns).query(columns, k=k + 1)
    rt_col = factor * dist[:, -1]
    metrics = support_metrics(
        col_normals[col_idx], rt_col[col_idx], cfg.normal_support_factor * layer_spacing
    )

    # PDE points: nodes, mid-layers below every column, triangle centroids at every level.
    tri = Delaunay(columns).simplices
    levels = np.unique(np.concatenate([depths, 0.5 * (depths[1:] + depths[:-1])]))
    mids = 0.5 * (depths[1:] + depths[:-1])
    extra = [
        col_surface[np.tile(np.arange(n_col), len(mids))]
        - np.repeat(mids, n_col)[:, None] * col_normals[np.tile(np.arange(n_col), len(mids))]
    ]
    cent = columns[tri].mean(axis=1)
    cent_surface, cent_normals = surface.surface_points(cent), surface.normals(cent)
    for lev in levels:
        extra.append(cent_surface - lev * cent_normals)
    pde_points = np.vstack([nodes, *extra])

    return PatchGeometry(
        surface=surface,
        wall_thickness_mm=float(wall_thickness_mm),
        layout=layout,
        hull_tangent_mm=hull,
        reference_positions_mm=ref.copy(),
        border_landmarks=border_landmarks,
        nodes_mm=nodes,
        node_tangent_mm=columns[col_idx],
        node_depth_mm=depth,
        node_normals=col_normals[col_idx],
        is_outer=is_outer,
        is_inner=is_inner,
        is_side=is_side,
        side_normals=np.where(is_side[:, None], side_dir[col_idx], 0.0),
        pde_points_mm=pde_points,
        support_metrics=metrics,
        basis_order=2 if layout == "paper" else cfg.basis_order,
        mesh=_oriented_mesh(surface, columns, tri),
    )

