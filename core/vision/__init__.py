"""core.vision: cameras and the rig, marker detection, triangulation, trinocular
correspondence and measurement-based tracking. Works in pixels and mm; knows nothing of the
heart model.
"""

from core.vision.camera import Camera
from core.vision.correspondence import (
    CorrespondenceConfig,
    Correspondences,
    find_correspondences,
    prediction_gates,
)
from core.vision.detection import Detections, DetectorConfig, MarkerDetector
from core.vision.measurement_tracking import (
    MeasurementTracker,
    MeasurementTrackerConfig,
    Track,
    track_recording,
)
from core.vision.rig import Rig, fundamental_matrix
from core.vision.triangulation import Triangulation, linear_triangulate, triangulate

__all__ = [
    "Camera",
    "CorrespondenceConfig",
    "Correspondences",
    "DetectorConfig",
    "Detections",
    "MarkerDetector",
    "MeasurementTracker",
    "MeasurementTrackerConfig",
    "Rig",
    "Track",
    "Triangulation",
    "find_correspondences",
    "fundamental_matrix",
    "linear_triangulate",
    "prediction_gates",
    "track_recording",
    "triangulate",
]
