"""The app on a 3D point tracks file, without a browser: what it shows in place of images,
opening tracks through the samples and the folder field (and their checks), and the
tracking panel on a PointTrackSession: per-point occlusions, plots against the input's
measurements, metrics."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from app.server import DEFAULT_TRACKS_FPS, App
from app.viewer.paths import SAMPLE_ROOT
from app.viewer.tracks_scene import MEASURED_RGB, WITHHELD_RGB
from core.data.tracks import PointTracks, load_tracks, write_tracks_csv
from core.tracking.config import TrackingConfig
from core.tracking.tracks_session import PointTrackSession
from tests.app.browser_kit import wait_until as _wait_until

PHANTOM = SAMPLE_ROOT / "phantom" / "tracks.csv"


class FakeClient:
    """Stands in for a browser: collects notifications."""

    def __init__(self) -> None:
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title: str, body: str, **_: object) -> None:
        self.notes.append((title, body))


def _event(client: FakeClient | None = None) -> Any:
    return SimpleNamespace(client=client, target=None)


def _flush(app: App) -> None:
    done: list[bool] = []
    app.worker.submit(lambda: done.append(True))
    wait_until(lambda: bool(done))


def wait_until(pred: Callable[[], bool], timeout_s: float = 30.0) -> None:
    _wait_until(pred, timeout_s=timeout_s)


@pytest.fixture(scope="module")
def short_tracks(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The phantom's first 200 frames as points 5-8, with time_s (25 fps)."""
    t = load_tracks(PHANTOM, fps=25.0).window(0, 200)
    renamed = PointTracks(t.positions, np.array([5, 6, 7, 8]), t.time_s, t.fps)
    return write_tracks_csv(tmp_path_factory.mktemp("tracks") / "short.csv", renamed)


@pytest.fixture(scope="module")
def tracking_app(short_tracks: Path, tmp_path_factory: pytest.TempPathFactory
                 ) -> Iterator[App]:
    a = App(short_tracks, port=0, export_dir=tmp_path_factory.mktemp("exports"),
            tracking_config=TrackingConfig(init_frames=(0, 100)))
    a.start()
    wait_until(lambda: a.current_frame == 0)
    yield a
    a.stop()


def test_the_phantom_opens_without_images(tmp_path: Path) -> None:
    a = App(PHANTOM, port=0, export_dir=tmp_path)
    a.start()
    try:
        wait_until(lambda: a.current_frame == 0)
        assert a.recording is None and a.tracks is not None and a.view is None
        assert a.tracks.fps == DEFAULT_TRACKS_FPS  # the file has no time_s
        assert a._images == []
        assert a._no_images is not None and "No camera images" in a._no_images.content
        assert "assumed" in a._info.content and "4 (ids 0, 1, 2, 3)" in a._info.content
        assert a._samples.value == "phantom"
        assert a._slider.max == 749 and not a._plot.visible and a._export.disabled
        assert a.tracks_view is not None
        np.testing.assert_allclose(a.tracks_view._points.batched_positions,
                                   a.tracks.positions[0], atol=1e-5)
        a.worker.seek(300)
        wait_until(lambda: a.current_frame == 300)
        np.testing.assert_allclose(a.tracks_view._points.batched_positions,
                                   a.tracks.positions[300], atol=1e-5)
        assert "Frame 300" in a._status.content and "4 of 4 points" in a._status.content
        c = FakeClient()
        a._on_export(_event(c))  # type: ignore[arg-type]
        assert c.notes and c.notes[0][0] == "Cannot export"
        # the view looks at the points from their camera's side (+z towards the origin)
        ov = a.tracks_view.view
        centre = np.nanmean(a.tracks.positions, axis=(0, 1))
        np.testing.assert_allclose(ov.look_at, centre, atol=1e-6)
        assert ov.up[2] < -0.9 and (ov.position - centre) @ ov.up > 0
    finally:
        a.stop()


def test_a_given_frame_rate_is_used(tmp_path: Path) -> None:
    a = App(PHANTOM, port=0, export_dir=tmp_path, tracks_fps=50.0)
    a.start()
    try:
        assert a.tracks is not None and a.tracks.fps == 50.0
        assert "assumed" not in a._info.content
    finally:
        a.stop()


