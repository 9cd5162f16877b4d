"""The browser app: one viser server that shows one recording to every connected browser.

The GUI and the scene are server-level (``server.gui``, ``server.scene``), so every browser
sees the same session and each other's actions; a browser that closes or reloads takes
nothing with it. Callbacks only ask the worker thread (:mod:`app.viewer.playback`) to do
things; decoding, overlay drawing, JPEG encoding, opening recordings and exporting all run
there. Errors reach the person who caused them as a notification, never as a traceback.

What is drawn on the images and in 3D comes from *annotators* (:mod:`app.viewer.overlay`):
today the ground truth; a tracking session plugs in through :meth:`App.set_annotator`.

The app also opens a 3D point tracks file (:mod:`core.data.tracks`; a ``.csv`` or ``.npz``,
or a sample folder holding one, :func:`app.viewer.paths.tracks_file`): then there are no
cameras, images or pressure; the 3D view shows the input's points
(:class:`app.viewer.tracks_scene.TracksScene`), the Cameras panel says in one line that
the input has no images, and the tracking panel drives a
:class:`core.tracking.tracks_session.PointTrackSession` with the same controls. A file
without ``time_s`` is shown at the frame rate the app was given (``--fps``), else at
:data:`DEFAULT_TRACKS_FPS`, said in the page.

(viser's type stubs declare ``handle.value`` read-only; its assignments carry
``type: ignore[misc]``.)
"""

from __future__ import annotations

import socket
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import viser
import viser.uplot

from app.viewer import access, geometry
from app.viewer.export import MAX_EXPORT_FRAMES, export_static_html
from app.viewer.overlay import (
    FrameAnnotations,
    FrameAnnotator,
    GroundTruthAnnotator,
    OverlayLayer,
    draw_annotations,
)
from app.viewer.pacing import BrowserPacer
from app.viewer.panel_host import PixelClickHandler
from app.viewer.paths import (
    DEFAULT_SAMPLE,
    REPO_ROOT,
    SAMPLE_ROOT,
    list_samples,
    resolve_recording_folder,
    resolve_sample,
    tracks_file,
)
from app.viewer.playback import SPEEDS, PlaybackState, PlaybackWorker
from app.viewer.scene import (
    VIEW_FOV_RAD,
    RecordingScene,
    notify,
    plain_lighting,
    quiet_server,
    set_initial_camera,
    stop_quietly,
)
from app.viewer.tracking_panel import TrackingPanel
from app.viewer.tracks_scene import NO_IMAGES_TEXT, TracksScene, tracks_summary_md
from core.data import Recording, load_recording
from core.data.tracks import PointTracks, load_tracks
from core.errors import HeartTrackerError, RecordingError
from core.tracking import TrackingConfig, warm_up

STATIC_DIR = REPO_ROOT / "static"
DEFAULT_EXPORT_DIR = STATIC_DIR / "exports"
NO_SAMPLE = "(choose a sample)"
PLOT_REFRESH_S = 0.2  # the pressure plot's cursor follows playback at 5 Hz
IMAGES_PANEL_PX = 330  # the Cameras panel: three images
NO_IMAGES_PANEL_PX = 200  # the Cameras panel of a tracks input: one line
DEFAULT_TRACKS_FPS = 25.0
"""Frame rate of a tracks file without ``time_s`` when the app was given none (the video
rate of such rigs; the bundled phantom's source states none)."""


def _warm_up_quietly(n_cameras: int) -> None:
    """:func:`warm_up` in the background: a failure here shows again, as a notification,
    where the tracker first needs the kernels; the log gets one line."""
    try:
        warm_up(n_cameras)
    except Exception as e:  # noqa: BLE001 - reported where it matters
        print(f"heart-tracker: compiling the tracking kernels failed: {_message(e)}",
              file=sys.stderr)


def _speed_label(s: float) -> str:
    return f"{s:g}x"


def _message(e: BaseException) -> str:
    """What a person sees for an error: the project's message, else type and text."""
    if isinstance(e, HeartTrackerError):
        return str(e)
    return f"{type(e).__name__}: {e}"


