"""What the real-browser tests share: the Chromium they drive, waiting, screenshots, and
clicking a world point in the browser's 3D view."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
SHOTS = Path(__file__).parent / "screenshots"
NEEDS_CHROMIUM = pytest.mark.skipif(not CHROMIUM.exists(),
                                    reason="Chromium is not installed at /usr/bin/chromium "
                                           "(apt-get install chromium)")
"""The browser tests' skip where Debian's Chromium is missing (with ``pytest.mark.browser``
in each test module's ``pytestmark``)."""


@contextlib.contextmanager
def chromium(*extra_args: str) -> Iterator[Any]:
    """Debian's Chromium launched headless through Playwright (the test is skipped without
    Playwright), closed at the end."""
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="Playwright is not installed (pip install playwright)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=[*CHROMIUM_ARGS, *extra_args])
        try:
            yield b
        finally:
            b.close()


def wait_until(pred: Callable[[], bool], timeout_s: float = 20.0, what: str = "") -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what or pred}")


def wait_for_text(page: Any, text: str, timeout_ms: float = 30_000) -> None:
    """Wait until the page's text holds ``text``."""
    page.wait_for_function("t => document.body.innerText.includes(t)", arg=text,
                           timeout=timeout_ms)


def shot(page: Any, name: str) -> Path:
    SHOTS.mkdir(parents=True, exist_ok=True)
    path = SHOTS / f"{name}.png"
    page.screenshot(path=str(path))
    return path


def screen_from_world(camera: Any, point: np.ndarray, width: float, height: float
                      ) -> np.ndarray:
    """Screen position (px, canvas) of a world point in a browser's view (OpenCV camera)."""
    import viser.transforms as vtf

    R_world_cam = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()
    p = R_world_cam.T @ (point - np.asarray(camera.position))
    f = 0.5 * height / np.tan(0.5 * camera.fov)
    return np.array([f * p[0] / p[2] + 0.5 * width, f * p[1] / p[2] + 0.5 * height])


def look_from(page: Any, client: Any, eye: np.ndarray, target: np.ndarray, up: np.ndarray
              ) -> dict[str, float]:
    """Point the browser's camera from ``eye`` at ``target``; the canvas box once it is there."""
    client.camera.up_direction = up
    client.camera.position = eye
    client.camera.look_at = target
    wait_until(lambda: np.allclose(client.camera.look_at, target, atol=1e-3)
               and np.allclose(client.camera.position, eye, atol=1e-3),
               what="the browser's camera")
    time.sleep(0.5)
    box: dict[str, float] = page.locator("canvas").first.bounding_box()
    return box


def click_world(page: Any, client: Any, eye: np.ndarray, target: np.ndarray,
                up: np.ndarray) -> None:
    """Look from ``eye`` at ``target`` and click the canvas where ``target`` shows."""
    canvas = look_from(page, client, eye, target, up)
    sx, sy = screen_from_world(client.camera, target, canvas["width"], canvas["height"])
    page.mouse.click(canvas["x"] + sx, canvas["y"] + sy)


def click_frustum_pixel(page: Any, client: Any, cam: Any, plane: Any, pixel: np.ndarray
                        ) -> None:
    """Look at a camera's frustum image (``plane``, drawn by the app) from just in front,
    and click ``pixel`` of it."""
    target = cam.R.T @ (plane.local_from_pixel(pixel[None])[0] - cam.t)
    eye = cam.center_world + 0.55 * plane.depth_mm * cam.R[2]
    eye = eye + (target - (cam.R.T @ (np.array([0.0, 0.0, plane.depth_mm]) - cam.t)))
    click_world(page, client, eye, target, -cam.R[1])
