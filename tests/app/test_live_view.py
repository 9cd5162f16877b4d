"""The app on a live run: the status, the live figures, the cameras with the landmarks
projected into them (a banner where a camera stopped), and the end-of-run button."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from app.live_view import IMAGE_SHRINK, LiveApp
from core.data import load_recording
from core.data.live_groups import FrameGroup
from core.data.live_recording import LiveRecording
from core.data.live_signals import SignalSource
from core.data.live_sources import ReplaySource
from core.errors import HeartTrackerError
from core.live import LiveFrame
from core.live.runner import LiveRunner, RunnerConfig

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "standard"


def test_the_live_app_listens_on_this_machine_only() -> None:
    rec = load_recording(SAMPLE, check_frames=False)
    try:
        with pytest.raises(HeartTrackerError, match="listens on this machine only"):
            LiveApp("0.0.0.0", 0, rec.cameras)
    finally:
        rec.close()


def test_a_page_of_another_origin_cannot_drive_the_live_app() -> None:
    """The recording app's guard: a hostile page's websocket (another Origin) and a rebound
    name are refused; the app's own page opens; closed, the port is no longer guarded."""
    from app.viewer import access
    from tests.app.test_access import http_get, refused_status

    rec = load_recording(SAMPLE, check_frames=False)
    app = LiveApp("127.0.0.1", 0, rec.cameras)
    port = int(app.server.get_port())
    try:
        assert refused_status(port, origin="http://evil.example") == 403
        assert refused_status(port, origin=f"http://rebind.example:{port}",
                              host=f"rebind.example:{port}") == 421
        assert http_get(port, headers={"Host": f"rebind.example:{port}"})[0] == 421
        assert refused_status(port, origin=f"http://127.0.0.1:{port}") is None
    finally:
        app.close()
        rec.close()
    assert access.policy_for(port) is None


def run_with_camera_1_stopped(rec: Any, app: LiveApp
                              ) -> tuple[LiveRecording, LiveRunner, list[np.ndarray]]:
    """A run of the sample attached to the app, not started: frame 0 arrived without camera
    1, the figures say 2 frames tracked and 1 skipped (latencies 4 and 6 ms), and the status
    that camera 1 stopped. Returns the live recording, the runner and frame 0's images."""
    live = LiveRecording(rec.cameras, rec.fps, 10, markers=rec.markers)
    images = rec.images(0)
    live.append(FrameGroup(0, time.time() - 0.05, (images[0], None, images[2])))
    runner = LiveRunner(live, ReplaySource(rec, stop=10), SignalSource(), [app])
    app.attach(runner)
    runner.stats.latencies_ms.extend([4.0, 6.0])
    runner.stats.frames_tracked, runner.stats.frames_skipped = 2, 1
    runner.stats.cameras_live = (True, False, True)
    app.publish_status("tracking", "camera 1 (cam1) stopped delivering")
    return live, runner, images


