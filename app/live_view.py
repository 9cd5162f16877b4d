"""The browser app on a live run: a :class:`~core.live.messages.FrameSink` with a viser server.

What it shows, refreshed a few times a second from its own thread (the runner's calls only
store the newest frame and return at once):

- the 3D scene: every landmark's estimate (green where measured this frame, orange where
  the model predicts it) and the patch as the runner sends it (about once a second);
- the cameras' newest images, black where a camera stopped delivering;
- the status (initializing / tracking / occluded / predicting only / stopped) with its
  detail, and the live figures: latency from capture to publication (median and 99th
  percentile of the recent frames), frames tracked and skipped, the queue of frames waiting
  to be tracked, each camera's state, garbage lines on the pressure stream, and a plot of
  the latency over the recent frames;
- the runner's notices.

The recording app's controls (occlusions, noise, landmark editing) are not offered on a
live run yet. The live app listens on this machine only (127.0.0.1 or ::1).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from core.errors import HeartTrackerError
from core.live.messages import LiveFrame, LiveStatus

if TYPE_CHECKING:
    from core.data.calibration import CameraCalibration
    from core.live.runner import LiveRunner

REFRESH_S = 0.2
"""Seconds between two refreshes of the page."""
PLOT_FRAMES = 300
"""Frames in the latency plot."""
_LOCAL = ("127.0.0.1", "localhost", "::1")


class LiveApp:
    """A viser server showing a live run (see the module docstring).

    Parameters
    ----------
    host, port : str, int
        Where to listen (this machine only); port 0 takes a free one.
    cameras : sequence of CameraCalibration
        The rig (the cameras' names and image sizes).

    Raises
    ------
    HeartTrackerError
        A host that is not this machine's loopback address.
    """

    def __init__(self, host: str, port: int, cameras: Sequence[CameraCalibration]) -> None:
        import viser

        from app.viewer.access import disable_share_url

        if host not in _LOCAL:
            raise HeartTrackerError(f"--host {host}: the live app listens on this machine only "
                                    "(127.0.0.1); use --no-app and --igtl-host to stream to "
                                    "other machines")
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        disable_share_url(self.server)
        self.server.scene.configure_environment_map(hdri=None)
        self.url = f"the app at http://{host}:{self.server.get_port()}"
        self.cameras = tuple(cameras)
        self.runner: LiveRunner | None = None
        self._frame: LiveFrame | None = None
        self._patch: tuple[np.ndarray, np.ndarray] | None = None
        self._patch_shown: tuple[np.ndarray, np.ndarray] | None = None
        self._status: tuple[LiveStatus, str] = ("initializing", "")
        self._latency: deque[tuple[int, float]] = deque(maxlen=PLOT_FRAMES)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        gui = self.server.gui
        self.status_md = gui.add_markdown("**initializing**")
        self.figures_md = gui.add_markdown("")
        self.plot = gui.add_uplot(
            (np.zeros(1), np.zeros(1)),
            (viser.uplot.Series(label="frame"),
             viser.uplot.Series(label="latency (ms)", stroke="#1f77b4", width=1.5)),
            scales={"x": viser.uplot.Scale(time=False, auto=True),
                    "y": viser.uplot.Scale(auto=True)},
            title="latency, capture to publication", aspect=2.0)
        self.notices_md = gui.add_markdown("")
        self.images = [gui.add_image(np.zeros((c.height // 4, c.width // 4, 3), np.uint8),
                                     label=c.name, format="jpeg") for c in self.cameras]
        self._points: Any = None
        self._mesh: Any = None
        self._thread = threading.Thread(target=self._refresh_loop, name="live-app",
                                        daemon=True)
        self._thread.start()

    def attach(self, runner: LiveRunner) -> None:
        """The runner whose figures and camera images the page shows."""
        self.runner = runner

    # ------------------------------------------------------------------ FrameSink

    def publish(self, frame: LiveFrame) -> None:
        with self._lock:
            self._frame = frame
            self._latency.append((frame.frame, 1e3 * (time.time() - frame.capture_time_s)))

    def publish_status(self, status: LiveStatus, detail: str = "") -> None:
        with self._lock:
            self._status = (status, detail)

    def publish_patch(self, vertices_mm: np.ndarray, faces: np.ndarray) -> None:
        with self._lock:
            self._patch = (vertices_mm, faces)

    def close(self) -> None:
        self._refresh()  # the final state stays on the page until the server stops
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.stop()

    # ------------------------------------------------------------------ the page

    def _refresh_loop(self) -> None:
        while not self._stop.wait(REFRESH_S):
            try:
                self._refresh()
            except Exception:  # a browser that went away mid-update: the next one comes
                continue

    def _refresh(self) -> None:
        with self._lock:
            frame, status, patch = self._frame, self._status, self._patch
            lat = np.array(self._latency, np.float64).reshape(-1, 2)
        self.status_md.content = f"**{status[0]}**" + (f" · {status[1]}" if status[1] else "")
        self.figures_md.content = self.figures_text(frame)
        if lat.shape[0] >= 2:
            self.plot.data = (lat[:, 0], lat[:, 1])
        r = self.runner
        if r is not None and r.notices:
            self.notices_md.content = "  \n".join(f"· {n}" for n in list(r.notices)[-5:])
        if frame is not None and frame.positions_mm.size:
            colors = np.where(frame.valid[:, None], np.array([[40, 180, 60]], np.uint8),
                              np.array([[240, 140, 20]], np.uint8)).astype(np.uint8)
            pts = frame.positions_mm.astype(np.float32)
            if self._points is None:
                self._points = self.server.scene.add_point_cloud(
                    "/live/estimates", pts, colors=colors, point_size=2.0,
                    point_shape="circle", precision="float32")
            else:
                self._points.points = pts
                self._points.colors = colors
        if patch is not None and patch is not self._patch_shown:
            self._patch_shown = patch
            v, f = patch
            self._mesh = self.server.scene.add_mesh_simple(
                "/live/patch", v.astype(np.float32), f.astype(np.uint32), color=(200, 90, 90),
                opacity=0.5)
        self._show_images(frame)

    def _show_images(self, frame: LiveFrame | None) -> None:
        import cv2

        r = self.runner
        if r is None or frame is None:
            return
        try:
            imgs = r.recording.group_images(frame.frame)
        except IndexError:
            return
        for handle, img, cam in zip(self.images, imgs, self.cameras, strict=True):
            small = (np.zeros((cam.height // 4, cam.width // 4, 3), np.uint8) if img is None
                     else cv2.resize(img, (cam.width // 4, cam.height // 4)))
            handle.image = small[:, :, ::-1]  # BGR -> RGB

    def figures_text(self, frame: LiveFrame | None) -> str:
        """The live figures as a markdown table."""
        r = self.runner
        if r is None:
            return ""
        s = r.stats.summary()

        def ms(v: float | None) -> str:
            return "-" if v is None else f"{v:.1f} ms"

        names = [c.name for c in self.cameras]
        cams = ", ".join(f"{n}: {'live' if ok else 'stopped'}"
                         for n, ok in zip(names, s["cameras_live"], strict=False))
        rows = [("frame", "-" if frame is None else str(frame.frame)),
                ("latency median / p99", f"{ms(s['latency_ms_median'])} / "
                                         f"{ms(s['latency_ms_p99'])}"),
                ("frames tracked / skipped", f"{s['frames_tracked']} / {s['frames_skipped']}"),
                ("queue depth", str(s["queue_depth"])),
                ("cameras", cams),
                ("pressure garbage lines", str(s["pressure_garbage_lines"]))]
        return "| live | |\n|---|---|\n" + "\n".join(f"| {a} | {b} |" for a, b in rows)
