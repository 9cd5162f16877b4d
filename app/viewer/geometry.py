"""Geometry of the 3D view: camera frusta, their image planes, and clicks on them.

viser draws a camera frustum (``scene.add_camera_frustum(fov, aspect, scale=...)``) in its
own local frame, which follows the OpenCV convention (+X right, +Y down, +Z forward). The
frustum is placed at the camera centre ``C = -R^T t`` with the orientation ``R^T``
(``R_world_cam``), so a world point ``X`` has the local coordinates ``R X + t``: the camera
coordinates. The image is drawn on the plane ``z = depth`` of that frame, centred on the
optical axis, spanning ``2 * half_width`` by ``2 * half_height``; the top-left corner of the
image is at ``(-half_width, -half_height)``.

The plane's size follows the viser client: with ``y0 = tan(fov / 2)``, ``x0 = aspect * y0``
and ``s = cbrt(x0 * y0 / 3)``, the plane lies at ``depth = scale / s`` with
``half_height = scale * y0 / s`` and ``half_width = aspect * half_height``.

Choice: the drawn frustum is always centred on the optical axis, while a real camera's
principal point is rarely exactly in the image centre. The image on the frustum is a picture
of the camera's view, not an exact re-projection; a click is therefore converted to a pixel
through the *drawn* plane (:func:`pixel_from_ray`), which is exact for what the user sees.
Pixels follow the project convention: pixel ``(0, 0)`` is the centre of the top-left pixel,
so the image spans ``-0.5 .. W - 0.5`` horizontally.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import viser.transforms as vtf

from core.data import CameraCalibration


@dataclass(frozen=True)
class FrustumPlane:
    """Where a camera image is drawn on its frustum, in the camera's local frame.

    Attributes
    ----------
    fov_rad : float
        Vertical field of view passed to viser, radians.
    aspect : float
        Width over height of the drawn image plane (viser's ``aspect``).
    scale_mm : float
        viser's frustum ``scale``, mm.
    width_px, height_px : int
        Size of the camera image, pixels.
    """

    fov_rad: float
    aspect: float
    scale_mm: float
    width_px: int
    height_px: int

    @property
    def _shrink(self) -> float:
        y0 = math.tan(self.fov_rad / 2.0)
        return (self.aspect * y0 * y0 / 3.0) ** (1.0 / 3.0)

    @property
    def depth_mm(self) -> float:
        """Distance of the image plane from the camera centre along +Z, mm."""
        return self.scale_mm / self._shrink

    @property
    def half_height_mm(self) -> float:
        """Half the drawn image height, mm."""
        return self.scale_mm * math.tan(self.fov_rad / 2.0) / self._shrink

    @property
    def half_width_mm(self) -> float:
        """Half the drawn image width, mm."""
        return self.aspect * self.half_height_mm

    def local_from_pixel(self, pixels: np.ndarray) -> np.ndarray:
        """Points on the drawn image plane for the given pixels.

        Parameters
        ----------
        pixels : (N, 2) float64, px
            Pixel coordinates (u right, v down).

        Returns
        -------
        (N, 3) float64, mm
            The points in the camera's local frame (on the plane ``z = depth_mm``).
        """
        uv = np.atleast_2d(np.asarray(pixels, dtype=np.float64))
        x = ((uv[:, 0] + 0.5) / self.width_px - 0.5) * 2.0 * self.half_width_mm
        y = ((uv[:, 1] + 0.5) / self.height_px - 0.5) * 2.0 * self.half_height_mm
        return np.column_stack([x, y, np.full(len(uv), self.depth_mm)])


def frustum_plane(camera: CameraCalibration, depth_mm: float) -> FrustumPlane:
    """The frustum of ``camera`` whose image plane lies ``depth_mm`` in front of it.

    The vertical field of view comes from ``fy`` and the aspect from both focal lengths, so
    the drawn frustum has the camera's true opening angles (up to the principal point).
    viser's ``scale`` normalizes the frustum's volume; it is chosen so that the image plane
    lands at ``depth_mm``.
    """
    if not depth_mm > 0:
        raise ValueError(f"depth_mm must be positive, got {depth_mm}")
    fx, fy = float(camera.K[0, 0]), float(camera.K[1, 1])
    fov = 2.0 * math.atan(camera.height / (2.0 * fy))
    aspect = (camera.width / fx) / (camera.height / fy)
    unit = FrustumPlane(fov, aspect, 1.0, int(camera.width), int(camera.height))
    scale = float(depth_mm) / unit.depth_mm
    return FrustumPlane(fov, aspect, scale, int(camera.width), int(camera.height))


def camera_pose(camera: CameraCalibration) -> tuple[np.ndarray, np.ndarray]:
    """The pose viser needs to draw ``camera``: ``(wxyz, position)``.

    Returns
    -------
    wxyz : (4,) float64
        Quaternion of ``R_world_cam = R^T``.
    position : (3,) float64, mm
        Camera centre in the world frame.
    """
    wxyz = vtf.SO3.from_matrix(np.asarray(camera.R, dtype=np.float64).T).wxyz
    return np.asarray(wxyz, dtype=np.float64), camera.center_world


def pixel_from_ray(
    ray_origin_world: np.ndarray,
    ray_direction_world: np.ndarray,
    R_cam_world: np.ndarray,
    t_cam_world: np.ndarray,
    plane: FrustumPlane,
) -> np.ndarray | None:
    """The pixel of a drawn camera image that a click ray hits.

    Parameters
    ----------
    ray_origin_world : (3,) float64, mm
        Ray origin in the world frame (viser's ``event.ray_origin``).
    ray_direction_world : (3,) float64
        Ray direction in the world frame (any length).
    R_cam_world : (3, 3) float64
        Rotation world -> camera.
    t_cam_world : (3,) float64, mm
        Translation world -> camera.
    plane : FrustumPlane
        The drawn image plane of that camera.

    Returns
    -------
    (2,) float64 or None
        Pixel ``(u, v)``, or None when the ray misses the image (parallel to the plane,
        hitting it behind the ray origin, or outside the image).
    """
    R = np.asarray(R_cam_world, dtype=np.float64)
    o = R @ np.asarray(ray_origin_world, dtype=np.float64) + np.asarray(t_cam_world, float)
    d = R @ np.asarray(ray_direction_world, dtype=np.float64)
    if abs(d[2]) < 1e-12:
        return None
    s = (plane.depth_mm - o[2]) / d[2]
    if s < 0:
        return None
    hit = o + s * d
    u = (hit[0] / (2.0 * plane.half_width_mm) + 0.5) * plane.width_px - 0.5
    v = (hit[1] / (2.0 * plane.half_height_mm) + 0.5) * plane.height_px - 0.5
    if not (-0.5 <= u <= plane.width_px - 0.5 and -0.5 <= v <= plane.height_px - 0.5):
        return None
    return np.array([u, v])


def closest_point_to_axes(cameras: tuple[CameraCalibration, ...]) -> np.ndarray:
    """The world point closest (least squares) to all cameras' optical axes.

    Returns
    -------
    (3,) float64, mm
        Where the rig looks; the centre of the cameras if their axes are parallel.
    """
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in cameras:
        d = np.asarray(cam.R, float)[2]  # optical axis in world coordinates
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ cam.center_world
    if np.linalg.cond(A) > 1e8:
        return np.mean([c.center_world for c in cameras], axis=0)
    return np.linalg.solve(A, b)


@dataclass(frozen=True)
class Overview:
    """A view of the whole rig: where to put the browser's camera initially.

    Attributes
    ----------
    position : (3,) float64, mm
        Viewer camera position, world frame.
    look_at : (3,) float64, mm
        Point looked at, world frame (between the patch and the rig).
    target : (3,) float64, mm
        The observed patch's centre, world frame.
    up : (3,) float64
        Unit "up" of the scene, world frame: from the observed patch towards the rig.
    image_up : (3,) float64
        Unit direction, perpendicular to ``up``, that points up in the cameras' images.
    distance_mm : float
        Mean distance of the cameras from ``look_at``, mm: sets the scale of the scene.
    """

    position: np.ndarray
    look_at: np.ndarray
    target: np.ndarray
    up: np.ndarray
    image_up: np.ndarray
    distance_mm: float


def overview(
    cameras: tuple[CameraCalibration, ...],
    target: np.ndarray | None = None,
    *,
    fov_rad: float = math.radians(50.0),
    aspect: float = 0.8,
) -> Overview:
    """A viewer pose that shows the patch below and the rig's frusta above it.

    The scene's up is the direction from the patch to the cameras (the patch lies like on a
    table, the rig above it). Seen from above, the viewer stands between the cameras (as far
    as possible from each, so no frustum is seen end-on and hides the patch), preferring
    the side of the images' bottom edge (of the first camera when the cameras' image-up
    directions cancel out, as in a ring rig) so that images look upright; about 40 degrees
    above the patch, and far enough back that the patch and every camera centre fit in its
    view with a 15 % margin.

    Parameters
    ----------
    cameras : tuple of CameraCalibration
        The rig.
    target : (3,) float64, mm, optional
        Point to look at (e.g. the centroid of the markers); default: where the optical axes
        meet (:func:`closest_point_to_axes`).
    fov_rad : float
        The viewer's vertical field of view, radians.
    aspect : float
        The viewer's width over height (the narrowest expected browser view).
    """
    look_at = closest_point_to_axes(cameras) if target is None else np.asarray(target, float)
    centers = np.array([c.center_world for c in cameras])
    dist = float(np.mean(np.linalg.norm(centers - look_at, axis=1)))
    up = centers.mean(axis=0) - look_at
    if np.linalg.norm(up) < 1e-9:
        up = -np.mean([np.asarray(c.R, float)[2] for c in cameras], axis=0)
    up = up / np.linalg.norm(up)

    def horizontal(v: np.ndarray) -> np.ndarray:
        return v - (v @ up) * up

    image_up = horizontal(-np.mean([np.asarray(c.R, float)[1] for c in cameras], axis=0))
    if np.linalg.norm(image_up) < 0.2:
        image_up = horizontal(-np.asarray(cameras[0].R, float)[1])
    if np.linalg.norm(image_up) < 1e-9:
        image_up = np.cross(up, [1.0, 0.0, 0.0])
        if np.linalg.norm(image_up) < 1e-9:
            image_up = np.cross(up, [0.0, 1.0, 0.0])
    image_up = image_up / np.linalg.norm(image_up)
    # Horizontal direction of the viewer from the patch: as far as possible from every
    # camera's (so that no frustum is seen end-on and hides the patch), and among equally
    # good ones the nearest to the images' bottom side.
    ref = -image_up
    ref_side = np.cross(up, ref)
    cam_dirs = np.array([horizontal(c - look_at) for c in centers])
    norms = np.linalg.norm(cam_dirs, axis=1)
    cam_dirs = cam_dirs[norms > 1e-6 * max(dist, 1.0)]
    cam_dirs /= np.linalg.norm(cam_dirs, axis=1, keepdims=True) if len(cam_dirs) else 1.0
    best, best_score = ref, -np.inf
    for deg in sorted(range(-180, 180, 5), key=abs):
        a = math.radians(deg)
        d = math.cos(a) * ref + math.sin(a) * ref_side
        score = float(np.min(np.arccos(np.clip(cam_dirs @ d, -1, 1)))) if len(cam_dirs) else 0.0
        if score > best_score + 1e-6:
            best, best_score = d, score
    middle = look_at + 0.2 * dist * up
    back = 0.9 * up + best
    back /= np.linalg.norm(back)
    # Screen axes of a viewer looking along -back with the scene's up.
    right = np.cross(-back, up)
    right /= np.linalg.norm(right)
    screen_up = np.cross(right, -back)
    tan_v = math.tan(fov_rad / 2.0) / 1.15
    tan_h = tan_v * aspect
    need = 0.0
    for p in [look_at, *centers]:
        q = p - middle
        toward = q @ back  # how far the point is in front of `middle`, towards the viewer
        need = max(need, toward + abs(q @ right) / tan_h, toward + abs(q @ screen_up) / tan_v)
    position = middle + need * back
    return Overview(position=position, look_at=middle, target=look_at, up=up, image_up=image_up,
                    distance_mm=dist)


def close_view(view: Overview, points_mm: np.ndarray, *, fov_rad: float,
               aspect: float = 0.8, elevation_rad: float = math.radians(55.0),
               margin: float = 1.25) -> tuple[np.ndarray, np.ndarray]:
    """A viewer pose close to the patch: (position, look_at), mm, world.

    The viewer looks at the centre of ``points_mm`` (the landmarks; rows with NaN are
    ignored) from ``elevation_rad`` above it, on the side of the images' bottom edge (as the
    overview does, so that the scene's up stays up), just far enough for the points' bounding
    sphere, enlarged by ``margin``, to fit in the narrower of the two fields of view
    (``fov_rad`` vertical, ``aspect`` width over height). Without a finite point it looks at
    the overview's target, a tenth of the rig's distance across.
    """
    pts = np.asarray(points_mm, np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts):
        centre = pts.mean(axis=0)
        radius = float(np.max(np.linalg.norm(pts - centre, axis=1)))
    else:
        centre, radius = np.asarray(view.target, np.float64), 0.0
    radius = max(radius, 0.05 * view.distance_mm)
    half = min(fov_rad / 2.0, math.atan(aspect * math.tan(fov_rad / 2.0)))
    direction = (math.sin(elevation_rad) * np.asarray(view.up, np.float64)
                 - math.cos(elevation_rad) * np.asarray(view.image_up, np.float64))
    return centre + (margin * radius / math.sin(half)) * direction, centre