def test_the_page_shows_the_run() -> None:
    rec = load_recording(SAMPLE)
    app = LiveApp("127.0.0.1", 0, rec.cameras)
    try:
        live, runner, images = run_with_camera_1_stopped(rec, app)
        truth = rec.ground_truth.positions[0]
        n = truth.shape[0]
        valid = np.arange(n) % 2 == 0
        app.publish(LiveFrame(0, time.time() - 0.05, np.arange(n), truth, np.ones(n), valid,
                              None, 0, "tracking", (True, False, True)))
        app._refresh()
        assert app.refresh_error is None
        assert app.status_md.content == "**tracking** · camera 1 (cam1) stopped delivering"
        table = app.figures_md.content
        assert "| latency median / p99 (caught up) | 5.0 ms / 6.0 ms |" in table
        assert "| frames tracked / skipped | 2 / 1 |" in table
        assert "cam0: live, cam1: stopped, cam2: live" in table
        h, w = rec.cameras[0].height // IMAGE_SHRINK, rec.cameras[0].width // IMAGE_SHRINK
        shown = [np.asarray(im.image) for im in app.images]
        assert all(s.shape == (h, w, 3) for s in shown)
        assert shown[1].any()  # the stopped camera's banner on black
        plain = images[0][::IMAGE_SHRINK, ::IMAGE_SHRINK, ::-1].astype(int)
        # the landmarks drawn: measured ones yellow, predicted ones orange (RGB)
        diff = np.abs(shown[0].astype(int) - plain).sum(axis=2) > 120
        assert diff.mean() > 0.001
        yellow = (shown[0][:, :, 0] > 200) & (shown[0][:, :, 1] > 200) & (shown[0][:, :, 2] < 80)
        orange = (shown[0][:, :, 0] > 200) & (shown[0][:, :, 1] < 160) & (shown[0][:, :, 2] < 60)
        assert yellow.sum() > 20 and orange.sum() > 20
        # the plots: the selected landmark's recent frames, measured where valid
        for k in (1, 2):
            live.append(FrameGroup(k, time.time(), tuple(images)))
            app.publish(LiveFrame(k, time.time(), np.arange(n), truth + k, np.ones(n),
                                  np.arange(n) % 2 == (k % 2), None, 0, "tracking",
                                  (True, True, True)))
        app._refresh()
        assert app.refresh_error is None
        assert app.landmark.options[:2] == ("0", "1") and app.landmark.value == "0"
        frames, measured, estimate, low, high = (np.asarray(a) for a in app.plots[0].data)
        assert frames.tolist() == [0.0, 1.0, 2.0]
        np.testing.assert_allclose(estimate, truth[0, 0] + np.arange(3))
        assert np.isnan(measured[1]) and measured[0] == estimate[0]  # landmark 0 at frame 1
        np.testing.assert_allclose(high - estimate, 1.0)
        app._set(horizon=5)  # no session yet: said, nothing changes
        assert "once the initialization is done" in app.controls_md.content
        app._end_run()
        assert runner._stop.is_set()
    finally:
        app.close()
        rec.close()


def test_a_refresh_part_waits_for_the_trackers_idle_time() -> None:
    """A part of a refresh begins right after a publication, not while a frame may be
    tracked: long after the last publication it waits for the next one."""

    from app import live_view

    rec = load_recording(SAMPLE, check_frames=False)
    app = LiveApp("127.0.0.1", 0, rec.cameras)
    try:
        n = 3
        frame = LiveFrame(frame=0, capture_time_s=time.time(), landmark_ids=np.arange(n),
                          positions_mm=np.zeros((n, 3)), sigma3_mm=np.ones(n),
                          valid=np.ones(n, bool), ahead_mm=None, horizon_frames=0,
                          status="tracking", cameras_live=(True, True, True))
        app._period_s = 60.0  # the idle share of a period is a long time: no race here
        app.publish(frame)
        t0 = time.monotonic()
        app._in_idle_time()  # just published: at once
        assert time.monotonic() - t0 < 0.5 * live_view.REFRESH_S
        app._published_at = time.monotonic() - 60.0  # a frame is due: wait for it
        returned = threading.Event()
        waiter = threading.Thread(target=lambda: (app._in_idle_time(), returned.set()))
        app._period_s = 1.0
        waiter.start()
        assert not returned.wait(0.5 * live_view.REFRESH_S)
        app.publish(frame)
        assert returned.wait(5.0)
        waiter.join()
    finally:
        app.close()
        rec.close()


def _ray_to(cam: Any, plane: Any, pixel: np.ndarray) -> SimpleNamespace:
    """A click event whose ray from the camera's centre hits ``pixel`` of its drawn image."""
    world = cam.R.T @ (plane.local_from_pixel(pixel[None])[0] - cam.t)
    return SimpleNamespace(ray_origin=tuple(cam.center_world),
                           ray_direction=tuple(world - cam.center_world), client=None)


