"""Make ``docs/phantom-bridge.png``: the app playing the phantom, point 3 bridged.

Serves ``sample_data/phantom/tracks.csv`` (25 fps assumed, as its README says), opens it in
headless Chromium (Playwright driving ``/usr/bin/chromium``), starts the initialization,
withholds point 3 on frames 600-699 from the Occlusion tab ("3@600:700"), shows point 3's
plots over the last 5 s, plays from frame 644 and pauses in the occlusion (at about frame
690) for the screenshot: the tracker's estimate of point 3 comes from its neighbours and
the model alone there.

    python docs/make_phantom_bridge.py [--out docs/phantom-bridge.png]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.server import App  # noqa: E402
from app.viewer.paths import SAMPLE_ROOT  # noqa: E402
from core.blas import single_threaded_blas  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _wait(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.05)
    raise SystemExit(f"timed out waiting for {what}")


def _close_notifications(page: Any) -> None:
    """Close the notifications still shown (the software-WebGL warning, the occlusion's);
    one that closes by itself meanwhile is skipped."""
    for close in page.locator(".mantine-Notification-closeButton").all():
        try:
            close.click(timeout=10_000)
        except Exception:  # noqa: BLE001 - gone already
            pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "phantom-bridge.png")
    ap.add_argument("--frame", type=int, default=684,
                    help="play until this frame, pause, take the screenshot")
    args = ap.parse_args()
    single_threaded_blas()
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        app = App(SAMPLE_ROOT / "phantom" / "tracks.csv", port=0, export_dir=Path(tmp),
                  tracks_fps=25.0)
        app.start()
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
                page = browser.new_page(viewport={"width": 1400, "height": 1300})
                page.goto(app.url)
                page.get_by_text("No camera images", exact=False).first.wait_for(
                    timeout=30_000)
                page.get_by_role("button", name="Start initialization").click()
                page.wait_for_function(
                    "() => document.body.innerText.includes('State: tracking')",
                    timeout=120_000)
                page.get_by_role("tab", name="Occlusion").click()
                # the tab's text boxes: "Range A:B", then "Points IDS@A:B"
                box = page.locator("input.mantine-TextInput-input:visible").nth(1)
                box.fill("3@600:700")
                box.press("Enter")
                _wait(lambda: app.tracking.occ_points.value == "3@600:700", 20,
                      "the points typed")
                page.get_by_role("button", name="Occlude points").click()
                page.get_by_text("Occlusions: point 3 600:700", exact=False).first.wait_for(
                    timeout=30_000)
                panel = app.tracking
                panel.landmark.value = "3"  # type: ignore[misc]
                panel.plot_span.value = "last 5 s"  # type: ignore[misc]
                page.get_by_role("tab", name="Plots").click()
                # the plots tell the bridge; in 3D the 3-sigma ellipsoids (several mm
                # across: the identified measurement noise) would hide the points
                panel.show_ellipsoids.value = False  # type: ignore[misc]
                _close_notifications(page)
                app.worker.seek(args.frame - 40)
                _wait(lambda: app.current_frame == args.frame - 40, 120, "the first frame")
                page.get_by_role("button", name="Play").click()
                _wait(lambda: app.current_frame >= args.frame, 120, f"frame {args.frame}")
                # paused in the occlusion (what the Pause button does; a click on the busy
                # software-rendered page takes seconds to arrive): the capture takes seconds
                # too, and a frame drawn meanwhile shows half-updated meshes
                app.worker.toggle()
                _wait(lambda: not app.playing, 20, "the pause")
                shown = app.current_frame
                _close_notifications(page)
                time.sleep(2.0)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out))
                print(f"wrote {args.out} (frame {shown})")
                browser.close()
        finally:
            app.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
