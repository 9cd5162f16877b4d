"""The tracker output contract and the evaluation against ground truth."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.data import GroundTruth
from core.data.estimates import TrackerEstimates, read_estimates, write_estimates
from core.data.evaluation import CHI2_3SIGMA_3DOF, evaluate, match_landmarks
from core.data.output import write_json
from core.errors import OutputError, RecordingError


def _run(rng: np.random.Generator, T: int = 50, M: int = 5, sigma: float = 0.1,
         horizon: int = 0) -> tuple[TrackerEstimates, GroundTruth, np.ndarray]:
    t = np.arange(T) / 30.0
    base = rng.uniform(-20, 20, (M, 3))
    truth = base[None] + np.sin(2 * np.pi * 1.2 * t)[:, None, None] * np.array([0.5, 0.7, 1.8])
    order = rng.permutation(M)  # landmark j follows marker order[j]
    tr = truth[:, order]
    est = tr + rng.normal(scale=sigma, size=tr.shape)
    cov = np.broadcast_to(np.eye(3) * sigma**2, (T, M, 3, 3)).copy()
    meas = tr + rng.normal(scale=sigma, size=tr.shape)
    phase = (np.arange(T) >= 10).astype(np.int8)
    occl = np.zeros(T, bool)
    occl[30:40] = True
    meas[occl] = np.nan
    ahead = None if horizon == 0 else np.repeat(est[:, None], horizon, axis=1)
    ahead_cov = None if horizon == 0 else np.repeat(cov[:, None], horizon, axis=1)
    e = TrackerEstimates(t, np.arange(M, dtype=np.int64) + 100, tr.mean(axis=0), est, cov, est,
                         meas, phase, occl, ahead, ahead_cov)
    return e, GroundTruth(truth), order


def test_round_trip_and_no_silent_overwrite(tmp_path: Path) -> None:
    e, _, _ = _run(np.random.default_rng(1), horizon=3)
    p = write_estimates(tmp_path / "out" / "estimates.npz", e)
    back = read_estimates(p)
    for name in ("time_s", "landmark_id", "estimate", "estimate_cov", "measurement",
                 "ahead_prediction"):
        np.testing.assert_array_equal(getattr(back, name), getattr(e, name))
    assert back.phase.dtype == np.int8 and back.occluded.dtype == np.bool_
    assert back.horizon == 3
    with pytest.raises(RecordingError, match="already exists"):
        write_estimates(p, e)
    write_estimates(p, e, overwrite=True)


def test_wrong_shapes_are_refused() -> None:
    e, _, _ = _run(np.random.default_rng(2))
    with pytest.raises(ValueError, match="estimate_cov"):
        TrackerEstimates(e.time_s, e.landmark_id, e.reference, e.estimate, e.estimate_cov[:, :, 0],
                         e.prediction, e.measurement, e.phase, e.occluded)


def test_matching_undoes_a_permutation() -> None:
    e, gt, order = _run(np.random.default_rng(3))
    m = match_landmarks(e, gt)
    np.testing.assert_array_equal(m.marker_of_landmark, order)


def test_false_landmark_is_flagged() -> None:
    e, gt, _ = _run(np.random.default_rng(4))
    e.measurement[:, 2] += 10.0  # this landmark is nowhere near a marker
    e.estimate[:, 2] += 10.0
    m = match_landmarks(e, gt)
    assert m.marker_of_landmark[2] == -1
    out = evaluate(e, gt)
    assert out["false_landmarks"] == 1 and out["marker_recall"] == pytest.approx(0.8)


def test_errors_and_consistency_match_the_noise() -> None:
    sigma = 0.1
    e, gt, _ = _run(np.random.default_rng(5), T=2000, M=6, sigma=sigma)
    out = evaluate(e, gt)
    # the norm of 3D Gaussian noise: mean sigma*sqrt(8/pi), rms sigma*sqrt(3)
    assert out["estimate_error_mm"]["mean"] == pytest.approx(sigma * np.sqrt(8 / np.pi), rel=0.03)
    assert out["reconstruction_error_mm"]["rms"] == pytest.approx(sigma * np.sqrt(3), rel=0.03)
    assert out["consistency_3sigma"] == pytest.approx(0.9973, abs=0.004)
    assert out["occluded_frames"] == 10
    assert out["occlusion_bridging_error_mm"]["n"] == 10 * 6
    assert CHI2_3SIGMA_3DOF == pytest.approx(14.156, abs=1e-2)
    # an overconfident filter is caught
    e2 = TrackerEstimates(e.time_s, e.landmark_id, e.reference, e.estimate, e.estimate_cov / 25,
                          e.prediction, e.measurement, e.phase, e.occluded)
    assert evaluate(e2, gt)["consistency_3sigma"] < 0.5


def test_a_full_disk_keeps_the_earlier_file_and_leaves_no_partial_one(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    e, _, _ = _run(np.random.default_rng(7))
    p = write_estimates(tmp_path / "estimates.npz", e)
    before = p.read_bytes()
    real = np.savez_compressed

    def full(file: Any, **arrays: Any) -> None:
        real(file, **arrays)  # some bytes reach the file, then the disk is full
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(np, "savez_compressed", full)
    with pytest.raises(OutputError, match="No space left on device"):
        write_estimates(p, e, overwrite=True)
    assert p.read_bytes() == before
    assert [q.name for q in tmp_path.iterdir()] == ["estimates.npz"]
    with pytest.raises(OutputError, match="No space left"):
        write_estimates(tmp_path / "new.npz", e)
    assert [q.name for q in tmp_path.iterdir()] == ["estimates.npz"]


def test_a_folder_in_the_way_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    e, _, _ = _run(np.random.default_rng(8))
    (tmp_path / "estimates.npz").mkdir()
    with pytest.raises(OutputError, match="is a folder in the way"):
        write_estimates(tmp_path / "estimates.npz", e, overwrite=True)
    assert [q.name for q in tmp_path.iterdir()] == ["estimates.npz"]
    assert list((tmp_path / "estimates.npz").iterdir()) == []


def test_metrics_with_nan_are_written_as_strict_json(tmp_path: Path) -> None:
    e, gt, _ = _run(np.random.default_rng(9))
    e.estimate[:] = np.nan  # no estimate at all: every error statistic is NaN
    metrics = evaluate(e, gt)
    with pytest.raises(ValueError):
        json.dumps(metrics, allow_nan=False)  # the raw dictionary is not JSON
    path = write_json(tmp_path / "metrics.json", metrics)

    def refuse(token: str) -> None:
        raise ValueError(token)

    back = json.loads(path.read_text(), parse_constant=refuse)
    assert back["estimate_error_mm"]["mean"] is None