def test_samples_and_the_folder_field_switch_between_tracks_and_recordings(
        small_recording: Path, short_tracks: Path, tmp_path: Path) -> None:
    a = App(small_recording, port=0, roots=[short_tracks.parent], export_dir=tmp_path)
    a.start()
    try:
        wait_until(lambda: a.current_frame == 0)
        assert "phantom" in a._samples.options
        c = FakeClient()
        a._samples.value = "phantom"
        a._on_sample(_event(c))  # type: ignore[arg-type]
        wait_until(lambda: a.tracks is not None and a.current_frame == 0)
        _flush(a)
        assert a.recording is None and a._images == [] and a.tracking.occ_points.visible
        assert ("Tracks opened" in [t for t, _ in c.notes])
        # a tracks file outside the server's roots is refused, inside one opened
        outside = tmp_path / "elsewhere.csv"
        write_tracks_csv(outside, load_tracks(short_tracks))
        a._folder.value = str(outside)
        a._on_open_folder(_event(c))  # type: ignore[arg-type]
        assert c.notes[-1][0] == "Cannot open recording" and "outside" in c.notes[-1][1]
        a._folder.value = str(short_tracks)
        a._on_open_folder(_event(c))  # type: ignore[arg-type]
        wait_until(lambda: a.tracks is not None and a.tracks.source == short_tracks.resolve()
                   or a.tracks is not None and a.tracks.source == short_tracks)
        _flush(a)
        assert a._samples.value == "(choose a sample)"
        assert list(a.tracks.point_id) == [5, 6, 7, 8]
        # and back to a recording: images, pressure plot, camera occlusions again
        a._folder.value = str(small_recording)
        a.roots = (*a.roots, small_recording)
        a._on_open_folder(_event(c))  # type: ignore[arg-type]
        wait_until(lambda: a.recording is not None and a.current_frame == 0)
        _flush(a)
        assert a.tracks is None and a.tracks_view is None and a._no_images is None
        assert len(a._images) == 3 and a._plot.visible and not a._export.disabled
        assert not a.tracking.occ_points.visible and len(a.tracking.occ_cams) == 3
        assert a.tracking.occ_cam_folder.visible
    finally:
        a.stop()


