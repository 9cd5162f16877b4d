"""The live benchmark's figures (delivery, latency before and after the catch-up, positions)
on small made-up client records with known answers, and its frames from an estimates.npz."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.data.estimates import TrackerEstimates
from tests.benchmark_kit import load_benchmark

lb = load_benchmark("live")

FPS = 30.0


def _estimates(T: int = 10, L: int = 4, seed: int = 0) -> TrackerEstimates:
    rng = np.random.default_rng(seed)
    est = rng.normal(0, 20, (T, L, 3))
    meas = est + rng.normal(0, 0.1, (T, L, 3))
    meas[3, 1] = np.nan
    cov = np.repeat(np.diag([0.04, 0.01, 0.09])[None, None], T, 0).repeat(L, 1)
    phase = np.ones(T, np.int8)
    phase[:2] = 0
    return TrackerEstimates(
        time_s=np.arange(T) / FPS, landmark_id=np.arange(L, dtype=np.int64) * 2,
        reference=est[0], estimate=est, estimate_cov=cov, prediction=est, measurement=meas,
        phase=phase, occluded=np.zeros(T, bool),
        ahead_prediction=est[:, None] + 1.0, ahead_cov=cov[:, None])


def _record(est: TrackerEstimates, frames: list[int], lag_s: list[float]) -> dict:
    t0 = 1.8e9
    pos = np.stack([est.estimate[k] for k in frames])
    return {"frame": np.array(frames), "timestamp_s": t0 + np.array(frames) / FPS,
            "received_s": t0 + np.array(frames) / FPS + np.array(lag_s),
            "positions_mm": pos, "positions_f32": pos.astype(np.float32).astype(np.float64),
            "crc_failures": np.array(0)}


def test_live_frames_are_the_tracked_frames_with_validity_and_3_sigma():
    est = _estimates()
    frames = lb.live_frames(est)
    assert [k for k, _ in frames] == list(range(2, 10))
    k3 = dict(frames)[3]
    assert k3["valid"].tolist() == [True, False, True, True]
    np.testing.assert_allclose(k3["sigma3_mm"], 3 * 0.3)  # largest sd: sqrt(0.09)
    np.testing.assert_array_equal(k3["ahead_mm"], est.estimate[3] + 1.0)
    assert k3["horizon_frames"] == 1 and k3["status"] == "tracking"


def test_figures_count_the_worst_client_and_the_latency_once_caught_up():
    est = _estimates()
    tracked = set(range(2, 10))
    # client 0: a catch-up (seconds, then ms); client 1 misses frame 5
    a = _record(est, list(range(2, 10)), [2.0, 1.0, 0.004, 0.002, 0.003, 0.5, 0.002, 0.001])
    b = _record(est, [2, 3, 4, 6, 7, 8, 9], [0.001] * 7)
    fig = lb.evaluate([a, b], None, est, tracked, FPS)
    assert fig["delivered_fraction_worst_client"] == round(7 / 8, 4)
    assert fig["latency_ms"]["messages"] == 15
    assert fig["latency_ms"]["max"] == 2000.0
    # caught up from the first message under one frame period: the 0.5 s spike stays in
    assert fig["latency_ms_caught_up"]["messages"] == 6 + 7
    assert fig["latency_ms_caught_up"]["max"] == 500.0
    assert fig["positions_max_abs_diff_mm"]["metadata_positions_mm"] == 0.0
    assert 0 < fig["positions_max_abs_diff_mm"]["point_fields"] < 1e-5

    wrong = _record(est, [2, 3], [0.001, 0.001])
    wrong["positions_mm"] = wrong["positions_mm"] + 1e-3
    fig = lb.evaluate([wrong], None, est, tracked, FPS)
    assert abs(fig["positions_max_abs_diff_mm"]["metadata_positions_mm"] - 1e-3) < 1e-9
    assert fig["delivered_fraction_worst_client"] == 0.25


def test_drop_figures_say_what_the_stream_said_and_the_error_against_the_truth() -> None:
    """A made-up run on the sample's first 12 frames: camera 1 dropped over frames 6-8
    (0.2-0.3 s); the estimate is the truth plus 0.1 mm on x, 0.3 mm during the drop."""
    from core.data import load_recording

    sample = Path(__file__).resolve().parents[2] / "sample_data" / "standard"
    rec = load_recording(sample, check_frames=False)
    gt = rec.ground_truth
    rec.close()
    assert gt is not None
    T, M = 12, gt.positions.shape[1]
    truth = gt.positions[:T]
    est = truth + [0.1, 0.0, 0.0]
    est[6:9] = truth[6:9] + [0.3, 0.0, 0.0]
    cov = np.repeat(np.eye(3)[None, None] * 0.01, T, 0).repeat(M, 1)
    phase = np.ones(T, np.int8)
    phase[:2] = 0
    occluded = np.zeros(T, bool)
    occluded[8] = True  # skipped: stepped, never published
    e = TrackerEstimates(time_s=np.arange(T) / FPS, landmark_id=np.arange(M, dtype=np.int64),
                         reference=truth[0], estimate=est, estimate_cov=cov, prediction=est,
                         measurement=est, phase=phase, occluded=occluded,
                         ahead_prediction=est[:, None], ahead_cov=cov[:, None])
    frames = [2, 3, 4, 5, 6, 7, 9, 10, 11]  # the published ones; 7 never reached the client
    received = [k for k in frames if k != 7]
    r = _record(e, received, [0.001] * len(received))
    r["cameras_live"] = np.array(["1,0,1" if 6 <= k < 9 else "1,1,1" for k in received])
    r["status"] = np.array(["tracking"] * len(received))
    groups = np.full((len(received), M), "estimate", dtype="<U16")
    groups[received.index(6), :3] = "predicted"
    r["groups"] = groups
    f = lb.drop_figures([r], e, sample, 1, (0.2, 0.3), FPS)
    assert f["frames"] == 3 and f["tracked"] == 2  # 6 and 7 (8 was skipped)
    assert f["received_worst_client"] == 1  # 7 was lost from the stream
    assert f["messages_saying_camera_off"] == 1.0 and f["statuses"] == ["tracking"]
    assert abs(f["points_measured_share"] - (M - 3) / M) < 1e-4  # frame 6 only
    assert abs(f["estimate_error_mm_during_drop"] - 0.3) < 1e-9
    assert abs(f["estimate_error_mm_elsewhere"] - 0.1) < 1e-9
