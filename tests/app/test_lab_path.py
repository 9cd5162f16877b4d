"""From a printed board to a tracked recording in the three commands the README gives:
``calibrate`` (board videos), ``assemble`` (the lab's videos and DAQ file with that rig),
``track``. The lab is synthetic, so the tracked landmarks can be held against the truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from core.data import load_recording
from core.data.estimates import read_estimates
from core.data.rig import load_rig
from core.vision.rig_calibration import rigid_alignment


@pytest.mark.slow
def test_board_videos_to_a_tracked_recording_in_three_commands(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # what the lab has: board videos and, separately, its heart videos and its DAQ's file
    assert main(["synth", str(tmp_path / "board"), "--scenario", "calibration", "--seed", "0",
                 "--frames", "40"]) == 0
    assert main(["synth", str(tmp_path / "lab"), "--seed", "0", "--frames", "110"]) == 0
    lab = tmp_path / "lab"
    (tmp_path / "daq.csv").write_text((lab / "signals.csv").read_text().replace(
        "frame,time_s,", "frame,t,"))
    # 1. calibrate (the default board is the one synth draws)
    rig = tmp_path / "rig.json"
    assert main(["calibrate", *(str(tmp_path / "board" / f"cam{c}.mp4") for c in range(3)),
                 "--out", str(rig)]) == 0
    report = load_rig(rig).calibration
    assert report is not None
    # 2. assemble the lab's files with that rig
    rec = tmp_path / "rec"
    assert main(["assemble", "--rig", str(rig), "--signals", str(tmp_path / "daq.csv"),
                 *(a for c in range(3) for a in ("--video", f"cam{c}={lab / f'cam{c}.mp4'}")),
                 "--out", str(rec)]) == 0
    assembled = load_recording(rec)
    assert assembled.frame_count == 110 and assembled.ground_truth is None
    assembled.close()
    # 3. track it
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["track", str(rec), "--out", str(out)]) == 0
    est = read_estimates(out / "estimates.npz")
    assert json.loads((out / "initialization.json").read_text())
    # the landmarks, in the calibrated rig's frame (its first camera's), against the truth
    # in the world's frame: matched by nearest rest position after a first alignment through
    # the true first camera, then aligned rigidly on the matched pairs
    truth_rec = load_recording(lab, check_frames=False)
    gt = truth_rec.ground_truth
    assert gt is not None
    cam0 = truth_rec.cameras[0]
    truth = gt.positions @ cam0.R.T + cam0.t  # (T, M, 3), the true first camera's frame
    truth_rec.close()
    tracked = est.phase == 1
    assert tracked.sum() >= 20
    mean_est = np.nanmean(est.estimate[tracked], axis=0)  # (L, 3)
    mean_true = truth[tracked].mean(axis=0)  # (M, 3)
    dist = np.linalg.norm(mean_est[:, None] - mean_true[None], axis=2)
    marker = dist.argmin(axis=1)
    close = dist.min(axis=1) < 2.0
    assert close.sum() >= 20 and np.unique(marker[close]).size == close.sum()
    R, t = rigid_alignment(mean_true[marker[close]], mean_est[close])
    aligned = truth[tracked][:, marker[close]] @ R.T + t  # (T', L', 3)
    err = np.linalg.norm(est.estimate[tracked][:, close] - aligned, axis=2)
    assert np.nanmean(err) < 0.1  # the true rig's figure: ~0.05 mm
