"""The 3D scene of one recording: camera frusta with their images, a grid, landmarks.

:class:`RecordingScene` draws on any viser ``SceneApi`` (the live server's, or a temporary
server's when exporting a static page). All nodes live below ``/rig`` and ``/landmarks`` so
that a new recording replaces them cleanly.

Scale: the scene is in mm. Each camera's image is drawn 12 % of the rig's mean camera
distance wide (:func:`frustum_depth_mm`), the
grid in the plane through the observed patch perpendicular to the scene's up (from the patch
towards the rig), with 10 mm cells and 50 mm sections.
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Callable

import cv2
import numpy as np
import trimesh.creation
import viser

from app.viewer.geometry import FrustumPlane, Overview, camera_pose, frustum_plane, overview
from app.viewer.overlay import Landmarks3D
from core.data import CameraCalibration, Recording

FRUSTUM_COLORS: tuple[tuple[int, int, int], ...] = ((230, 80, 60), (60, 170, 80), (60, 110, 230))

FRUSTUM_TEXTURE_WIDTH = 320
"""Width of the images sent for the frusta, px."""

ClickHandler = Callable[[int, viser.SceneNodePointerEvent], None]

SPHERE_SUBDIVISIONS = 1
"""Subdivisions of the icospheres drawn for markers, estimates and ellipsoids (80 faces
each). A software-rendered browser's time to draw the scene grows with the triangles it
sets up: with two subdivisions (320 faces) the sample's 26 markers alone took a fifth of
its time to draw a frame."""


def unit_sphere(radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere of :data:`SPHERE_SUBDIVISIONS`: (V, 3) float32 vertices, (F, 3) uint32
    faces."""
    s = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=radius)
    return np.asarray(s.vertices, np.float32), np.asarray(s.faces, np.uint32)


VIEW_FOV_RAD = math.radians(50.0)
"""Vertical field of view of the browser's 3D view, radians (less distortion than 75)."""


def quiet_server(host: str, port: int, label: str | None = None) -> viser.ViserServer:
    """A viser server started without its banner on stdout (the app prints its own URL)."""
    with contextlib.redirect_stdout(io.StringIO()):
        return viser.ViserServer(host=host, port=port, label=label, verbose=False)


def plain_lighting(server: viser.ViserServer) -> None:
    """Light the scene without an environment map (it froze software-rendered browsers for
    seconds at the start) and without shadow maps (nothing here needs them, and they are
    drawn every frame: a software-rendered browser played the tracked sample at 3.0 frames/s
    with them, 5.1 without)."""
    server.scene.configure_environment_map(hdri=None)
    server.scene.configure_default_lights(cast_shadow=False)


def stop_quietly(server: viser.ViserServer) -> None:
    """Stop ``server`` without its "Server stopped" line on stdout."""
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def notify(server: viser.ViserServer, client: viser.ClientHandle | None, title: str,
           body: str, *, error: bool = False, seconds: float | None = 6.0) -> None:
    """Tell one browser (or every one, for ``client=None``); an error stays until closed."""
    clients = [client] if client is not None else list(server.get_clients().values())
    for c in clients:
        try:
            c.add_notification(title, body, color="red" if error else "blue",
                               auto_close_seconds=None if error else seconds)
        except Exception:  # a browser that just left cannot be told
            pass


def set_initial_camera(server: viser.ViserServer, view: Overview) -> None:
    """Make ``view`` the pose new browsers (and "reset view") start from."""
    ic = server.initial_camera
    ic.position, ic.look_at, ic.up = view.position, view.look_at, view.up
    ic.near, ic.far = 1.0, 20.0 * view.distance_mm
    ic.fov = VIEW_FOV_RAD


def _fit_width(image: np.ndarray, width: int) -> np.ndarray:
    """``image`` shrunk to ``width`` pixels wide (aspect kept), or as it is if narrower."""
    h, w = image.shape[:2]
    if w <= width:
        return image
    return cv2.resize(image, (width, round(h * width / w)), interpolation=cv2.INTER_AREA)