class App:
    """The heart-tracker web app.

    Parameters
    ----------
    recording : Path, optional
        Recording folder (or 3D point tracks file) opened first; default: the bundled
        ``sample_data/standard``.
    host : str
        Interface to listen on; the default serves this machine only.
    port : int
        Port; 0 lets the OS choose. A busy port moves to the next free one: read
        :attr:`port` after :meth:`start`.
    roots : sequence of Path
        Folders whose recordings browsers may open (``sample_data`` is always allowed; so is
        ``recording`` itself).
    export_dir : Path, optional
        Where static HTML exports go; default ``static/exports``.
    sample_root : Path
        Folder of the bundled sample recordings (offered in a dropdown, always allowed).
    tracking_config : TrackingConfig, optional
        Configuration of the tracking sessions started from the page; default the
        tracker's.
    allow_origins : sequence of str
        Origins (``http(s)://host[:port]``) besides the app's own whose pages may connect,
        for a proxy in front of the app (see :mod:`app.viewer.access`).
    token : str, optional
        Access token every browser must bring (in the URL, then a cookie). Default: none on
        loopback; generated at start when ``host`` reaches beyond this machine.
    tracks_fps : float, optional
        Frame rate of tracks files without a ``time_s`` column, frames/s; default
        :data:`DEFAULT_TRACKS_FPS` (the page says so).
    """

    def __init__(
        self,
        recording: Path | None = None,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        roots: Sequence[Path] = (),
        export_dir: Path | None = None,
        sample_root: Path = SAMPLE_ROOT,
        tracking_config: TrackingConfig | None = None,
        allow_origins: Sequence[str] = (),
        token: str | None = None,
        tracks_fps: float | None = None,
    ) -> None:
        self.sample_root = Path(sample_root)
        self._default = self.sample_root / DEFAULT_SAMPLE.name
        self._first = Path(recording) if recording is not None else self._default
        self.host = host
        self._port_asked = port
        self._allow_origins = tuple(allow_origins)
        self.token = (token if token is not None
                      else None if access.is_loopback(host) else access.generate_token())
        self._policy: access.AccessPolicy | None = None
        self.roots: tuple[Path, ...] = tuple(Path(r) for r in roots)
        self.export_dir = Path(export_dir) if export_dir is not None else DEFAULT_EXPORT_DIR
        self.server: viser.ViserServer | None = None
        self.recording: Recording | None = None
        self.view: RecordingScene | None = None
        self.tracks_fps = tracks_fps
        self.tracks: PointTracks | None = None  # shown instead of a recording
        self.tracks_view: TracksScene | None = None
        self._no_images: viser.GuiMarkdownHandle | None = None
        self._fps_note = ""
        self._lock = threading.Lock()
        self._annotators: dict[str, FrameAnnotator] = {"truth": GroundTruthAnnotator()}
        self._click: tuple[int, np.ndarray] | None = None
        self._pixel_handlers: list[PixelClickHandler] = []
        self._last_plot_s = 0.0
        self._images: list[viser.GuiImageHandle] = []
        self.pacer: BrowserPacer | None = None
        self.worker = PlaybackWorker(self._render, self._on_worker_error, self._on_state,
                                     ready=self._browsers_ready)
        self.tracking = TrackingPanel(self, tracking_config)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Load the first recording, start the server and the worker.

        Raises
        ------
        RecordingError
            When the first recording cannot be opened (nothing is left running).
        """
        if not self._first.exists() and self._first == self._default:
            raise RecordingError(self._first, "the bundled sample recording is missing; give "
                                              "a recording folder explicitly")
        access.check_listen_address(self.host, self._port_asked)
        port = self._port_asked or access.free_port(self.host)
        self._policy = access.AccessPolicy.build(port, listen_host=self.host,
                                                 allowed_origins=self._allow_origins,
                                                 token=self.token)
        first_tracks = tracks_file(self._first)
        src: Recording | PointTracks = (self._load_tracks(first_tracks)
                                        if first_tracks is not None
                                        else load_recording(self._first))
        # the first recording (or tracks file) may be opened again
        self.roots = (*self.roots, src.path if isinstance(src, Recording) else first_tracks)
        # the checks are in place before the server accepts its first connection
        try:
            server, self._policy = access.open_guarded(
                lambda p: quiet_server(self.host, p, label="Heart surface tracker"),
                self._policy)
        except BaseException:
            _close(src)
            raise
        self.server = server
        access.disable_share_url(server)
        self.pacer = BrowserPacer(server)
        try:
            plain_lighting(server)
            server.gui.configure_theme(control_width="medium", show_logo=False,
                                       show_share_button=False, brand_color=(178, 34, 52))
            self._build_gui()
            if isinstance(src, Recording):
                self._adopt(src)
            else:
                self._adopt_tracks(src)
        except BaseException:
            self._stop_server()
            _close(src)
            raise
        self.worker.start()
        self.worker.seek(0)
        # the tracker's compiled kernels: loaded from numba's cache, or compiled on a
        # machine's first run (about half a minute) while the user looks at the recording
        n_cameras = len(src.cameras) if isinstance(src, Recording) else 3
        threading.Thread(target=_warm_up_quietly, args=(n_cameras,), daemon=True,
                         name="compile-kernels").start()

    @property
    def port(self) -> int:
        """The port actually served (valid after :meth:`start`)."""
        if self.server is None:
            raise RuntimeError("the app is not started")
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        """The address to open in a browser on this machine (with the token, if any)."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "", "::") else self.host
        if ":" in host:
            host = f"[{host}]"
        query = f"/?{access.TOKEN_QUERY}={self.token}" if self.token is not None else ""
        return f"http://{host}:{self.port}{query}"

    def _stop_server(self) -> None:
        if self.server is not None:
            stop_quietly(self.server)
        if self._policy is not None:
            access.unregister(self._policy.port)

    def stop(self) -> None:
        """Stop the worker and the server, close the recording (a tracks input holds no
        file open)."""
        self.worker.stop()
        self._stop_server()
        if self.recording is not None:
            self.recording.close()

    # ------------------------------------------------------------------ accessors (tests)

    @property
    def current_frame(self) -> int:
        """The frame shown last (-1 before the first is drawn)."""
        return self.worker.state().frame

    @property
    def playing(self) -> bool:
        return self.worker.state().playing

    @property
    def last_click(self) -> tuple[int, np.ndarray] | None:
        """The last clicked camera image pixel: ``(camera index, (2,) px)``, or None."""
        with self._lock:
            return None if self._click is None else (self._click[0], self._click[1].copy())

    def add_pixel_click_handler(self, handler: PixelClickHandler) -> None:
        """Also call ``handler(camera, pixel, client)`` when a camera image is clicked in 3D.

        It runs in the worker thread (it may do real work, e.g. add a landmark at the
        pixel), after the click is marked; a :class:`HeartTrackerError` it raises is shown
        to the browser that clicked. ``pixel`` is (2,) float64 px, ``client`` the clicking
        browser (or None).
        """
        with self._lock:
            self._pixel_handlers.append(handler)

    def set_annotator(self, name: str, annotator: FrameAnnotator | None) -> None:
        """Add, replace (or with None remove) a named source of overlays; redraws the frame."""
        with self._lock:
            if annotator is None:
                self._annotators.pop(name, None)
            else:
                self._annotators[name] = annotator
        self.worker.submit(self._redraw)

    # ------------------------------------------------------------------ GUI

    def _build_gui(self) -> None:
        assert self.server is not None
        gui = self.server.gui
        gui.add_markdown("## Heart surface tracker")
        self._status = gui.add_markdown("")

        with gui.add_folder("Playback"):
            self._play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY_FILLED,
                                        hint="Play or pause (at the recording's frame rate)")
            self._step = gui.add_button_group("Step", ("Back", "Forward"),
                                              hint="One frame back or forward")
            self._slider = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
            self._speed = gui.add_dropdown("Speed", tuple(_speed_label(s) for s in SPEEDS),
                                           initial_value="1x")
            self._loop = gui.add_checkbox("Loop", True)
            self._plot = gui.add_uplot(
                (np.zeros(2), np.zeros(2), np.full(2, np.nan)),
                (viser.uplot.Series(label="time (s)"),
                 viser.uplot.Series(label="pressure (kPa)", stroke="#b22234", width=1.5,
                                    points={"show": False}),
                 viser.uplot.Series(label="now", stroke="#1c4fa0", width=0,
                                    points={"show": True, "size": 9, "fill": "#1c4fa0"})),
                scales={"x": {"time": False}},
                legend={"show": False},
                title="Pressure (kPa) over time (s)",
                aspect=2.0,
            )
        self.tracking.build(gui)
        with gui.add_folder("Recording"):
            self._samples = gui.add_dropdown("Sample", (NO_SAMPLE,), initial_value=NO_SAMPLE)
            self._folder = gui.add_text("Folder", "", hint="Path of a recording folder, or "
                                                           "of a 3D point tracks file (.csv, "
                                                           ".npz)")
            self._open = gui.add_button("Open folder", icon=viser.Icon.FOLDER_OPEN)
            self._info = gui.add_markdown("")
        with gui.add_folder("View"):
            self._gt_images = gui.add_checkbox("Truth in images", True,
                                               hint="True markers projected into the cameras")
            self._gt_scene = gui.add_checkbox("Truth in 3D", True,
                                              hint="True markers as spheres (clickable)")
            self._frusta_images = gui.add_checkbox(
                "Images on frusta", True,
                hint="Show the camera images in the 3D view (off: lighter for slow computers)")
            self._view_btns = gui.add_button_group("Camera", ("Whole rig", "Patch"),
                                                   hint="Move your view: the rig and its "
                                                        "frusta, or close to the patch")
            self._click_info = gui.add_markdown(
                "Click a camera image in the 3D view to read its pixel.")
        with gui.add_folder("Export", expand_by_default=False):
            self._exp_first = gui.add_number("First frame", 0, min=0, step=1)
            self._exp_last = gui.add_number("Last frame", 0, min=0, step=1)
            self._export = gui.add_button("Export static HTML", icon=viser.Icon.DOWNLOAD)
            self._export_info = gui.add_markdown("")
        with gui.add_folder("Help", expand_by_default=False):
            help_md = STATIC_DIR / "help.md"
            gui.add_markdown(help_md.read_text(encoding="utf-8") if help_md.is_file()
                             else "See the project README.")

        panel = gui.add_panel()
        self._images_panel = panel
        self._images_tab = panel.add_tab("Cameras", viser.Icon.CAMERA)
        panel.dock_left()
        panel.set_width(IMAGES_PANEL_PX)
        gui.main_panel.dock_right()

        self._play.on_click(lambda _: self.worker.toggle())
        self._step.on_click(lambda ev: self.worker.step(-1 if ev.target.value == "Back" else 1))
        self._slider.on_update(self._on_slider)
        self._speed.on_update(self._on_speed)
        self._loop.on_update(lambda _: self.worker.set_loop(self._loop.value))
        self._samples.on_update(self._on_sample)
        self._view_btns.on_click(self._on_view)
        self._open.on_click(self._on_open_folder)
        self._gt_images.on_update(lambda _: self.worker.submit(self._redraw))
        self._gt_scene.on_update(lambda _: self.worker.submit(self._redraw))
        self._frusta_images.on_update(lambda _: self.worker.submit(self._frusta_changed))
        self._export.on_click(self._on_export)

    def notify(self, client: viser.ClientHandle | None, title: str, body: str, *,
               error: bool = False) -> None:
        """Tell one browser (or all, for ``client=None``); errors stay until closed."""
        self._notify(client, title, body, error=error)

    def show_truth_in_images(self, show: bool) -> None:
        """Set the "Truth in images" toggle (the redraw follows)."""
        self._gt_images.value = show  # type: ignore[misc]

    def redraw(self) -> None:
        """Draw the current frame again (call in the worker thread)."""
        self._redraw()

    def _notify(self, client: viser.ClientHandle | None, title: str, body: str, *,
                error: bool = False, seconds: float | None = 6.0) -> None:
        """Tell one browser (or all, for ``client=None``)."""
        assert self.server is not None
        notify(self.server, client, title, body, error=error, seconds=seconds)

    # ------------------------------------------------------------------ callbacks (viser)

    def _browser_int(self, value: object, what: str, client: viser.ClientHandle | None
                     ) -> int | None:
        """A whole number a browser sent (viser checks neither type nor range), or None
        after telling the browser what was wrong."""
        if isinstance(value, (int, float)) and not isinstance(value, bool) \
                and np.isfinite(value) and float(value).is_integer():
            return int(value)
        self._notify(client, "Refused", f"{what}: {str(value)[:40]!r} is not a whole number",
                     error=True)
        return None

    def _on_slider(self, event: viser.GuiEvent) -> None:
        if event.client is None:  # set by the worker while playing: not a user action
            return
        k = self._browser_int(self._slider.value, "Frame", event.client)
        if k is not None:
            self.worker.seek(k)

    def _on_speed(self, event: viser.GuiEvent) -> None:
        labels = {_speed_label(s): s for s in SPEEDS}
        value = self._speed.value
        if value not in labels:
            self._notify(event.client, "Refused", f"Speed: {str(value)[:40]!r} is not one of "
                         f"{', '.join(labels)}", error=True)
            self._speed.value = _speed_label(self.worker.state().speed)  # type: ignore[misc]
            return
        self.worker.set_speed(labels[value])

    def _on_sample(self, event: viser.GuiEvent) -> None:
        if event.client is None or self._samples.value == NO_SAMPLE:
            return
        try:
            path = resolve_sample(str(self._samples.value), self.sample_root)
        except RecordingError as e:
            self._notify(event.client, "Cannot open recording", str(e), error=True)
            self._sync_sample_dropdown()
            return
        self.worker.submit(lambda: self._open_recording(path, event.client))

    def _on_open_folder(self, event: viser.GuiEvent) -> None:
        text = self._folder.value
        try:
            path = resolve_recording_folder(text, self.roots, sample_root=self.sample_root)
        except RecordingError as e:
            self._notify(event.client, "Cannot open recording", str(e), error=True)
            return
        self.worker.submit(lambda: self._open_recording(path, event.client))

    def _on_export(self, event: viser.GuiEvent) -> None:
        if self.tracks is not None:
            self._notify(event.client, "Cannot export", "the static export shows camera "
                         "images; a tracks file has none", error=True)
            return
        first = self._browser_int(self._exp_first.value, "First frame", event.client)
        last = self._browser_int(self._exp_last.value, "Last frame", event.client)
        if first is None or last is None:
            return
        self.worker.submit(lambda: self._export_range(first, last, event.client))

    def _on_frustum_click(self, camera: int, event: viser.SceneNodePointerEvent) -> None:
        view = self.view
        if view is None or view.recording is not self.recording:
            return
        cam = view.recording.cameras[camera]
        px = geometry.pixel_from_ray(np.asarray(event.ray_origin), np.asarray(event.ray_direction),
                                     cam.R, cam.t, view.planes[camera])
        if px is None:
            return
        with self._lock:
            self._click = (camera, px)
        self._click_info.content = (f"Clicked **{cam.name}** at pixel "
                                    f"(u, v) = ({px[0]:.1f}, {px[1]:.1f})")
        self._notify(event.client, f"{cam.name}: pixel ({px[0]:.1f}, {px[1]:.1f})",
                     "Clicked in the camera image.", seconds=4.0)
        with self._lock:
            handlers = list(self._pixel_handlers)
        client = event.client

        def mark() -> None:
            view.show_click(camera, px)
            for handler in handlers:
                try:
                    handler(camera, px.copy(), client)
                except HeartTrackerError as e:  # e.g. "no marker near this pixel"
                    self._notify(client, "Not possible", str(e), error=True)
            self._redraw()

        self.worker.submit(mark)

    def _on_landmark_click(self, group: str, index: int, event: viser.SceneNodePointerEvent
                           ) -> None:
        rec = self.recording
        if rec is None or rec.ground_truth is None or group != "truth":
            return
        k = max(self.current_frame, 0)
        p = rec.ground_truth.positions[k, index]
        self._notify(event.client, f"True marker m{index}",
                     f"frame {k}: ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm", seconds=5.0)

    # ------------------------------------------------------------------ worker thread

    def _on_state(self, state: PlaybackState) -> None:
        self._play.label = "Pause" if state.playing else "Play"
        self._play.icon = (viser.Icon.PLAYER_PAUSE_FILLED if state.playing
                           else viser.Icon.PLAYER_PLAY_FILLED)

    def _on_worker_error(self, e: BaseException) -> None:
        traceback.print_exception(e, file=sys.stderr)
        self._notify(None, "Something went wrong", _message(e), error=True)

    def _load_tracks(self, path: Path) -> PointTracks:
        """Read a tracks file at the app's frame rate (:data:`DEFAULT_TRACKS_FPS` for a file
        without ``time_s`` when none was given; :attr:`_fps_note` says so in the page).

        Raises
        ------
        RecordingError
            As :func:`core.data.tracks.load_tracks`.
        """
        self._fps_note = ""
        if self.tracks_fps is not None:
            return load_tracks(path, fps=self.tracks_fps)
        try:
            return load_tracks(path)
        except RecordingError as e:
            if "no time_s" not in str(e):
                raise
        self._fps_note = (" (assumed: the file has no time_s; serve it with --fps F for "
                          "another)")
        return load_tracks(path, fps=DEFAULT_TRACKS_FPS)

    def _open_tracks(self, path: Path, client: viser.ClientHandle | None) -> None:
        try:
            tracks = self._load_tracks(path)
        except RecordingError as e:
            self._notify(client, "Cannot open tracks", str(e), error=True)
            self._sync_sample_dropdown()
            return
        old = self.recording
        self._adopt_tracks(tracks)
        if old is not None:
            old.close()
        self.worker.seek(0)
        self._notify(client, "Tracks opened",
                     f"{path.name}: {tracks.point_count} points, {tracks.frame_count} frames "
                     f"at {tracks.fps:g} fps{' (assumed)' if self._fps_note else ''}")

    def _open_recording(self, path: Path, client: viser.ClientHandle | None) -> None:
        tf = tracks_file(path)
        if tf is not None:
            self._open_tracks(tf, client)
            return
        try:
            rec = load_recording(path)
        except RecordingError as e:
            self._notify(client, "Cannot open recording", str(e), error=True)
            self._sync_sample_dropdown()
            return
        old = self.recording
        self._adopt(rec)
        if old is not None:
            old.close()
        self.worker.seek(0)
        self._notify(client, "Recording opened", f"{rec.path.name}: {rec.frame_count} frames "
                                                 f"at {rec.fps:g} fps")
        if rec.warnings:
            self._notify(client, "Recording warnings", "\n".join(rec.warnings), seconds=20.0)

    def _forget_shown(self) -> None:
        """Take the shown input's scene nodes, images and its tracks-only widgets away."""
        if self.view is not None:
            self.view.remove()
            self.view = None
        if self.tracks_view is not None:
            self.tracks_view.remove()
            self.tracks_view = None
        if self._no_images is not None:
            self._no_images.remove()
            self._no_images = None
        for h in self._images:
            h.remove()
        self._images = []
        self.tracks = None
        with self._lock:
            self._click = None

    def _show_view(self, ov: geometry.Overview) -> None:
        """Make ``ov`` the initial camera and move every browser's camera there."""
        assert self.server is not None
        set_initial_camera(self.server, ov)
        for client in self.server.get_clients().values():
            try:
                client.camera.position, client.camera.look_at = ov.position, ov.look_at
                client.camera.up_direction = ov.up
                client.camera.fov = VIEW_FOV_RAD
            except Exception:
                pass

    def _set_frames(self, n: int, fps: float) -> None:
        self._slider.max = max(n - 1, 1)
        self._slider.value = 0  # type: ignore[misc]
        self._exp_first.max = n - 1
        self._exp_last.max = n - 1
        self._exp_first.value = 0  # type: ignore[misc]
        self._exp_last.value = min(n - 1, int(round(2 * fps)) - 1)  # type: ignore[misc]

    def _adopt_tracks(self, tracks: PointTracks) -> None:
        """Make ``tracks`` the shown input: its points in 3D, no images, no pressure."""
        assert self.server is not None
        self.worker.pause()
        self._forget_shown()
        self.recording = None
        self.tracks = tracks
        self.tracks_view = TracksScene(self.server.scene, tracks)
        self._show_view(self.tracks_view.view)
        name = tracks.source.name if tracks.source is not None else "point tracks"
        with self._images_tab:
            self._no_images = self.server.gui.add_markdown(
                NO_IMAGES_TEXT.format(name=name))
        self._images_panel.set_width(NO_IMAGES_PANEL_PX)
        self._click_info.content = "A tracks file has no camera images to click."
        self._set_frames(tracks.frame_count, tracks.fps)
        for h in (self._gt_images, self._gt_scene, self._frusta_images, self._export):
            h.disabled = True
        self._plot.visible = False  # no pressure
        self._info.content = tracks_summary_md(tracks, self._fps_note)
        self._sync_sample_dropdown()
        self.tracking.on_tracks(tracks)
        self.worker.set_recording(tracks.frame_count, tracks.fps)

    def _adopt(self, rec: Recording) -> None:
        """Make ``rec`` the shown recording: scene, images, plot, slider, info."""
        assert self.server is not None
        self.worker.pause()
        self._forget_shown()
        for h in (self._frusta_images, self._export):
            h.disabled = False
        self._plot.visible = True
        self._images_panel.set_width(IMAGES_PANEL_PX)
        self.recording = rec
        self.view = RecordingScene(self.server.scene, rec,
                                   on_frustum_click=self._on_frustum_click)
        self._show_view(self.view.view)
        self._click_info.content = "Click a camera image in the 3D view to read its pixel."

        blank = [np.zeros((c.height, c.width, 3), np.uint8) for c in rec.cameras]
        with self._images_tab:
            self._images = [self.server.gui.add_image(b, label=c.name, format="jpeg",
                                                      jpeg_quality=85)
                            for b, c in zip(blank, rec.cameras, strict=True)]
        n = rec.frame_count
        self._set_frames(n, rec.fps)
        self._gt_images.disabled = rec.ground_truth is None
        self._gt_scene.disabled = rec.ground_truth is None
        self._info.content = self._summary_md(rec)
        self._plot_time = rec.signals.time_s.astype(np.float64)
        self._plot_p = rec.signals.pressure_filled().astype(np.float64)
        # A fixed y range: the "now" series is NaN but at one frame, and uPlot's auto-range
        # breaks on NaN when data are updated.
        ok = np.isfinite(self._plot_p)
        lo, hi = ((float(self._plot_p[ok].min()), float(self._plot_p[ok].max())) if ok.any()
                  else (0.0, 1.0))
        pad = 0.08 * max(hi - lo, 1e-3)
        self._plot.scales = {"x": {"time": False}, "y": {"range": (lo - pad, hi + pad)}}
        self._plot.data = (self._plot_time, self._plot_p, np.full(n, np.nan))
        self._sync_sample_dropdown()
        self.tracking.on_recording(rec)
        self.worker.set_recording(n, rec.fps)

    def _sync_sample_dropdown(self) -> None:
        samples = list_samples(self.sample_root)
        names = tuple(p.name for p in samples)
        self._samples.options = (NO_SAMPLE, *names)
        rec, tracks = self.recording, self.tracks
        shown = (rec.path if rec is not None
                 else tracks.source.resolve().parent if tracks is not None
                 and tracks.source is not None else None)
        in_samples = shown is not None and shown.parent == self.sample_root.resolve()
        current = shown.name if shown is not None and in_samples else NO_SAMPLE
        self._samples.value = current if current in names else NO_SAMPLE  # type: ignore[misc]

    @staticmethod
    def _summary_md(rec: Recording) -> str:
        p = rec.signals.pressure_kpa
        pr = (f"{np.nanmin(p):.2f} .. {np.nanmax(p):.2f} kPa" if np.isfinite(p).any()
              else "no samples")
        cams = ", ".join(f"{c.name} ({c.width}x{c.height})" for c in rec.cameras)
        truth = (f"{rec.ground_truth.positions.shape[1]} markers" if rec.ground_truth is not None
                 else "none")
        return "\n".join([
            f"**{rec.path.name}**",
            "",
            "| | |",
            "|---|---|",
            f"| frames | {rec.frame_count} at {rec.fps:g} fps ({rec.duration_s:.1f} s) |",
            f"| cameras | {cams} |",
            f"| pressure | {pr} |",
            f"| ground truth | {truth} |",
        ])

    def _annotations(self, rec: Recording, k: int) -> FrameAnnotations:
        ann = FrameAnnotations.empty(rec.camera_count)
        with self._lock:
            annotators = dict(self._annotators)
            click = self._click
        for name, a in annotators.items():
            part = a.annotate(rec, k)
            if name == "truth":
                part = FrameAnnotations(
                    cameras=part.cameras if self._gt_images.value
                    else FrameAnnotations.empty(rec.camera_count).cameras,
                    landmarks=part.landmarks if self._gt_scene.value else {})
            ann = ann.merged(part)
        if click is not None:
            layers: list[tuple[OverlayLayer, ...]] = [()] * rec.camera_count
            cam, px = click
            layers[cam] = (OverlayLayer(px, (200, 0, 255), "cross", radius_px=10.0,
                                        labels=(f"({px[0]:.0f}, {px[1]:.0f})",)),)
            ann = ann.merged(FrameAnnotations(cameras=tuple(layers)))
        return ann

    def _on_view(self, event: viser.GuiEvent) -> None:
        """Move the clicking browser's camera (each browser keeps its own view)."""
        client = event.client
        ov = (self.view.view if self.view is not None
              else self.tracks_view.view if self.tracks_view is not None else None)
        if client is None or ov is None:
            return
        if event.target.value == "Patch":
            position, look_at = geometry.close_view(ov, self._patch_points(),
                                                    fov_rad=VIEW_FOV_RAD)
        else:
            position, look_at = ov.position, ov.look_at
        with client.atomic():
            client.camera.up_direction = ov.up
            client.camera.position = position
            client.camera.look_at = look_at

    def _patch_points(self) -> np.ndarray:
        """Where the patch is now: the tracked estimates, else the true markers of the frame
        shown, else nothing (the overview's target)."""
        s = self.tracking.session
        rec = s.history.last() if s is not None and s.state == "tracking" else None
        if rec is not None and rec.estimate.size:
            return np.asarray(rec.estimate)
        k = max(self.current_frame, 0)
        if self.tracks is not None:
            return np.asarray(self.tracks.positions[min(k, self.tracks.frame_count - 1)])
        gt = self.recording.ground_truth if self.recording is not None else None
        if gt is not None and k < gt.positions.shape[0]:
            return np.asarray(gt.positions[k])
        return np.zeros((0, 3))

    def _browsers_ready(self, period_s: float) -> bool:
        return self.pacer is None or self.pacer.ready(period_s)

    def _frusta_changed(self) -> None:
        if self.view is not None and not self._frusta_images.value:
            self.view.clear_images()
        self._redraw()

    def _redraw(self) -> None:
        k = self.current_frame
        if k >= 0:
            self._render(k)

    def _render_tracks(self, k: int) -> None:
        """Frame ``k`` of a tracks input: its points, the status line, the tracking panel."""
        tracks, tv = self.tracks, self.tracks_view
        if tracks is None or tv is None or self.server is None:
            return
        state = self.worker.state()
        positions = tracks.positions[k]
        measured = int(np.all(np.isfinite(positions), axis=1).sum())
        with self.server.atomic():
            tv.update(positions, self.tracking.withheld_points(k))
            self._slider.value = k  # type: ignore[misc]
            self._status.content = (
                f"**Frame {k}** / {tracks.frame_count - 1} &nbsp;·&nbsp; "
                f"{tracks.time_s[k]:.3f} s &nbsp;·&nbsp; {measured} of {tracks.point_count} "
                "points measured")
            self.tracking.render(None, k, FrameAnnotations.empty(0), state.playing)
        if state.playing and self.pacer is not None:
            self.pacer.frame_sent()

    def _render(self, k: int) -> None:
        if self.tracks is not None:
            self._render_tracks(k)
            return
        rec, view = self.recording, self.view
        if rec is None or view is None or self.server is None:
            return
        ann = self._annotations(rec, k)
        rgb = [cv2.cvtColor(draw_annotations(img, ann, c), cv2.COLOR_BGR2RGB)
               for c, img in enumerate(rec.images(k))]
        p = rec.signals.pressure_kpa[k]
        p_text = f"{p:.2f} kPa" if np.isfinite(p) else "missing"
        state = self.worker.state()
        now = time.monotonic()
        with self.server.atomic():
            for h, img in zip(self._images, rgb, strict=True):
                h.image = img
            if self._frusta_images.value:
                view.set_images(rgb)
            view.set_landmarks(ann.landmarks, on_click=self._on_landmark_click)
            self._slider.value = k  # type: ignore[misc]
            self._status.content = (
                f"**Frame {k}** / {rec.frame_count - 1} &nbsp;·&nbsp; "
                f"{rec.signals.time_s[k]:.3f} s &nbsp;·&nbsp; pressure **{p_text}**")
            if not state.playing or now - self._last_plot_s >= PLOT_REFRESH_S:
                cursor = np.full(rec.frame_count, np.nan)
                cursor[k] = self._plot_p[k]
                self._plot.data = (self._plot_time, self._plot_p, cursor)
                self._last_plot_s = now
            self.tracking.render(rec, k, ann, state.playing)
        if state.playing and self.pacer is not None:
            self.pacer.frame_sent()

    def _export_range(self, first: int, last: int, client: viser.ClientHandle | None) -> None:
        rec = self.recording
        if rec is None:
            return
        if not (0 <= first <= last < rec.frame_count) or last - first + 1 > MAX_EXPORT_FRAMES:
            self._notify(client, "Cannot export",
                         f"choose 0 <= first <= last <= {rec.frame_count - 1}, at most "
                         f"{MAX_EXPORT_FRAMES} frames", error=True)
            return
        note = None
        if client is not None:
            note = client.add_notification("Exporting…", f"frames {first}..{last}",
                                           loading=True, with_close_button=False)
        try:
            with self._lock:
                annotators = tuple(self._annotators.values())
            out = export_static_html(rec, first, last, self.export_dir, annotators=annotators)
        except (HeartTrackerError, OSError, ValueError) as e:
            if note is not None:
                note.remove()
            self._notify(client, "Export failed", _message(e), error=True)
            return
        if note is not None:
            note.remove()
        self._export_info.content = f"Saved `{out}`"
        self._notify(client, "Exported", f"Saved {out}", seconds=10.0)


