"""The live app in a real browser (Playwright, Debian's Chromium): the status line, the live
figures, the three camera images (the stopped one with its banner), a click on a camera's
image in the 3D view (read as a pixel of the frame shown), and "End the run", clicked in the
browser, ending the run. Times are printed, never asserted; a screenshot
goes to ``tests/app/screenshots/``."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from app.live_view import LiveApp
from core.data import load_recording
from core.live import LiveFrame
from tests.app.browser_kit import (
    NEEDS_CHROMIUM,
    chromium,
    click_frustum_pixel,
    shot,
    wait_for_text,
    wait_until,
)
from tests.app.test_live_view import run_with_camera_1_stopped

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    NEEDS_CHROMIUM,
]

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "standard"



def _shown_image(page: Any, index: int) -> np.ndarray:
    """The index-th camera image as the browser decoded it (RGB)."""
    img = page.locator("img[src^='blob:']").nth(index)
    png = img.screenshot()
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]


def test_the_browser_shows_the_live_run_and_ends_it() -> None:
    rec = load_recording(SAMPLE)
    app = LiveApp("127.0.0.1", 0, rec.cameras)
    try:
        _, runner, _ = run_with_camera_1_stopped(rec, app)
        truth = rec.ground_truth.positions[0]
        n = truth.shape[0]
        app.publish(LiveFrame(0, time.time() - 0.05, np.arange(n), truth, np.ones(n),
                              np.ones(n, bool), None, 0, "tracking", (True, False, True)))
        url = f"http://127.0.0.1:{app.server.get_port()}"
        with chromium() as b:
            page = b.new_page(viewport={"width": 1300, "height": 900})
            t0 = time.perf_counter()
            page.goto(url)
            wait_for_text(page, "camera 1 (cam1) stopped delivering")
            dt_status = time.perf_counter() - t0
            wait_for_text(page, "frames tracked / skipped")
            wait_for_text(page, "2 / 1")
            wait_for_text(page, "cam0: live, cam1: stopped, cam2: live")
            page.get_by_role("tab", name="Cameras").click()
            wait_until(lambda: page.locator("img[src^='blob:']").count() == 3,
                       what="the three camera images")
            live_img, stopped_img = _shown_image(page, 0), _shown_image(page, 1)
            # a live camera shows its image (the sample's bright markers on a dark heart),
            # the stopped one its banner on black
            assert live_img.mean() > 3 * stopped_img.mean() > 0
            shot(page, "live_app_cameras")
            page.get_by_role("tab", name="Controls").click()
            # camera 0's frame-0 image on its frustum, clicked in the 3D view
            client = next(iter(app.server.get_clients().values()))
            pixel = np.array([321.0, 200.0])
            click_frustum_pixel(page, client, rec.cameras[0], app.rig.planes[0], pixel)
            wait_for_text(page, "clicked cam0, pixel (321")
            assert app.controls_md.content.endswith(", frame 0")
            u, v = (float(x) for x in app.controls_md.content.split("(")[1].split(")")[0]
                    .split(","))
            assert abs(u - pixel[0]) < 3 and abs(v - pixel[1]) < 3  # a click lands on a px
            shot(page, "live_app_clicked")
            t1 = time.perf_counter()
            page.get_by_role("button", name="End the run").click()
            wait_until(runner._stop.is_set, what="the run to be told to end")
            dt_end = time.perf_counter() - t1
        assert app.refresh_error is None
        print(f"\npage opened to the status shown: {dt_status:.2f} s; 'End the run' to the "
              f"runner told: {dt_end * 1e3:.0f} ms")
    finally:
        app.close()
        rec.close()
