"""The app's tracking controls: initialization, landmarks, occlusions, noise, plots, export.

One :class:`TrackingPanel` belongs to the app, which it reaches only through
:class:`app.viewer.panel_host.PanelHost` (what a panel may use of it). It owns at most one
:class:`core.tracking.session.TrackingSession` (for the recording shown), which
:class:`SessionAnnotator` plugs into the app's frame annotators: showing frame ``k`` while
tracking steps the session up to ``k`` (in the app's worker thread, never in a viser
callback); frames already processed come from what was kept. The initialization runs in a
thread of its own, so playback and the page stay live meanwhile.

On a 3D point tracks input (``PanelHost.tracks``) the session is a
:class:`core.tracking.tracks_session.PointTrackSession`: the same tabs, with what images
would give left out (adding landmarks by a click, per-camera occlusions), a per-point
occlusion (``IDS@A:B``) added, and the input's own measurements in the place of the truth
(:mod:`app.viewer.tracks_view`). The app shows no frame annotations then; the panel steps
the session in :meth:`TrackingPanel.render`.

Every action of a browser is queued on the worker (:meth:`PlaybackWorker.submit`), so that
the session sees one thing at a time in a defined order; a ``TrackingError`` becomes a
notification to the browser that asked.

(viser's type stubs declare ``handle.value`` read-only; its assignments carry
``type: ignore[misc]``.)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import viser
import viser.uplot

from app.viewer.export import fresh_path
from app.viewer.overlay import FrameAnnotations
from app.viewer.panel_host import PanelHost
from app.viewer.tracking_scene import TrackingScene
from app.viewer.tracking_view import (
    SessionAnnotator,
    landmark_plot,
    landmarks_markdown,
    metrics_markdown,
    padded_range,
    record_states,
    summary_markdown,
    tracking_metrics,
)
from app.viewer.tracks_scene import ESTIMATE_RADIUS, point_spacing_mm
from app.viewer.tracks_view import (
    LANDMARKS_NOTE,
    PLOTS_NOTE,
    point_occluded,
    tracks_landmarks_markdown,
    tracks_metrics_markdown,
)
from core.data import Recording
from core.data.estimates import write_estimates
from core.data.evaluation import landmark_markers
from core.data.tracks import PointTracks
from core.errors import HeartTrackerError, RecordingError, TrackingError
from core.tracking.config import TrackingConfig
from core.tracking.live import LIVE_BOUNDS, check_live
from core.tracking.occlusion import FrameRange, PointOcclusion
from core.tracking.session import TrackingSession
from core.tracking.tracks_session import PointTrackSession

CLICK_READ = "reads the pixel"
CLICK_ADD = "adds a landmark"
CLICK_REPLACE = "replaces the selected"
NO_LANDMARK = "(none)"
PLOT_REFRESH_S = 0.3
AXES = ("x", "y", "z")
PLOT_SPANS_S: dict[str, float | None] = {"all": None, "last 20 s": 20.0, "last 10 s": 10.0,
                                         "last 5 s": 5.0}
"""The plots' time spans: every processed frame, or the last seconds of them."""


