"""The marker a person points at: near a pixel of one camera view, or near a 3D point.

A landmark added by hand starts from one reconstructed marker on the frame clicked (the
current one, or on a live run the recent one whose image was shown); its reference then needs
its positions on a few frames around it, found by following it from frame to frame in small
windows (:func:`recent_measurements`: back over earlier frames, and on to the frames tracked
since the one clicked). Everything here raises :class:`TrackingError`
with what to do instead when there is no such marker.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.data.recording import Recording
from core.errors import TrackingError
from core.vision.correspondence import CorrespondenceConfig, find_correspondences
from core.vision.detection import MarkerDetector
from core.vision.rig import Rig

PICK_RADII = 1.5
"""A click picks the nearest marker within this many expected marker radii, px."""
FOLLOW_WINDOW_RADII = 2.5
"""Following a marker: window half side in expected marker radii, px."""
FOLLOW_STEP_DIAMETERS = 0.3
"""Following a marker: it moves less than this share of a diameter per frame."""


def marker_at_pixel(recording: Recording, rig: Rig, detector: MarkerDetector,
                    corr_config: CorrespondenceConfig, camera: int,
                    pixel_xy: np.ndarray | tuple[float, float], frame: int) -> np.ndarray:
    """(3,) float64, mm, world: the reconstructed marker near a pixel of one camera.

    Raises
    ------
    TrackingError
        No such camera, a pixel outside its image, no marker near the pixel, or a marker
        that no second camera sees.
    """
    if not 0 <= camera < rig.size:
        raise TrackingError(f"camera {camera} does not exist (0..{rig.size - 1})")
    xy = np.asarray(pixel_xy, np.float64).reshape(2)
    cam = rig.cameras[camera]
    if not (0 <= xy[0] < cam.width and 0 <= xy[1] < cam.height):
        raise TrackingError(f"pixel ({xy[0]:.0f}, {xy[1]:.0f}) lies outside camera "
                            f"{cam.name}'s {cam.width}x{cam.height} image")
    images = recording.images(frame)
    dets = detector.detect(images)
    d = dets[camera].centers_px
    r = detector.expected_radius_px(camera)
    if len(d) == 0 or np.min(np.linalg.norm(d - xy, axis=1)) > PICK_RADII * r:
        raise TrackingError(f"no marker near pixel ({xy[0]:.0f}, {xy[1]:.0f}) in camera "
                            f"{cam.name} at frame {frame}: click on a green marker")
    i = int(np.argmin(np.linalg.norm(d - xy, axis=1)))
    corr = find_correspondences(rig, dets, corr_config)
    hit = np.flatnonzero(corr.pixel_index[:, camera] == i)
    if hit.size == 0:
        raise TrackingError(f"the marker at ({d[i, 0]:.0f}, {d[i, 1]:.0f}) in camera "
                            f"{cam.name} is not seen by a second camera at frame {frame}; "
                            "try another frame")
    return corr.points_world[int(hit[0])]


def marker_near_point(recording: Recording, rig: Rig, detector: MarkerDetector,
                      corr_config: CorrespondenceConfig, point_mm: np.ndarray,
                      frame: int) -> np.ndarray:
    """(3,) float64, mm, world: the reconstructed marker nearest a 3D point (mm, world).

    Raises
    ------
    TrackingError
        No marker reconstructed, or none within a marker diameter of the point.
    """
    X = np.asarray(point_mm, np.float64).reshape(3)
    dets = detector.detect(recording.images(frame))
    corr = find_correspondences(rig, dets, corr_config)
    if len(corr) == 0:
        raise TrackingError(f"no marker is reconstructed at frame {frame}")
    dist = np.linalg.norm(corr.points_world - X, axis=1)
    j = int(np.argmin(dist))
    diameter = recording.markers.diameter_mm
    if dist[j] > diameter:
        raise TrackingError(f"no marker within {diameter:g} mm of the point ({X[0]:.1f}, "
                            f"{X[1]:.1f}, {X[2]:.1f}) mm at frame {frame}")
    return corr.points_world[j]


def recent_measurements(recording: Recording, rig: Rig, detector: MarkerDetector,
                        corr_config: CorrespondenceConfig, X: np.ndarray, frame: int,
                        earlier_frames: Sequence[int], later_frames: Sequence[int] = ()
                        ) -> list[tuple[int, np.ndarray]]:
    """The marker at ``X`` (mm, world) on ``frame``, followed back over ``earlier_frames``
    and on over ``later_frames`` (frame to frame from ``frame``; a frame where it is not
    found is left out, and the next step starts from where it was last found).

    Returns
    -------
    list of (frame, (3,) float64 mm)
        Its measured positions, ``frame`` included, in frame order.
    """
    out = [(frame, X)]
    out += _follow(recording, rig, detector, corr_config, X, sorted(earlier_frames,
                                                                   reverse=True))
    out += _follow(recording, rig, detector, corr_config, X, sorted(later_frames))
    return sorted(out, key=lambda t: t[0])


def _follow(recording: Recording, rig: Rig, detector: MarkerDetector,
            corr_config: CorrespondenceConfig, X: np.ndarray, frames: Sequence[int]
            ) -> list[tuple[int, np.ndarray]]:
    """The marker from ``X`` over ``frames`` in their order: where it was found."""
    out: list[tuple[int, np.ndarray]] = []
    last = X
    for f in frames:
        dets = detector.detect_windows(
            recording.images(f), [cam.project(last[None]) for cam in rig.cameras],
            detector.expected_radius_px(0) * FOLLOW_WINDOW_RADII)
        corr = find_correspondences(rig, dets, corr_config)
        if len(corr) == 0:
            continue
        dist = np.linalg.norm(corr.points_world - last, axis=1)
        j = int(np.argmin(dist))
        if dist[j] < FOLLOW_STEP_DIAMETERS * recording.markers.diameter_mm:
            last = corr.points_world[j]
            out.append((f, last))
    return out
