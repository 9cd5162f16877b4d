"""The tracking panel's actions, without a browser: a real session on a short recording.

The actions are called as viser would (with a stand-in event), and the worker is flushed
before each check.
"""

from __future__ import annotations

import threading
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.server import App
from app.viewer.overlay import project_points
from app.viewer.tracking_view import OCCLUDED_TEXT
from core.errors import TrackingError
from core.tracking.config import TrackingConfig
from core.tracking.occlusion import FrameRange

FAST = TrackingConfig(init_frames=(0, 20), identify_parameters=False, state_noise_mm2=0.01,
                      carrier_motion=False)
CLIENT = object()  # a stand-in for the browser that asked


def flush(app: App, timeout_s: float = 60.0) -> None:
    """Wait until the worker has run everything queued so far."""
    done = threading.Event()
    app.worker.submit(done.set)
    assert done.wait(timeout_s), "the worker did not get through its queue"


def in_worker(app: App, fn: Any, *args: Any, timeout_s: float = 60.0) -> Any:
    """Run ``fn(*args)`` in the app's worker (as the app does); its result or its error."""
    box: dict[str, Any] = {}
    done = threading.Event()

    def task() -> None:
        try:
            box["value"] = fn(*args)
        except BaseException as e:  # handed to the test thread
            box["error"] = e
        finally:
            done.set()
    app.worker.submit(task)
    assert done.wait(timeout_s), "the worker did not run the task"
    if "error" in box:
        raise box["error"]
    return box.get("value")


def show(app: App, k: int, timeout_s: float = 60.0) -> None:
    """Seek frame ``k`` and wait until it is drawn (tasks run before frames)."""
    app.worker.seek(k)
    done = threading.Event()

    def check() -> None:
        while app.current_frame != k:
            threading.Event().wait(0.02)
        done.set()
    threading.Thread(target=check, daemon=True).start()
    assert done.wait(timeout_s), (f"frame {k} was not shown (shown: {app.current_frame}, "
                                  f"tracked: {app.tracking.session.frame})")
    flush(app)


def event(**kw: Any) -> Any:
    return types.SimpleNamespace(client=CLIENT, **kw)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory: pytest.TempPathFactory, standard_recording: Path
            ) -> Iterator[tuple[App, list[tuple[str, str, bool]]]]:
    app = App(standard_recording, port=0, export_dir=tmp_path_factory.mktemp("out"),
              tracking_config=FAST)
    told: list[tuple[str, str, bool]] = []
    app.start()
    app.notify = lambda client, title, body, error=False: told.append(  # type: ignore[method-assign,misc]
        (title, body, error))
    panel = app.tracking
    panel._on_start(event())
    done = threading.Event()

    def wait() -> None:
        while panel.annotator is None and not any(t[2] for t in told):
            threading.Event().wait(0.05)
        done.set()
    threading.Thread(target=wait, daemon=True).start()
    assert done.wait(180), "the initialization did not end"
    flush(app)
    yield app, told
    app.stop()


def test_initialization_shows_the_values_and_hides_the_truth(tracked: Any) -> None:
    app, told = tracked
    panel = app.tracking
    assert panel.session.state == "tracking"
    assert ("Tracking", f"initialized in {panel.init_seconds:.1f} s; "
            f"{len(panel.session.landmark_ids())} landmarks", False) in told
    assert "E_kpa" in panel.params_md.content and "process (kPa²)" in panel.params_md.content
    assert not app._gt_images.value
    assert panel.start_btn.disabled and not panel.reset_btn.disabled
    panel._on_start(event())  # a second start is refused
    assert told[-1][0] == "Not possible" and "reset it first" in told[-1][1]


def test_showing_a_frame_steps_once_and_scrubbing_back_uses_the_store(tracked: Any) -> None:
    app, _ = tracked
    s, ann = app.tracking.session, app.tracking.annotator
    k = s.frame + 3
    show(app, k)
    assert s.frame == k and app.current_frame == k
    assert {k - 2, k - 1, k} <= set(ann.results)
    n = len(s.history)
    a1 = ann.annotate(app.recording, k)
    a2 = ann.annotate(app.recording, k - 10)  # the initialization window: from the record
    assert s.frame == k and len(s.history) == n
    assert len(a1.cameras) == 3 and any(a1.cameras) and any(a2.cameras)
    assert f"frame **{k}** (tracking" in app.tracking.state_md.content