def test_occlusions_and_landmarks_on_a_live_run() -> None:
    """The Controls tab on a live run: the next frames occluded (every camera: the stream
    says ``occluded`` and no point is measured; then one camera: tracking goes on with the
    other two), a landmark dropped (gone from the next frames), and the same marker added
    again by a click on its image on a camera's frustum in the 3D view (found on the frame
    shown there while the run tracked on, then measured on every frame); a wrong count, a
    click on no marker, on a frame no longer kept, or a control used before the
    initialization is refused in a line beside the controls."""
    from app.live_view import EVERY_CAMERA
    from app.viewer.overlay import project_points
    from app.viewer.tracking_panel import CLICK_ADD, CLICK_READ
    from tests.live.test_runner import Sink, _quick_runner

    rec = load_recording(SAMPLE)
    app = LiveApp("127.0.0.1", 0, rec.cameras)
    frames = 110
    live = LiveRecording(rec.cameras, rec.fps, frames, markers=rec.markers)
    told: dict[str, str] = {}
    dropped: list[int] = []
    marker: list[int] = []  # the dropped landmark's marker (the truth's index)
    rec_truth = rec.ground_truth.positions
    added_at: list[int] = []  # the session's frame when the click's landmark was added

    class Controls(Sink):  # presses the controls as the run reaches a frame
        def publish(self, frame: LiveFrame) -> None:
            super().publish(frame)
            if frame.frame == 40:
                app.occ_frames.value = 0
                app._occlude()
                told["zero"] = app.controls_md.content
                assert app.occ_frames.value == 30  # the previous count stays
                app.occ_frames.value = 15
                app._occlude()  # every camera: frames 41..55
                told["all"] = app.controls_md.content
            elif frame.frame == 60:
                app.occ_which.value = app.occ_which.options[2]  # camera 1: frames 61..75
                app._occlude()
            elif frame.frame == 80:
                app.drop_which.options = [str(int(i)) for i in frame.landmark_ids]
                app.drop_which.value = app.drop_which.options[3]
                dropped.append(int(app.drop_which.value))
                j = int(np.flatnonzero(frame.landmark_ids == dropped[0])[0])
                truth = rec.ground_truth.positions[frame.frame]
                marker.append(int(np.nanargmin(np.linalg.norm(truth - frame.positions_mm[j],
                                                              axis=1))))
                app._drop()
                told["drop"] = app.controls_md.content
            elif frame.frame == 90:
                app.publish(frame)
                app._refresh()  # the frusta show frame 90; the clicks come while it tracks on
                clicker.start()

    def click() -> None:  # a person, a few frames later
        session = runner.session
        while session.frame < 94 and not runner._stop.is_set():
            time.sleep(0.002)
        cam, plane = rec.cameras[0], app.rig.planes[0]
        pixel = project_points(cam, rec_truth[90][marker[0]][None])[0]
        app._on_frustum_click(0, _ray_to(cam, plane, pixel))
        told["read"] = app.controls_md.content
        app.click_mode.value = CLICK_ADD
        app._on_frustum_click(0, _ray_to(cam, plane, np.array([3.0, 3.0])))
        told["nothing"] = app.controls_md.content
        app.on_pixel(0, pixel, 2)
        told["gone"] = app.controls_md.content
        app._on_frustum_click(0, _ray_to(cam, plane, pixel))
        told["add"] = app.controls_md.content
        added_at.append(session.frame)
        app.click_mode.value = CLICK_READ

    clicker = threading.Thread(target=click)
    sink = Controls()
    runner = _quick_runner(live, ReplaySource(rec, speed=4.0, stop=frames), rec, sink,
                           RunnerConfig(max_queue=None))
    app.attach(runner)
    try:
        app._occlude()  # not initialized yet
        assert "once the initialization is done" in app.controls_md.content
        runner.start()
        assert runner.wait(240.0)
        runner.finish()
        clicker.join(10.0)
    finally:
        app.close()
        rec.close()
    assert runner.error is None, runner.error
    assert told["zero"].startswith("occluded frames must be between 1 and")
    assert told["all"] == f"frames 41..55 withheld ({EVERY_CAMERA}): the model bridges them"
    by_frame = {f.frame: f for f in sink.frames}
    assert all(by_frame[k].status == "occluded" and not by_frame[k].valid.any()
               for k in range(41, 56))
    assert by_frame[40].valid.any() and by_frame[56].valid.any()
    assert all(by_frame[k].status == "tracking" and by_frame[k].valid.any()
               for k in range(61, 76))  # camera 1 withheld: the other two measure
    assert told["drop"] == f"landmark {dropped[0]} dropped"
    assert dropped[0] in by_frame[80].landmark_ids
    assert all(dropped[0] not in by_frame[k].landmark_ids for k in range(81, frames))
    assert told["read"].startswith("clicked cam0, pixel (") and told["read"].endswith(
        ", frame 90")
    assert told["nothing"].startswith("no marker near pixel (3, 3) in camera cam0 at frame 90")
    assert told["gone"].startswith("frame 2 is no longer kept") or \
        told["gone"].startswith("frame 2 is not a tracked frame"), told["gone"]
    added = told["add"]
    assert added.startswith("landmark ") and added.endswith(", frame 90)"), added
    new = int(added.split()[1])
    assert new > dropped[0]
    assert added_at[0] >= 94  # the run had tracked on past the frame shown
    later = [by_frame[k] for k in range(added_at[0] + 1, frames) if k in by_frame]
    assert later and all(new in f.landmark_ids for f in later)
    for f in later[-5:]:  # measured, on the marker that was dropped, as well as the others
        j = int(np.flatnonzero(f.landmark_ids == new)[0])
        assert f.valid[j]
        d = np.linalg.norm(f.positions_mm[:, None] - rec_truth[f.frame][None], axis=2)
        assert np.nanargmin(d[j]) == marker[0]
        assert np.nanmin(d[j]) <= 1.5 * np.median(np.nanmin(d, axis=1))


