"""The project's exceptions.

Every function that can fail on user data raises a subclass of :class:`HeartTrackerError`
with a message a person can act on. The command line and the app show that message, never a
traceback.
"""

from __future__ import annotations

from pathlib import Path


class HeartTrackerError(Exception):
    """Base class of every error the project reports to a user."""


class RecordingError(HeartTrackerError):
    """A recording folder, or one of its files, is missing, malformed or inconsistent.

    Parameters
    ----------
    path : Path or str or None
        The file (or folder) at fault; it starts the message.
    problem : str
        What is wrong and, where possible, what to do about it.
    """

    def __init__(self, path: Path | str | None, problem: str) -> None:
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)


class VisionError(HeartTrackerError):
    """Bad input to the vision front end (wrong image size or type, bad calibration)."""


class ModelError(HeartTrackerError):
    """The physical model cannot be built (degenerate geometry, bad parameters)."""


class IdentificationError(HeartTrackerError):
    """Parameter or noise identification cannot proceed (too short or degenerate data)."""


class EstimationError(HeartTrackerError):
    """Bad input to the estimators (shapes, non-positive-definite covariances)."""


class TrackingError(HeartTrackerError):
    """A tracking-session action is not possible (wrong state, click on no marker, ...)."""
