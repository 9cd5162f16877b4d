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

__all__ = [
    "CameraCalibration",
    "GroundTruth",
    "MarkerSpec",
    "Recording",
    "RecordingWriter",
    "Signals",
    "decompose_projection",
    "load_recording",
]