def test_the_view_moves_between_the_rig_and_the_patch_and_a_bad_click_mode_is_refused(
        ) -> None:
    """"Camera: Whole rig / Patch" moves the clicking browser's camera (the overview, or
    close to the newest frame's landmarks); a click mode a browser made up is refused and
    the mode goes back to reading the pixel."""
    import contextlib

    from app.live_view import PATCH, WHOLE_RIG
    from app.viewer.geometry import close_view
    from app.viewer.scene import VIEW_FOV_RAD
    from app.viewer.tracking_panel import CLICK_READ

    rec = load_recording(SAMPLE, check_frames=False)
    app = LiveApp("127.0.0.1", 0, rec.cameras)
    try:
        client = SimpleNamespace(camera=SimpleNamespace(), atomic=contextlib.nullcontext,
                                 add_notification=lambda *a, **k: None)
        app._move_view(PATCH, client)  # no frame yet: the overview
        np.testing.assert_allclose(client.camera.position, app.view.position)
        pts = rec.ground_truth.positions[0]
        n = pts.shape[0]
        app.publish(LiveFrame(0, time.time(), np.arange(n), pts, np.ones(n),
                              np.ones(n, bool), None, 0, "tracking", (True, True, True)))
        app._move_view(PATCH, client)
        position, look_at = close_view(app.view, pts, fov_rad=VIEW_FOV_RAD)
        np.testing.assert_allclose(client.camera.position, position)
        np.testing.assert_allclose(client.camera.look_at, look_at)
        assert np.linalg.norm(position - look_at) < np.linalg.norm(
            app.view.position - app.view.look_at)  # closer than the whole rig
        app._move_view(WHOLE_RIG, client)
        np.testing.assert_allclose(client.camera.position, app.view.position)
        np.testing.assert_allclose(client.camera.up_direction, app.view.up)
        app.click_mode.value = "deletes everything"
        app.on_pixel(0, np.array([10.0, 10.0]), 0, client)
        assert app.click_mode.value == CLICK_READ
        assert app.controls_md.content.startswith("camera click: 'deletes everything' is not")
    finally:
        app.close()
        rec.close()