class TrackingPanel:
    """Widgets and actions of the tracking session (see the module docstring).

    Parameters
    ----------
    app : PanelHost
        The app (its server, worker and notifications).
    config : TrackingConfig, optional
        The session's configuration; default the tracker's.
    """

    def __init__(self, app: PanelHost, config: TrackingConfig | None = None) -> None:
        self.app = app
        self.config = config or TrackingConfig()
        self.session: TrackingSession | None = None
        self.annotator: SessionAnnotator | None = None
        self.scene: TrackingScene | None = None
        self.init_seconds: float | None = None
        self._generation = 0
        self._starting = False
        self._start_lock = threading.Lock()
        self._matched: dict[int, int] = {}
        self._last_plot_s = 0.0
        self._last_metrics_s = 0.0
        self._table_md = ""
        self._ids: tuple[int, ...] = ()
        self._ranges: dict[int, tuple[float, float]] = {}
        self._x_ranges: dict[int, tuple[float, float] | None] = {}
        self._occ_n_good = 80  # the last accepted "occlude next N frames"

    # ------------------------------------------------------------------ GUI

    def build(self, gui: viser.GuiApi) -> None:
        """Add the tracking folder to ``gui`` (called once, by the app)."""
        with gui.add_folder("Tracking"):
            self.state_md = gui.add_markdown("State: **idle**")
            tabs = gui.add_tab_group()
            with tabs.add_tab("Run", viser.Icon.PLAYER_PLAY):
                self.start_btn = gui.add_button(
                    "Start initialization", icon=viser.Icon.ROCKET,
                    hint="Measurement-based tracking over the first heartbeats, then the "
                         "model, its parameters and the noise are identified")
                self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
                self.progress_md = gui.add_markdown("")
                self.reset_btn = gui.add_button("Reset tracking", icon=viser.Icon.REFRESH,
                                                color="gray", disabled=True)
                self.show_windows = gui.add_checkbox(
                    "Search windows", False, hint="The windows searched around each prediction")
                self.show_detections = gui.add_checkbox(
                    "Detections", True, hint="Marker centres found in the windows (crosses)")
                self.show_nodes = gui.add_checkbox("Model nodes", False,
                                                   hint="The model's nodes in 3D")
                self.show_ellipsoids = gui.add_checkbox(
                    "3-sigma ellipsoids", True, hint="The estimates' 3-sigma ellipsoids in 3D")
                self.params_md = gui.add_markdown("")
            with tabs.add_tab("Landmarks", viser.Icon.MAP_PIN):
                self.landmark = gui.add_dropdown("Landmark", (NO_LANDMARK,),
                                                 initial_value=NO_LANDMARK)
                self.lm_buttons = gui.add_button_group("Selected", ("Drop", "Replace"))
                self.click_mode = gui.add_dropdown(
                    "Camera click", (CLICK_READ, CLICK_ADD, CLICK_REPLACE),
                    initial_value=CLICK_READ,
                    hint="What a click on a camera image in the 3D view does")
                self.lm_note = gui.add_markdown(LANDMARKS_NOTE, visible=False)
                self.table_md = gui.add_markdown("No landmarks yet.")
            with tabs.add_tab("Occlusion", viser.Icon.EYE_OFF):
                occ = LIVE_BOUNDS["occlusion_frames"]
                self.occ_n = gui.add_number("Frames", 80, min=int(occ.low), max=int(occ.high),
                                            step=1)
                self.occ_next = gui.add_button("Occlude next N frames",
                                               icon=viser.Icon.EYE_OFF)
                self.occ_range = gui.add_text("Range A:B", "", hint="Frames A to B-1")
                self.occ_range_btn = gui.add_button("Occlude range")
                self.occ_cams: list[viser.GuiCheckboxHandle] = []
                self.occ_cams_md = gui.add_markdown("Only these cameras (none: all):")
                self.occ_cam_folder = gui.add_folder("Cameras", expand_by_default=True)
                self.occ_points = gui.add_text(
                    "Points IDS@A:B", "", visible=False,
                    hint="Withhold only these points (the input's ids) on frames A to B-1, "
                         "e.g. 3@600:700 or 0,2@100:180")
                self.occ_points_btn = gui.add_button("Occlude points", visible=False,
                                                     icon=viser.Icon.EYE_OFF)
                self.occ_clear = gui.add_button("Clear occlusions", color="gray")
                self.occ_md = gui.add_markdown("Occlusions: none")
            with tabs.add_tab("Noise", viser.Icon.ADJUSTMENTS):
                proc = LIVE_BOUNDS["process_noise_kpa2"]
                scale = LIVE_BOUNDS["measurement_scale"]
                state = LIVE_BOUNDS["state_noise_mm2"]
                hor = LIVE_BOUNDS["horizon_frames"]
                self.noise_process = gui.add_number(
                    "Process (kPa²)", 0.0, min=0.0, max=proc.high, step=1e-6,
                    disabled=True,
                    hint="Variance of the pressure noise (identified by the initialization)")
                self.noise_meas = gui.add_number(
                    "Measurement (× R)", 1.0, min=scale.low, max=scale.high, step=1e-3,
                    disabled=True,
                    hint="Scales the identified 3x3 measurement covariance R: each axis "
                         "alike, so its shape (which axis is noisier) stays")
                self.noise_meas_md = gui.add_markdown("")
                self.noise_state = gui.add_number(
                    "State (mm²)", 0.0, min=0.0, max=state.high, step=1e-9,
                    disabled=True,
                    hint="Model-mismatch state noise per step (identified)")
                self.horizon = gui.add_slider(
                    "Horizon (frames)", min=int(hor.low), max=int(hor.high), step=1,
                    initial_value=int(min(self.config.horizon, hor.high)))
            with tabs.add_tab("Plots", viser.Icon.CHART_LINE):
                self.plot_md = gui.add_markdown("Select a landmark (Landmarks tab).")
                self.plot_span = gui.add_dropdown(
                    "Span", tuple(PLOT_SPANS_S), initial_value="all",
                    hint="The plots show every processed frame, or the last seconds of them")
                self.plots = [self._new_plot(f"{a} (mm) over time (s)") for a in AXES]
                self.err_plot = gui.add_uplot(
                    (np.zeros(2), np.full(2, np.nan), np.full(2, np.nan)),
                    (viser.uplot.Series(label="t (s)"),
                     viser.uplot.Series(label="error", stroke="#b22234", width=1.5,
                                        points={"show": False}),
                     viser.uplot.Series(label="occluded", stroke="rgba(200,40,40,0.7)",
                                        width=6, points={"show": False})),
                    scales={"x": {"time": False}}, title="error vs truth (mm)",
                    legend={"show": False}, aspect=2.2)
            with tabs.add_tab("Metrics", viser.Icon.REPORT_ANALYTICS):
                self.metrics_md = gui.add_markdown("Start the initialization first.")
                self.save_btn = gui.add_button("Save results", icon=viser.Icon.DEVICE_FLOPPY,
                                               disabled=True)
                self.save_md = gui.add_markdown("")

        self.start_btn.on_click(self._on_start)
        self.reset_btn.on_click(lambda ev: self._submit(self._reset, ev.client))
        for box in (self.show_nodes, self.show_windows, self.show_detections):
            box.on_update(lambda _: self.app.worker.submit(self.app.redraw))
        self.show_ellipsoids.on_update(lambda _: self.app.worker.submit(self.app.redraw))
        self.lm_buttons.on_click(self._on_landmark_button)
        self.landmark.on_update(lambda _: self.app.worker.submit(self._refresh_plots_now))
        self.plot_span.on_update(lambda _: self.app.worker.submit(self._refresh_plots_now))
        self.occ_next.on_click(self._on_occlude_next)
        self.occ_range_btn.on_click(self._on_occlude_range)
        self.occ_points_btn.on_click(self._on_occlude_points)
        self.occ_clear.on_click(lambda ev: self._submit(self._clear_occlusions, ev.client))
        self.noise_process.on_update(lambda ev: self._on_noise(ev, "process_kpa2"))
        self.noise_meas.on_update(lambda ev: self._on_noise(ev, "measurement_scale"))
        self.noise_state.on_update(lambda ev: self._on_noise(ev, "state_mm2"))
        self.horizon.on_update(self._on_horizon)
        def save(client: viser.ClientHandle | None) -> None:
            self._save(client)
        self.save_btn.on_click(lambda ev: self._submit(save, ev.client))
        app = self.app
        app.add_pixel_click_handler(self._on_pixel)

    def _new_plot(self, title: str) -> viser.GuiUplotHandle:
        assert self.app.server is not None
        n = np.full(2, np.nan)
        return self.app.server.gui.add_uplot(
            (np.zeros(2), n, n, n, n, n, n),
            (viser.uplot.Series(label="t (s)"),
             viser.uplot.Series(label="measured", stroke="#1c4fa0", width=0,
                                points={"show": True, "size": 4, "fill": "#1c4fa0"}),
             viser.uplot.Series(label="estimate", stroke="#2a9d3a", width=1.5,
                                points={"show": False}),
             viser.uplot.Series(label="-3σ", stroke="#2a9d3a", width=0.8, dash=(4, 3),
                                points={"show": False}),
             viser.uplot.Series(label="+3σ", stroke="#2a9d3a", width=0.8, dash=(4, 3),
                                points={"show": False}),
             viser.uplot.Series(label="truth", stroke="#222222", width=1.0,
                                points={"show": False}),
             viser.uplot.Series(label="occluded", stroke="rgba(200,40,40,0.7)", width=6,
                                points={"show": False})),
            scales={"x": {"time": False}}, title=title, legend={"show": False}, aspect=2.2)

    def set_cameras(self, names: list[str]) -> None:
        """One "occlude" checkbox per camera of the recording shown."""
        for h in self.occ_cams:
            h.remove()
        with self.occ_cam_folder:
            assert self.app.server is not None
            self.occ_cams = [self.app.server.gui.add_checkbox(n, False) for n in names]

    # ------------------------------------------------------------------ helpers

    def _notify(self, client: viser.ClientHandle | None, title: str, body: str, *,
                error: bool = False) -> None:
        self.app.notify(client, title, body, error=error)

    def _submit(self, task: Callable[[viser.ClientHandle | None], None],
                client: viser.ClientHandle | None) -> None:
        """Run ``task(client)`` in the worker; a HeartTrackerError becomes a notification."""
        def run() -> None:
            try:
                task(client)
            except HeartTrackerError as e:
                self._notify(client, "Not possible", str(e), error=True)
        self.app.worker.submit(run)

    def _tracking_session(self) -> TrackingSession:
        s = self.session
        if s is None or s.state != "tracking":
            raise TrackingError("start the initialization first (Tracking, Run)")
        return s

    # ------------------------------------------------------------------ recording

    def on_recording(self, recording: Recording) -> None:
        """A new recording is shown: forget the session (worker thread)."""
        self._generation += 1
        self._drop_session()
        self.set_cameras([c.name for c in recording.cameras])
        self._show_for_tracks(False)

    def on_tracks(self, tracks: PointTracks) -> None:
        """A tracks input is shown: forget the session; the controls images would need
        give way to the per-point ones (worker thread)."""
        self._generation += 1
        self._drop_session()
        self.set_cameras([])
        self._show_for_tracks(True)

    def _show_for_tracks(self, tracks: bool) -> None:
        self.lm_note.visible = tracks
        self.occ_cams_md.visible = not tracks
        self.occ_cam_folder.visible = not tracks
        self.occ_points.visible = tracks
        self.occ_points_btn.visible = tracks
        self.click_mode.disabled = tracks
        self.err_plot.title = ("error vs the input's measurement (mm)" if tracks
                               else "error vs truth (mm)")
        self.start_btn.hint = (
            "The model, its latent load and the noise are identified on the first "
            "heartbeats of the points' motion" if tracks else
            "Measurement-based tracking over the first heartbeats, then the model, its "
            "parameters and the noise are identified")

    def withheld_points(self, k: int) -> np.ndarray | None:
        """(L,) bool: the points of a tracks session whose measurement of frame ``k`` is
        withheld (None without one)."""
        s = self.session
        if not isinstance(s, PointTrackSession) or s.state != "tracking" \
                or not 0 <= k < s.frame_count:
            return None
        return s.withheld()[k]

    def _drop_session(self) -> None:
        self.app.set_annotator("tracking", None)
        if self.scene is not None:
            self.scene.remove()
        self.scene = None
        self.session = None
        self.annotator = None
        self._matched = {}
        self._table_md = ""
        self._ids = ()
        self.start_btn.disabled = False
        self.reset_btn.disabled = True
        self.save_btn.disabled = True
        for h in (self.noise_process, self.noise_meas, self.noise_state):
            h.disabled = True  # no noise before the initialization identified it
        self.noise_meas_md.content = ""
        self.progress.visible = False
        self.progress_md.content = ""
        self.params_md.content = ""
        self.table_md.content = "No landmarks yet."
        self.metrics_md.content = "Start the initialization first."
        self.landmark.options = (NO_LANDMARK,)
        self.landmark.value = NO_LANDMARK  # type: ignore[misc]
        self.state_md.content = "State: **idle**"

    def _reset(self, client: viser.ClientHandle | None) -> None:
        if self._starting or (self.session is not None
                              and self.session.state == "initializing"):
            raise TrackingError("the initialization is running; wait for it to end")
        self._generation += 1
        self._drop_session()
        self.app.redraw()

    # ------------------------------------------------------------------ initialization

    def _on_start(self, event: viser.GuiEvent) -> None:
        rec: Recording | PointTracks | None = self.app.recording or self.app.tracks
        if rec is None:
            return
        with self._start_lock:
            if self.session is not None or self._starting:
                state = self.session.state if self.session is not None else "initializing"
                self._notify(event.client, "Not possible",
                             f"the session is {state}; reset it first", error=True)
                return
            self._starting = True
        gen = self._generation
        self.start_btn.disabled = True
        self.progress.value = 0.0  # type: ignore[misc]
        self.progress.visible = True
        self.progress_md.content = ("identifying the points' motion"
                                    if isinstance(rec, PointTracks)
                                    else "preparing the cameras and the detector")
        self.state_md.content = "State: **initializing**"
        threading.Thread(target=self._initialize, args=(rec, gen, event.client),
                         name="initialization", daemon=True).start()

    def _on_progress(self, gen: int, fraction: float, message: str) -> None:
        if gen != self._generation:
            return
        self.progress.value = float(np.clip(100.0 * fraction, 0.0, 100.0))  # type: ignore[misc]
        self.progress_md.content = message

    def _initialize(self, rec: Recording | PointTracks, gen: int,
                    client: viser.ClientHandle | None) -> None:
        """The initialization thread: a new session for ``rec``, initialized."""
        t0 = time.perf_counter()
        try:
            try:
                session = (PointTrackSession(rec, self.config) if isinstance(rec, PointTracks)
                           else TrackingSession(rec, self.config))
            finally:
                with self._start_lock:
                    self._starting = False
            if gen != self._generation:
                return
            self.session = session
            report = session.start_initialization(
                progress=lambda f, m: self._on_progress(gen, f, m))
        except HeartTrackerError as e:
            if gen == self._generation:
                self.app.worker.submit(self._drop_session)
                self._notify(client, "Initialization failed", str(e), error=True)
            return
        except Exception as e:  # shown, never a traceback in the page
            if gen == self._generation:
                self.app.worker.submit(self._drop_session)
                self._notify(client, "Initialization failed", f"{type(e).__name__}: {e}",
                             error=True)
            return
        self.init_seconds = time.perf_counter() - t0

        def adopt() -> None:
            if gen != self._generation or self.session is not session:
                return
            self._adopt_session(session, report.summary())
            self._notify(client, "Tracking",
                         f"initialized in {self.init_seconds:.1f} s; "
                         f"{len(session.landmark_ids())} landmarks")
        self.app.worker.submit(adopt)

    def _adopt_session(self, session: TrackingSession, summary: dict[str, Any]) -> None:
        """The initialization is done (worker thread): show its values, start drawing."""
        assert self.app.server is not None and session.system is not None
        geom = session.system.model.geometry
        # a tracks input has no marker size: a share of the points' spacing
        refs = np.array(list(session.history.references.values()))
        radius = (ESTIMATE_RADIUS * point_spacing_mm(refs)
                  if isinstance(session, PointTrackSession)
                  else 0.45 * session.recording.markers.diameter_mm)
        self.scene = TrackingScene(self.app.server.scene, geom.mesh, geom.nodes_mm, radius,
                                   on_click=self._on_estimate_click)
        self.annotator = SessionAnnotator(session, self.show_windows, self.show_detections)
        self.annotator.progress = lambda j, k: setattr(
            self.state_md, "content",
            f"State: **tracking** · processing frame {j} of {k} (catching up)")
        self.app.show_truth_in_images(False)  # the tracker's own overlays take their place
        self.progress.visible = False
        self.progress_md.content = ""
        self.reset_btn.disabled = False
        self.save_btn.disabled = False
        self.params_md.content = summary_markdown(summary)
        self._show_settings(session)
        self._update_matches()
        self.app.set_annotator("tracking", self.annotator)

    def _update_matches(self) -> None:
        s = self.session
        rec = self.app.recording
        if s is None or rec is None or rec.ground_truth is None:
            self._matched = {}
            return
        self._matched = landmark_markers(s.estimates(), rec.ground_truth)

    # ------------------------------------------------------------------ landmarks

    def _selected(self) -> int:
        v = self.landmark.value
        if v == NO_LANDMARK:
            raise TrackingError("select a landmark first")
        if v not in self.landmark.options:  # a browser may send any value for a dropdown
            raise TrackingError(f"{str(v)[:40]!r} is not one of the landmarks")
        return int(v)

    def _on_landmark_button(self, event: viser.GuiEvent) -> None:
        which = event.target.value
        if which == "Drop":
            def drop(client: viser.ClientHandle | None) -> None:
                lid = self._selected()
                self._tracking_session().drop_landmark(lid)
                self._notify(client, "Landmark dropped", f"landmark {lid}")
                self._refresh_landmarks(force=True)
                self.app.redraw()
            self._submit(drop, event.client)
        else:
            try:
                lid = self._selected()
                self._tracking_session()
            except TrackingError as e:
                self._notify(event.client, "Not possible", str(e), error=True)
                return
            self.click_mode.value = CLICK_REPLACE  # type: ignore[misc]
            self._notify(event.client, f"Replace landmark {lid}",
                         "click the new marker in a camera image (3D view)")

    def _on_estimate_click(self, landmark_id: int, event: viser.SceneNodePointerEvent) -> None:
        """A click on an estimate's sphere selects that landmark (for the plots)."""
        if str(landmark_id) in self.landmark.options:
            self.landmark.value = str(landmark_id)  # type: ignore[misc]
        self._notify(event.client, f"Landmark {landmark_id}", "selected (Landmarks, Plots)")
        self.app.worker.submit(self._refresh_plots_now)

    def _on_pixel(self, camera: int, pixel: np.ndarray, client: viser.ClientHandle | None
                  ) -> None:
        mode = self.click_mode.value
        if mode == CLICK_READ:
            return
        if mode not in (CLICK_ADD, CLICK_REPLACE):
            self.click_mode.value = CLICK_READ  # type: ignore[misc]
            raise TrackingError(f"camera click: {str(mode)[:40]!r} is not one of "
                                f"{CLICK_READ!r}, {CLICK_ADD!r}, {CLICK_REPLACE!r}")
        s = self._tracking_session()
        shown = self.app.current_frame
        if shown != s.frame:
            raise TrackingError(f"landmarks are added on the newest processed frame ({s.frame});"
                                f" frame {shown} is shown: step forward to it first")
        if mode == CLICK_ADD:
            lid = s.add_landmark_from_pixel(camera, pixel)
            self._notify(client, "Landmark added", f"landmark {lid} (camera "
                                                   f"{s.recording.cameras[camera].name})")
        else:
            old = self._selected()
            lid = s.replace_landmark(old, camera, pixel)
            self.click_mode.value = CLICK_READ  # type: ignore[misc]
            self._notify(client, "Landmark replaced", f"landmark {old} -> {lid}")
        self._update_matches()
        self._refresh_landmarks(force=True)
        self.landmark.value = str(lid)  # type: ignore[misc]

    def _refresh_landmarks(self, force: bool = False) -> None:
        s = self.session
        if s is None or s.state != "tracking":
            return
        rows = s.landmark_table()
        md = (tracks_landmarks_markdown(rows, s.point_ids.tolist())
              if isinstance(s, PointTrackSession) else landmarks_markdown(rows))
        if force or md != self._table_md:
            self.table_md.content = md
            self._table_md = md
        ids = tuple(int(r["id"]) for r in rows)
        if ids != self._ids:
            self._ids = ids
            cur = self.landmark.value
            opts = tuple(str(i) for i in ids) or (NO_LANDMARK,)
            self.landmark.options = opts
            self.landmark.value = cur if cur in opts else opts[0]  # type: ignore[misc]

    # ------------------------------------------------------------------ occlusion, noise

    def _cameras_checked(self) -> list[int]:
        return [i for i, h in enumerate(self.occ_cams) if h.value]

    def _occlude(self, r: FrameRange, client: viser.ClientHandle | None) -> None:
        s = self._tracking_session()
        cams = self._cameras_checked()
        again = s.occlude(r, cams)  # frames tracked already are tracked again
        if again is not None and self.annotator is not None:
            self.annotator.forget_from(again)  # the results drawn of them are gone
        start = max(r.start, s.first_tracked_frame)
        self.occ_md.content = f"Occlusions: {self._occlusions_text(s)}"
        who = ("cameras " + ", ".join(s.recording.cameras[c].name for c in cams)) if cams \
            else "all cameras"
        note = (f"; tracking went back to frame {again} to track them again (landmark "
                "changes made after that frame are undone)" if again is not None else "")
        self._notify(client, "Occlusion added", f"frames {start}..{r.stop - 1}, {who}{note}")
        if again is not None:
            self.app.worker.seek(again)

    def _on_occlude_next(self, event: viser.GuiEvent) -> None:
        value = self.occ_n.value

        def task(client: viser.ClientHandle | None) -> None:
            try:
                n = int(check_live("occlusion_frames", value))
            except TrackingError:
                self.occ_n.value = self._occ_n_good  # type: ignore[misc]
                raise
            self._occ_n_good = n
            s = self._tracking_session()
            a = max(s.frame, self.app.current_frame) + 1
            if a >= s.frame_count:
                raise TrackingError(f"the session has tracked the recording to its last frame "
                                    f"({s.frame_count - 1}): there are no next frames to "
                                    "occlude; press Reset tracking and Start initialization "
                                    "to track it again with an occlusion")
            self._occlude(FrameRange(a, min(a + max(n, 1), s.frame_count)), client)
        self._submit(task, event.client)

    @staticmethod
    def _occlusions_text(s: TrackingSession) -> str:
        return (s.describe_occlusions() if isinstance(s, PointTrackSession)
                else s.occlusions.describe())

    def _on_occlude_points(self, event: viser.GuiEvent) -> None:
        text = self.occ_points.value

        def task(client: viser.ClientHandle | None) -> None:
            s = self._tracking_session()
            if not isinstance(s, PointTrackSession):
                raise TrackingError("per-point occlusions are for a tracks file")
            occ = PointOcclusion.parse(str(text)[:200])
            if occ.frames.stop > s.frame_count:
                raise TrackingError(f"point occlusion {occ}: the tracks have "
                                    f"{s.frame_count} frames (0..{s.frame_count - 1})")
            try:
                again = s.occlude_points(occ)
            except RecordingError as e:  # an id the file does not have
                raise TrackingError(str(e)) from None
            if again is not None and self.annotator is not None:
                self.annotator.forget_from(again)
            self.occ_md.content = f"Occlusions: {s.describe_occlusions()}"
            start = max(occ.frames.start, s.first_tracked_frame)
            names = ", ".join(str(i) for i in occ.point_ids)
            note = (f"; tracking went back to frame {again} to track them again"
                    if again is not None else "")
            self._notify(client, "Occlusion added",
                         f"point {names}, frames {start}..{occ.frames.stop - 1}{note}")
            if again is not None:
                self.app.worker.seek(again)
        self._submit(task, event.client)

    def _on_occlude_range(self, event: viser.GuiEvent) -> None:
        text = self.occ_range.value
        self._submit(lambda c: self._occlude(FrameRange.parse(text.strip()), c), event.client)

    def _clear_occlusions(self, client: viser.ClientHandle | None) -> None:
        s = self._tracking_session()
        s.clear_occlusions()
        self.occ_md.content = "Occlusions: none"
        self._notify(client, "Occlusions cleared", "every measurement is used again")

    def _show_settings(self, session: TrackingSession) -> None:
        """The live settings' widgets show the session's values (the filter's noise); the
        noise fields are usable once the initialization identified the noise."""
        R = session.measurement_cov_mm2
        for h in (self.noise_process, self.noise_meas, self.noise_state):
            h.disabled = False
        self.noise_process.value = session.process_noise_kpa2  # type: ignore[misc]
        self.noise_meas.value = round(session.measurement_scale, 6)  # type: ignore[misc]
        self.noise_state.value = session.state_noise_mm2  # type: ignore[misc]
        self.noise_meas_md.content = (
            "R per axis (mm²): " + " · ".join(f"{a} {v:.3g}" for a, v in
                                               zip(AXES, np.diag(R), strict=True)))
        self.horizon.value = int(min(session.horizon,  # type: ignore[misc]
                                     LIVE_BOUNDS["horizon_frames"].high))

    def _on_noise(self, event: viser.GuiEvent, which: str) -> None:
        """One noise field changed: only its value goes to the session (which checks it);
        a refused value is notified and every field shows the session's values again."""
        if event.client is None:  # the app set it
            return
        value = {"process_kpa2": self.noise_process, "measurement_scale": self.noise_meas,
                 "state_mm2": self.noise_state}[which].value

        def task(client: viser.ClientHandle | None) -> None:
            s = self._tracking_session()
            try:
                s.set_noise(**{which: value})
            finally:
                self._show_settings(s)
        self._submit(task, event.client)

    def _on_horizon(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        k = self.horizon.value

        def task(client: viser.ClientHandle | None) -> None:
            s = self._tracking_session()
            try:
                s.set_horizon(k)
            finally:
                self._show_settings(s)
        self._submit(task, event.client)

    # ------------------------------------------------------------------ export

    def _save(self, client: viser.ClientHandle | None) -> Path:
        s = self._tracking_session()
        folder = self.app.export_dir
        folder.mkdir(parents=True, exist_ok=True)
        est = s.estimates()
        while True:
            out = fresh_path(folder, f"{self._input_name(s)}-estimates", ".npz")
            try:
                out.open("x").close()  # take the name: never replace a file
            except FileExistsError:
                continue
            break
        out.unlink()
        write_estimates(out, est)
        self.save_md.content = f"Saved `{out}`"
        self._notify(client, "Results saved", f"Saved {out}")
        return out

    @staticmethod
    def _input_name(s: TrackingSession) -> str:
        if isinstance(s, PointTrackSession):
            src = s.tracks.source
            return src.parent.name if src is not None and src.stem == "tracks" else (
                src.stem if src is not None else "tracks")
        return s.recording.path.name

    # ------------------------------------------------------------------ drawing (worker)

    def render(self, recording: Recording | None, k: int, annotations: FrameAnnotations,
               playing: bool) -> None:
        """Draw the session's part of frame ``k`` (after the annotators ran; on a tracks
        input, ``recording`` None, the session is stepped up to ``k`` here)."""
        s, a = self.session, self.annotator
        if s is None:
            return
        if s.state != "tracking" or a is None:
            self.state_md.content = f"State: **{s.state}**"
            return
        withheld = None
        if isinstance(s, PointTrackSession):
            a.advance_to(k)
            withheld = self.withheld_points(k)
        res = a.result(k)
        record = res.record if res is not None else s.history.at(k)
        states = res.states if res is not None else (record_states(record) if record
                                                     else [])
        occluded = bool(annotations.banners)
        if record is None:
            line = (f"State: **tracking** · frame {k} is before the tracked frames "
                    f"(processed up to {s.frame})")
        else:
            what = "initialization window" if record.phase == 0 else "tracking"
            line = f"State: **tracking** · frame **{k}** ({what}; processed up to {s.frame})"
            if record.occluded:
                line += " · **OCCLUDED - prediction only**"
            elif occluded:
                line += " · some cameras **OCCLUDED**"
            elif withheld is not None and withheld.any():
                ids = ", ".join(str(int(i)) for i in s.point_ids[withheld])  # type: ignore[attr-defined]
                line += f" · point {ids} **OCCLUDED** (bridged by the model)"
        self.state_md.content = line
        if self.scene is not None:
            refs = (np.array([s.history.references[int(i)] for i in record.landmark_id])
                    .reshape(-1, 3) if record is not None else np.zeros((0, 3)))
            self.scene.update(record, states, refs, show_nodes=self.show_nodes.value,
                              show_ellipsoids=self.show_ellipsoids.value)
        now = time.monotonic()
        self._refresh_landmarks()
        if not playing or now - self._last_plot_s >= PLOT_REFRESH_S:
            self._refresh_plots_now()
            self._last_plot_s = now
        if not playing or now - self._last_metrics_s >= 1.0:
            self._refresh_metrics()
            self._last_metrics_s = now

    def _refresh_plots_now(self) -> None:
        s, rec = self.session, self.app.recording
        tracks = isinstance(s, PointTrackSession)
        if s is None or (rec is None and not tracks) or s.state != "tracking":
            return
        v = self.landmark.value
        if v == NO_LANDMARK or v not in self.landmark.options:
            return
        lid = int(v)
        truth = None
        j = self._matched.get(lid)
        series = s.history.landmark_series(lid)
        if isinstance(s, PointTrackSession):
            truth = s.tracks.positions[:, lid]  # the input's measurement, withheld ones too
            series["occluded"] = series["occluded"] | point_occluded(
                series["frame"], s.withheld(), lid)
        elif j is not None and rec is not None and rec.ground_truth is not None:
            truth = rec.ground_truth.positions[:, j]
        span = PLOT_SPANS_S.get(str(self.plot_span.value))  # a browser may send any value
        x_range = None
        if span is not None and series["time_s"].size:
            # the last seconds up to the frame shown (or the last processed), on an x axis
            # that moves in steps of a fifth of the span (each move rebuilds the chart)
            shown = np.flatnonzero(series["frame"] <= max(self.app.current_frame, 0))
            end = float(series["time_s"][shown[-1] if shown.size else -1])
            step = span / 5.0
            x1 = float(np.ceil(end / step) * step)
            x_range = (x1 - span, x1)
            keep = (series["time_s"] >= x1 - span) & (series["time_s"] <= end)
            series = {k: v[keep] for k, v in series.items()}
        lp = landmark_plot(series, truth)
        t = lp.time_s
        if t.size < 2:
            return
        if isinstance(s, PointTrackSession):
            self.plot_md.content = (f"Landmark **{lid}** = point **{int(s.point_ids[lid])}**."
                                    f" {PLOTS_NOTE}")
        else:
            self.plot_md.content = (f"Landmark **{lid}**" + (f" (true marker m{j})"
                                                            if j is not None
                                                            else " (no true marker)"))
        for a, plot in enumerate(self.plots):
            cols = [lp.measurement[:, a], lp.estimate[:, a], lp.lower[:, a], lp.upper[:, a],
                    lp.truth[:, a] if lp.truth is not None else np.full(t.size, np.nan)]
            lo, hi = padded_range(*cols, pad=0.12)
            shade = np.where(lp.occluded, lo + 0.02 * (hi - lo), np.nan)
            self._set_range(plot, lo, hi, x_range)
            plot.data = (t, *cols, shade)
        err = lp.error_mm if lp.error_mm is not None else np.full(t.size, np.nan)
        _, hi = padded_range(err, np.zeros(1))
        self._set_range(self.err_plot, -0.04 * hi, hi, x_range)
        self.err_plot.data = (t, err, np.where(lp.occluded, -0.02 * hi, np.nan))

    def _set_range(self, plot: viser.GuiUplotHandle, lo: float, hi: float,
                   x_range: tuple[float, float] | None = None) -> None:
        """Give ``plot`` the y range ``lo..hi`` unless its range is close to it already (and
        the x range ``x_range``, s, where given; else the browser fits x to the data).

        A new range rebuilds the chart in the browser, so it is sent only when the data
        leave the current range or fill less than 60 % of it, or the x range moved.
        """
        old = self._ranges.get(id(plot))
        if old is not None and old[0] <= lo and hi <= old[1] \
                and hi - lo >= 0.6 * (old[1] - old[0]) \
                and self._x_ranges.get(id(plot)) == x_range:
            return
        self._ranges[id(plot)] = (lo, hi)
        self._x_ranges[id(plot)] = x_range
        x: dict[str, Any] = {"time": False}
        if x_range is not None:
            x["range"] = x_range
        plot.scales = {"x": x, "y": {"range": (lo, hi)}}

    def _refresh_metrics(self) -> None:
        s, a, rec = self.session, self.annotator, self.app.recording
        if isinstance(s, PointTrackSession) and a is not None:
            frames = int((s.estimates().phase == 1).sum())
            timings = a.timings_ms
            self.metrics_md.content = tracks_metrics_markdown(
                s.metrics(), frames, float(np.median(timings)) if timings else float("nan"),
                self.init_seconds)
            return
        if s is None or a is None or rec is None:
            return
        est = s.estimates()
        if rec.ground_truth is not None and not set(est.landmark_id.tolist()) <= set(
                self._matched):  # a landmark without its marker yet: match again
            self._matched = landmark_markers(est, rec.ground_truth)
        m = tracking_metrics(est, rec.ground_truth, s.frame + 1, a.timings_ms)
        res = s.residuals.summary() if s.residuals is not None else None
        cn = s.carrier_noise.summary() if s.carrier_noise is not None else None
        self.metrics_md.content = metrics_markdown(m, self.init_seconds, res, cn)
