"""The real-tracks benchmark's protocol logic, on small synthetic tracks with known answers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.data.tracks import PointTracks, write_tracks_csv
from tests.benchmark_kit import load_benchmark

rt = load_benchmark("real_tracks")

FPS = 30.0
T, TRAIN = 300, (0, 200)


def _tracks(pos: np.ndarray, fps: float = FPS) -> PointTracks:
    return PointTracks(pos, np.array([0, 1, 2, 5]), np.arange(pos.shape[0]) / fps, fps)


def _periodic(period_frames: float, harmonics: int, seed: int) -> np.ndarray:
    """(T, 4, 3) mm: a pure periodic motion about fixed rest positions."""
    rng = np.random.default_rng(seed)
    k = np.arange(T)[:, None, None]
    pos = rng.normal(0, 5, (1, 4, 3)) + np.array([0, 0, 50.0])
    for h in range(1, harmonics + 1):
        a, b = rng.normal(0, 1.0 / h, (2, 1, 4, 3))
        w = 2 * np.pi * h * k / period_frames
        pos = pos + a * np.cos(w) + b * np.sin(w)
    return pos


def _mean(result: Any, name: str, proto: str, point: str) -> float:
    return result.results[name][proto]["per_point"][point]["mean_mm"]


@pytest.mark.parametrize(("period", "harmonics", "seed"),
                         [(13.7, 3, 0), (21.25, 1, 1), (9.4, 2, 2), (16.8, 1, 3), (11.3, 1, 4),
                          (25.9, 1, 5)])
def test_harmonic_fit_recovers_a_pure_periodic_signal(period: float, harmonics: int, seed: int):
    tr = _tracks(_periodic(period, harmonics, seed))
    res = rt.benchmark(tr, TRAIN, ["harmonic"], poi_column=3)
    # the period itself, not twice it (a subharmonic explains the same variance)
    assert res.fitted["harmonic"]["period_frames"] == pytest.approx(period, rel=1e-6)
    assert res.fitted["harmonic"]["harmonics"] >= harmonics
    for proto in ("onestep", "tenstep", "bridge", "poi_aps"):
        for stats in res.results["harmonic"][proto]["per_point"].values():
            assert stats["max_mm"] < 1e-6


def test_aliased_harmonic_fit_recovers_harmonics_above_the_frame_rate_limit():
    """9.4 frames a beat: 4 harmonics below the frame-rate limit; the 5th-7th are aliased,
    still periodic: only the aliased fit recovers the motion."""
    tr = _tracks(_periodic(9.4, 7, 6))
    res = rt.benchmark(tr, TRAIN, ["harmonic", "harmonic_aliased"], poi_column=3)
    assert res.fitted["harmonic"]["harmonics"] <= 4
    assert res.fitted["harmonic_aliased"]["harmonics"] == 7
    assert res.fitted["harmonic_aliased"]["period_frames"] == pytest.approx(9.4, rel=1e-7)
    assert _mean(res, "harmonic", "onestep", "5") > 0.01
    for stats in res.results["harmonic_aliased"]["onestep"]["per_point"].values():
        assert stats["max_mm"] < 1e-5


def test_harmonic_period_uses_the_training_frames_only():
    pos = _periodic(13.7, 2, 3)
    pos[TRAIN[1]:] = _periodic(19.0, 2, 3)[TRAIN[1]:]  # the test frames beat otherwise
    res = rt.benchmark(_tracks(pos), TRAIN, ["harmonic"], poi_column=3)
    assert res.fitted["harmonic"]["period_frames"] == pytest.approx(13.7, rel=1e-6)


def test_hold_error_equals_its_closed_form_on_a_ramp():
    rng = np.random.default_rng(5)
    v = rng.normal(0, 0.3, (4, 3))  # mm per frame, one velocity per point
    pos = rng.normal(0, 5, (1, 4, 3)) + np.arange(T)[:, None, None] * v
    res = rt.benchmark(_tracks(pos), TRAIN, ["hold"], poi_column=3, horizon=7,
                       bridge=(230, 250), poi_frames=(200, 260))
    speed = np.linalg.norm(v, axis=1)
    L = 20
    for m, pid in enumerate(("0", "1", "2", "5")):
        assert _mean(res, "hold", "onestep", pid) == pytest.approx(speed[m], rel=1e-9)
        assert _mean(res, "hold", "7step", pid) == pytest.approx(7 * speed[m], rel=1e-9)
        # withheld from frame 230 on: frame 230 + j is j + 1 frames past the last measurement
        steps = np.arange(1, L + 1)
        b = res.results["hold"]["bridge"]["per_point"][pid]
        assert b["mean_mm"] == pytest.approx(speed[m] * (L + 1) / 2, rel=1e-9)
        assert b["rms_mm"] == pytest.approx(speed[m] * np.sqrt(np.mean(steps**2)), rel=1e-9)
        assert b["mse_mm2"] == pytest.approx(b["rms_mm"] ** 2 / 3, rel=1e-9)
        np.testing.assert_allclose(b["mse_xyz_mm2"], v[m] ** 2 * np.mean(steps**2), rtol=1e-9)
    poi = res.results["hold"]["poi_aps"]["per_point"]
    assert list(poi) == ["5"]
    assert poi["5"]["mean_mm"] == pytest.approx(speed[3] * 61 / 2, rel=1e-9)


class _Spy:
    """A predictor that records what it is shown, and checks the order of the calls."""

    name = "spy"

    def __init__(self, tracks: PointTracks):
        self.tracks = tracks
        self.seen: list[tuple[int, np.ndarray]] = []

    def fit(self, train):
        assert train.frame_count == TRAIN[1] - TRAIN[0]
        np.testing.assert_array_equal(train.positions, self.tracks.positions[TRAIN[0]:TRAIN[1]])
        return {}

    def start(self, first_frame, time_s):
        assert first_frame == TRAIN[0]
        spy = self

        class Run:
            k_next = first_frame

            def predict(self, k):
                assert k == self.k_next
                return np.zeros((4, 3))

            def update(self, k, measured):
                assert k == self.k_next
                self.k_next += 1
                spy.seen.append((k, measured.copy()))
                return np.zeros((4, 3))

            def ahead(self, k, horizon):
                assert k == self.k_next - 1  # after frame k's update, before k+1's
                return np.zeros((horizon, 4, 3))

        return Run()


def test_withheld_measurements_never_reach_a_predictor():
    pos = _periodic(13.7, 2, 6)
    tr = _tracks(pos)
    protos = rt.phantom_protocols(TRAIN[1], T, 4, 3, bridge=(240, 270), poi_frames=(200, 230))
    for p in protos:
        spy = _Spy(tr)
        rt.run_protocol(spy, tr, p, TRAIN[0])
        assert [k for k, _ in spy.seen] == list(range(TRAIN[0], p.frames[1]))
        for k, measured in spy.seen:
            hidden = set(p.withheld) if p.frames[0] <= k < p.frames[1] else set()
            for m in range(4):
                if m in hidden:
                    assert np.all(np.isnan(measured[m])), (p.name, k, m)
                else:  # and nothing else is withheld
                    np.testing.assert_array_equal(measured[m], pos[k, m])


def test_a_predictor_that_peeks_is_caught():
    """The same check, done by the predictor itself: it raises on a withheld value."""
    tr = _tracks(_periodic(13.7, 2, 7))
    hidden = {"bridge": ((250, 270), [0, 1, 2, 3]), "poi_aps": ((200, 230), [3])}

    class Strict(rt.HoldPredictor):
        def start(self, first_frame, time_s):
            inner = super().start(first_frame, time_s)
            proto = self.proto

            class Run:
                def predict(self, k):
                    return inner.predict(k)

                def update(self, k, measured):
                    if proto in hidden:
                        (a, b), cols = hidden[proto]
                        if a <= k < b and np.isfinite(measured[cols]).any():
                            raise AssertionError(f"{proto}: saw a withheld value on frame {k}")
                    return inner.update(k, measured)

                def ahead(self, k, horizon):
                    return inner.ahead(k, horizon)

            return Run()

    for proto in rt.phantom_protocols(TRAIN[1], T, 4, 3, bridge=(250, 270),
                                      poi_frames=(200, 230)):
        strict = Strict()
        strict.proto = proto.name
        strict.fit(PointTracks(tr.positions[:200], tr.point_id, tr.time_s[:200], FPS))
        rt.run_protocol(strict, tr, proto, 0)
        leaky = rt.BenchProtocol(proto.name, proto.kind, proto.frames, (), proto.horizon)
        if proto.name in hidden:
            with pytest.raises(AssertionError, match="saw a withheld value"):
                rt.run_protocol(strict, tr, leaky, 0)


def test_ar_recovers_a_noise_free_periodic_signal_and_bridges_it():
    tr = _tracks(_periodic(13.7, 2, 8))
    res = rt.benchmark(tr, TRAIN, ["ar", "ar_bic"], poi_column=3)
    for name in ("ar", "ar_bic"):
        for proto in ("onestep", "tenstep", "bridge", "poi_aps"):
            assert res.results[name][proto]["all_scored"]["max_mm"] < 1e-5, (name, proto)


def test_same_time_map_recovers_an_affine_neighbourhood():
    rng = np.random.default_rng(9)
    pos = _periodic(13.7, 2, 9) + rng.normal(0, 0.3, (T, 4, 3))
    A, b = rng.normal(0, 0.3, (3, 9)), rng.normal(0, 1, 3)
    pos[:, 3] = pos[:, :3].reshape(T, 9) @ A.T + b
    res = rt.benchmark(_tracks(pos), TRAIN, ["map", "hold"], poi_column=3)
    assert res.results["map"]["poi_aps"]["per_point"]["5"]["max_mm"] < 1e-9
    for proto in ("onestep", "tenstep", "bridge"):  # it takes part in poi_aps only
        assert res.results["map"][proto]["per_point"]["5"] is None
    table = res.poi_table()
    assert table["map"]["onestep"] is None and table["hold"]["onestep"] > 0.1
    assert "| map | - | - | - | 0.000" in rt.markdown_table(res)


def test_default_point_of_interest_is_the_inner_point():
    rest = np.array([[0, 0, 50], [10, 0, 50], [5, 9, 50], [5, 3, 50.5]])
    pos = np.broadcast_to(rest, (T, 4, 3)).astype(float)
    assert rt.default_poi(_tracks(pos), TRAIN) == 3


def test_command_line_on_any_tracks_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    path = write_tracks_csv(tmp_path / "t.csv", _tracks(_periodic(13.7, 2, 10)),
                            with_time=False)
    out = tmp_path / "r.json"
    argv = ["--tracks", str(path), "--fps", "30", "--train", "0:200", "--poi", "5",
            "--predictors", "hold,harmonic", "--out", str(out)]
    assert rt.main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text())
    assert printed["setup"]["protocols"]["bridge"]["frames"] == [250, 300]
    assert printed["setup"]["protocols"]["tenstep"]["frames"] == [210, 300]
    assert printed["setup"]["poi"] == 5  # CSV coordinates rounded to 1e-6 mm:
    assert printed["poi_mean_mm"]["harmonic"]["bridge"] < 1e-5
    # an existing output file is never overwritten
    assert rt.main(argv) == 2
    assert "exists already" in capsys.readouterr().err
    for bad, message in ((["--poi", "4"], "--poi 4 names point(s) 4"),
                         (["--fps", "30", "--train", "0:300"], "training window 0:300"),
                         (["--fps", "30", "--train", "0:200", "--predictors", "oracle"],
                          "no predictor 'oracle'"),
                         ([], "no time_s in the file and no frame rate given")):
        extra = [] if "--fps" in bad or not bad else ["--fps", "30"]
        assert rt.main(["--tracks", str(path), *extra, *bad]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1


def test_synthetic_tracks_are_a_scenarios_true_motion_with_noise() -> None:
    from core.data.synth.scenarios import SCENARIOS
    from core.data.synth.world import build_world

    tracks = rt.synthetic_tracks("standard:2", frames=120, points=5, noise_mm=0.05)
    assert tracks.positions.shape == (120, 5, 3) and tracks.fps == SCENARIOS["standard"].fps
    assert tracks.point_id.tolist() == [0, 1, 2, 3, 4]
    truth = build_world(SCENARIOS["standard"], 2, 120).ground_truth.positions
    whole = np.flatnonzero(np.all(np.isfinite(truth[:, :, 0]), axis=0))[:5]
    noise = tracks.positions - truth[:, whole]
    assert abs(noise.std() - 0.05) < 0.005 and abs(noise.mean()) < 0.01
    again = rt.synthetic_tracks("standard:2", frames=120, points=5, noise_mm=0.05)
    np.testing.assert_array_equal(again.positions, tracks.positions)  # seeded
    other = rt.synthetic_tracks("standard", frames=120, points=5, noise_mm=0.05)  # seed 0
    assert not np.allclose(other.positions, tracks.positions)


@pytest.mark.parametrize("argv, match", [
    (["--synthetic", "cardiac"], "no scenario 'cardiac'"),
    (["--synthetic", "standard:x"], "the seed must be an integer"),
    (["--synthetic", "standard", "--tracks", "x.csv"], "not both"),
])
def test_bad_synthetic_specs_are_one_line(argv, match, capsys) -> None:
    assert rt.main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1
