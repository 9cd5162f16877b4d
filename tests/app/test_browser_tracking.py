"""The tracking controls in a real browser: Playwright drives Debian's Chromium.

One app serves a 100-frame recording of the synthetic world; the tests run in order on it:
initialization, stepping, dropping a landmark and adding it back by clicking its marker in a
camera image, an occlusion. Each prints the time from the click to the visible change
(wall clock on a shared machine: reported, never asserted); screenshots go to
``tests/app/screenshots/``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.server import App
from app.viewer.overlay import project_points
from core.tracking.config import TrackingConfig
from tests.app.browser_kit import (
    NEEDS_CHROMIUM,
    chromium,
    click_frustum_pixel,
    shot,
    wait_until,
)

VIEWPORT = {"width": 1400, "height": 900}
# A short initialization (20 frames, prior parameters, no carrier): the controls are under
# test here, not the identification.
FAST = TrackingConfig(init_frames=(0, 20), identify_parameters=False, state_noise_mm2=0.01,
                      carrier_motion=False)

pytestmark = [
    pytest.mark.browser,
    NEEDS_CHROMIUM,
]


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory, standard_recording: Path) -> Iterator[App]:
    a = App(standard_recording, port=0, export_dir=tmp_path_factory.mktemp("exports"),
            tracking_config=FAST)
    a.start()
    yield a
    a.stop()


@pytest.fixture(scope="module")
def page(app: App) -> Iterator[Any]:
    with chromium() as b:
        pg = b.new_page(viewport=VIEWPORT)
        pg.goto(app.url)
        pg.wait_for_function(
            "() => document.querySelectorAll(\"img[src^='blob:']\").length >= 3",
            timeout=20_000)
        pg.evaluate(WATCH_JS)
        yield pg


WATCH_JS = """() => {
  window.__lastClick = null;
  document.addEventListener('pointerdown', () => { window.__lastClick = performance.now(); },
                            true);
}"""


def ms_until_text(page: Any, text: str, timeout_ms: float = 20_000) -> float:
    """Wait until ``text`` is on the page; ms from the last pointer-down to that, in the
    page's own clock (polled every animation frame)."""
    page.wait_for_function("t => document.body.innerText.includes(t)", arg=text,
                           polling="raf", timeout=timeout_ms)
    return float(page.evaluate("() => performance.now() - window.__lastClick"))


def test_start_initialization_reaches_tracking(app: App, page: Any) -> None:
    page.get_by_role("button", name="Start initialization").click()
    t_first = ms_until_text(page, "initializing")
    t_done = ms_until_text(page, "State: tracking", timeout_ms=120_000) / 1e3
    assert app.tracking.session is not None and app.tracking.session.state == "tracking"
    page.get_by_text("E_kpa", exact=False).first.wait_for(timeout=10_000)
    time.sleep(0.5)
    print(f"\n'Start initialization' -> 'initializing' shown: {t_first:.0f} ms; "
          f"-> 'tracking' shown: {t_done:.1f} s (initialization "
          f"{app.tracking.init_seconds:.1f} s); screenshot {shot(page, 'tracking_initialized')}")


def test_frames_advance_with_overlays(app: App, page: Any) -> None:
    s = app.tracking.session
    assert s is not None
    first = s.frame + 1
    app.worker.seek(first)
    page.get_by_text(f"frame {first} (tracking", exact=False).first.wait_for(timeout=20_000)
    page.get_by_role("button", name="Forward").click()
    dt = ms_until_text(page, f"frame {first + 1} (tracking")
    res = app.tracking.annotator.result(first + 1)  # type: ignore[union-attr]
    assert res is not None and res.outcome is not None
    assert sum(st == "tracked" for st in res.states) >= 0.8 * len(res.states)
    # Scrub back: the stored result is shown, nothing is processed again.
    processed = s.frame
    app.worker.seek(first - 3)
    page.get_by_text(f"frame {first - 3} (", exact=False).first.wait_for(timeout=20_000)
    assert s.frame == processed
    app.worker.seek(first + 1)
    page.get_by_text(f"frame {first + 1} (tracking", exact=False).first.wait_for(
        timeout=20_000)
    time.sleep(0.8)
    print(f"\n'Forward' while tracking -> next frame's state shown: {dt:.0f} ms; "
          f"screenshot {shot(page, 'tracking_frame')}")


