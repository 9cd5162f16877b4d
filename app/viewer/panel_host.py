"""What a panel of the app may use of the app: :class:`PanelHost`.

A panel (:class:`app.viewer.tracking_panel.TrackingPanel`) adds its widgets to the server's
GUI and scene, reads the recording and the frame shown, queues its work on the playback
worker, plugs an annotator into the frame drawing, and tells browsers what happened. That,
and nothing else of :class:`app.server.App`, is what this protocol names, so that a panel
does not reach into the app's own widgets or state (the type checker holds the panel to
it, and ``tests/app/test_panel_host.py`` checks the panel's uses and the app's side).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np
import viser

from app.viewer.overlay import FrameAnnotator
from core.data import Recording
from core.data.tracks import PointTracks

PixelClickHandler = Callable[[int, np.ndarray, "viser.ClientHandle | None"], None]
"""``handler(camera index, (2,) float64 pixel, clicking browser or None)``."""


class PanelWorker(Protocol):
    """The playback worker, as a panel uses it (:class:`app.viewer.playback.PlaybackWorker`)."""

    def submit(self, task: Callable[[], None]) -> None:
        """Run ``task`` in the worker thread, before the next frame."""
        ...

    def seek(self, k: int) -> None:
        """Show frame ``k`` (clipped to the recording)."""
        ...


class PanelHost(Protocol):
    """The part of the app a panel may use (:class:`app.server.App` is one); read-only."""

    @property
    def server(self) -> viser.ViserServer | None:
        """The viser server (None before the app started): its ``gui`` and ``scene``."""
        ...

    @property
    def worker(self) -> PanelWorker:
        """Where a panel queues its work (never in a viser callback)."""
        ...

    @property
    def recording(self) -> Recording | None:
        """The recording shown."""
        ...

    @property
    def tracks(self) -> PointTracks | None:
        """The 3D point tracks shown instead of a recording (then ``recording`` is None)."""
        ...

    @property
    def export_dir(self) -> Path:
        """Where files a browser asks for are saved."""
        ...

    @property
    def current_frame(self) -> int:
        """The frame shown last (-1 before the first is drawn)."""
        ...

    def notify(self, client: viser.ClientHandle | None, title: str, body: str, *,
               error: bool = False) -> None:
        """Tell one browser (or all, for ``client=None``); errors stay until closed."""
        ...

    def redraw(self) -> None:
        """Draw the current frame again (call in the worker thread)."""
        ...

    def set_annotator(self, name: str, annotator: FrameAnnotator | None) -> None:
        """Add, replace (or with None remove) a named source of overlays."""
        ...

    def show_truth_in_images(self, show: bool) -> None:
        """Show or hide the ground truth drawn on the camera images."""
        ...

    def add_pixel_click_handler(self, handler: PixelClickHandler) -> None:
        """Also call ``handler`` when a camera image is clicked in the 3D view (worker
        thread; a ``HeartTrackerError`` it raises is shown to the browser that clicked)."""
        ...
