"""Playback in a real browser: the frames per second the app's page shows (prints JSON).

Serves the app on the bundled sample (or a recording given) and opens it in Debian's
Chromium, headless (software WebGL where the machine has no GPU), at 1400x860. The browser
runs as a user's would: no automation driver is attached. The script speaks to it only
through the DevTools protocol, and only to evaluate a few lines in the page (install a
counter, read it, click "Start initialization"). A Playwright driver, as the browser tests
use, receives every WebSocket frame the page gets and takes CPU from the browser on a small
machine: playing the recording, the same page showed 13.3 frames a second under Playwright
and 18.4 without it (two runs minutes apart; 9.4-10.0 and 14.2-19.5 in two later pairs).

Measured, playing at 1x: the animation frames per second that paint new camera images
(``page_fps``, frames shown per second), how often the images' sources change
(``image_updates_per_s``: higher than ``page_fps`` when updates arrive faster than the page
paints, so only the last of them is seen), all the page's animation frames per second, the
server's own rate, and the CPU share of the browser's processes and of the server. First
the recording alone, then after "Start initialization" (estimates, ellipsoids and patch
drawn too), then paused with the camera swinging a few degrees about the view's target
(the 3D scene drawn with nothing else changing: its drawing rate). ``--screenshots DIR``
saves what the page showed at the end of each measurement, to check that the scene was in
view.

To find what bounds the page, the served app can be changed in this process (the app's code
is not): ``--skip views`` stops updating the three camera views in the panel, ``--skip
frusta`` the frustum textures (as unticking "Images on frusta"), ``--skip scene`` the 3D
markers, estimates, ellipsoids and patch; ``--scene-every N`` updates those only on every
N-th frame; ``--url-query '?fixedDpr=0.5'`` opens the page with viser's fixed device pixel
ratio; ``--busy`` keeps one core busy in a separate process throughout; ``--no-pacing``
draws every frame whether or not the page has taken in the last (as before the app paced
playback by the browsers); ``--chromium-args`` replaces the browser's options (default: the
browser tests' ones).

Usage::

    python benchmarks/playback.py [REC] [--seconds 4] [--width 1400 --height 860]
                                  [--screenshots DIR] [--skip views,frusta,scene]
                                  [--scene-every N] [--url-query Q] [--busy]
                                  [--no-pacing] [--chromium-args "ARGS"]

Needs Chromium at /usr/bin/chromium (``apt-get install chromium``).
"""

from __future__ import annotations

import argparse
import base64
import collections
import json
import multiprocessing
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.server import App  # noqa: E402
from tests.app.browser_kit import CHROMIUM, CHROMIUM_ARGS, wait_until  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "standard"

# counts <img> source changes, animation frames, and the animation frames that came after
# at least one source change (those paint new camera images; several changes between two
# frames paint only the last) -- installed once; a second call only resets the counts
WATCH_JS = """(() => {
  window.__imgChanges = 0;
  window.__frames = 0;
  window.__framesWithImages = 0;
  window.__seenChanges = 0;
  if (window.__watching) return;
  window.__watching = true;
  new MutationObserver(ms => {
    for (const m of ms) if (m.target.tagName === 'IMG') window.__imgChanges++;
  }).observe(document.body, {subtree: true, attributes: true, attributeFilter: ['src']});
  const f = () => {
    window.__frames++;
    if (window.__imgChanges !== window.__seenChanges) {
      window.__framesWithImages++;
      window.__seenChanges = window.__imgChanges;
    }
    requestAnimationFrame(f);
  };
  requestAnimationFrame(f);
})()"""

READ_JS = ("[performance.now(), window.__imgChanges, window.__frames, "
           "window.__framesWithImages]")


class Page:
    """One page of a Chromium started with ``--remote-debugging-port``, spoken to over the
    DevTools protocol (only what this script needs)."""

    def __init__(self, ws_url: str) -> None:
        from websockets.sync.client import connect

        self._ws = connect(ws_url, max_size=None)
        self._id = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self._ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                result: dict[str, Any] = msg["result"]
                return result

    def eval(self, expression: str) -> Any:
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True,
                      awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"page error: {r['exceptionDetails']}")
        return r["result"].get("value")

    def screenshot(self, path: Path) -> None:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))

    def close(self) -> None:
        self._ws.close()


