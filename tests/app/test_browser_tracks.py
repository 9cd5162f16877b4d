"""The app on the phantom's point tracks in a real browser (Playwright, Debian's Chromium).

The phantom's first 200 frames: the page says there are no camera images, the
initialization runs from its button, point 3 is withheld from the Occlusion tab, and the
browser then shows it: the state line, point 3's sphere turning red in the 3D view (read
off the canvas), its plots. Times are printed, never asserted; screenshots go to
``tests/app/screenshots/``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
import pytest

from app.server import App
from app.viewer.paths import SAMPLE_ROOT
from core.data.tracks import load_tracks, write_tracks_csv
from core.tracking.config import TrackingConfig
from tests.app.browser_kit import (
    NEEDS_CHROMIUM,
    chromium,
    look_from,
    screen_from_world,
    shot,
    wait_for_text,
)

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    NEEDS_CHROMIUM,
]


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[App]:
    t = load_tracks(SAMPLE_ROOT / "phantom" / "tracks.csv", fps=25.0).window(0, 200)
    path = write_tracks_csv(tmp_path_factory.mktemp("phantom") / "phantom200.csv", t)
    a = App(path, port=0, export_dir=tmp_path_factory.mktemp("exports"),
            # the prior parameters: the controls are under test here, not the identification
            tracking_config=TrackingConfig(init_frames=(0, 100), identify_parameters=False))
    a.start()
    yield a
    a.stop()


@pytest.fixture(scope="module")
def page(app: App) -> Iterator[Any]:
    with chromium() as b:
        pg = b.new_page(viewport={"width": 1300, "height": 900})
        pg.goto(app.url)
        yield pg



def _rgb_at(page: Any, x: float, y: float) -> np.ndarray:
    """Mean RGB of the 5x5 page pixels around (x, y)."""
    png = page.screenshot(clip={"x": x - 2, "y": y - 2, "width": 5, "height": 5})
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return img.reshape(-1, 3).mean(axis=0)[::-1]


def test_occluding_point_3_shows_in_3d_and_in_the_plots(app: App, page: Any) -> None:
    wait_for_text(page, "No camera images")
    assert page.locator("img[src^='blob:']").count() == 0  # no camera image anywhere
    page.get_by_role("button", name="Start initialization").click()
    wait_for_text(page, "State: tracking", 120_000)
    s = app.tracking.session
    assert s is not None and s.first_tracked_frame == 100
    app.worker.seek(140)
    wait_for_text(page, "frame 140 (tracking")

    # look at point 3 from above its plane; read its sphere's colour on the canvas
    assert app.server is not None and app.tracks_view is not None
    client = next(iter(app.server.get_clients().values()))
    ov = app.tracks_view.view
    target = s.tracks.positions[140, 3]
    eye = target + 25.0 * np.asarray(ov.up) - 8.0 * np.asarray(ov.image_up)
    canvas = look_from(page, client, eye, target, np.asarray(ov.up))
    sx, sy = screen_from_world(client.camera, target, canvas["width"], canvas["height"])
    x, y = canvas["x"] + sx, canvas["y"] + sy
    time.sleep(0.5)
    before = _rgb_at(page, x, y)

    page.get_by_role("tab", name="Occlusion").click()
    box = page.locator("input.mantine-TextInput-input:visible").nth(1)  # after "Range A:B"
    box.fill("3@120:160")
    box.press("Enter")
    t0 = time.perf_counter()
    page.get_by_role("button", name="Occlude points").click()
    wait_for_text(page, "Occlusions: point 3 120:160")
    app.worker.seek(140)
    wait_for_text(page, "point 3 OCCLUDED")
    dt = time.perf_counter() - t0
    assert app.tracks_view.shown_withheld.tolist() == [False, False, False, True]
    deadline = time.monotonic() + 10.0
    after = _rgb_at(page, x, y)
    while time.monotonic() < deadline and not after[0] > max(after[1], after[2]) + 20:
        time.sleep(0.3)
        after = _rgb_at(page, x, y)
    # the withheld measurement is drawn red inside the predicted estimate
    assert after[0] > max(after[1], after[2]) + 20, (before, after)
    assert (after[0] - after[2]) - (before[0] - before[2]) > 20, (before, after)
    shot(page, "tracks_point_occluded")

    # its plots: the landmark chosen in the Landmarks tab, drawn in the Plots tab
    page.get_by_role("tab", name="Landmarks").click()
    wait_for_text(page, "needs camera images")
    app.tracking.landmark.value = "3"  # type: ignore[misc]
    page.get_by_role("tab", name="Plots").click()
    wait_for_text(page, "= point 3")
    wait_for_text(page, "error vs the input's measurement (mm)")
    shade = np.asarray(app.tracking.plots[0].data[-1])
    assert np.isfinite(shade).sum() == 21  # frames 120-140 marked withheld
    print(f"\n'Occlude points' -> 'point 3 OCCLUDED' shown: {dt:.1f} s; "
          f"point 3's pixel {before.round()} -> {after.round()}; "
          f"screenshot {shot(page, 'tracks_plots')}")