def frustum_depth_mm(camera: CameraCalibration, distance_mm: float,
                     image_width_fraction: float = 0.12) -> float:
    """How far in front of ``camera`` its image is drawn, mm.

    The image gets a width of ``image_width_fraction * distance_mm``, so that a narrow
    (telephoto) camera's image is as visible as a wide one's; the depth is capped at 60 % of
    ``distance_mm`` to keep the image well above the observed patch.
    """
    tan_half_width = camera.width / (2.0 * float(camera.K[0, 0]))
    depth = image_width_fraction * distance_mm / (2.0 * tan_half_width)
    return float(min(depth, 0.6 * distance_mm))


def _grid_wxyz(normal: np.ndarray) -> np.ndarray:
    """Quaternion turning the grid's default xy plane (normal +Z) to face ``normal``."""
    import viser.transforms as vtf

    z = np.array([0.0, 0.0, 1.0])
    n = normal / np.linalg.norm(normal)
    axis = np.cross(z, n)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        return np.array([1.0, 0, 0, 0]) if n[2] > 0 else np.array([0.0, 1, 0, 0])
    angle = np.arctan2(s, z @ n)
    return np.asarray(vtf.SO3.exp(axis / s * angle).wxyz)


LandmarkClickHandler = Callable[[str, int, viser.SceneNodePointerEvent], None]


def _bind_camera(handler: ClickHandler, camera: int
                 ) -> Callable[[viser.SceneNodePointerEvent], None]:
    def on_click(event: viser.SceneNodePointerEvent) -> None:
        handler(camera, event)
    return on_click


def _bind_group(handler: LandmarkClickHandler, group: str
                ) -> Callable[[viser.SceneNodePointerEvent], None]:
    def on_click(event: viser.SceneNodePointerEvent) -> None:
        handler(group, event.instance_index or 0, event)
    return on_click


