"""The tracker's output contract: ``estimates.npz`` (see docs/recording-format.md).

The arrays named by the format are always present; the k-step-ahead predictions of
``heart-tracker track --horizon K`` are a compatible extension (``ahead_prediction`` and
``ahead_cov``, absent without a horizon). Nothing is pickled, an existing file is never
overwritten unless asked, and a file is written whole or not at all.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.data.output import write_file_atomic
from core.errors import OutputError, RecordingError

REQUIRED = ("time_s", "landmark_id", "reference", "estimate", "estimate_cov", "prediction",
            "measurement", "phase", "occluded")


@dataclass(frozen=True, eq=False)
class TrackerEstimates:
    """A whole tracking run, T frames and L landmarks.

    Attributes
    ----------
    time_s : (T,) float64, s
    landmark_id : (L,) int64, stable ids
    reference : (L, 3) float64, mm: rest position from initialization
    estimate : (T, L, 3) float64, mm: filtered mean; NaN before the landmark exists
    estimate_cov : (T, L, 3, 3) float64, mm^2
    prediction : (T, L, 3) float64, mm: one-step prediction for frame k made at k-1
    measurement : (T, L, 3) float64, mm: accepted measurement; NaN where none
    phase : (T,) int8: 0 initialization, 1 physics-based tracking
    occluded : (T,) bool: frames whose measurements were withheld on purpose
    ahead_prediction : (T, K, L, 3) float64 or None, mm: at frame k, the predictions for
        frames k+1..k+K (extension; None without a horizon)
    ahead_cov : (T, K, L, 3, 3) float64 or None, mm^2: their covariances
    """

    time_s: np.ndarray
    landmark_id: np.ndarray
    reference: np.ndarray
    estimate: np.ndarray
    estimate_cov: np.ndarray
    prediction: np.ndarray
    measurement: np.ndarray
    phase: np.ndarray
    occluded: np.ndarray
    ahead_prediction: np.ndarray | None = None
    ahead_cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        T, L = self.time_s.shape[0], self.landmark_id.shape[0]
        shapes = {
            "time_s": (T,), "landmark_id": (L,), "reference": (L, 3), "estimate": (T, L, 3),
            "estimate_cov": (T, L, 3, 3), "prediction": (T, L, 3), "measurement": (T, L, 3),
            "phase": (T,), "occluded": (T,),
        }
        for name, shape in shapes.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {got}")
        if (self.ahead_prediction is None) != (self.ahead_cov is None):
            raise ValueError("ahead_prediction and ahead_cov come together")
        if self.ahead_prediction is not None:
            K = self.ahead_prediction.shape[1]
            if self.ahead_prediction.shape != (T, K, L, 3):
                raise ValueError(f"ahead_prediction: expected (T, K, L, 3) = ({T}, K, {L}, 3)")
            if self.ahead_cov is None or self.ahead_cov.shape != (T, K, L, 3, 3):
                raise ValueError(f"ahead_cov: expected ({T}, {K}, {L}, 3, 3)")

    @property
    def horizon(self) -> int:
        return 0 if self.ahead_prediction is None else int(self.ahead_prediction.shape[1])


def write_estimates(path: Path | str, est: TrackerEstimates, *, overwrite: bool = False) -> Path:
    """Write ``estimates.npz``; refuses to replace an existing file unless ``overwrite``.

    The file is written under a temporary name beside ``path`` and renamed over it at the
    end (:func:`core.data.output.write_file_atomic`): a failure (full disk, a folder in the
    way) leaves neither a partial file nor a damaged earlier one.

    Raises
    ------
    core.errors.RecordingError
        ``path`` exists and ``overwrite`` is False.
    core.errors.OutputError
        ``path`` is a folder, or the file system refuses the write.
    """
    path = Path(path)
    if path.exists() and not path.is_dir() and not overwrite:
        raise RecordingError(path, "already exists; choose another output folder or allow "
                                   "overwriting")
    arrays = {
        "time_s": np.asarray(est.time_s, np.float64),
        "landmark_id": np.asarray(est.landmark_id, np.int64),
        "reference": np.asarray(est.reference, np.float64),
        "estimate": np.asarray(est.estimate, np.float64),
        "estimate_cov": np.asarray(est.estimate_cov, np.float64),
        "prediction": np.asarray(est.prediction, np.float64),
        "measurement": np.asarray(est.measurement, np.float64),
        "phase": np.asarray(est.phase, np.int8),
        "occluded": np.asarray(est.occluded, np.bool_),
    }
    if est.ahead_prediction is not None and est.ahead_cov is not None:
        arrays["ahead_prediction"] = np.asarray(est.ahead_prediction, np.float64)
        arrays["ahead_cov"] = np.asarray(est.ahead_cov, np.float64)
    if not path.parent.is_dir():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(path, f"its folder cannot be created ({e.strerror})") from None
    return write_file_atomic(path, lambda f: np.savez_compressed(f, **arrays))  # type: ignore[arg-type]


def read_estimates(path: Path | str) -> TrackerEstimates:
    """Read and check an ``estimates.npz`` written by the tracker."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(path, "no such estimates file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except ValueError as e:
        raise RecordingError(path, f"holds object arrays or is corrupt ({e})") from None
    except Exception as e:
        raise RecordingError(path, f"not a readable .npz file ({type(e).__name__})") from None
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise RecordingError(path, f"lacks the array(s) {missing}")
    try:
        return TrackerEstimates(**{k: arrays[k] for k in REQUIRED},
                                ahead_prediction=arrays.get("ahead_prediction"),
                                ahead_cov=arrays.get("ahead_cov"))
    except ValueError as e:
        raise RecordingError(path, str(e)) from None