def test_a_broken_tracks_file_keeps_what_is_shown(tracking_app: App, tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,point,x_mm,y_mm,z_mm\n0,0,1,2,nan\n")
    before = tracking_app.tracks
    c = FakeClient()
    tracking_app.worker.submit(lambda: tracking_app._open_tracks(bad, c))  # type: ignore[arg-type]
    _flush(tracking_app)
    assert tracking_app.tracks is before
    assert c.notes[-1][0] == "Cannot open tracks" and "bad.csv" in c.notes[-1][1]


def _start(app: App) -> PointTrackSession:
    app.tracking._on_start(_event())  # type: ignore[arg-type]
    wait_until(lambda: app.tracking.session is not None
               and app.tracking.session.state == "tracking"
               and app.tracking.annotator is not None, 60.0)
    s = app.tracking.session
    assert isinstance(s, PointTrackSession)
    return s


@pytest.mark.slow
def test_tracking_a_point_occlusion_bridges_and_shows_it(tracking_app: App) -> None:
    a = tracking_app
    panel = a.tracking
    assert panel.lm_note.visible and panel.click_mode.disabled
    assert not panel.occ_cam_folder.visible and not panel.occ_cams
    s = _start(a)
    assert s.first_tracked_frame == 100
    a.worker.seek(150)
    wait_until(lambda: a.current_frame == 150 and s.frame >= 150)
    c = FakeClient()
    # a point the file does not have: refused, in the file's words
    panel.occ_points.value = "3@120:160"
    panel._on_occlude_points(_event(c))  # type: ignore[arg-type]
    _flush(a)
    assert c.notes[-1][0] == "Not possible" and "5, 6, 7, 8" in c.notes[-1][1]
    panel.occ_points.value = "8@120:160"
    panel._on_occlude_points(_event(c))  # type: ignore[arg-type]
    _flush(a)
    assert c.notes[-1][0] == "Occlusion added" and "went back to frame 120" in c.notes[-1][1]
    assert panel.occ_md.content == "Occlusions: point 8 120:160"
    a.worker.seek(140)
    wait_until(lambda: a.current_frame == 140 and s.frame >= 140)
    _flush(a)
    assert "point 8 **OCCLUDED**" in panel.state_md.content
    tv = a.tracks_view
    assert tv is not None and tv.shown_withheld.tolist() == [False, False, False, True]
    np.testing.assert_array_equal(tv._points.batched_colors[3], WITHHELD_RGB)
    np.testing.assert_array_equal(tv._points.batched_colors[0], MEASURED_RGB)
    rec = s.history.at(140)
    assert rec is not None and np.isnan(rec.measurement[3]).all()
    # the plots of landmark 3 (point 8): the input's withheld measurement as the reference,
    # the withheld frames marked
    panel.landmark.value = "3"
    a.worker.submit(panel._refresh_plots_now)
    _flush(a)
    assert "point **8**" in panel.plot_md.content
    t, meas, est, lo, hi, ref, shade = panel.plots[2].data
    frames = np.round(np.asarray(t) * 25.0).astype(int)
    hidden = (frames >= 120) & (frames < 141)
    assert np.isfinite(np.asarray(shade)[hidden]).all()
    assert np.isnan(np.asarray(shade)[~hidden & (frames >= 100)]).all()
    assert np.isnan(np.asarray(meas)[hidden]).all()  # the tracker saw none of them
    np.testing.assert_allclose(np.asarray(ref)[hidden], s.tracks.positions[frames[hidden], 3, 2])
    assert (np.asarray(lo) <= np.asarray(est) + 1e-12)[np.isfinite(lo)].all()
    err = np.asarray(panel.err_plot.data[1])[hidden]
    assert np.isfinite(err).all() and err.mean() < 0.5  # bridged, not held
    panel.plot_span.value = "last 5 s"  # 125 frames at 25 fps
    a.worker.submit(panel._refresh_plots_now)
    _flush(a)
    t5 = np.asarray(panel.plots[0].data[0])
    assert t5[-1] == pytest.approx(140 / 25.0)  # up to the frame shown
    x0, x1 = panel.plots[0].scales["x"]["range"]  # type: ignore[index]
    assert x1 - x0 == pytest.approx(5.0) and x1 >= t5[-1] and t5[0] >= x0 - 1e-9
    assert t5[0] < x0 + 1.0 / 25.0 + 1e-9
    panel.plot_span.value = "all"
    # metrics: the bridge against the withheld measurements, beside holding
    panel._refresh_metrics()
    md = panel.metrics_md.content
    assert "| withheld measurements (tracked) | 21 |" in md
    m = s.metrics()
    assert f"**{m['bridging_error_mm']['mean']:.3f}**" in md  # type: ignore[index]
    assert m["bridging_error_mm"]["mean"] < m["bridging_hold_last_mm"]["mean"]  # type: ignore[index]
    rows = panel.table_md.content
    assert "| 3 | 8 |" in rows
    # the Landmarks tab says why a click adds none; saving names the file
    assert "camera images" in panel.lm_note.content
    out = panel._save(None)
    assert out.name.startswith("short-estimates") and out.is_file()


def test_serve_takes_a_tracks_file_and_its_frame_rate(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli import build_parser, main

    args = build_parser().parse_args(["serve", str(PHANTOM), "--fps", "25"])
    assert args.fps == 25.0 and args.recording == str(PHANTOM)
    assert main(["serve", str(PHANTOM), "--fps", "-3"]) == 2
    bad = tmp_path / "dup.csv"
    bad.write_text("frame,point,x_mm,y_mm,z_mm\n" + "0,0,1,2,3\n" * 2)
    capsys.readouterr()
    assert main(["serve", str(bad), "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("heart-tracker: error:") and "dup.csv" in err[0]