class RecordingScene:
    """Scene nodes for one recording.

    Parameters
    ----------
    scene : viser.SceneApi
        Where to draw.
    recording : Recording
        The recording shown.
    on_frustum_click : callable (camera index, event) -> None, optional
        Called when a camera's frustum (its image) is clicked.
    image_width_fraction : float
        Width of the drawn images as a fraction of the mean camera distance.
    """

    def __init__(
        self,
        scene: viser.SceneApi,
        recording: Recording,
        *,
        on_frustum_click: ClickHandler | None = None,
        image_width_fraction: float = 0.12,
    ) -> None:
        self.scene = scene
        self.recording = recording
        gt = recording.ground_truth
        target = None
        if gt is not None and np.isfinite(gt.positions[0]).all(axis=1).any():
            target = np.nanmean(gt.positions[0], axis=0)
        self.view: Overview = overview(recording.cameras, target, fov_rad=VIEW_FOV_RAD)
        self.planes: tuple[FrustumPlane, ...] = tuple(
            frustum_plane(c, frustum_depth_mm(c, self.view.distance_mm, image_width_fraction))
            for c in recording.cameras)
        self.frusta: list[viser.CameraFrustumHandle] = []
        self._landmarks: dict[str, viser.BatchedMeshHandle] = {}
        self._landmark_visible: dict[str, bool] = {}
        self._click_marker: viser.IcosphereHandle | None = None

        scene.set_up_direction(np.asarray(self.view.up, dtype=np.float64))
        extent = max(0.5 * self.view.distance_mm, 100.0)
        scene.add_grid(
            "/rig/grid", width=extent, height=extent, cell_size=10.0, section_size=50.0,
            cell_color=(215, 215, 215), section_color=(160, 160, 160),
            fade_distance=20.0 * self.view.distance_mm,
            wxyz=_grid_wxyz(self.view.up),
            position=self.view.target - 0.02 * self.view.distance_mm * self.view.up,
        )
        # the world axes as three line segments (red x, green y, blue z): a frame's
        # cylinders and origin sphere are over a thousand triangles
        axes = 40.0 * np.eye(3)
        scene.add_line_segments(
            "/rig/world", np.stack([np.zeros((3, 3)), axes], axis=1).astype(np.float32),
            colors=np.repeat(np.array([[220, 40, 40], [40, 170, 40], [40, 80, 230]],
                                      np.uint8)[:, None], 2, axis=1),
            thickness=3.0, thickness_units="screen")
        for i, (cam, plane) in enumerate(zip(recording.cameras, self.planes, strict=True)):
            wxyz, pos = camera_pose(cam)
            h = scene.add_camera_frustum(
                f"/rig/cam{i}", fov=plane.fov_rad, aspect=plane.aspect, scale=plane.scale_mm,
                thickness=max(0.6, 0.004 * self.view.distance_mm),
                color=FRUSTUM_COLORS[i % len(FRUSTUM_COLORS)],
                wxyz=wxyz, position=pos,
            )
            scene.add_label(f"/rig/cam{i}/label", cam.name, position=(0.0, 0.0, 0.0))
            if on_frustum_click is not None:
                h.on_click(_bind_camera(on_frustum_click, i))
            self.frusta.append(h)

    def set_images(self, images_rgb: list[np.ndarray]) -> None:
        """Show one (H, W, 3) uint8 RGB image per camera on its frustum.

        Images wider than :data:`FRUSTUM_TEXTURE_WIDTH` are shrunk first: they are small on
        screen, and every byte is sent to every browser (or into an export) each frame.
        """
        if len(images_rgb) != len(self.frusta):
            raise ValueError(f"{len(images_rgb)} images for {len(self.frusta)} cameras")
        for c, img in enumerate(images_rgb):
            self.set_image(c, img)

    def set_image(self, camera: int, image_rgb: np.ndarray) -> None:
        """Show one camera's (H, W, 3) uint8 RGB image on its frustum (shrunk as in
        :meth:`set_images`)."""
        self.frusta[camera].image = _fit_width(image_rgb, FRUSTUM_TEXTURE_WIDTH)

    def clear_images(self) -> None:
        """Take the images off the frusta (wireframes stay)."""
        for h in self.frusta:
            h.image = None

    def set_landmarks(self, groups: dict[str, Landmarks3D],
                      on_click: LandmarkClickHandler | None = None) -> None:
        """Show named groups of 3D points as batched spheres; groups not given are hidden."""
        for name in list(self._landmarks):
            if name not in groups:
                self._landmarks[name].visible = False
        for name, lm in groups.items():
            pos = np.asarray(lm.positions_mm, dtype=np.float64).reshape(-1, 3)
            ok = np.all(np.isfinite(pos), axis=1)
            shown = np.where(ok[:, None], pos, 0.0).astype(np.float32)
            scales = np.where(ok, 1.0, 0.0).astype(np.float32)
            h = self._landmarks.get(name)
            if h is None or len(h.batched_positions) != len(pos):
                if h is not None:
                    h.remove()
                h = self.scene.add_batched_meshes_simple(
                    f"/landmarks/{name}", *unit_sphere(lm.radius_mm),
                    batched_wxyzs=np.tile(np.array([1.0, 0, 0, 0], np.float32), (len(pos), 1)),
                    batched_positions=shown, batched_scales=scales,
                    batched_colors=lm.color_rgb, lod="off",
                )
                if on_click is not None:
                    h.on_click(_bind_group(on_click, name))
                self._landmarks[name] = h
            else:
                h.batched_positions = shown
                h.batched_scales = scales
                if not h.visible:
                    h.visible = True

    def show_click(self, camera: int, pixel: np.ndarray) -> np.ndarray:
        """Put a small marker where ``pixel`` of ``camera`` lies on its frustum image.

        Parameters
        ----------
        camera : int
            Camera index.
        pixel : (2,) float64, px
            Pixel ``(u, v)`` of that camera's image.

        Returns
        -------
        (3,) float64, mm
            The marker's world position.
        """
        cam = self.recording.cameras[camera]
        local = self.planes[camera].local_from_pixel(np.asarray(pixel, float).reshape(1, 2))[0]
        world = np.asarray(cam.R, float).T @ (local - np.asarray(cam.t, float))
        r = max(0.8, 0.003 * self.view.distance_mm)
        if self._click_marker is None:
            self._click_marker = self.scene.add_icosphere(
                "/rig/click", radius=r, color=(255, 0, 200), position=world,
                subdivisions=2)  # one sphere: 320 faces (viser's default, 3, has 1,280)
        else:
            self._click_marker.position = world
        return world

    def remove(self) -> None:
        """Remove every node of this recording from the scene."""
        for name in ("/rig", "/landmarks"):
            self.scene.remove_by_name(name)
