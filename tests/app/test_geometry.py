from __future__ import annotations

import math

import numpy as np
import pytest
import viser.transforms as vtf

from app.viewer.geometry import (
    camera_pose,
    close_view,
    closest_point_to_axes,
    frustum_plane,
    overview,
    pixel_from_ray,
)
from core.data import CameraCalibration


def _camera(width: int = 640, height: int = 480, centred: bool = True) -> CameraCalibration:
    """A camera about 480 mm above the origin looking down at it, slightly off-axis."""
    z = np.array([5.0, 3.0, 0.0]) - np.array([40.0, -30.0, 480.0])
    z /= np.linalg.norm(z)
    y = np.array([0.0, -1.0, 0.0]) - (np.array([0.0, -1.0, 0.0]) @ z) * z
    y /= np.linalg.norm(y)
    R = np.vstack([np.cross(y, z), y, z])
    t = -R @ np.array([40.0, -30.0, 480.0])
    cx = width / 2 - 0.5 if centred else 300.0
    cy = height / 2 - 0.5 if centred else 250.0
    K = np.array([[900.0, 0, cx], [0, 880.0, cy], [0, 0, 1]])
    return CameraCalibration("c", width, height, K, np.zeros(0), R, t, "c.mp4")


def test_plane_matches_the_viser_client_formula() -> None:
    cam = _camera()
    plane = frustum_plane(cam, depth_mm=70.0)
    # The client (CameraFrustumVariants.tsx): y = tan(fov/2), x = y * aspect, z = 1, all
    # divided by cbrt(x*y*z/3) and multiplied by scale; the image spans aspect*y*2 by y*2.
    y = math.tan(plane.fov_rad / 2)
    x = y * plane.aspect
    v = (x * y / 3) ** (1 / 3)
    assert plane.depth_mm == pytest.approx(70.0)
    assert plane.scale_mm / v == pytest.approx(70.0)
    assert plane.half_height_mm == pytest.approx(y / v * plane.scale_mm)
    assert plane.half_width_mm == pytest.approx(plane.aspect * y / v * plane.scale_mm)


def test_plane_has_the_camera_opening_angles() -> None:
    cam = _camera()
    plane = frustum_plane(cam, depth_mm=50.0)
    # Image corners' edges seen from the centre: half-width / depth = (W/2) / fx.
    assert plane.half_width_mm / plane.depth_mm == pytest.approx(cam.width / 2 / cam.K[0, 0])
    assert plane.half_height_mm / plane.depth_mm == pytest.approx(cam.height / 2 / cam.K[1, 1])


def test_ray_through_pinhole_hits_the_same_pixel() -> None:
    """With a centred principal point the drawn image is the exact pinhole image."""
    cam = _camera()
    plane = frustum_plane(cam, depth_mm=60.0)
    rng = np.random.default_rng(0)
    pixels = rng.uniform([-0.4, -0.4], [cam.width - 0.6, cam.height - 0.6], size=(20, 2))
    for uv in pixels:
        ray_cam = np.linalg.solve(cam.K, np.array([uv[0], uv[1], 1.0]))
        d_world = cam.R.T @ ray_cam
        got = pixel_from_ray(cam.center_world, d_world, cam.R, cam.t, plane)
        assert got is not None
        np.testing.assert_allclose(got, uv, atol=1e-9)


def test_round_trip_from_an_arbitrary_viewpoint() -> None:
    cam = _camera(centred=False)
    plane = frustum_plane(cam, depth_mm=45.0)
    rng = np.random.default_rng(1)
    pixels = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], size=(20, 2))
    local = plane.local_from_pixel(pixels)
    world = (local - cam.t) @ cam.R  # R^T (local - t), row-wise
    for uv, target in zip(pixels, world, strict=True):
        origin = rng.normal([0.0, -900.0, 700.0], 50.0)
        got = pixel_from_ray(origin, 3.7 * (target - origin), cam.R, cam.t, plane)
        assert got is not None
        np.testing.assert_allclose(got, uv, atol=1e-8)


def test_corner_convention() -> None:
    """Pixel (0, 0) is the centre of the top-left pixel: the plane's corner is (-0.5, -0.5)."""
    cam = _camera()
    plane = frustum_plane(cam, depth_mm=40.0)
    corner = plane.local_from_pixel(np.array([[-0.5, -0.5]]))[0]
    np.testing.assert_allclose(corner, [-plane.half_width_mm, -plane.half_height_mm,
                                        plane.depth_mm])


def test_misses_give_none() -> None:
    cam = _camera()
    plane = frustum_plane(cam, depth_mm=40.0)
    c = cam.center_world
    axis = cam.R[2]
    side = cam.R[0]
    assert pixel_from_ray(c, side, cam.R, cam.t, plane) is None  # parallel to the plane
    assert pixel_from_ray(c, -axis, cam.R, cam.t, plane) is None  # plane behind the ray
    outside = cam.R.T @ np.array([3 * plane.half_width_mm, 0.0, plane.depth_mm]) + c
    assert pixel_from_ray(c, outside - c, cam.R, cam.t, plane) is None


def test_camera_pose_puts_the_frustum_on_the_camera() -> None:
    cam = _camera()
    wxyz, pos = camera_pose(cam)
    R_world_cam = vtf.SO3(wxyz).as_matrix()
    np.testing.assert_allclose(R_world_cam @ [0, 0, 1], cam.R[2], atol=1e-12)  # +Z forward
    np.testing.assert_allclose(R_world_cam @ [0, 1, 0], cam.R[1], atol=1e-12)  # +Y down
    np.testing.assert_allclose(pos, -cam.R.T @ cam.t)


def test_frustum_plane_rejects_a_bad_depth() -> None:
    with pytest.raises(ValueError, match="depth_mm"):
        frustum_plane(_camera(), depth_mm=0.0)


def test_closest_point_to_axes_finds_where_the_rig_looks(rig: list[CameraCalibration]) -> None:
    np.testing.assert_allclose(closest_point_to_axes(tuple(rig)), 0.0, atol=1e-9)


def test_overview_sees_patch_and_cameras(rig: list[CameraCalibration]) -> None:
    ov = overview(tuple(rig), np.zeros(3))
    assert ov.up @ np.array([0.0, 0.0, 1.0]) > 0.99  # from the patch towards the rig
    fwd = ov.look_at - ov.position
    fwd /= np.linalg.norm(fwd)
    half_fov = math.radians(50.0) / 2  # the app's viewer field of view (vertical)
    for p in [np.zeros(3), *(c.center_world for c in rig)]:
        d = p - ov.position
        angle = math.acos(d @ fwd / np.linalg.norm(d))
        assert angle < half_fov


def test_close_view_fits_the_patch_and_keeps_the_scene_upright(
        rig: list[CameraCalibration]) -> None:
    """Looking at the points' centre from above the images' bottom side, every point lies
    inside the narrower field of view with a margin; without points, the overview's target."""
    ov = overview(tuple(rig), np.zeros(3))
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-20, 20, (26, 2)), rng.uniform(-3, 3, 26)])
    pts[3] = np.nan  # an unknown point is ignored
    fov = math.radians(50.0)
    pos, look = close_view(ov, pts, fov_rad=fov, aspect=0.8)
    ok = np.all(np.isfinite(pts), axis=1)
    np.testing.assert_allclose(look, pts[ok].mean(axis=0))
    fwd = (look - pos) / np.linalg.norm(look - pos)
    assert -fwd @ ov.up > 0.7 and fwd @ ov.image_up > 0.4  # above, from the images' bottom
    half = min(fov / 2, math.atan(0.8 * math.tan(fov / 2)))
    for p in pts[ok]:
        d = p - pos
        assert math.acos(d @ fwd / np.linalg.norm(d)) < half / 1.1
    # closer than the overview: the patch fills the view
    assert np.linalg.norm(pos - look) < 0.5 * np.linalg.norm(ov.position - ov.look_at)
    pos0, look0 = close_view(ov, np.full((3, 3), np.nan), fov_rad=fov)
    np.testing.assert_allclose(look0, ov.target)
    assert np.linalg.norm(pos0 - look0) > 0
