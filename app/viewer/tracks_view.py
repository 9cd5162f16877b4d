"""What the tracking panel shows of a session on 3D point tracks (pure functions).

A :class:`core.tracking.tracks_session.PointTrackSession` has no truth: the reference for
its estimates is the input's own measurement, withheld ones included (what an occlusion
hid from the tracker is still in the file). So the plots draw the input's measurement where
a recording's draw the matched true marker, and the Metrics tab gives the errors of
:meth:`PointTrackSession.metrics` (the estimate on the withheld measurements, the one-step
prediction on the seen ones, each beside holding the last seen measurement).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

LANDMARKS_NOTE = ("The landmarks are the input's points (landmark *j* is the file's "
                  "*j*-th point, its id in the table). Adding or replacing a landmark by a "
                  "click needs camera images, which a tracks file has not; a point can be "
                  "dropped, or withheld over frames (Occlusion tab).")

PLOTS_NOTE = ("Blue dots: measurements used · green: estimate, 3σ dashed · black: the "
              "input, withheld ones too · red bar: withheld")


def point_occluded(series_frames: np.ndarray, withheld: np.ndarray, column: int
                   ) -> np.ndarray:
    """(F,) bool: the frames of a landmark's series on which its point was withheld.

    Parameters
    ----------
    series_frames : (F,) int64
        The frames of ``RunHistory.landmark_series``.
    withheld : (T, L) bool
        ``PointTrackSession.withheld()``.
    column : int
        The landmark's column (its id).
    """
    f = np.asarray(series_frames, np.int64)
    w = np.asarray(withheld, bool)
    ok = (f >= 0) & (f < w.shape[0])
    out = np.zeros(f.shape, bool)
    if 0 <= column < w.shape[1]:
        out[ok] = w[f[ok], column]
    return out


def tracks_landmarks_markdown(rows: list[dict[str, Any]], point_ids: Sequence[int]) -> str:
    """The landmark table of a tracks session: landmark id, the input's point id, state."""
    if not rows:
        return "No landmarks."
    out = [f"{len(rows)} landmarks (the input's points)", "",
           "| landmark | point | state |", "|---|---|---|"]
    for r in rows:
        j = int(r["id"])
        pid = str(int(point_ids[j])) if 0 <= j < len(point_ids) else "?"
        out.append(f"| {j} | {pid} | {r['state']} |")
    return "\n".join(out)


def _mm(v: object) -> str:
    return f"{v:.3f}" if isinstance(v, (int, float)) and np.isfinite(v) else "n/a"


def tracks_metrics_markdown(m: dict[str, Any], frames: int, median_ms: float,
                            init_seconds: float | None) -> str:
    """The Metrics tab for a tracks session (:meth:`PointTrackSession.metrics`).

    Parameters
    ----------
    m : dict
        ``bridging_error_mm``, ``bridging_hold_last_mm``, ``one_step_prediction_error_mm``,
        ``withheld_measurements`` (:func:`core.tracking.tracks_session.tracks_metrics`).
    frames : int
        Frames tracked by the physics-based loop so far.
    median_ms : float
        Median time per frame, ms (NaN: none yet).
    init_seconds : float or None
        The initialization's duration, s.
    """
    b, hold = m["bridging_error_mm"], m["bridging_hold_last_mm"]
    one = m["one_step_prediction_error_mm"]
    lines = ["Errors against the input's own measurements (3D, mm, mean / RMS).", "",
             "| metric | value |", "|---|---|",
             f"| tracked frames | {frames} |",
             f"| time per frame (median) | {_mm(median_ms)} ms |"]
    if init_seconds is not None:
        lines.append(f"| initialization | {init_seconds:.1f} s |")
    lines.append(f"| withheld measurements (tracked) | {m['withheld_measurements']} |")
    if b["n"]:
        lines.append(f"| bridging: estimate | **{_mm(b['mean'])}** / {_mm(b['rms'])} |")
        lines.append(f"| bridging: holding the last | {_mm(hold['mean'])} / "
                     f"{_mm(hold['rms'])} |")
        per = ", ".join(f"point {i}: {_mm(v)}" for i, v in b["per_point_mean"].items()
                        if v is not None)
        lines.append(f"| bridging per point (mean) | {per} |")
    else:
        lines.append("| bridging | nothing withheld yet (Occlusion tab) |")
    phys, hl = one["physics_based"], one["hold_last"]
    lines.append(f"| one-step prediction | {_mm(phys['mean'])} / {_mm(phys['rms'])} |")
    lines.append(f"| one-step: holding the last | {_mm(hl['mean'])} / {_mm(hl['rms'])} |")
    return "\n".join(lines)
