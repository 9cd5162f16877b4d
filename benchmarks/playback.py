"""Playback in a real browser: the frames per second the app's page shows (prints JSON).

Serves the app on the bundled sample (or a recording given), opens it in Debian's Chromium
through Playwright (as the browser tests do: software WebGL where the machine has no GPU),
plays at 1x for a few seconds and counts how often the three camera images change in the
page, once on the recording alone and once after "Start initialization" (the tracker's
estimates, ellipsoids and patch drawn too). Also reported: the server's own rate, and the
page's animation frames per second (the browser's rendering rate), and that rate while
paused with the camera orbiting (the 3D scene drawn with nothing else changing).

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

# counts <img> source changes and animation frames in the page (installed once; a second
# call only resets the counts)
WATCH_JS = """() => {
  window.__imgChanges = 0;
  window.__frames = 0;
  if (window.__watching) return;
  window.__watching = true;
  new MutationObserver(ms => {
    for (const m of ms) if (m.target.tagName === 'IMG') window.__imgChanges++;
  }).observe(document.body, {subtree: true, attributes: true, attributeFilter: ['src']});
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


def orbit(page: Any, app: App, seconds: float) -> dict[str, float]:
    """Paused, the browser's camera turned about the view's target a little every 10 ms:
    how fast the page draws the 3D scene when nothing else changes."""
    import numpy as np

    assert app.server is not None
    client = next(iter(app.server.get_clients().values()))
    page.evaluate(WATCH_JS)
    target = np.asarray(client.camera.look_at, np.float64)
    start = np.asarray(client.camera.position, np.float64) - target
    t0, f0 = page.evaluate("() => [performance.now(), window.__frames]")
    n, t_end = 0, time.monotonic() + seconds
    while time.monotonic() < t_end:
        a = 0.02 * n
        c, s = np.cos(a), np.sin(a)
        client.camera.position = target + np.array([[c, -s, 0.0], [s, c, 0.0],
                                                    [0.0, 0.0, 1.0]]) @ start
        n += 1
        time.sleep(0.01)
    t1, f1 = page.evaluate("() => [performance.now(), window.__frames]")
    client.camera.position = target + start
    return {"animation_frames_per_s": round((f1 - f0) / ((t1 - t0) / 1000.0), 1),
            "camera_moves_per_s": round(n / seconds, 1)}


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
            out["paused_orbiting"] = orbit(page, app, args.seconds)
            out["recording_fps"] = app.recording.fps if app.recording is not None else None
            browser.close()
    finally:
        app.stop()
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
