"""The browser app on a live run: a :class:`~core.live.messages.FrameSink` with a viser server.

What it shows, refreshed a few times a second from its own thread (the runner's calls only
store the newest frame and return at once):

- the 3D scene of the recording app (:class:`app.viewer.tracking_scene.TrackingScene`):
  every landmark's estimate coloured by its state (measured this frame, or predicted by the
  model), its 3-sigma ellipsoid (a toggle), and the patch moved and coloured by the
  displacement;
- the cameras' newest images with the landmarks projected into them (the recording app's
  overlay colours), black with a banner where a camera stopped delivering;
- the status (initializing / tracking / occluded / predicting only / stopped) with its
  detail, and the live figures: latency from capture to publication (median and 99th
  percentile of the recent frames), frames tracked and skipped, the queue of frames waiting
  to be tracked, each camera's state, garbage lines on the pressure stream, and a plot of
  the latency over the recent frames; the runner's notices;
- the plots of the recording app for one landmark (a dropdown): its recent estimate per
  axis with the 3-sigma band, and its measurements.

The 3D view also holds the rig: each camera's frustum with its newest image (as in the
recording app), and the view moves between the whole rig and the patch.

Controls: the ellipsoids on or off, the prediction horizon and the measurement noise (the
session's live settings, within :data:`core.tracking.live.LIVE_BOUNDS`), an occlusion of
the next frames (every camera's or one camera's,
:meth:`~core.tracking.TrackingSession.occlude_next`), clearing the occlusions, dropping the
selected landmark, what a click on a camera's image in the 3D view does (read the pixel,
add the marker there as a landmark, or replace the selected landmark by it), and a button
that ends the run (as Ctrl-C does: the outputs are written). A click is taken on the frame
whose image was clicked: the run has tracked on meanwhile, so the marker is found on that
frame and followed on to the newest (:meth:`~core.tracking.TrackingSession.
add_landmark_from_pixel` with ``frame``). The recording app's other controls (occluding
frames already tracked, seeking back) are not offered on a live run: a live run keeps only
its recent frames. The live app listens on this machine only (127.0.0.1 or ::1).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from core.errors import HeartTrackerError
from core.live.messages import LiveFrame, LiveStatus

if TYPE_CHECKING:
    from app.viewer.scene import RecordingScene
    from app.viewer.tracking_scene import TrackingScene
    from core.data.calibration import CameraCalibration
    from core.live.runner import LiveRunner
    from core.tracking import TrackingSession

REFRESH_S = 0.2
"""Seconds between two refreshes of the page."""
IDLE_SHARE = 0.5
"""A part of a refresh starts only within this share of a frame period after a frame was
published: in the tracker's idle time. A refresh holds Python's interpreter lock for 14 ms
(median; p90 32 ms, measured on the sample with one browser): drawn whole at any moment it
overlapped the tracking of a frame, whose step then waited for the lock (latency p99 53 ms
against 17 ms without the app)."""
PLOT_FRAMES = 300
"""Frames in the latency plot."""
IMAGE_SHRINK = 2
"""The camera images are shown at 1 / IMAGE_SHRINK of their size (the page's bandwidth)."""
_LOCAL = ("127.0.0.1", "localhost", "::1")
EVERY_CAMERA = "every camera"
"""The occlusion control's choice that withholds every camera's frames."""
WHOLE_RIG, PATCH = "Whole rig", "Patch"
"""The 3D view's two places (the recording app's)."""
NO_LANDMARK = "-"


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

        from app.viewer import access

        if host not in _LOCAL:
            raise HeartTrackerError(f"--host {host}: the live app listens on this machine only "
                                    "(127.0.0.1); use --no-app and --igtl-host to stream to "
                                    "other machines")
        # the recording app's guard (app/viewer/access.py): only the app's own pages may
        # open its websocket, a page of another origin or a rebound name is refused; in
        # place before the server accepts its first connection
        access.check_listen_address(host, port)
        port = port or access.free_port(host)
        self.server, self._policy = access.open_guarded(
            lambda p: viser.ViserServer(host=host, port=p, verbose=False),
            access.AccessPolicy.build(port, listen_host=host))
        access.disable_share_url(self.server)
        self.server.scene.configure_environment_map(hdri=None)
        from app.viewer.geometry import overview
        from app.viewer.scene import VIEW_FOV_RAD, set_initial_camera

        self.view = overview(tuple(cameras), fov_rad=VIEW_FOV_RAD)
        set_initial_camera(self.server, self.view)
        self.url = f"the app at http://{host}:{self.server.get_port()}"
        self.cameras = tuple(cameras)
        self.runner: LiveRunner | None = None
        self._frame: LiveFrame | None = None
        self._patch: tuple[np.ndarray, np.ndarray] | None = None
        self._status: tuple[LiveStatus, str] = ("initializing", "")
        self._latency: deque[tuple[int, float]] = deque(maxlen=PLOT_FRAMES)
        self._lock = threading.Lock()
        self._drawing = threading.Lock()
        self._stop = threading.Event()
        self._published = threading.Event()
        self._published_at = -float("inf")
        self._period_s = 1.0 / 30.0
        self.refresh_error: str | None = None
        self._recent: deque[LiveFrame] = deque(maxlen=PLOT_FRAMES)
        gui = self.server.gui
        self.status_md = gui.add_markdown("**initializing**")
        self.view_buttons = gui.add_button_group("Camera", (WHOLE_RIG, PATCH))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Live", viser.Icon.ACTIVITY):
            self.figures_md = gui.add_markdown("")
            self.plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                (viser.uplot.Series(label="frame"),
                 viser.uplot.Series(label="latency (ms)", stroke="#1f77b4", width=1.5)),
                scales={"x": viser.uplot.Scale(time=False, auto=True),
                        "y": viser.uplot.Scale(auto=True)},
                title="latency, capture to publication", aspect=2.0)
            self.notices_md = gui.add_markdown("")
        with tabs.add_tab("Cameras", viser.Icon.CAMERA):
            self.images = [gui.add_image(np.zeros((c.height // IMAGE_SHRINK,
                                                   c.width // IMAGE_SHRINK, 3), np.uint8),
                                         label=c.name, format="jpeg") for c in self.cameras]
        with tabs.add_tab("Plots", viser.Icon.CHART_LINE):
            self.landmark = gui.add_dropdown("Landmark", ("-",), initial_value="-")
            self.plots = [self._axis_plot(viser, a) for a in "xyz"]
        with tabs.add_tab("Controls", viser.Icon.ADJUSTMENTS):
            from core.tracking.live import LIVE_BOUNDS

            hor, scale = LIVE_BOUNDS["horizon_frames"], LIVE_BOUNDS["measurement_scale"]
            self.ellipsoids = gui.add_checkbox("3-sigma ellipsoids", initial_value=True)
            self.horizon = gui.add_slider("Horizon (frames)", min=int(hor.low),
                                          max=int(hor.high), step=1, initial_value=0)
            self.meas_scale = gui.add_number("Measurement (× R)", 1.0, min=scale.low,
                                             max=scale.high, step=1e-3)
            occ = LIVE_BOUNDS["occlusion_frames"]
            self._occ_good = 30
            self.occ_frames = gui.add_number("Occlude (frames)", self._occ_good,
                                             min=int(occ.low), max=int(occ.high), step=1)
            self.occ_which = gui.add_dropdown(
                "Occlude which", (EVERY_CAMERA, *(f"camera {i} ({c.name})"
                                                  for i, c in enumerate(self.cameras))),
                initial_value=EVERY_CAMERA)
            self.occ_button = gui.add_button("Occlude the next frames")
            self.occ_clear = gui.add_button("Clear occlusions")
            self.drop_which = gui.add_dropdown("Selected landmark", (NO_LANDMARK,),
                                               initial_value=NO_LANDMARK)
            self.drop_button = gui.add_button("Drop landmark")
            from app.viewer.tracking_panel import CLICK_ADD, CLICK_READ, CLICK_REPLACE

            self.click_mode = gui.add_dropdown(
                "Camera click", (CLICK_READ, CLICK_ADD, CLICK_REPLACE),
                initial_value=CLICK_READ,
                hint="What a click on a camera's image in the 3D view (Camera: Whole rig) does")
            self.controls_md = gui.add_markdown("")
            self.stop_button = gui.add_button("End the run")
        self.stop_button.on_click(lambda _: self._end_run())
        self.occ_button.on_click(lambda _: self._occlude())
        self.occ_clear.on_click(lambda _: self._clear_occlusions())
        self.drop_button.on_click(lambda _: self._drop())
        self.view_buttons.on_click(lambda ev: self._move_view(str(ev.target.value), ev.client))
        self.horizon.on_update(lambda _: self._set(horizon=int(self.horizon.value)))
        self.meas_scale.on_update(lambda _: self._set(scale=float(self.meas_scale.value)))
        self.scene: TrackingScene | None = None
        self.rig: RecordingScene | None = None
        self._frustum_frames: list[int | None] = [None] * len(self.cameras)
        self._thread = threading.Thread(target=self._refresh_loop, name="live-app",
                                        daemon=True)
        self._thread.start()

    def attach(self, runner: LiveRunner) -> None:
        """The runner whose figures and camera images the page shows."""
        from app.viewer.scene import RecordingScene

        self.runner = runner
        self._period_s = 1.0 / runner.recording.fps
        if self.rig is None:
            self.rig = RecordingScene(self.server.scene, runner.recording,
                                      on_frustum_click=self._on_frustum_click)

    # ------------------------------------------------------------------ FrameSink

    def publish(self, frame: LiveFrame) -> None:
        with self._lock:
            self._frame = frame
            self._recent.append(frame)
            self._latency.append((frame.frame, 1e3 * (time.time() - frame.capture_time_s)))
            self._published_at = time.monotonic()
        self._published.set()

    def publish_status(self, status: LiveStatus, detail: str = "") -> None:
        with self._lock:
            self._status = (status, detail)

    def publish_patch(self, vertices_mm: np.ndarray, faces: np.ndarray) -> None:
        # the scene moves the patch itself, every refresh, from the session's record
        with self._lock:
            self._patch = (vertices_mm, faces)

    def close(self) -> None:
        self._refresh()  # the final state stays on the page until the server stops
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.stop()
        from app.viewer import access

        access.unregister(self._policy.port)

    # ------------------------------------------------------------------ the page

    def _refresh_loop(self) -> None:
        while not self._stop.wait(REFRESH_S):
            try:
                self._refresh(self._in_idle_time)
            except Exception as e:  # a browser gone mid-update: the next refresh redraws
                self.refresh_error = f"{type(e).__name__}: {e}"

    def _in_idle_time(self) -> None:
        """Return once the tracker is idle: within ``IDLE_SHARE`` of a frame period after
        a publication (waiting for the next one, at most ``REFRESH_S``: a run that publishes
        nothing, initializing or stopped, is drawn all the same)."""
        with self._lock:
            since = time.monotonic() - self._published_at
        if since <= IDLE_SHARE * self._period_s:
            return
        self._published.clear()
        self._published.wait(REFRESH_S)

    def _refresh(self, before_part: Callable[[], None] | None = None) -> None:
        """Redraw the page from the newest frame (the app's thread, or the end of the run),
        part by part; ``before_part`` is called before each part (it waits for the tracker's
        idle time)."""
        def newest() -> LiveFrame | None:  # each part draws the newest frame of its time
            with self._lock:
                return self._frame

        with self._drawing:
            parts: list[Callable[[], None]] = [lambda: self._show_figures(newest()),
                                               lambda: self._show_scene(newest())]
            parts += [lambda c=c: self._show_image(newest(), c)
                      for c in range(len(self.images))]
            parts.append(self._show_plots)
            for part in parts:
                if before_part is not None:
                    before_part()
                part()

    def _show_figures(self, frame: LiveFrame | None) -> None:
        with self._lock:
            status = self._status
            lat = np.array(self._latency, np.float64).reshape(-1, 2)
        self.status_md.content = f"**{status[0]}**" + (f" · {status[1]}" if status[1] else "")
        self.figures_md.content = self.figures_text(frame)
        if lat.shape[0] >= 2:
            self.plot.data = (lat[:, 0], lat[:, 1])
        r = self.runner
        if r is not None and r.notices:
            self.notices_md.content = "  \n".join(f"· {n}" for n in list(r.notices)[-5:])

    def _end_run(self) -> None:
        if self.runner is not None:
            self.runner.stop()

    def _axis_plot(self, viser: Any, axis: str) -> Any:
        """An empty plot of one axis of a landmark over the frame index: measured (points),
        estimate, and the estimate ±3σ."""
        n = np.full(2, np.nan)
        green = "#2a9d3a"
        return self.server.gui.add_uplot(
            (np.zeros(2), n, n, n, n),
            (viser.uplot.Series(label="frame"),
             viser.uplot.Series(label="measured", stroke="#1c4fa0", width=0,
                                points={"show": True, "size": 4, "fill": "#1c4fa0"}),
             viser.uplot.Series(label="estimate", stroke=green, width=1.5,
                                points={"show": False}),
             viser.uplot.Series(label="-3σ", stroke=green, width=0.8, dash=(4, 3),
                                points={"show": False}),
             viser.uplot.Series(label="+3σ", stroke=green, width=0.8, dash=(4, 3),
                                points={"show": False})),
            scales={"x": {"time": False}}, title=f"{axis} (mm)", legend={"show": False},
            aspect=2.2)

    def _tracking_session(self) -> TrackingSession | None:
        """The run's session once it tracks; else None, said beside the controls."""
        session = None if self.runner is None else self.runner.session
        if session is None or session.state != "tracking":
            self.controls_md.content = "The controls act once the initialization is done."
            return None
        return session

    def _occlude(self) -> None:
        """Withhold the next frames (every camera's or one camera's): the model bridges
        them, the stream says ``occluded`` (or tracks on the other cameras)."""
        from core.tracking.live import check_live

        session = self._tracking_session()
        if session is None:
            return
        which = str(self.occ_which.value)
        cams = () if which == EVERY_CAMERA else (list(self.occ_which.options).index(which) - 1,)
        try:
            n = int(check_live("occlusion_frames", float(self.occ_frames.value)))
        except HeartTrackerError as e:
            self.occ_frames.value = self._occ_good
            self.controls_md.content = str(e)
            return
        self._occ_good = n
        try:
            frames = session.occlude_next(n, cams)
        except HeartTrackerError as e:
            self.controls_md.content = str(e)
            return
        self.controls_md.content = (f"frames {frames.start}..{frames.stop - 1} withheld "
                                    f"({which}): the model bridges them")

    def _clear_occlusions(self) -> None:
        session = self._tracking_session()
        if session is not None:
            session.clear_occlusions()
            self.controls_md.content = "occlusions cleared: every measurement from the next frame"

    def _drop(self) -> None:
        """Drop the chosen landmark from the model (its id is never used again)."""
        session = self._tracking_session()
        if session is None:
            return
        value = str(self.drop_which.value)
        try:
            if not value.isdigit():
                raise HeartTrackerError("choose the landmark to drop first (Selected landmark)")
            session.drop_landmark(int(value))
        except HeartTrackerError as e:
            self.controls_md.content = str(e)
            return
        self.controls_md.content = f"landmark {value} dropped"
        self.drop_which.options = (tuple(o for o in self.drop_which.options if o != value)
                                   or (NO_LANDMARK,))

    # ------------------------------------------------------------------ clicks, the view

    def _on_frustum_click(self, camera: int, event: Any) -> None:
        """A click on a camera's image in the 3D view: its pixel, on the frame shown there."""
        from app.viewer.geometry import pixel_from_ray

        rig = self.rig
        if rig is None:
            return
        cam = self.cameras[camera]
        px = pixel_from_ray(np.asarray(event.ray_origin), np.asarray(event.ray_direction),
                            cam.R, cam.t, rig.planes[camera])
        if px is None:
            return
        with self._lock:
            shown = self._frustum_frames[camera]
        rig.show_click(camera, px)
        self.on_pixel(camera, px, shown, event.client)

    def on_pixel(self, camera: int, pixel: np.ndarray, frame: int | None,
                 client: Any = None) -> None:
        """What the "Camera click" control says a click on ``pixel`` of ``camera``'s image
        of ``frame`` does; the outcome beside the controls and to the clicking browser."""
        from app.viewer.scene import notify
        from app.viewer.tracking_panel import CLICK_ADD, CLICK_READ, CLICK_REPLACE

        cam = self.cameras[camera]
        where = (f"{cam.name}, pixel ({pixel[0]:.1f}, {pixel[1]:.1f})"
                 + ("" if frame is None else f", frame {frame}"))
        mode = str(self.click_mode.value)
        if mode not in (CLICK_READ, CLICK_ADD, CLICK_REPLACE):  # a browser sent another
            self.click_mode.value = CLICK_READ
            self.controls_md.content = (f"camera click: {mode[:40]!r} is not one of "
                                        f"{CLICK_READ!r}, {CLICK_ADD!r}, {CLICK_REPLACE!r}")
            notify(self.server, client, "Refused", self.controls_md.content, error=True)
            return
        if mode == CLICK_READ:
            self.controls_md.content = f"clicked {where}"
            notify(self.server, client, "Clicked", where, seconds=4.0)
            return
        session = self._tracking_session()
        if session is None:
            notify(self.server, client, "Not yet", self.controls_md.content, error=True)
            return
        try:
            if frame is None:
                raise HeartTrackerError(f"no image of {cam.name} is shown yet")
            if mode == CLICK_ADD:
                lid = session.add_landmark_from_pixel(camera, pixel, frame=frame)
                title, text = "Landmark added", f"landmark {lid} ({where})"
            else:
                old = str(self.drop_which.value)
                if not old.isdigit():
                    raise HeartTrackerError("choose the landmark to replace first "
                                            "(Selected landmark)")
                lid = session.replace_landmark(int(old), camera, pixel, frame=frame)
                self.click_mode.value = CLICK_READ
                title, text = "Landmark replaced", f"landmark {old} -> {lid} ({where})"
        except HeartTrackerError as e:
            self.controls_md.content = str(e)
            notify(self.server, client, "Not possible", str(e), error=True)
            return
        self.controls_md.content = text
        notify(self.server, client, title, text)

    def _move_view(self, where: str, client: Any) -> None:
        """Move the clicking browser's camera to the whole rig or to the patch (each
        browser keeps its own view)."""
        from app.viewer.geometry import close_view
        from app.viewer.scene import VIEW_FOV_RAD

        with self._lock:
            frame = self._frame
        if client is None:
            return
        if where == PATCH and frame is not None and frame.positions_mm.size:
            position, look_at = close_view(self.view, frame.positions_mm, fov_rad=VIEW_FOV_RAD)
        else:
            position, look_at = self.view.position, self.view.look_at
        with client.atomic():
            client.camera.up_direction = self.view.up
            client.camera.position = position
            client.camera.look_at = look_at

    def _set(self, *, horizon: int | None = None, scale: float | None = None) -> None:
        """A control changed: the session takes it from its next frame (or refuses it in
        one line, shown beside the controls)."""
        session = self._tracking_session()
        if session is None:
            return
        try:
            if horizon is not None:
                session.set_horizon(horizon)
            if scale is not None:
                session.set_noise(measurement_scale=scale)
        except HeartTrackerError as e:
            self.controls_md.content = str(e)
            return
        self.controls_md.content = (f"horizon {session.horizon} frames, measurement noise "
                                    f"{session.measurement_scale:.3g} × R")

    def _show_plots(self) -> None:
        """The selected landmark's recent estimate (±3σ) and measurements, per axis."""
        with self._lock:
            recent = list(self._recent)
        if not recent:
            return
        ids = [str(int(i)) for i in recent[-1].landmark_ids]
        if tuple(ids) != tuple(self.landmark.options) and ids:
            self.landmark.options = ids
        if tuple(ids) != tuple(self.drop_which.options) and ids:
            self.drop_which.options = ids
        if self.landmark.value not in ids:
            return
        lid = int(self.landmark.value)
        t, est, sig, meas = [], [], [], []
        for f in recent:
            j = np.flatnonzero(f.landmark_ids == lid)
            if not j.size:
                continue
            t.append(float(f.frame))
            p = f.positions_mm[j[0]]
            est.append(p)
            sig.append(float(f.sigma3_mm[j[0]]))
            meas.append(p if f.valid[j[0]] else np.full(3, np.nan))
        if len(t) < 2:
            return
        tt, e, sg, m = np.array(t), np.array(est), np.array(sig), np.array(meas)
        for a, plot in enumerate(self.plots):
            plot.data = (tt, m[:, a], e[:, a], e[:, a] - sg, e[:, a] + sg)

    @staticmethod
    def states_of(frame: LiveFrame) -> list[str]:
        """Each landmark's state for the overlay colours: measured this frame or not."""
        return ["tracked" if v else "predicted" for v in frame.valid]

    def _show_scene(self, frame: LiveFrame | None) -> None:
        r = self.runner
        session = None if r is None else r.session
        if frame is None or session is None or session.system is None:
            return
        if self.scene is None:
            from app.viewer.tracking_scene import TrackingScene

            geom = session.system.model.geometry
            self.scene = TrackingScene(self.server.scene, geom.mesh, geom.nodes_mm,
                                       0.45 * session.recording.markers.diameter_mm)
            self._look_at_patch(frame.positions_mm)
        record = session.history.at(frame.frame)
        if record is None:
            return
        refs = np.array([session.history.references[int(j)] for j in record.landmark_id]
                        ).reshape(-1, 3)
        self.scene.update(record, self.states_of(frame), refs, show_nodes=False,
                          show_ellipsoids=bool(self.ellipsoids.value))

    def _look_at_patch(self, points_mm: np.ndarray) -> None:
        """Every browser (and every one that comes later) looks at the patch, as the
        recording app's "Patch" view does."""
        from app.viewer.geometry import close_view
        from app.viewer.scene import VIEW_FOV_RAD

        position, look_at = close_view(self.view, points_mm, fov_rad=VIEW_FOV_RAD)
        ic = self.server.initial_camera
        ic.position, ic.look_at = position, look_at
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.up_direction = self.view.up
                client.camera.position = position
                client.camera.look_at = look_at

    def _show_image(self, frame: LiveFrame | None, c: int) -> None:
        """Camera ``c``'s image of ``frame`` with the landmarks projected into it (one camera
        a part of a refresh: the three together took 11 ms, most of a frame's idle time)."""
        import cv2

        from app.viewer.overlay import draw_banner, draw_overlay, landmark_layers, project_points

        r = self.runner
        if r is None or frame is None:
            return
        try:
            img = r.recording.group_images(frame.frame)[c]
        except IndexError:
            return
        cam = self.cameras[c]
        size = (cam.width // IMAGE_SHRINK, cam.height // IMAGE_SHRINK)
        if img is None:
            shown = draw_banner(np.zeros((size[1], size[0], 3), np.uint8),
                                f"{cam.name}: no frames")
        else:  # drawn on the shrunk image (a quarter of the pixels to draw and send)
            f = float(IMAGE_SHRINK)
            small = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            px = (project_points(cam, frame.positions_mm) + 0.5) / f - 0.5
            shown = draw_overlay(small, landmark_layers(
                px, None, frame.landmark_ids.tolist(), self.states_of(frame)))
        rgb = np.ascontiguousarray(shown[:, :, ::-1])  # BGR -> RGB
        self.images[c].image = rgb
        if self.rig is not None:  # the same picture on the camera's frustum, to click on
            self.rig.set_image(c, rgb)
            with self._lock:
                self._frustum_frames[c] = frame.frame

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
                ("latency median / p99 (caught up)", f"{ms(s['latency_ms_median'])} / "
                                         f"{ms(s['latency_ms_p99'])}"),
                ("frames tracked / skipped", f"{s['frames_tracked']} / {s['frames_skipped']}"),
                ("queue depth", str(s["queue_depth"])),
                ("cameras", cams),
                ("pressure garbage lines", str(s["pressure_garbage_lines"]))]
        if r.ecg is not None:
            rows.append(("ECG garbage lines", str(s["ecg_garbage_lines"])))
        return "| live | |\n|---|---|\n" + "\n".join(f"| {a} | {b} |" for a, b in rows)