def _close(src: Recording | PointTracks) -> None:
    if isinstance(src, Recording):
        src.close()


def serve(
    recording: Path | None,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    roots: Sequence[Path] = (),
    allow_origins: Sequence[str] = (),
    token: str | None = None,
    tracks_fps: float | None = None,
) -> None:
    """Serve ``recording`` (a recording folder or a tracks file; default: the bundled
    sample) until Ctrl-C. ``tracks_fps``: the frame rate of a tracks file without
    ``time_s`` (default :data:`DEFAULT_TRACKS_FPS`).

    Prints the URL actually served (a busy port moves to the next free one), with its
    access token where there is one.

    Raises
    ------
    RecordingError
        When the recording cannot be opened.
    AccessError
        For an address or port the server cannot listen on, or a malformed origin or token.
    """
    app = App(recording, host=host, port=port, roots=roots, allow_origins=allow_origins,
              token=token, tracks_fps=tracks_fps)
    app.start()
    try:
        print(f"Heart surface tracker: open {app.url} in a browser (Ctrl-C to stop)", flush=True)
        if not access.is_loopback(host):
            print(f"From other machines: http://{socket.gethostname()}:{app.port}/"
                  f"?{access.TOKEN_QUERY}={app.token} (or this machine's address); anyone "
                  "with this URL can drive the app", flush=True)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