def open_browser(url: str, width: int, height: int, profile: Path,
                 chromium_args: list[str] | None = None
                 ) -> tuple[subprocess.Popen[bytes], Page]:
    """Start headless Chromium on ``url``; its page, sized ``width`` x ``height``."""
    proc = subprocess.Popen(
        [str(CHROMIUM), "--headless", f"--window-size={width},{height}",
         "--remote-debugging-port=0", f"--user-data-dir={profile}",
         *(CHROMIUM_ARGS if chromium_args is None else chromium_args),
         "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    port_file = profile / "DevToolsActivePort"
    wait_until(lambda: port_file.exists() and len(port_file.read_text().split()) >= 2,
               30.0, "Chromium's DevTools port")
    port = int(port_file.read_text().split()[0])
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json") as r:
        targets = json.load(r)
    page = Page(next(t for t in targets if t["type"] == "page")["webSocketDebuggerUrl"])
    page.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
              deviceScaleFactor=1, mobile=False)
    page.call("Page.navigate", url=url)
    return proc, page


class CpuMeter:
    """CPU time of this process and of Chromium's processes, grouped by kind."""

    def __init__(self, browser_pid: int) -> None:
        self.kinds = {os.getpid(): "server"}
        for pid in [browser_pid, *self._descendants(browser_pid)]:
            try:
                args = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").split()
            except OSError:
                continue
            kind = next((a[7:].decode() for a in args if a.startswith(b"--type=")),
                        "browser")
            self.kinds[pid] = f"chromium {kind}"

    @staticmethod
    def _descendants(pid: int) -> list[int]:
        children: dict[int, list[int]] = collections.defaultdict(list)
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
                except (OSError, IndexError, ValueError):
                    continue
                children[ppid].append(int(d))
        out, todo = [], [pid]
        while todo:
            for c in children.get(todo.pop(), []):
                out.append(c)
                todo.append(c)
        return out

    def read(self) -> collections.Counter[str]:
        ticks: collections.Counter[str] = collections.Counter()
        for pid, kind in self.kinds.items():
            try:
                st = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            ticks[kind] += int(st[11]) + int(st[12])
        return ticks


def measure(page: Page, app: App, cpu: CpuMeter, seconds: float, *, play: bool = True,
            during: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Count for ``seconds`` (playing at 1x after one second to settle, unless ``play`` is
    False; ``during`` runs instead of sleeping)."""
    page.eval(WATCH_JS)
    if play:
        app.worker.set_loop(True)
        app.worker.play()
        wait_until(lambda: app.playing, what="playing")
        time.sleep(1.0)
    c0 = cpu.read()
    t0, n0, f0, s0 = page.eval(READ_JS)
    if during is not None:
        during(seconds)
    else:
        time.sleep(seconds)
    t1, n1, f1, s1 = page.eval(READ_JS)
    c1 = cpu.read()
    server_fps = app.worker.shown_fps
    if play:
        app.worker.pause()
        wait_until(lambda: not app.playing, what="paused")
        time.sleep(0.3)
    dt = (t1 - t0) / 1000.0
    tck = os.sysconf("SC_CLK_TCK")
    out: dict[str, Any] = {
        "animation_frames_per_s": round((f1 - f0) / dt, 1),
        "cpu_percent": {k: round(100.0 * (c1[k] - c0[k]) / tck / dt) for k in sorted(c1)},
    }
    if play:
        out = {"page_fps": round((s1 - s0) / dt, 1),
               # three images change per frame; above page_fps when the page receives more
               # frames than it paints
               "image_updates_per_s": round((n1 - n0) / 3 / dt, 1),
               **out, "server_fps": round(server_fps, 1)}
    return out


def swing(app: App, amplitude_rad: float = 0.05) -> Callable[[float], None]:
    """Turn the browser's camera back and forth about the view's up axis through its
    target, every 10 ms (the scene stays in view)."""
    assert app.server is not None
    client = next(iter(app.server.get_clients().values()))
    target = np.asarray(client.camera.look_at, np.float64)
    offset = np.asarray(client.camera.position, np.float64) - target
    up = np.asarray(client.camera.up_direction, np.float64)
    up /= np.linalg.norm(up)

    def run(seconds: float) -> None:
        t_end, a = time.monotonic() + seconds, 0.0
        while time.monotonic() < t_end:
            a += 0.05
            ang = amplitude_rad * np.sin(a)
            c, s = np.cos(ang), np.sin(ang)
            v = offset * c + np.cross(up, offset) * s + up * np.dot(up, offset) * (1 - c)
            # setting the position alone moves the look-at point with it
            client.camera.position = target + v
            client.camera.look_at = target
            time.sleep(0.01)
        client.camera.position = target + offset
        client.camera.look_at = target

    return run


SKIPPABLE = ("views", "frusta", "scene")


class _InertImage:
    """Stands in for a panel image whose updates are skipped."""

    def __init__(self, handle: Any) -> None:
        self._handle = handle

    @property
    def image(self) -> Any:
        return self._handle.image

    @image.setter
    def image(self, value: Any) -> None:
        pass

    def remove(self) -> None:
        self._handle.remove()


def change_app(app: App, skip: set[str], scene_every: int, pacing: bool = True) -> None:
    """Stop some of the served app's per-frame updates, or its pacing (see the module's
    docstring)."""
    from app.viewer.tracking_scene import TrackingScene

    if not pacing:
        app.pacer = None

    if "views" in skip:
        app._images = [_InertImage(h) for h in app._images]
    if "frusta" in skip:
        app._frusta_images.value = False  # type: ignore[misc]
        app._frusta_changed()
    if "scene" not in skip and scene_every <= 1:
        return
    view = app.view
    assert view is not None
    set_landmarks, update = view.set_landmarks, TrackingScene.update

    def now() -> bool:
        return "scene" not in skip and app.current_frame % scene_every == 0

    def landmarks(*a: Any, **k: Any) -> None:
        if now():
            set_landmarks(*a, **k)

    def tracking(self: TrackingScene, *a: Any, **k: Any) -> None:
        if now():
            update(self, *a, **k)

    view.set_landmarks = landmarks  # type: ignore[method-assign]
    TrackingScene.update = tracking  # type: ignore[method-assign]


def _busy(stop: Any) -> None:
    while not stop.is_set():
        pass


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("recording", nargs="?", default=str(SAMPLE))
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=860)
    ap.add_argument("--screenshots", type=Path, default=None,
                    help="folder for a PNG of the page after each measurement")
    ap.add_argument("--skip", default="",
                    help=f"comma-separated updates not to send: {', '.join(SKIPPABLE)}")
    ap.add_argument("--scene-every", type=int, default=1,
                    help="update the 3D markers, estimates and patch every N-th frame only")
    ap.add_argument("--url-query", default="", help="appended to the page's address")
    ap.add_argument("--busy", action="store_true",
                    help="keep one core busy in another process while measuring")
    ap.add_argument("--no-pacing", action="store_true",
                    help="draw every frame, whether or not the page took in the last")
    ap.add_argument("--chromium-args", default=None,
                    help="the browser's options, replacing the browser tests' ones")
    args = ap.parse_args(argv)
    skip = {k for k in args.skip.split(",") if k}
    if not skip <= set(SKIPPABLE) or args.scene_every < 1:
        ap.error(f"--skip takes {', '.join(SKIPPABLE)}; --scene-every takes N >= 1")
    if not CHROMIUM.exists():
        print(f"error: Chromium is not installed at {CHROMIUM} (apt-get install chromium)",
              file=sys.stderr)
        return 2
    if args.screenshots is not None:
        args.screenshots.mkdir(parents=True, exist_ok=True)

    def shot(page: Page, name: str) -> None:
        if args.screenshots is not None:
            page.screenshot(args.screenshots / f"playback_{name}.png")

    app = App(Path(args.recording), port=0)
    app.start()
    profile = Path(tempfile.mkdtemp(prefix="playback-chromium-"))
    proc: subprocess.Popen[bytes] | None = None
    out: dict[str, Any] = {"recording": Path(args.recording).name,
                           "viewport": [args.width, args.height]}
    if skip or args.scene_every > 1:
        out["changed"] = {"skip": sorted(skip), "scene_every": args.scene_every}
    for key in ("url_query", "busy", "no_pacing", "chromium_args"):
        if getattr(args, key):
            out[key] = getattr(args, key)
    stop_busy = multiprocessing.Event()
    busy = multiprocessing.Process(target=_busy, args=(stop_busy,), daemon=True)
    try:
        proc, page = open_browser(
            app.url + args.url_query, args.width, args.height, profile,
            None if args.chromium_args is None else args.chromium_args.split())
        wait_until(lambda: (page.eval(
            "document.querySelectorAll(\"img[src^='blob:']\").length") or 0) >= 3,
            60.0, "the three camera images")
        time.sleep(5.0)  # the app loads (or compiles) the tracker's kernels as it starts
        change_app(app, skip, args.scene_every, pacing=not args.no_pacing)
        if args.busy:
            busy.start()
        cpu = CpuMeter(proc.pid)
        out["recording_only"] = measure(page, app, cpu, args.seconds)
        shot(page, "recording")
        clicked = page.eval("(() => { const b = [...document.querySelectorAll('button')]"
                            ".find(b => b.textContent.trim() === 'Start initialization');"
                            " if (b) b.click(); return !!b; })()")
        if not clicked:
            raise RuntimeError("no 'Start initialization' button in the page")
        wait_until(lambda: app.tracking.session is not None
                   and app.tracking.session.state == "tracking", 120.0, "tracking")
        time.sleep(1.0)
        out["tracking"] = measure(page, app, cpu, args.seconds)
        shot(page, "tracking")
        out["paused_camera_swinging"] = measure(page, app, cpu, args.seconds, play=False,
                                                during=swing(app))
        shot(page, "paused")
        out["recording_fps"] = app.recording.fps if app.recording is not None else None
        page.close()
    finally:
        stop_busy.set()
        if busy.is_alive():
            busy.join(5)
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        app.stop()
        shutil.rmtree(profile, ignore_errors=True)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
