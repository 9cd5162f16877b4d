"""``heart-tracker live``: bad input is one line and exit 2 before anything runs; a run
stopped by SIGTERM still writes its estimates and its recording."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from core.data import load_recording
from core.data.estimates import read_estimates
from core.data.rig import save_rig

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "sample_data" / "standard"


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    code = main(["live", *args])
    return code, capsys.readouterr().err.strip().splitlines()


def one_error(capsys: pytest.CaptureFixture[str], args: list[str], match: str) -> None:
    code, err = run_cli(args, capsys)
    assert code == 2
    errors = [e for e in err if e.startswith("heart-tracker: error:")]
    assert len(errors) == 1, err
    assert match in errors[0], errors[0]
    assert not any("Traceback" in e for e in err)


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rec = load_recording(SAMPLE, check_frames=False)
    try:
        return save_rig(tmp_path_factory.mktemp("rig") / "rig.json", rec.cameras)
    finally:
        rec.close()


@pytest.fixture
def busy_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


def test_a_port_out_of_range_fails_at_once(capsys: pytest.CaptureFixture[str]) -> None:
    code, err = run_cli(["--replay", str(SAMPLE), "--port", "70000"], capsys)
    assert code == 2 and "70000 is not a port" in err[-1] and len(err) <= 2


def test_a_port_in_use_fails_at_once(capsys: pytest.CaptureFixture[str], busy_port: int
                                     ) -> None:
    one_error(capsys, ["--replay", str(SAMPLE), "--port", str(busy_port)],
              f"--port {busy_port} on 127.0.0.1 is in use by another program")
    one_error(capsys, ["--replay", str(SAMPLE), "--no-app", "--igtl-port", str(busy_port)],
              f"--igtl-port {busy_port} on 127.0.0.1 is in use")


def test_the_igtl_server_lazily(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    if importlib.util.find_spec("core.live.igtl") is None:
        one_error(capsys, ["--replay", str(SAMPLE), "--no-app", "--igtl-port", "0",
                           "--duration", "0.1"],
                  "the OpenIGTLink server (core.live.igtl) is not part of this build yet")
    else:  # with the server: a run too short to initialize, still one line
        one_error(capsys, ["--replay", str(SAMPLE), "--no-app", "--igtl-port", "0",
                           "--duration", "0.5", "--speed", "10"], "before the 2 heartbeats")


def test_a_camera_that_does_not_open(capsys: pytest.CaptureFixture[str], rig_file: Path,
                                     tmp_path: Path) -> None:
    missing = str(tmp_path / "no-such-camera.mp4")
    one_error(capsys, ["--rig", str(rig_file), "--cameras", missing, missing, missing,
                       "--no-app"], f"camera URL {missing!r} does not open")
    one_error(capsys, ["--rig", str(rig_file), "--cameras", "0,1", "--no-app"],
              "2 camera(s) given, but the rig has 3")
    one_error(capsys, ["--cameras", "0,1,2", "--no-app"], "--cameras needs the calibrated rig")


def test_bad_fault_pressure_and_output_options(capsys: pytest.CaptureFixture[str],
                                               tmp_path: Path) -> None:
    base = ["--replay", str(SAMPLE), "--no-app"]
    one_error(capsys, [*base, "--drop-camera", "5@1:2"], "there is no camera 5")
    one_error(capsys, [*base, "--drop-camera", "1@x"], "write it as CAMERA@A:B")
    one_error(capsys, [*base, "--pressure", "tcp:9"], "write udp:PORT")
    one_error(capsys, [*base, "--ecg", "tcp:9"], "--ecg 'tcp:9': write udp:PORT")
    one_error(capsys, [*base, "--ecg", "serial:/dev/no-such-line"],
              "--ecg serial:/dev/no-such-line: ")
    one_error(capsys, [*base, "--max-queue", "-1"], "--max-queue -1")
    one_error(capsys, [*base, "--rt-priority", "100"],
              "--rt-priority 100: 2 to 99 (SCHED_FIFO's priorities above the app's), or 0 "
              "for normal priority")
    one_error(capsys, [*base, "--rt-priority", "1"], "--rt-priority 1: 2 to 99")
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "keep.txt").write_text("mine")
    one_error(capsys, [*base, "--record", str(tmp_path / "rec")], "the folder is not empty")
    assert (tmp_path / "rec" / "keep.txt").read_text() == "mine"
    one_error(capsys, [*base, "--host", "0.0.0.0", "--no-app", "--rig", "x"],
              "--rig is for --cameras")


def test_a_run_that_ends_before_the_initialization(capsys: pytest.CaptureFixture[str],
                                                   tmp_path: Path) -> None:
    out = tmp_path / "out"
    one_error(capsys, ["--replay", str(SAMPLE), "--no-app", "--duration", "1", "--speed",
                       "10", "--out", str(out), "--record", str(tmp_path / "rec")],
              "the run ended after 30 frames, before the 2 heartbeats")
    assert not out.exists() and not (tmp_path / "rec").exists()  # nothing written


def test_the_kernels_are_compiled_before_the_cameras_start(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """The first run on a machine compiles for about half a minute: before the sources
    start (not inside the initialization, holding the first frames back), saying so when
    it takes a while."""
    import core.tracking
    from app import cli_live
    from core.data.live_sources import ReplaySource

    order: list[str] = []

    def slow_warm_up(n_cameras: int) -> None:
        order.append(f"warm_up({n_cameras})")
        time.sleep(cli_live.COMPILE_NOTICE_S + 0.5)

    start = ReplaySource.start
    monkeypatch.setattr(core.tracking, "warm_up", slow_warm_up)
    monkeypatch.setattr(ReplaySource, "start",
                        lambda self, *a: (order.append("cameras"), start(self, *a))[1])
    code, err = run_cli(["--replay", str(SAMPLE), "--no-app", "--duration", "1", "--speed",
                         "10"], capsys)
    assert code == 2  # the replay ends before the initialization: beside the point here
    assert order == ["warm_up(3)", "cameras"]
    assert any(e.startswith("live: compiling the tracker's kernels") for e in err), err


@pytest.mark.slow
def test_sigterm_ends_the_run_and_writes_its_outputs(capsys: pytest.CaptureFixture[str],
                                                     tmp_path: Path) -> None:
    out, rec = tmp_path / "out", tmp_path / "rec"
    told = sys.stderr  # captured: its text so far is readable

    def terminate_once_tracking() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if "live: tracking" in told.getvalue():  # type: ignore[attr-defined]
                break
            time.sleep(0.05)
        time.sleep(0.3)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=terminate_once_tracking, daemon=True).start()
    code = main(["live", "--replay", str(SAMPLE), "--no-app", "--loop", "3",
                 "--init-frames", "0:30", "--no-carrier-motion", "--no-identify-parameters",
                 "--out", str(out), "--record", str(rec)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "live: interrupted; finishing the outputs" in captured.err
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["interrupted"] and summary["frames_tracked"] > 0
    est = read_estimates(out / "estimates.npz")
    recorded = load_recording(rec)
    try:
        assert est.estimate.shape[0] == recorded.frame_count == summary["frames_arrived"]
    finally:
        recorded.close()
    tracked = np.isfinite(est.estimate[:, 0, 0])
    assert tracked[30:30 + summary["frames_tracked"]].all()
    written = json.loads((out / "live.json").read_text())
    assert written["init_frames"] == [0, 30]
    # the live threads asked for real-time priority 10 (the default); granted or not, the
    # run says which
    assert written["realtime"]["priority"] == 10
    told = [e for e in captured.err.splitlines() if e.startswith("live: the cameras and the "
                                                                 "tracker run at ")]
    assert len(told) == 1
    assert ("real-time priority 10" in told[0]) == written["realtime"]["granted"]
    # and this process's threads have their own policy back
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_a_pressure_stream_of_garbage(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    stop = threading.Event()

    def send_garbage() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not stop.wait(0.05):
                s.sendto(b"PRESSURE=12.5 kPa\n", ("127.0.0.1", port))

    threading.Thread(target=send_garbage, daemon=True).start()
    try:
        one_error(capsys, ["--replay", str(SAMPLE), "--no-app", "--pressure",
                           f"udp:127.0.0.1:{port}"],
                  "the stream sends lines that are not 'time_s,value' (e.g. "
                  "'PRESSURE=12.5 kPa')")
    finally:
        stop.set()


def test_a_run_on_a_serial_pressure_line(capsys: pytest.CaptureFixture[str],
                                         tmp_path: Path) -> None:
    """``--pressure serial:DEVICE`` (a pseudo-terminal here, written as a monitor writes):
    the run initializes on the line's beats and tracks; every recorded frame's pressure is
    the line's, not the replayed recording's own; garbage lines are counted, not fatal."""
    pytest.importorskip("serial")
    sender, device = os.openpty()
    port = os.ttyname(device)
    sample = load_recording(SAMPLE, check_frames=False)
    t_rec, p_rec = sample.signals.time_s, sample.signals.pressure_kpa
    sample.close()
    speed = 10.0
    stop = threading.Event()

    def monitor() -> None:  # the recording's pressure at its own pace, wall-clock stamped
        t0 = time.time()
        while not stop.wait(0.002):
            now = time.time()
            p = float(np.interp(((now - t0) * speed) % t_rec[-1], t_rec, p_rec))
            os.write(sender, f"{now:.6f},{p:.4f}\r\n".encode())
            if int(4 * (now - t0)) % 2 and int(4 * (now - 0.002 - t0)) % 2 == 0:
                os.write(sender, b"P=oops\r\n")  # twice a second

    writer = threading.Thread(target=monitor, daemon=True)
    writer.start()
    out, rec = tmp_path / "out", tmp_path / "rec"
    try:
        code = main(["live", "--replay", str(SAMPLE), "--no-app", "--speed", str(speed),
                     "--duration", "6", "--init-frames", "0:60", "--no-carrier-motion",
                     "--no-identify-parameters", "--pressure", f"serial:{port}",
                     "--out", str(out), "--record", str(rec)])
    finally:
        stop.set()
        writer.join()
        os.close(sender)
        os.close(device)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"pressure from serial line {port}" in captured.err
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["frames_tracked"] > 0 and summary["pressure_garbage_lines"] >= 1
    recorded = load_recording(rec)
    try:
        p = recorded.signals.pressure_kpa
        assert np.isfinite(p).all() and p.min() >= p_rec.min() - 1e-6
        assert p.max() <= p_rec.max() + 1e-6
        assert not np.allclose(p, p_rec[:p.size])  # the line's, not the replay's own
    finally:
        recorded.close()
