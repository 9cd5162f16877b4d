"""The session's 3D nodes on a real viser server (no browser): the patch is drawn as
colour bands that are updated in place, not added anew every frame."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import trimesh
import viser

from app.viewer.scene import quiet_server, stop_quietly, unit_sphere
from app.viewer.tracking_scene import PATCH_BANDS, TrackingScene
from core.tracking.history import FrameRecord


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    s = quiet_server("127.0.0.1", 0)
    yield s
    stop_quietly(s)


def _record(est: np.ndarray) -> FrameRecord:
    L = len(est)
    cov = np.broadcast_to(np.eye(3) * 0.04, (L, 3, 3)).copy()
    return FrameRecord(5, 5 / 30.0, 1, False, np.arange(L, dtype=np.int64), est, cov, est,
                       cov, est)


def test_patch_bands_move_in_place(server: viser.ViserServer) -> None:
    rng = np.random.default_rng(3)
    refs = np.column_stack([rng.uniform(-15, 15, (12, 2)), np.zeros(12)])
    hull = trimesh.Trimesh(refs, _fan(refs), process=False)
    ts = TrackingScene(server.scene, hull, refs, radius_mm=1.0)
    states = ["tracked"] * 12
    ts.update(None, [], refs, show_nodes=False, show_ellipsoids=False)  # at rest: band 0
    bands = list(ts._bands)
    assert len(bands) == PATCH_BANDS
    assert bands[0].visible and not any(h.visible for h in bands[1:])
    rest_top = float(np.max(np.concatenate([h.vertices for h in bands if h.visible])[:, 2]))
    assert rest_top == pytest.approx(0.0, abs=1e-5)
    # the landmarks rise by up to 2 mm from one side to the other: several bands, moved
    lift = np.interp(refs[:, 0], [-15, 15], [0.0, 2.0])
    est = refs + np.column_stack([np.zeros((12, 2)), lift])
    ts.update(_record(est), states, refs, show_nodes=False, show_ellipsoids=True)
    assert ts._bands == bands  # the same handles, updated
    shown = [h for h in bands if h.visible]
    assert len(shown) > 2
    top = float(np.max(np.concatenate([h.vertices for h in shown])[:, 2]))
    assert top == pytest.approx(lift.max(), abs=1e-4)  # IDW is exact at the landmarks
    assert sum(len(h.faces) for h in shown) == len(ts.faces)


def _fan(points: np.ndarray) -> np.ndarray:
    """Faces of a fan around the points' centroid-nearest point, in angular order."""
    c = int(np.argmin(np.linalg.norm(points[:, :2] - points[:, :2].mean(0), axis=1)))
    others = [i for i in range(len(points)) if i != c]
    ang = np.arctan2(*(points[others, :2] - points[c, :2]).T[::-1])
    ring = [others[i] for i in np.argsort(ang)]
    return np.array([[c, ring[i], ring[(i + 1) % len(ring)]] for i in range(len(ring))])


def test_scene_stays_within_a_software_renderers_triangle_budget(
        server: viser.ViserServer) -> None:
    """A software-rendered browser's time to draw a frame grows with the triangles it sets
    up: a session the size of the sample (26 landmarks, with ellipsoids and the true
    markers) is drawn with fewer than 8,000 (it was ~26,000 with two sphere subdivisions
    and a patch subdivided twice, and the page drew the paused scene at about 0.6 of
    today's rate)."""
    L = 26
    golden = np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt((np.arange(L) + 0.5) / L)
    refs = np.column_stack([15 * r * np.cos(golden * np.arange(L)),
                            15 * r * np.sin(golden * np.arange(L)), -4.0 * r ** 2])
    hull = trimesh.convex.convex_hull(refs)
    ts = TrackingScene(server.scene, hull, refs, radius_mm=1.0)
    ts.update(_record(refs + 0.1), ["tracked"] * L, refs, show_nodes=False,
              show_ellipsoids=True)
    assert ts._estimates is not None and ts._ellipsoids is not None
    spheres = sum(len(h.faces) * len(h.batched_positions)
                  for h in (ts._estimates, ts._ellipsoids))
    patch = sum(len(h.faces) for h in ts._bands if h.visible)
    markers = len(unit_sphere()[1]) * L  # the true markers, drawn with the same sphere
    assert patch == len(ts.faces)
    assert spheres + patch + markers < 8000
