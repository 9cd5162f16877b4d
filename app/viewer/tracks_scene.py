"""3D point tracks in the 3D view: the input's points, their paths, a view of them.

A tracks file (:mod:`core.data.tracks`) has no cameras, so the app shows no frusta and no
images; what it draws instead lies below ``/input``:

- ``points``: the input's measured position of each point on the frame shown, a small
  opaque sphere (blue, :data:`MEASURED_RGB`); a measurement an occlusion withholds from the
  tracker is drawn hollow-looking grey-red (:data:`WITHHELD_RGB`), so that the estimate
  bridging it can be judged against it;
- ``paths``: each point's whole path over the input (thin lines), the motion at a glance;
- ``labels``: "point N" beside each point (the input's ids);
- ``grid``: a millimetre grid behind the points, on their plane.

The view (:func:`tracks_overview`): the coordinates are a camera's (a rig's measurements
come in the frame of one of its cameras), so the scene's up is the points' plane normal
turned towards the coordinates' origin (where that camera is,
:func:`core.tracking.tracks_session.normal_hint_from_points`) and "up in the image" is -y
(OpenCV convention); the viewer looks at the points from 50 degrees above their plane, so
that the depth motion (usually the largest) shows.
"""

from __future__ import annotations

import math

import numpy as np
import viser

from app.viewer.geometry import Overview, close_view
from app.viewer.scene import VIEW_FOV_RAD, unit_sphere
from core.data.tracks import PointTracks
from core.tracking.tracks_session import normal_hint_from_points

ROOT = "/input"
MEASURED_RGB = (28, 79, 160)
WITHHELD_RGB = (200, 40, 40)
PATH_RGB = (120, 140, 180)
MEASURED_RADIUS = 0.07
"""Radius of a measured point's sphere, a share of the points' smallest spacing (the
tracker's estimates are drawn at :data:`ESTIMATE_RADIUS`, translucent around them)."""
ESTIMATE_RADIUS = 0.12
NO_IMAGES_TEXT = "**No camera images**: the input is 3D point tracks (`{name}`)."


def rest_points(tracks: PointTracks) -> np.ndarray:
    """(M, 3) float64, mm: each point's mean position over the frames it was measured."""
    with np.errstate(invalid="ignore"):
        return np.nanmean(np.asarray(tracks.positions, np.float64), axis=0)


def point_spacing_mm(points_mm: np.ndarray) -> float:
    """The smallest distance between two of ``points_mm`` (M, 3) mm (1 mm for one point)."""
    P = np.asarray(points_mm, np.float64).reshape(-1, 3)
    if len(P) < 2:
        return 1.0
    d = np.linalg.norm(P[:, None] - P[None], axis=2)
    return float(np.min(d[np.triu_indices(len(P), 1)]))


def tracks_overview(tracks: PointTracks, *, elevation_rad: float = math.radians(50.0)
                    ) -> Overview:
    """A viewer pose for point tracks (see the module docstring).

    Returns
    -------
    Overview
        ``target`` and ``look_at`` the points' centre; ``distance_mm`` ten times their
        largest distance from it (the scene's scale); ``position`` just far enough for every
        point's path to fit in view.
    """
    rest = rest_points(tracks)
    centre = rest.mean(axis=0)
    up = normal_hint_from_points(rest)
    image_up = np.array([0.0, -1.0, 0.0]) - (-up[1]) * up
    if np.linalg.norm(image_up) < 1e-6:
        image_up = np.cross(up, [1.0, 0.0, 0.0])
    image_up /= np.linalg.norm(image_up)
    pos = np.asarray(tracks.positions, np.float64).reshape(-1, 3)
    pos = pos[np.all(np.isfinite(pos), axis=1)]
    reach = float(np.max(np.linalg.norm(pos - centre, axis=1))) if len(pos) else 1.0
    base = Overview(position=centre + 10.0 * reach * up, look_at=centre, target=centre,
                    up=up, image_up=image_up, distance_mm=10.0 * max(reach, 1e-3))
    position, look_at = close_view(base, pos, fov_rad=VIEW_FOV_RAD,
                                   elevation_rad=elevation_rad, margin=1.15)
    return Overview(position=position, look_at=look_at, target=centre, up=up,
                    image_up=image_up, distance_mm=base.distance_mm)


def tracks_summary_md(tracks: PointTracks, fps_note: str = "") -> str:
    """The Recording folder's table for a tracks file."""
    name = tracks.source.name if tracks.source is not None else "point tracks"
    ids = ", ".join(str(int(i)) for i in tracks.point_id)
    share = float(tracks.measured.mean())
    T = tracks.frame_count
    return "\n".join([
        f"**{name}** (3D point tracks)",
        "",
        "| | |",
        "|---|---|",
        f"| frames | {T} at {tracks.fps:g} fps{fps_note} ({T / tracks.fps:.1f} s) |",
        f"| points | {tracks.point_count} (ids {ids}) |",
        f"| measured | {100 * share:.1f} % of point-frames |",
        "| cameras | none (no images) |",
        "| pressure | none (the latent load drives the model) |",
    ])