def test_each_noise_field_sends_only_its_value_and_R_stays_as_identified(
        tracked: Any) -> None:
    app, told = tracked
    panel, s = app.tracking, app.tracking.session
    R0 = s.report.measurement_cov_mm2
    np.testing.assert_array_equal(s.measurement_cov_mm2, R0)
    assert np.ptp(np.diag(R0)) > 0.05 * np.mean(np.diag(R0))  # anisotropic as identified
    assert panel.noise_meas.value == 1.0 and "R per axis (mm²)" in panel.noise_meas_md.content
    assert not panel.noise_process.disabled  # usable once the noise is identified
    q0 = s.state_noise_mm2
    # the process noise: R stays exactly as identified (not its mean diagonal)
    panel.noise_process.value = 0.25
    panel._on_noise(event(), "process_kpa2")
    flush(app)
    assert s.process_noise_kpa2 == 0.25 and s.state_noise_mm2 == q0
    np.testing.assert_array_equal(s.measurement_cov_mm2, R0)
    # the measurement field scales the identified R, each axis alike
    panel.noise_meas.value = 2.0
    panel._on_noise(event(), "measurement_scale")
    flush(app)
    np.testing.assert_allclose(s.measurement_cov_mm2, 2.0 * R0, rtol=1e-15)
    assert s.process_noise_kpa2 == 0.25
    assert f"z {2.0 * R0[2, 2]:.3g}" in panel.noise_meas_md.content
    panel.noise_state.value = 0.003
    panel._on_noise(event(), "state_mm2")
    flush(app)
    assert s.state_noise_mm2 == 0.003
    np.testing.assert_allclose(s.measurement_cov_mm2, 2.0 * R0, rtol=1e-15)
    panel.noise_meas.value = 1.0
    panel._on_noise(event(), "measurement_scale")
    flush(app)
    np.testing.assert_allclose(s.measurement_cov_mm2, R0, rtol=1e-15)
    panel.horizon.value = 7
    panel._on_horizon(event())
    flush(app)
    assert s.horizon == 7


def test_absurd_live_settings_are_refused_and_the_last_good_value_stays(
        tracked: Any) -> None:
    app, told = tracked
    panel, s = app.tracking, app.tracking.session
    R = s.measurement_cov_mm2.copy()
    good = (s.process_noise_kpa2, s.state_noise_mm2)
    for which, handle, bad in (("process_kpa2", panel.noise_process, 1e300),
                               ("process_kpa2", panel.noise_process, 1e-300),
                               ("measurement_scale", panel.noise_meas, 1e-300),
                               ("measurement_scale", panel.noise_meas, 1e300),
                               ("state_mm2", panel.noise_state, 1e300)):
        n = len(told)
        handle.value = bad
        panel._on_noise(event(), which)
        flush(app)
        assert len(told) == n + 1 and told[-1][2] and "previous value stays" in told[-1][1]
        assert handle.value != bad  # the widget shows the value in use again
    assert panel.noise_process.value == good[0] and panel.noise_state.value == good[1]
    assert panel.noise_meas.value == 1.0
    np.testing.assert_array_equal(s.measurement_cov_mm2, R)
    assert (s.process_noise_kpa2, s.state_noise_mm2) == good
    panel.horizon.value = 1000
    panel._on_horizon(event())
    flush(app)
    assert told[-1][2] and "horizon" in told[-1][1]
    assert s.horizon == 7 and panel.horizon.value == 7
    panel.occ_n.value = 1e300
    panel._on_occlude_next(event())
    flush(app)
    assert told[-1][2] and "occluded frames" in told[-1][1] and panel.occ_n.value == 80
    assert s.occlusions.describe() == "none"
    # tracking goes on: the next frames are tracked and drawn
    n = len(told)
    k = s.frame + 2
    show(app, k)
    assert s.frame == k and np.all(np.isfinite(s.history.at(k).estimate))
    assert not any(t[2] for t in told[n:])


def test_camera_occlusion_marks_only_that_camera_and_clears(tracked: Any) -> None:
    app, told = tracked
    panel, s = app.tracking, app.tracking.session
    a = s.frame + 1
    panel.occ_cams[1].value = True
    panel.occ_range.value = f"{a}:{a + 2}"
    panel._on_occlude_range(event())
    flush(app)
    assert s.occlusions.cameras == {1: [FrameRange(a, a + 2)]} and not s.occlusions.total
    show(app, a)
    ann = panel.annotator.annotate(app.recording, a)
    assert ann.banners == {1: OCCLUDED_TEXT}
    assert "cameras **OCCLUDED**" in panel.state_md.content
    panel.occ_cams[1].value = False
    panel.occ_range.value = "9:3"
    panel._on_occlude_range(event())
    flush(app)
    assert told[-1][2] and "empty or negative" in told[-1][1]
    in_worker(app, panel._clear_occlusions, None)
    assert s.occlusions.describe() == "none"
    # frames the session has tracked already: it goes back and tracks them again, occluded
    # (on frames after the landmark changes of the tests above, which therefore stay)
    show(app, s.frame + 8)
    ids = list(s.landmark_ids())
    last = s.frame
    a = last - 5
    before = s.history.at(a).estimate.copy()
    panel.occ_range.value = f"{a}:{last - 2}"  # the last two frames measured again

    def occlude_and_look() -> tuple[int, Any]:
        # the state right after the occlusion, in the same worker task: the worker then
        # draws (and so tracks) the frame the occlusion seeks to
        panel._occlude(FrameRange.parse(panel.occ_range.value), None)
        return s.frame, panel.annotator.result(a)

    frame, old_result = in_worker(app, occlude_and_look)
    assert not told[-1][2] and "went back to frame" in told[-1][1]
    assert frame == a - 1 and s.occlusions.is_total(a)
    assert old_result is None  # the old result of that frame is gone
    show(app, a)  # playback went to the first occluded frame
    show(app, last)
    assert s.frame == last and s.history.at(a).occluded
    assert not np.array_equal(s.history.at(a).estimate, before)  # prediction only now
    assert list(s.landmark_ids()) == ids
    in_worker(app, panel._clear_occlusions, None)
    # the initialization window cannot be occluded: a clear refusal, nothing changes
    w0 = s.report.window[0]
    panel.occ_range.value = f"{w0}:{w0 + 2}"
    panel._on_occlude_range(event())
    flush(app)
    assert told[-1][2] and "initialization window" in told[-1][1]
    assert s.occlusions.describe() == "none" and s.frame == last