def test_view_buttons_move_the_browsers_camera(app: App, page: Any) -> None:
    """"Patch" brings this browser's camera close to the tracked landmarks, "Whole rig" back
    to the overview."""
    s = app.tracking.session
    assert s is not None and app.server is not None and app.view is not None
    client = next(iter(app.server.get_clients().values()))
    centre = np.nanmean(s.history.last().estimate, axis=0)  # type: ignore[union-attr]
    page.get_by_role("button", name="Patch").click()
    wait_until(lambda: np.allclose(client.camera.look_at, centre, atol=0.5),
               what="the camera looking at the patch")
    near = float(np.linalg.norm(np.asarray(client.camera.position) - centre))
    ov = app.view.view
    assert near < 0.5 * float(np.linalg.norm(ov.position - ov.look_at))
    time.sleep(1.0)
    print(f"\nscreenshot {shot(page, 'patch_view')}")
    page.get_by_role("button", name="Whole rig").click()
    wait_until(lambda: np.allclose(client.camera.look_at, ov.look_at, atol=0.5),
               what="the camera back at the overview")


def _click_image_pixel(app: App, page: Any, camera: int, pixel: np.ndarray) -> None:
    """Look at ``camera``'s frustum image from just in front, click ``pixel`` of it."""
    assert app.server is not None and app.view is not None and app.recording is not None
    client = next(iter(app.server.get_clients().values()))
    click_frustum_pixel(page, client, app.recording.cameras[camera], app.view.planes[camera],
                        pixel)


def test_drop_a_landmark_and_add_it_back_by_clicking_its_marker(
        app: App, page: Any) -> None:
    panel = app.tracking
    s = panel.session
    assert s is not None
    page.get_by_role("tab", name="Landmarks").click()
    lid = 5
    assert lid in s.landmark_ids()
    marker_world = s.history.last().estimate[list(s.landmark_ids()).index(lid)]  # type: ignore[union-attr]
    panel.landmark.value = str(lid)  # type: ignore[misc]
    wait_until(lambda: panel.landmark.value == str(lid), what="selection")
    time.sleep(0.3)
    page.get_by_role("button", name="Drop").click()
    dt_drop = ms_until_text(page, "Landmark dropped")
    wait_until(lambda: lid not in s.landmark_ids(), what="landmark dropped")
    assert f"| {lid} |" not in panel.table_md.content
    shot(page, "landmark_dropped")

    panel.click_mode.value = "adds a landmark"  # type: ignore[misc]
    time.sleep(0.3)
    assert app.recording is not None
    cam = app.recording.cameras[0]
    pixel = project_points(cam, marker_world[None])[0]
    n_before = len(s.landmark_ids())
    _click_image_pixel(app, page, 0, pixel)
    dt_add = ms_until_text(page, "Landmark added")
    new = max(s.landmark_ids())
    assert len(s.landmark_ids()) == n_before + 1 and new > lid
    page.get_by_text(f"{new}", exact=True).first.wait_for(timeout=10_000)
    assert f"| {new} | user |" in panel.table_md.content
    time.sleep(0.5)
    print(f"\n'Drop' -> notification: {dt_drop:.0f} ms; click on the marker -> "
          f"'Landmark added' shown: {dt_add:.0f} ms; "
          f"screenshot {shot(page, 'landmark_added')}")
    panel.click_mode.value = "reads the pixel"  # type: ignore[misc]