class TracksScene:
    """Scene nodes of one tracks input (see the module docstring).

    Parameters
    ----------
    scene : viser.SceneApi
        Where to draw.
    tracks : PointTracks
        The input.
    """

    def __init__(self, scene: viser.SceneApi, tracks: PointTracks) -> None:
        self.scene = scene
        self.tracks = tracks
        self.view = tracks_overview(tracks)
        rest = rest_points(tracks)
        M = tracks.point_count
        self.radius_mm = MEASURED_RADIUS * point_spacing_mm(rest)
        self._offset = 1.6 * self.radius_mm * np.asarray(self.view.image_up)
        scene.set_up_direction(np.asarray(self.view.up, np.float64))
        P = np.asarray(tracks.positions, np.float64)
        segs = []
        for m in range(M):
            p = P[:, m]
            ok = np.all(np.isfinite(p[:-1]), axis=1) & np.all(np.isfinite(p[1:]), axis=1)
            segs.append(np.stack([p[:-1][ok], p[1:][ok]], axis=1))
        lines = np.concatenate(segs).astype(np.float32) if segs else np.zeros((0, 2, 3),
                                                                              np.float32)
        if len(lines):
            self._paths: viser.LineSegmentsHandle | None = scene.add_line_segments(
                f"{ROOT}/paths", lines, colors=PATH_RGB, thickness=1.0,
                thickness_units="screen")
        else:
            self._paths = None
        spread = float(np.max(np.linalg.norm(rest - rest.mean(axis=0), axis=1)))
        extent = max(4.0 * spread, 10.0)
        scene.add_grid(f"{ROOT}/grid", width=extent, height=extent, cell_size=1.0,
                       section_size=5.0, cell_color=(225, 225, 225),
                       section_color=(175, 175, 175), plane="xy",
                       wxyz=_wxyz_z_to(np.asarray(self.view.up)),
                       position=rest.mean(axis=0) - 1.5 * np.asarray(self.view.up)
                       * max(np.abs((rest - rest.mean(axis=0)) @ self.view.up).max(), 1.0))
        verts, faces = unit_sphere(self.radius_mm)
        self._points = scene.add_batched_meshes_simple(
            f"{ROOT}/points", verts, faces,
            batched_wxyzs=np.tile(np.array([1.0, 0, 0, 0], np.float32), (M, 1)),
            batched_positions=np.where(np.isfinite(rest), rest, 0.0).astype(np.float32),
            batched_colors=np.tile(np.array(MEASURED_RGB, np.uint8), (M, 1)), lod="off")
        self._labels = [scene.add_label(f"{ROOT}/labels/{int(i)}", f"point {int(i)}",
                                        position=tuple(rest[m] + self._offset))
                        for m, i in enumerate(tracks.point_id)]
        self.shown_withheld = np.zeros(M, bool)

    def update(self, positions_mm: np.ndarray, withheld: np.ndarray | None = None) -> None:
        """Show the input's positions of one frame.

        Parameters
        ----------
        positions_mm : (M, 3) float64, mm
            NaN where the point was not measured (hidden).
        withheld : (M,) bool, optional
            Measurements an occlusion withholds from the tracker (drawn in
            :data:`WITHHELD_RGB`).
        """
        P = np.asarray(positions_mm, np.float64).reshape(-1, 3)
        ok = np.all(np.isfinite(P), axis=1)
        w = (np.zeros(len(P), bool) if withheld is None
             else np.asarray(withheld, bool).reshape(-1))
        self._points.batched_positions = np.where(ok[:, None], P, 0.0).astype(np.float32)
        self._points.batched_scales = np.where(ok, 1.0, 0.0).astype(np.float32)
        if not np.array_equal(w, self.shown_withheld):
            self._points.batched_colors = np.where(
                w[:, None], np.array(WITHHELD_RGB, np.uint8),
                np.array(MEASURED_RGB, np.uint8)).astype(np.uint8)
            self.shown_withheld = w.copy()
        for m, label in enumerate(self._labels):
            if ok[m]:
                label.position = tuple(P[m] + self._offset)

    def remove(self) -> None:
        """Remove every node of this input from the scene."""
        self.scene.remove_by_name(ROOT)


def _wxyz_z_to(direction: np.ndarray) -> np.ndarray:
    """(4,) quaternion (scalar first) turning +z onto the unit ``direction``."""
    z = np.array([0.0, 0.0, 1.0])
    d = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    axis = np.cross(z, d)
    s = float(np.linalg.norm(axis))
    c = float(z @ d)
    if s < 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0]) if c > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    angle = math.atan2(s, c)
    axis /= s
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])
