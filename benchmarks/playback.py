"""Playback in a real browser: the frames per second the app's page shows (prints JSON).

Serves the app on the bundled sample (or a recording given), opens it in Debian's Chromium
through Playwright (as the browser tests do: software WebGL where the machine has no GPU),
plays at 1x for a few seconds and counts how often the three camera images change in the
page, once on the recording alone and once after "Start initialization" (the tracker's
estimates, ellipsoids and patch drawn too). Also reported: the server's own rate, and the
page's animation frames per second (the browser's rendering rate).

Usage::

    python benchmarks/playback.py [REC] [--seconds 4] [--width 1400 --height 860]

Needs Chromium at /usr/bin/chromium (``apt-get install chromium``) and Playwright.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.server import App  # noqa: E402
from tests.app.browser_kit import CHROMIUM, CHROMIUM_ARGS, wait_until  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "standard"

# counts <img> source changes and animation frames in the page
WATCH_JS = """() => {
  window.__imgChanges = 0;
  new MutationObserver(ms => {
    for (const m of ms) if (m.target.tagName === 'IMG') window.__imgChanges++;
  }).observe(document.body, {subtree: true, attributes: true, attributeFilter: ['src']});
  window.__frames = 0;
  const f = () => { window.__frames++; requestAnimationFrame(f); };
  requestAnimationFrame(f);
}"""


def measure(page: Any, app: App, seconds: float) -> dict[str, float]:
    """Play for ``seconds`` (after one second to settle) and count."""
    page.evaluate(WATCH_JS)
    app.worker.set_loop(True)
    page.get_by_role("button", name="Play").click()
    wait_until(lambda: app.playing, what="playing")
    time.sleep(1.0)
    read = "() => [performance.now(), window.__imgChanges, window.__frames]"
    t0, n0, f0 = page.evaluate(read)
    time.sleep(seconds)
    t1, n1, f1 = page.evaluate(read)
    server_fps = app.worker.shown_fps
    page.get_by_role("button", name="Pause").click()
    wait_until(lambda: not app.playing, what="paused")
    dt = (t1 - t0) / 1000.0
    return {"page_fps": round((n1 - n0) / 3 / dt, 1),  # three images change per frame
            "animation_frames_per_s": round((f1 - f0) / dt, 1),
            "server_fps": round(server_fps, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("recording", nargs="?", default=str(SAMPLE))
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=860)
    args = ap.parse_args(argv)
    if not CHROMIUM.exists():
        print(f"error: Chromium is not installed at {CHROMIUM} (apt-get install chromium)",
              file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    app = App(Path(args.recording), port=0)
    app.start()
    out: dict[str, Any] = {"recording": Path(args.recording).name,
                           "viewport": [args.width, args.height]}
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": args.width, "height": args.height})
            page.goto(app.url)
            page.wait_for_function(
                "() => document.querySelectorAll(\"img[src^='blob:']\").length >= 3",
                timeout=60_000)
            time.sleep(5.0)  # the app loads (or compiles) the tracker's kernels as it starts
            out["recording_only"] = measure(page, app, args.seconds)
            page.get_by_role("button", name="Start initialization").click()
            wait_until(lambda: app.tracking.session is not None
                       and app.tracking.session.state == "tracking", 120.0, "tracking")
            time.sleep(1.0)
            out["tracking"] = measure(page, app, args.seconds)
            out["recording_fps"] = app.recording.fps if app.recording is not None else None
            browser.close()
    finally:
        app.stop()
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
