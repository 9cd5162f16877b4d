"""core.data: the recording contract (load, validate, write), the synthetic world, evaluation.

Nothing else in the project reads or writes files.
"""

from core.data.recording import (
    CameraCalibration,
    GroundTruth,
    MarkerSpec,
    Recording,
    RecordingWriter,
    Signals,
    decompose_projection,
    load_recording,
)
from core.data.tracks import PointTracks, check_window, load_tracks, write_tracks_csv

__all__ = [
    "CameraCalibration",
    "GroundTruth",
    "MarkerSpec",
    "PointTracks",
    "Recording",
    "RecordingWriter",
    "Signals",
    "check_window",
    "decompose_projection",
    "load_recording",
    "load_tracks",
    "write_tracks_csv",
]
