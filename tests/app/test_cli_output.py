"""The command line's output guarantees: checked before any work, written whole or not at
all, ``--overwrite`` leaves exactly the run's files, strict JSON, bounded ``synth`` runs.

The tracking run itself is replaced by a stand-in (``fake_run``) that returns a small result
or fails where a test says, so that these tests are about the output, and fast; one test at
the end runs the real tracker.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import app.paper_sim_figure as paper_sim_figure
import core.experiments.paper_sim as paper_sim
import core.experiments.tracking_run as experiment
from app.cli import TRACK_FILES, main
from core.data.estimates import TrackerEstimates, read_estimates
from core.data.output import STAGE_PREFIX
from core.data.synth import write_scenario
from core.experiments.tracking_run import RunResult


def strict_json(text: str) -> Any:
    """Parse JSON as a strict parser does: NaN, Infinity and -Infinity are errors."""
    def refuse(token: str) -> None:
        raise ValueError(f"non-standard JSON token {token}")
    return json.loads(text, parse_constant=refuse)


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (hidden ones included) with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if STAGE_PREFIX in p.name or ".partial" in p.name]


def one_error_line(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    """The one error line on stderr, last after the progress lines, with every needle in it;
    it names no staging folder."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert [ln for ln in lines if ln.startswith("heart-tracker:")] == lines[-1:], lines
    line = lines[-1]
    assert line.startswith("heart-tracker: error: ") and STAGE_PREFIX not in line, line
    for n in needles:
        assert n in line, (n, line)
    return line


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 3-frame recording with ground truth, and a copy of it without."""
    base = tmp_path_factory.mktemp("recordings")
    with_truth = write_scenario(base / "truth", "standard", 0, frame_count=3)
    without = base / "no_truth"
    shutil.copytree(with_truth, without)
    meta = json.loads((without / "recording.json").read_text())
    del meta["ground_truth"]
    (without / "recording.json").write_text(json.dumps(meta))
    (without / "ground_truth.npz").unlink()
    return with_truth, without


@dataclass
class FakeReport:
    def summary(self) -> dict[str, Any]:
        return {"window_frames": [0, 2], "process_noise_kpa2": float("nan"),
                "measurement_cov_mm2": np.array([0.01, np.inf, 0.02])}


def fake_metrics() -> dict[str, Any]:
    nan = float("nan")
    return {"landmarks": np.int64(2), "true_markers": 26, "false_landmarks": 0,
            "estimate_error_mm": {"mean": np.float64(0.2), "p95": nan},
            "one_step_prediction_error_mm": {"mean": 0.3},
            "occlusion_bridging_error_mm": {"mean": nan, "max": float("inf")},
            "consistency_3sigma": 0.99, "occluded_frames": 0,
            "time_per_frame_ms": {"total": {"median": 1.0, "p99": 2.0}},
            "initialization_s": 0.5, "occlusions": ()}


class FakeRun:
    """Stands in for ``run_recording``; ``fail`` raises instead of returning."""

    def __init__(self) -> None:
        self.calls = 0
        self.fail: BaseException | None = None

    def __call__(self, rec: Any, config: Any, *, occlusions: Any = (),
                 progress: Any = None) -> RunResult:
        self.calls += 1
        self.config = config
        if self.fail is not None:
            raise self.fail
        T, L = rec.frame_count, 2
        est = np.zeros((T, L, 3))
        est[0] = np.nan
        e = TrackerEstimates(np.arange(T) / rec.fps, np.arange(L, dtype=np.int64),
                             np.zeros((L, 3)), est, np.zeros((T, L, 3, 3)), est, est,
                             np.ones(T, np.int8), np.zeros(T, bool))
        metrics = fake_metrics() if rec.ground_truth is not None else None
        return RunResult(e, FakeReport(), metrics, {}, 0.5)  # type: ignore[arg-type]


@pytest.fixture
def fake_run(monkeypatch: pytest.MonkeyPatch) -> FakeRun:
    run = FakeRun()
    monkeypatch.setattr(experiment, "run_recording", run)
    return run


def track(rec: Path, out: Path | str, *extra: str) -> int:
    return main(["track", str(rec), "--out", str(out), *extra])


# ------------------------------------------------------------------ item: checked first


@pytest.mark.parametrize("case", ["out_is_a_file", "parent_is_a_file", "under_proc",
                                  "name_too_long", "path_too_long", "under_dev"])
def test_a_bad_out_is_refused_before_any_work(case: str, recordings: tuple[Path, Path],
                                              fake_run: FakeRun, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    rec, _ = recordings
    (tmp_path / "file").write_text("mine\n")
    out, needle = {
        "out_is_a_file": (tmp_path / "file", "is a file, not a folder"),
        "parent_is_a_file": (tmp_path / "file" / "out", "is a file, so no folder"),
        "under_proc": (Path("/proc/heart-tracker-out"), "lies under /proc"),
        "name_too_long": (tmp_path / ("x" * 300), "bytes long, the file system allows"),
        "path_too_long": (tmp_path.joinpath(*["y" * 200] * 25), "choose a shorter path"),
        "under_dev": (Path("/dev/shm/heart-tracker-out"), "lies under /dev"),
    }[case]
    before = snapshot(tmp_path)
    assert track(rec, out) == 2
    one_error_line(capsys, needle)
    assert fake_run.calls == 0
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)
    assert not Path("/dev/shm/heart-tracker-out").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="the superuser may write anywhere")
def test_an_unwritable_parent_is_refused_before_the_run(
        recordings: tuple[Path, Path], fake_run: FakeRun, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        assert track(recordings[0], locked / "out") == 2
    finally:
        locked.chmod(0o700)
    one_error_line(capsys, "cannot write in", "Permission denied")
    assert fake_run.calls == 0 and list(locked.iterdir()) == []


def test_a_refused_staging_folder_stops_the_run_before_it_starts(
        recordings: tuple[Path, Path], fake_run: FakeRun, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    # as the superuser runs the tests, a permission refusal is simulated at the one mkdir
    # that proves the place writable
    real_mkdir = Path.mkdir

    def refuse(self: Path, *args: Any, **kwargs: Any) -> None:
        if self.name.startswith(STAGE_PREFIX):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", refuse)
    assert track(recordings[0], tmp_path / "a" / "b" / "out") == 2
    one_error_line(capsys, "cannot write in", "Permission denied")
    assert fake_run.calls == 0
    assert list(tmp_path.iterdir()) == []  # the parents it created are gone again


def test_existing_output_is_refused_before_the_run(recordings: tuple[Path, Path],
                                                   fake_run: FakeRun, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("{}\n")
    assert track(recordings[0], out) == 2
    one_error_line(capsys, "metrics.json: already exists", "--overwrite")
    (out / "metrics.json").unlink()
    (out / "estimates.npz").mkdir()  # a folder in the way, even with --overwrite
    assert track(recordings[0], out, "--overwrite") == 2
    one_error_line(capsys, "estimates.npz: is a folder in the way")
    assert fake_run.calls == 0 and [p.name for p in out.iterdir()] == ["estimates.npz"]


# ------------------------------------------------------------------ item: atomic writes


def test_a_run_writes_its_files_and_nothing_else(recordings: tuple[Path, Path],
                                                 fake_run: FakeRun, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "new" / "out"
    assert track(recordings[0], out) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(TRACK_FILES)
    assert read_estimates(out / "estimates.npz").landmark_id.tolist() == [0, 1]
    assert not leftovers(tmp_path)
    assert oct(out.stat().st_mode & 0o777) != oct(0o700)  # not a private temporary folder


@pytest.mark.parametrize("failing_write", [1, 2, 3])
def test_a_full_disk_leaves_nothing_and_keeps_the_earlier_run(
        failing_write: int, recordings: tuple[Path, Path], fake_run: FakeRun, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert track(recordings[0], out) == 0
    before = snapshot(tmp_path)
    capsys.readouterr()
    real_fsync = os.fsync
    count = {"n": 0}

    def full(fd: int) -> None:  # the n-th file written hits a full disk
        count["n"] += 1
        if count["n"] == failing_write:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full)
    assert track(recordings[0], out, "--overwrite") == 2
    one_error_line(capsys, "No space left on device")
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)


def test_a_new_folder_is_not_left_behind_by_a_failed_run(
        recordings: tuple[Path, Path], fake_run: FakeRun, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))))
    assert track(recordings[0], tmp_path / "a" / "out") == 2
    one_error_line(capsys, "No space left")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("failure", [RuntimeError("a bug mid-run"), KeyboardInterrupt()])
def test_an_exception_mid_run_leaves_nothing(failure: BaseException,
                                             recordings: tuple[Path, Path], fake_run: FakeRun,
                                             tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert track(recordings[0], out) == 0
    before = snapshot(tmp_path)
    fake_run.fail = failure
    if isinstance(failure, KeyboardInterrupt):
        assert track(recordings[0], out, "--overwrite") == 130
    else:
        with pytest.raises(RuntimeError, match="a bug mid-run"):
            track(recordings[0], out, "--overwrite")
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)
    fresh = tmp_path / "fresh" / "out"
    if isinstance(failure, KeyboardInterrupt):
        assert track(recordings[0], fresh) == 130
    else:
        with pytest.raises(RuntimeError, match="a bug mid-run"):
            track(recordings[0], fresh)
    assert not (tmp_path / "fresh").exists()


# ------------------------------------------------------------------ item: --overwrite


def test_overwrite_leaves_exactly_this_runs_files(recordings: tuple[Path, Path],
                                                  fake_run: FakeRun, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    with_truth, without = recordings
    out = tmp_path / "out"
    assert track(with_truth, out) == 0
    assert (out / "metrics.json").is_file()
    (out / "notes.txt").write_text("the user's own file\n")
    capsys.readouterr()
    assert track(without, out, "--overwrite") == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["estimates.npz", "initialization.json", "notes.txt"]  # stale metrics gone
    assert (out / "notes.txt").read_text() == "the user's own file\n"
    err = capsys.readouterr().err
    assert "notes.txt" in err and "left as they are" in err
    assert not leftovers(tmp_path)


# ------------------------------------------------------------------ item: strict JSON


def test_json_outputs_are_strict(recordings: tuple[Path, Path], fake_run: FakeRun,
                                 tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert track(recordings[0], out) == 0
    metrics = strict_json((out / "metrics.json").read_text())
    assert metrics["occlusion_bridging_error_mm"] == {"mean": None, "max": None}
    assert metrics["estimate_error_mm"] == {"mean": 0.2, "p95": None}
    assert metrics["landmarks"] == 2 and metrics["occlusions"] == []
    init = strict_json((out / "initialization.json").read_text())
    assert init["process_noise_kpa2"] is None
    assert init["measurement_cov_mm2"] == [0.01, None, 0.02]


# ------------------------------------------------------------------ paper-sim


@dataclass
class FakePaperResult:
    def to_json(self) -> dict[str, Any]:
        return {"ratio_arx_to_physics": float("nan"), "spectral_radius": np.float64(0.9)}

    def table(self) -> str:
        return "table"


@pytest.fixture
def fake_paper(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls: list[int] = []

    def run(config: Any, seed: int = 0) -> FakePaperResult:
        calls.append(seed)
        return FakePaperResult()

    def figure(result: Any, path: Any) -> None:
        Path(path).write_bytes(b"\x89PNG\r\n\x1a\nfake")

    monkeypatch.setattr(paper_sim, "run_paper_simulation", run)
    monkeypatch.setattr(paper_sim_figure, "write_figure", figure)
    return calls


def test_paper_sim_json_is_strict(fake_paper: list[int],
                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["paper-sim", "--json"]) == 0
    out = strict_json(capsys.readouterr().out)
    assert out == {"ratio_arx_to_physics": None, "spectral_radius": 0.9}


@pytest.mark.parametrize("case", ["folder", "exists", "not_png", "under_proc", "parent_file"])
def test_paper_sim_plot_is_checked_before_the_simulation(
        case: str, fake_paper: list[int], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "old.png").write_bytes(b"old")
    (tmp_path / "dir.png").mkdir()
    plot, needle = {
        "folder": (tmp_path / "dir.png", "is a folder, not a file"),
        "exists": (tmp_path / "old.png", "already exists"),
        "not_png": (tmp_path / "fig.jpg", "give the file a .png name"),
        "under_proc": (Path("/proc/fig.png"), "lies under /proc"),
        "parent_file": (tmp_path / "old.png" / "fig.png", "is a file, so no folder"),
    }[case]
    before = snapshot(tmp_path)
    assert main(["paper-sim", "--plot", str(plot)]) == 2
    one_error_line(capsys, needle)
    assert fake_paper == [] and snapshot(tmp_path) == before


def test_paper_sim_plot_is_written_whole(fake_paper: list[int], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    plot = tmp_path / "figs" / "fig.png"
    assert main(["paper-sim", "--plot", str(plot)]) == 0
    assert plot.read_bytes().startswith(b"\x89PNG") and not leftovers(tmp_path)
    assert main(["paper-sim", "--plot", str(plot), "--overwrite"]) == 0
    assert sorted(p.name for p in plot.parent.iterdir()) == ["fig.png"]


# ------------------------------------------------------------------ synth


@pytest.mark.parametrize(("args", "needle"), [
    (["--seed", "-1"], "--seed must be a non-negative integer"),
    (["--seed", str(2**64)], "--seed must be a non-negative integer below 2**64"),
    (["--frames", "0"], "--frames must be positive"),
    (["--frames", "100000000"], "--frames must be at most 24855"),
    (["--frames", "many"], "argument --frames: invalid int value"),
    (["--scenario", "nope"], "unknown scenario 'nope'"),
])
def test_synth_validates_before_it_allocates(args: list[str], needle: str, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    import tracemalloc

    tracemalloc.start()
    try:
        assert main(["synth", str(tmp_path / "rec"), *args]) == 2
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    one_error_line(capsys, needle)
    assert peak < 20e6  # bytes: nothing of the world was built
    assert list(tmp_path.iterdir()) == []


def test_synth_output_is_checked_and_written_whole(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    import core.data.synth.scenarios as scenarios

    (tmp_path / "file").write_text("x")
    assert main(["synth", str(tmp_path / "file"), "--frames", "2"]) == 2
    one_error_line(capsys, "is a file, not a folder")
    rec = tmp_path / "rec"
    assert main(["synth", str(rec), "--frames", "2", "--scenario", "stereo"]) == 0
    before = snapshot(tmp_path)
    real = scenarios._render_all

    def render_then_fail(scene: Any, writer: Any, n: int, progress: Any) -> None:
        real(scene, writer, 1, progress)  # some frames are written, then the disk is full
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(scenarios, "_render_all", render_then_fail)
    assert main(["synth", str(rec), "--frames", "2", "--overwrite"]) == 2
    one_error_line(capsys, "No space left")
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)
    assert main(["synth", str(tmp_path / "new"), "--frames", "2"]) == 2
    assert not (tmp_path / "new").exists()
    monkeypatch.setattr(scenarios, "_render_all", real)
    # a 3-camera recording replaces the 2-camera one; a file of the user's stays
    (rec / "notes.txt").write_text("mine")
    assert main(["synth", str(rec), "--frames", "2", "--overwrite"]) == 0
    assert sorted(p.name for p in rec.iterdir()) == [
        "cam0.mp4", "cam1.mp4", "cam2.mp4", "ground_truth.npz", "notes.txt", "recording.json",
        "signals.csv"]
    # and back: the third camera of the old recording is removed with it
    assert main(["synth", str(rec), "--frames", "2", "--overwrite", "--scenario",
                 "stereo"]) == 0
    assert "cam2.mp4" not in [p.name for p in rec.iterdir()]
    assert (rec / "notes.txt").read_text() == "mine"


def test_synth_refuses_to_replace_a_file_that_is_not_a_recordings(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "cam0.mp4").write_bytes(b"someone's video")
    assert main(["synth", str(out), "--frames", "2"]) == 2
    one_error_line(capsys, "cam0.mp4: is in the way of the new recording")
    assert sorted(p.name for p in out.iterdir()) == ["cam0.mp4"]
    assert (out / "cam0.mp4").read_bytes() == b"someone's video"


def test_a_terminated_run_leaves_nothing(recordings: tuple[Path, Path],
                                         tmp_path: Path) -> None:
    """SIGTERM (as ``kill`` or a job scheduler sends it) unwinds the run like Ctrl-C."""
    import signal
    import subprocess
    import sys
    import time

    script = (
        "import sys, time\n"
        "import core.experiments.tracking_run as experiment\n"
        "from app.cli import main\n"
        "experiment.run_recording = lambda *a, **k: time.sleep(60)\n"
        "sys.exit(main(sys.argv[1:]))\n")
    out = tmp_path / "new" / "out"
    proc = subprocess.Popen([sys.executable, "-c", script, "track", str(recordings[0]),
                             "--out", str(out)], cwd=Path(__file__).resolve().parents[2],
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not leftovers(tmp_path) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert leftovers(tmp_path), "the run never started staging"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []
