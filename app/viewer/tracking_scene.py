"""The tracking session in the 3D view: estimates, their ellipsoids, the patch, the nodes.

All nodes live below ``/tracking``:

- ``estimates``: one translucent sphere per landmark at its estimate, coloured by state;
- ``ellipsoids``: the estimates' 3-sigma ellipsoids (translucent, per-axis scaled spheres);
- ``patch``: the convex-hull patch of the model, moved and coloured by the landmarks'
  displacement (:func:`app.viewer.tracking_view.idw_displacement`), on a colour scale
  ``0 .. colour_max_mm`` that grows with the largest displacement seen, in
  :data:`PATCH_BANDS` bands (one mesh each, updated in place every frame);
- ``nodes``: the model nodes at their reference positions (a toggle).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import trimesh
import viser

from app.viewer.scene import unit_sphere
from app.viewer.tracking_view import (
    STATE_COLORS_RGB,
    band_colors,
    displacement_bands,
    ellipsoid_axes,
    idw_displacement,
)
from core.tracking.history import FrameRecord

ROOT = "/tracking"

#: Colour bands of the patch's displacement (``0 .. colour_max_mm``).
PATCH_BANDS = 12

#: Loop subdivisions of the hull drawn as the patch (each splits a triangle in four): the
#: bands follow the displacement more finely. One, not two: a software-rendered browser's
#: frame time grows with the triangles it draws (the sample's patch: 288, not 1,152).
PATCH_SUBDIVISIONS = 1


class TrackingScene:
    """Scene nodes of one tracking session.

    Parameters
    ----------
    scene : viser.SceneApi
        Where to draw.
    mesh : trimesh.Trimesh
        The patch (world, mm) at the reference configuration.
    nodes_mm : (n, 3) float64, mm
        Model nodes, world.
    radius_mm : float
        Radius of the estimate spheres, mm (translucent, so that the true markers, drawn
        smaller, show through).
    on_click : callable (landmark id, event) -> None, optional
        Called when an estimate's sphere is clicked.
    """

    def __init__(self, scene: viser.SceneApi, mesh: trimesh.Trimesh, nodes_mm: np.ndarray,
                 radius_mm: float, *,
                 on_click: Callable[[int, viser.SceneNodePointerEvent], None] | None = None
                 ) -> None:
        self.scene = scene
        self.on_click = on_click
        self.ids = np.zeros(0, np.int64)
        shown = mesh
        for _ in range(PATCH_SUBDIVISIONS):
            shown = shown.subdivide()
        self.vertices_mm = np.asarray(shown.vertices, np.float64)
        self.faces = np.asarray(shown.faces, np.uint32)
        self.radius_mm = float(radius_mm)
        self.colour_max_mm = 1.0
        self._sphere = unit_sphere()
        self._estimates: viser.BatchedMeshHandle | None = None
        self._ellipsoids: viser.BatchedMeshHandle | None = None
        self._bands: list[viser.MeshHandle] = []
        self._nodes = scene.add_point_cloud(
            f"{ROOT}/nodes", np.asarray(nodes_mm, np.float32), colors=(40, 40, 40),
            point_size=max(0.4 * self.radius_mm, 0.3), point_shape="circle",
            precision="float32", visible=False)

    def _batched(self, name: str, n: int, opacity: float | None) -> viser.BatchedMeshHandle:
        return self.scene.add_batched_meshes_simple(
            f"{ROOT}/{name}", *self._sphere,
            batched_wxyzs=np.tile(np.array([1.0, 0, 0, 0], np.float32), (n, 1)),
            batched_positions=np.zeros((n, 3), np.float32),
            batched_scales=np.ones((n, 3), np.float32),
            batched_colors=np.full((n, 3), 200, np.uint8), opacity=opacity, lod="off",
            cast_shadow=False, receive_shadow=False)

    def update(self, record: FrameRecord | None, states: Sequence[str],
               references_mm: np.ndarray, *, show_nodes: bool, show_ellipsoids: bool) -> None:
        """Show one frame (None: hide the estimates and show the patch at rest).

        Parameters
        ----------
        record : FrameRecord or None
            The frame's estimates (L, 3) mm and covariances (L, 3, 3) mm^2.
        states : sequence of str
            Each landmark's state (a key of :data:`STATE_COLORS_RGB`).
        references_mm : (L, 3) float64, mm
            The landmarks' reference positions (for the displacement).
        """
        self._nodes.visible = show_nodes
        L = 0 if record is None else len(record.landmark_id)
        if record is None or L == 0:
            for h in (self._estimates, self._ellipsoids):
                if h is not None:
                    h.visible = False
            self._show_patch(np.zeros_like(self.vertices_mm))
            return
        est = np.asarray(record.estimate, np.float64)
        ok = np.all(np.isfinite(est), axis=1)
        pos = np.where(ok[:, None], est, 0.0).astype(np.float32)
        colors = np.array([STATE_COLORS_RGB.get(s, (200, 200, 200)) for s in states],
                          np.uint8).reshape(-1, 3)
        if self._estimates is None or len(self._estimates.batched_positions) != L:
            if self._estimates is not None:
                self._estimates.remove()
            self._estimates = self._batched("estimates", L, 0.6)
            self._estimates.on_click(self._clicked)
        h = self._estimates
        self.ids = np.asarray(record.landmark_id, np.int64).copy()
        h.batched_positions = pos
        h.batched_scales = np.repeat(np.where(ok, self.radius_mm, 0.0)[:, None], 3,
                                     axis=1).astype(np.float32)
        h.batched_colors = colors
        h.visible = True
        if show_ellipsoids:
            wxyz, axes = ellipsoid_axes(record.estimate_cov)
            axes = np.where(ok[:, None] & np.isfinite(axes), axes, 0.0)
            if self._ellipsoids is None or len(self._ellipsoids.batched_positions) != L:
                if self._ellipsoids is not None:
                    self._ellipsoids.remove()
                self._ellipsoids = self._batched("ellipsoids", L, 0.25)
            e = self._ellipsoids
            e.batched_positions = pos
            e.batched_wxyzs = np.nan_to_num(wxyz).astype(np.float32)
            e.batched_scales = axes.astype(np.float32)
            e.batched_colors = colors
            e.visible = True
        elif self._ellipsoids is not None:
            self._ellipsoids.visible = False
        disp = est - np.asarray(references_mm, np.float64).reshape(-1, 3)
        self._show_patch(idw_displacement(self.vertices_mm, references_mm, disp))

    def _clicked(self, event: viser.SceneNodePointerEvent) -> None:
        i = event.instance_index
        if self.on_click is not None and i is not None and 0 <= i < len(self.ids):
            self.on_click(int(self.ids[i]), event)

    def _show_patch(self, vertex_disp_mm: np.ndarray) -> None:
        mag = np.linalg.norm(vertex_disp_mm, axis=1)
        if mag.size and np.isfinite(mag).any():
            self.colour_max_mm = max(self.colour_max_mm, float(np.nanmax(mag)))
        bands = displacement_bands(self.vertices_mm + np.nan_to_num(vertex_disp_mm),
                                   self.faces, mag, self.colour_max_mm, PATCH_BANDS)
        if not self._bands:
            colors = band_colors(PATCH_BANDS)
            self._bands = [
                self.scene.add_mesh_simple(
                    f"{ROOT}/patch/band{b}", v, f, color=colors[b],
                    side="double", cast_shadow=False, receive_shadow=False,
                    visible=len(f) > 0)
                for b, (v, f) in enumerate(bands)]
            return
        for h, (v, f) in zip(self._bands, bands, strict=True):
            if len(f) == 0:  # keep the last geometry, hidden
                if h.visible:
                    h.visible = False
                continue
            h.vertices = v
            if len(f) != len(h.faces) or not np.array_equal(f, h.faces):
                h.faces = f
            if not h.visible:
                h.visible = True

    def remove(self) -> None:
        """Remove every node of the session from the scene."""
        self.scene.remove_by_name(ROOT)