def test_occlusion_shows_and_predictions_go_on(app: App, page: Any) -> None:
    panel = app.tracking
    s = panel.session
    assert s is not None
    assert app.server is not None
    client = next(iter(app.server.get_clients().values()))
    assert app.view is not None
    ov = app.view.view  # look at the patch from above, a little from the images' bottom
    centre = np.nanmean(s.history.last().estimate, axis=0)  # type: ignore[union-attr]
    client.camera.up_direction = ov.up
    client.camera.position = centre + 110.0 * ov.up - 60.0 * ov.image_up
    client.camera.look_at = centre
    page.get_by_role("tab", name="Occlusion").click()
    k0 = s.frame
    page.get_by_role("button", name="Occlude next N frames").click()
    page.get_by_text("Occlusion added", exact=False).first.wait_for(timeout=20_000)
    page.get_by_role("button", name="Forward").click()
    dt = ms_until_text(page, "OCCLUDED - prediction only")
    for _ in range(4):  # four clicks at once: each one frame (also while one draws)
        page.get_by_role("button", name="Forward").click()
    wait_until(lambda: s.frame >= k0 + 5, what="five occluded frames")
    page.get_by_text(f"frame {k0 + 5} (tracking", exact=False).first.wait_for(timeout=20_000)
    for k in range(k0 + 1, k0 + 6):
        rec = s.history.at(k)
        assert rec is not None and rec.occluded
        assert np.isnan(rec.measurement).all()
        np.testing.assert_allclose(rec.estimate, rec.prediction, atol=1e-9)
    res = panel.annotator.result(k0 + 5)  # type: ignore[union-attr]
    assert res is not None and set(res.states) <= {"predicted", "lost"}
    shot(page, "occlusion_tab")
    page.get_by_role("tab", name="Plots").click()
    time.sleep(1.0)
    print(f"\n'Forward' into the occlusion -> 'OCCLUDED' shown: {dt:.0f} ms; "
          f"screenshot {shot(page, 'occluded')}")
    page.get_by_text("z (mm) over time", exact=False).first.scroll_into_view_if_needed()
    time.sleep(0.5)
    shot(page, "plots")
    page.get_by_role("tab", name="Metrics").click()
    page.get_by_text("occlusion-bridging", exact=False).first.wait_for(timeout=10_000)
    shot(page, "metrics")
    page.get_by_role("button", name="Save results").click()
    page.get_by_text("Results saved", exact=False).first.wait_for(timeout=20_000)
    saved = sorted(app.export_dir.glob("*.npz"))
    assert len(saved) == 1


def test_occluding_frames_tracked_already_goes_back_and_tracks_them_again(
        app: App, page: Any) -> None:
    panel = app.tracking
    s = panel.session
    assert s is not None
    page.get_by_role("tab", name="Occlusion").click()
    page.get_by_role("button", name="Clear occlusions").click()
    page.get_by_text("Occlusions cleared", exact=False).first.wait_for(timeout=20_000)
    for _ in range(12):  # track a dozen frames with every measurement
        page.get_by_role("button", name="Forward").click()
    wait_until(lambda: app.current_frame == s.frame and s.frame >= 12, what="frames tracked")
    last = s.frame
    a, b = last - 8, last - 3
    assert not s.history.at(a).occluded  # type: ignore[union-attr]
    # the tab's text box (the recording's folder box below it is the other one)
    box = page.locator("input.mantine-TextInput-input:visible").first
    box.fill(f"{a}:{b}")
    box.press("Enter")
    wait_until(lambda: panel.occ_range.value == f"{a}:{b}", what="the range typed")
    page.get_by_role("button", name="Occlude range").click()
    page.get_by_text("went back to frame", exact=False).first.wait_for(timeout=20_000)
    # playback goes to the first occluded frame, tracked again without measurements
    wait_until(lambda: app.current_frame == a, what=f"playback at frame {a}")
    page.get_by_text("OCCLUDED - prediction only", exact=False).first.wait_for(timeout=20_000)
    rec = s.history.at(a)
    assert rec is not None and rec.occluded and np.isnan(rec.measurement).all()
    print(f"\nscreenshot {shot(page, 'occluded_again')}")