def test_replace_and_refusals_change_nothing(tracked: Any) -> None:
    app, _ = tracked
    panel, s = app.tracking, app.tracking.session
    ids = list(s.landmark_ids())
    est = s.history.last().estimate
    cam = app.recording.cameras[0]
    px_of = {i: project_points(cam, est[j][None])[0] for j, i in enumerate(ids)}
    panel.landmark.value = str(ids[1])
    panel.click_mode.value = "replaces the selected"
    # the same marker: refused, nothing changes
    with pytest.raises(TrackingError, match="already"):
        in_worker(app, panel._on_pixel, 0, px_of[ids[1]], None)
    assert list(s.landmark_ids()) == ids
    # drop another landmark, then replace the selected one by that marker
    s.drop_landmark(ids[2])
    in_worker(app, panel._on_pixel, 0, px_of[ids[2]], None)
    now = list(s.landmark_ids())
    assert ids[1] not in now and ids[2] not in now and max(now) > max(ids)
    assert panel.click_mode.value == "reads the pixel"
    assert f"| {max(now)} | user |" in panel.table_md.content
    # adding on a frame that is not the newest processed one is refused
    panel.click_mode.value = "adds a landmark"
    show(app, s.frame - 5)
    with pytest.raises(TrackingError, match="newest processed frame"):
        in_worker(app, panel._on_pixel, 0, px_of[ids[3]], None)
    panel.click_mode.value = "reads the pixel"
    show(app, s.frame)


def test_crafted_dropdown_values_are_refused(tracked: Any) -> None:
    """A browser may send any value for a dropdown: only the options are taken."""
    app, _ = tracked
    panel, s = app.tracking, app.tracking.session
    ids = list(s.landmark_ids())
    panel.landmark.value = "../../etc"
    with pytest.raises(TrackingError, match="not one of the landmarks"):
        panel._selected()
    panel.landmark.value = str(max(ids) + 1000)  # a number, but no landmark of this run
    with pytest.raises(TrackingError, match="not one of the landmarks"):
        panel._selected()
    panel.click_mode.value = "deletes everything"
    with pytest.raises(TrackingError, match="camera click"):
        in_worker(app, panel._on_pixel, 0, np.array([10.0, 10.0]), None)
    assert panel.click_mode.value == "reads the pixel"
    assert list(s.landmark_ids()) == ids
    panel.landmark.value = str(ids[0])


def test_a_jump_forward_reports_its_progress_and_a_sphere_click_selects(tracked: Any
                                                                         ) -> None:
    app, _ = tracked
    panel, s = app.tracking, app.tracking.session
    seen: list[tuple[int, int]] = []
    keep = panel.annotator.progress
    panel.annotator.progress = lambda j, k: seen.append((j, k))
    try:
        target = s.frame + 25
        show(app, target)
    finally:
        panel.annotator.progress = keep
    assert s.frame == target and len(seen) >= 2
    assert all(k == target for _, k in seen) and [j for j, _ in seen] == sorted(
        j for j, _ in seen)
    lid = int(panel.scene.ids[3])
    panel.scene._clicked(types.SimpleNamespace(instance_index=3, client=None))
    assert panel.landmark.value == str(lid)


def test_save_never_overwrites(tracked: Any) -> None:
    app, told = tracked
    panel = app.tracking
    first = in_worker(app, panel._save, None)
    second = in_worker(app, panel._save, None)
    assert first != second and first.exists() and second.exists()
    with np.load(first) as z:
        T, L = app.recording.frame_count, len(panel.session.history.references)
        assert z["estimate"].shape == (T, L, 3)
        assert np.isfinite(z["estimate"][panel.session.frame]).any()
    assert str(second) in panel.save_md.content


def test_reset_forgets_the_session(tracked: Any) -> None:
    app, _ = tracked
    panel = app.tracking
    in_worker(app, panel._reset, None)
    assert panel.session is None and panel.annotator is None and panel.scene is None
    assert "tracking" not in app._annotators
    assert panel.state_md.content == "State: **idle**" and not panel.start_btn.disabled
    with pytest.raises(TrackingError, match="start the initialization"):
        panel._tracking_session()
