"""The app in a real browser: Playwright drives Debian's Chromium (software WebGL).

Each test prints what it measured (frames shown per second, click-to-change latency);
screenshots go to ``tests/app/screenshots/``. Timings on a shared machine are noisy; they
are reported, never asserted.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.server import App
from tests.app.browser_kit import (
    NEEDS_CHROMIUM,
    chromium,
    click_world,
    look_from,
    screen_from_world,
    shot,
    wait_until,
)

VIEWPORT = {"width": 1400, "height": 860}

pytestmark = [
    pytest.mark.browser,
    NEEDS_CHROMIUM,
]

# Records, in the page, when any <img> changes its source and when the user last clicked.
WATCH_JS = """() => {
  window.__imgChanges = [];
  window.__lastClick = null;
  document.addEventListener('pointerdown', () => { window.__lastClick = performance.now(); },
                            true);
  new MutationObserver(ms => {
    for (const m of ms) if (m.target.tagName === 'IMG') window.__imgChanges.push(performance.now());
  }).observe(document.body, {subtree: true, attributes: true, attributeFilter: ['src']});
}"""


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory, small_recording: Path
           ) -> Iterator[tuple[App, Path]]:
    root = tmp_path_factory.mktemp("root")
    broken = root / "broken"
    broken.mkdir()
    (broken / "recording.json").write_text("{ not json", encoding="utf-8")
    app = App(small_recording, port=0, roots=[root], export_dir=root / "exports")
    app.start()
    yield app, root
    app.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with chromium() as b:
        yield b


def open_page(browser: Any, app: App) -> Any:
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(app.url)
    page.wait_for_function("() => document.querySelectorAll(\"img[src^='blob:']\").length >= 3",
                           timeout=20_000)
    page.evaluate(WATCH_JS)
    return page


@pytest.fixture
def page(browser: Any, served: tuple[App, Path]) -> Iterator[Any]:
    app, _ = served
    app.worker.pause()
    app.worker.set_speed(1.0)
    app.worker.seek(0)
    wait_until(lambda: app.current_frame == 0, what="frame 0")
    pg = open_page(browser, app)
    yield pg
    pg.close()


def test_page_shows_three_camera_images(page: Any, served: tuple[App, Path]) -> None:
    app, _ = served
    imgs = page.locator("img[src^='blob:']")
    assert imgs.count() == 3
    for i in range(3):
        box = imgs.nth(i).bounding_box()
        assert box is not None and box["width"] > 100 and box["height"] > 50
    for name in ("cam0", "cam1", "cam2", "Heart surface tracker"):
        assert page.get_by_text(name, exact=True).first.is_visible()
    page.get_by_text("Frame 0", exact=False).first.wait_for()
    time.sleep(1.0)  # let the 3D view draw
    print(f"\nscreenshot: {shot(page, 'page_loaded')}")


def test_play_advances_frames(page: Any, served: tuple[App, Path]) -> None:
    app, _ = served
    page.get_by_role("button", name="Play").click()
    wait_until(lambda: app.playing, what="playing")
    page.get_by_role("button", name="Pause").wait_for()
    t0 = page.evaluate("() => performance.now()")
    n0 = page.evaluate("() => window.__imgChanges.length")
    time.sleep(3.0)
    t1 = page.evaluate("() => performance.now()")
    n1 = page.evaluate("() => window.__imgChanges.length")
    server_fps = app.worker.shown_fps
    shot(page, "playing")
    page.get_by_role("button", name="Pause").click()
    wait_until(lambda: not app.playing, what="paused")
    browser_fps = (n1 - n0) / 3 / ((t1 - t0) / 1000.0)  # three images change per frame
    print(f"\nplayback at 1x ({app.recording.fps:g} fps recording): server rendered "
          f"{server_fps:.1f} frames/s, browser received {browser_fps:.1f} frames/s")
    assert n1 - n0 >= 3 * 5, "the camera images did not advance while playing"
    assert server_fps > 0


def test_slider_scrubs(page: Any, served: tuple[App, Path]) -> None:
    app, _ = served
    # from frame 0, whatever the tests before left on the page (the slider's keys move
    # from the value the page shows)
    app.worker.seek(0)
    wait_until(lambda: app.current_frame == 0, what="frame 0")
    page.get_by_text("Frame 0 ", exact=False).first.wait_for()
    slider = page.get_by_role("slider").first
    slider.focus()
    for _ in range(5):
        slider.press("ArrowRight")
    wait_until(lambda: app.current_frame == 5, what="frame 5")
    page.get_by_text("Frame 5", exact=False).first.wait_for()
    # Time from a click on "Forward" to the camera images changing, in the page's clock.
    n0 = page.evaluate("() => window.__imgChanges.length")
    page.get_by_role("button", name="Forward").click()
    page.wait_for_function(f"() => window.__imgChanges.length >= {n0 + 3}")
    latency_ms = page.evaluate(
        f"() => window.__imgChanges[{n0 + 2}] - window.__lastClick")
    wait_until(lambda: app.current_frame == 6, what="frame 6")
    print(f"\nclick on Forward -> all three images changed: {latency_ms:.0f} ms")
    shot(page, "scrubbed")


def test_bad_recording_gives_a_notification_and_keeps_the_current(
        page: Any, served: tuple[App, Path]) -> None:
    app, root = served
    before = app.recording.path
    folder = page.locator("input.mantine-TextInput-input:visible").first
    # Outside every allowed root.
    folder.fill(str(root.parent / "elsewhere"))
    page.get_by_role("button", name="Open folder").click()
    page.get_by_text("outside the folders", exact=False).first.wait_for(timeout=10_000)
    # Inside a root, but broken.
    folder.fill(str(root / "broken"))
    page.get_by_role("button", name="Open folder").click()
    page.get_by_text("invalid JSON", exact=False).first.wait_for(timeout=10_000)
    shot(page, "bad_recording")
    assert app.recording.path == before
    page.get_by_role("button", name="Forward").click()  # the current recording still plays
    wait_until(lambda: app.current_frame == 1, what="frame 1 after the error")


def test_click_on_a_camera_image_reports_its_pixel(page: Any, served: tuple[App, Path]) -> None:
    app, _ = served
    assert app.server is not None and app.view is not None
    client = next(iter(app.server.get_clients().values()))
    cam, plane = app.recording.cameras[0], app.view.planes[0]
    # Look at camera 0's image from just in front of the camera, image up on screen up.
    centre_world = cam.R.T @ (np.array([0.0, 0.0, plane.depth_mm]) - cam.t)
    canvas = look_from(page, client, cam.center_world + 0.15 * plane.depth_mm * cam.R[2],
                       centre_world, -cam.R[1])
    assert abs(client.camera.aspect - canvas["width"] / canvas["height"]) < 0.02
    target_px = np.array([0.68 * cam.width, 0.62 * cam.height])
    world = cam.R.T @ (plane.local_from_pixel(target_px[None])[0] - cam.t)
    sx, sy = screen_from_world(client.camera, world, canvas["width"], canvas["height"])
    # How many image pixels one screen pixel spans here: the tolerance of the check.
    world_dx = cam.R.T @ (plane.local_from_pixel((target_px + [10.0, 0.0])[None])[0] - cam.t)
    image_px_per_screen_px = 10.0 / np.linalg.norm(
        screen_from_world(client.camera, world_dx, canvas["width"], canvas["height"]) - [sx, sy])
    page.mouse.click(canvas["x"] + sx, canvas["y"] + sy)
    wait_until(lambda: app.last_click is not None, what="a click on the image")
    cam_index, px = app.last_click
    page.get_by_text(f"{cam.name}: pixel", exact=False).first.wait_for(timeout=10_000)
    time.sleep(0.5)
    shot(page, "clicked_pixel")
    print(f"\nclicked pixel {px.round(2)}, expected {target_px.round(2)} "
          f"({image_px_per_screen_px:.2f} image px per screen px)")
    assert cam_index == 0
    assert np.abs(px - target_px).max() <= 1.0 + 1.5 * image_px_per_screen_px


def test_click_on_a_true_marker_names_it(page: Any, served: tuple[App, Path]) -> None:
    app, _ = served
    assert app.server is not None and app.recording.ground_truth is not None
    client = next(iter(app.server.get_clients().values()))
    k = app.current_frame
    marker = app.recording.ground_truth.positions[k, 4]
    click_world(page, client, marker + np.array([0.0, -40.0, 90.0]), marker,
                np.array([0.0, 0.0, 1.0]))
    page.get_by_text("True marker m4", exact=True).first.wait_for(timeout=10_000)
    shot(page, "clicked_marker")


def test_two_browsers_share_one_session(browser: Any, page: Any,
                                        served: tuple[App, Path]) -> None:
    app, _ = served
    other = open_page(browser, app)
    try:
        other.get_by_role("button", name="Forward").click()
        wait_until(lambda: app.current_frame == 1, what="frame 1")
        page.get_by_text("Frame 1", exact=False).first.wait_for(timeout=10_000)
        other.reload()  # a reload breaks nothing
        other.wait_for_function(
            "() => document.querySelectorAll(\"img[src^='blob:']\").length >= 3")
        other.get_by_text("Frame 1", exact=False).first.wait_for(timeout=10_000)
    finally:
        other.close()
    page.get_by_role("button", name="Forward").click()
    wait_until(lambda: app.current_frame == 2, what="frame 2 after the other browser left")


def test_export_button_writes_a_page(page: Any, served: tuple[App, Path], browser: Any
                                     ) -> None:
    app, root = served
    page.get_by_text("Export", exact=True).first.click()  # open the folder
    page.get_by_role("button", name="Export static HTML").click()
    page.get_by_text("Saved", exact=False).first.wait_for(timeout=60_000)
    files = sorted((root / "exports").glob("*.html"))
    assert files, "no export written"
    static = browser.new_page(viewport=VIEWPORT)
    try:
        static.goto(files[-1].as_uri())
        static.wait_for_timeout(3000)
        print(f"\nexport: {files[-1].name} ({files[-1].stat().st_size / 1e6:.1f} MB); "
              f"screenshot {shot(static, 'exported_page')}")
    finally:
        static.close()
