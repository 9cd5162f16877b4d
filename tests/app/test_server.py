"""The app without a browser: start, render, plug-in annotators, open recordings, clicks."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import app.server as server_module
from app.server import App
from app.viewer.overlay import FrameAnnotations, OverlayLayer
from core.data import Recording
from core.errors import RecordingError


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError("timed out")


@pytest.fixture
def running(small_recording: Path, tmp_path: Path) -> Iterator[App]:
    a = App(small_recording, port=0, roots=[tmp_path], export_dir=tmp_path / "exports")
    a.start()
    wait_until(lambda: a.current_frame == 0)
    yield a
    a.stop()


def test_starts_on_a_free_port_and_shows_frame_zero(running: App) -> None:
    assert running.port > 0
    assert running.url == f"http://127.0.0.1:{running.port}"
    assert not running.playing
    assert len(running._images) == 3
    img = running._images[0].image
    assert img.shape == (240, 320, 3)
    expected = running.recording.image(0, 0)[..., ::-1]  # BGR -> RGB, before the overlay
    assert np.mean(np.abs(img.astype(int) - expected)) < 10  # the frame, plus thin overlays


def test_a_plugged_in_annotator_is_drawn(running: App) -> None:
    class Box:
        def annotate(self, recording: Recording, k: int) -> FrameAnnotations:
            layers = [()] * recording.camera_count
            layers[1] = (OverlayLayer(np.array([[40.0, 200.0]]), (255, 0, 255), "dot",
                                      radius_px=12.0),)
            return FrameAnnotations(cameras=tuple(layers))

    running.set_annotator("tracking", Box())
    wait_until(lambda: tuple(running._images[1].image[200, 40]) == (255, 0, 255))
    assert tuple(running._images[0].image[200, 40]) != (255, 0, 255)
    running.set_annotator("tracking", None)
    wait_until(lambda: tuple(running._images[1].image[200, 40]) != (255, 0, 255))


def test_truth_overlay_can_be_switched_off(running: App) -> None:
    rec = running.recording
    u, v = np.round(running._annotations(rec, 0).cameras[0][0].points_px[0]).astype(int)
    ring = (v, u + 9 * 320 // 640 + 1)  # on the drawn circle (radius 9 px at 640 px)
    with_truth = running._images[0].image.copy()
    running._gt_images.value = False
    running.worker.submit(running._redraw)
    wait_until(lambda: not np.array_equal(running._images[0].image, with_truth))
    np.testing.assert_allclose(running._images[0].image[ring].astype(int),
                               rec.image(0, 0)[ring][::-1].astype(int), atol=12)


def test_a_broken_recording_keeps_the_current_one(running: App, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "recording.json").write_text('{"format": "heart-recording", "version": 7}')
    before = running.recording
    done: list[bool] = []
    running.worker.submit(lambda: running._open_recording(bad, None))
    running.worker.submit(lambda: done.append(True))
    wait_until(lambda: bool(done))
    assert running.recording is before
    running.worker.step(1)
    wait_until(lambda: running.current_frame == 1)


def test_opening_another_recording_replaces_everything(
        running: App, recording_factory: Callable[..., Path]) -> None:
    other = recording_factory("longer", frames=12, width=200, height=150)
    done: list[bool] = []
    running.worker.submit(lambda: running._open_recording(other, None))
    running.worker.submit(lambda: done.append(True))
    wait_until(lambda: bool(done) and running.current_frame == 0)
    assert running.recording.path == other.resolve()
    assert running._slider.max == 11
    assert [h.image.shape for h in running._images] == [(150, 200, 3)] * 3
    assert "longer" in running._info.content


def test_a_click_on_a_frustum_gives_the_pixel(running: App) -> None:
    cam, plane = running.recording.cameras[2], running.view.planes[2]
    pixel = np.array([100.0, 60.0])
    world = cam.R.T @ (plane.local_from_pixel(pixel[None])[0] - cam.t)
    origin = np.array([300.0, -700.0, 900.0])
    event = SimpleNamespace(ray_origin=tuple(origin), ray_direction=tuple(world - origin),
                            client=None)
    running._on_frustum_click(2, event)  # type: ignore[arg-type]
    got = running.last_click
    assert got is not None and got[0] == 2
    np.testing.assert_allclose(got[1], pixel, atol=1e-6)
    assert "(100.0, 60.0)" in running._click_info.content


def test_the_missing_default_sample_is_reported(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="sample"):
        App(None, port=0, sample_root=tmp_path).start()


class FakeClient:
    """Stands in for a browser: collects notifications."""

    def __init__(self) -> None:
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title: str, body: str, **_: object) -> None:
        self.notes.append((title, body))


def test_samples_are_offered_and_opened(recording_factory: Callable[..., Path],
                                        tmp_path: Path) -> None:
    standard = recording_factory("samples/standard", frames=6)
    recording_factory("samples/occlusion", frames=9)
    a = App(None, port=0, sample_root=standard.parent)
    a.start()
    try:
        assert a.recording.path == standard.resolve()
        assert a._samples.options == (server_module.NO_SAMPLE, "occlusion", "standard")
        assert a._samples.value == "standard"
        client = FakeClient()
        a._samples.value = "occlusion"  # what a browser's choice sets, then the callback:
        a._on_sample(SimpleNamespace(client=client))  # type: ignore[arg-type]
        wait_until(lambda: bool(client.notes))
        assert client.notes[0][0] == "Recording opened"
        assert a.recording.path.name == "occlusion" and a.recording.frame_count == 9
    finally:
        a.stop()


def test_a_folder_outside_the_roots_is_refused_with_a_notification(running: App) -> None:
    client = FakeClient()
    running._folder.value = "/"
    running._on_open_folder(SimpleNamespace(client=client))  # type: ignore[arg-type]
    assert client.notes and client.notes[0][0] == "Cannot open recording"
    assert "outside the folders" in client.notes[0][1]


def test_frustum_images_can_be_switched_off(running: App) -> None:
    assert all(h.image is not None for h in running.view.frusta)
    assert running.view.frusta[0].image.shape == (240, 320, 3)
    running._frusta_images.value = False
    running.worker.submit(running._frusta_changed)
    wait_until(lambda: all(h.image is None for h in running.view.frusta))
    running.worker.step(1)
    wait_until(lambda: running.current_frame == 1)
    assert all(h.image is None for h in running.view.frusta)


@pytest.mark.parametrize("width,height", [(320, 240), (640, 480)])
def test_render_throughput(recording_factory: Callable[..., Path], tmp_path: Path,
                           width: int, height: int) -> None:
    """Prints the time to decode, annotate, encode and send one frame of 3 cameras.

    Measured, never asserted (the machine is shared). The frames are read twice: the first
    pass decodes the video, the second hits the frame cache as scrubbing does.
    """
    path = recording_factory(f"r{width}", frames=40, width=width, height=height)
    a = App(path, port=0, export_dir=tmp_path)
    a.start()
    try:
        n = a.recording.frame_count
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            for k in range(n):
                a._render(k)
            times.append((time.perf_counter() - t0) / n)
        print(f"\nrender of one frame of 3 cameras at {width}x{height}: "
              f"{1e3 * times[0]:.1f} ms decoding ({1 / times[0]:.0f} frames/s), "
              f"{1e3 * times[1]:.1f} ms cached ({1 / times[1]:.0f} frames/s)")
        assert a._slider.value == n - 1
        assert a._images[0].image.shape == (height, width, 3)
    finally:
        a.stop()


def test_speed_and_loop_controls_reach_the_player(running: App) -> None:
    running._speed.value = "4x"
    running._loop.value = False
    state = running.worker.state()
    assert state.speed == 4.0 and state.loop is False
    running._speed.value = "0.25x"
    assert running.worker.state().speed == 0.25


def test_pixel_click_handlers_run_in_the_worker(running: App) -> None:
    import threading

    from core.errors import TrackingError

    seen: list[tuple[int, tuple[float, float], str]] = []

    def add_landmark(camera: int, pixel: np.ndarray, client: object) -> None:
        seen.append((camera, (float(pixel[0]), float(pixel[1])),
                     threading.current_thread().name))
        raise TrackingError("no marker near this pixel")

    running.add_pixel_click_handler(add_landmark)
    cam, plane = running.recording.cameras[1], running.view.planes[1]
    pixel = np.array([50.0, 70.0])
    world = cam.R.T @ (plane.local_from_pixel(pixel[None])[0] - cam.t)
    client = FakeClient()
    event = SimpleNamespace(ray_origin=tuple(cam.center_world),
                            ray_direction=tuple(world - cam.center_world), client=client)
    running._on_frustum_click(1, event)  # type: ignore[arg-type]
    wait_until(lambda: len(client.notes) >= 2)
    assert seen[0][0] == 1 and seen[0][2] == "playback"
    np.testing.assert_allclose(seen[0][1], pixel, atol=1e-6)
    assert client.notes[-1] == ("Not possible", "no marker near this pixel")


def test_serve_prints_its_url_and_stops_on_ctrl_c(small_recording: Path) -> None:
    import signal
    import subprocess
    import sys
    import tempfile
    import urllib.request

    repo = Path(server_module.__file__).resolve().parents[1]
    # Ctrl-C as a terminal delivers it: a test run started in the background of a
    # non-interactive shell has SIGINT ignored, and a child inherits that (the server never
    # saw the Ctrl-C; faulthandler showed it still asleep in serve)
    code = ("import signal, sys; from pathlib import Path; from app.server import serve; "
            "signal.signal(signal.SIGINT, signal.default_int_handler); "
            "serve(Path(sys.argv[1]), port=0)")
    # stderr to a file, never an unread pipe (a full pipe would stop the server mid-exit);
    # faulthandler: a server that does not stop says where it hangs (SIGABRT dumps its
    # threads into that file, shown in the failure)
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-c", code,
                                 str(small_recording)], cwd=repo, stdout=subprocess.PIPE,
                                stderr=err, text=True)
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            assert "open http://127.0.0.1:" in line
            url = line.split("open ", 1)[1].split()[0]
            with urllib.request.urlopen(url, timeout=10) as r:  # the served page answers
                assert r.status == 200
            proc.send_signal(signal.SIGINT)
            try:
                code_ = proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGABRT)
                proc.wait(timeout=10)
                err.seek(0)
                pytest.fail("the server did not stop within 20 s of Ctrl-C:\n" + err.read())
            err.seek(0)
            assert code_ == 0, err.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_serve_is_the_default_command() -> None:
    from app.cli import _with_command, build_parser

    assert _with_command([]) == ["serve"]
    assert _with_command(["--port", "8081"]) == ["serve", "--port", "8081"]
    assert _with_command(["info", "rec"]) == ["info", "rec"]
    assert _with_command(["--help"]) == ["--help"]
    args = build_parser().parse_args(_with_command(["--host", "0.0.0.0", "--port", "8081"]))
    assert args.command == "serve" and args.port == 8081 and args.host == "0.0.0.0"
