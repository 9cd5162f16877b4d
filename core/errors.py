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


class ConfigError(HeartTrackerError, ValueError):
    """A configuration value (a field of one of the frozen ``*Config`` dataclasses, or the
    command-line option made from it) is of the wrong type or outside its plausible range.

    A ``ValueError`` too, so that callers that catch bad values generically still do.

    Parameters
    ----------
    name : str or None
        The field at fault (``horizon``, ``fps``); it starts the message.
    problem : str
        What is wrong with it (``must lie in 0..60 frames, got 70``).
    """

    def __init__(self, name: str | None, problem: str) -> None:
        self.name = name
        self.problem = problem
        super().__init__(f"{name} {problem}" if name else problem)


class OutputError(HeartTrackerError):
    """An output file or folder cannot be written (a file in the way, no permission, no
    space left, a name too long); nothing of the run was left behind.

    Parameters
    ----------
    path : Path or str
        The output path as the user gave it; it starts the message.
    problem : str
        What is wrong and what to do about it.
    """

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class LiveError(HeartTrackerError):
    """A live source cannot be used: a camera that does not open, a URL that fails, frames
    of the wrong size for the rig, a pressure stream that cannot be read."""
