from __future__ import annotations

import base64
from pathlib import Path

import pytest

from app.viewer.export import export_static_html, fresh_path
from app.viewer.overlay import GroundTruthAnnotator
from core.data import load_recording


def test_fresh_path_never_reuses_a_name(tmp_path: Path) -> None:
    a = fresh_path(tmp_path, "scene", ".html")
    assert a == tmp_path / "scene.html"
    a.write_text("x")
    b = fresh_path(tmp_path, "scene", ".html")
    assert b == tmp_path / "scene-2.html"
    b.write_text("y")
    assert fresh_path(tmp_path, "scene", ".html") == tmp_path / "scene-3.html"


def test_export_writes_a_self_contained_page_and_never_overwrites(small_recording: Path,
                                                                  tmp_path: Path) -> None:
    rec = load_recording(small_recording)
    try:
        out = tmp_path / "exports"
        fractions: list[float] = []
        first = export_static_html(rec, 2, 5, out, annotators=(GroundTruthAnnotator(),),
                                   progress=fractions.append)
        html = first.read_text(encoding="utf-8")
        assert "window.__VISER_EMBED_DATA__=" in html
        payload = html.split('window.__VISER_EMBED_DATA__="', 1)[1].split('"', 1)[0]
        assert len(base64.b64decode(payload)) > 10_000  # the recorded scene with its images
        assert fractions == [0.25, 0.5, 0.75, 1.0]
        second = export_static_html(rec, 2, 5, out)
        assert second != first and second.exists()
        assert first.read_text(encoding="utf-8") == html
    finally:
        rec.close()


@pytest.mark.parametrize("first,last", [(-1, 3), (5, 4), (0, 20)])
def test_export_refuses_a_bad_range(small_recording: Path, tmp_path: Path, first: int,
                                    last: int) -> None:
    rec = load_recording(small_recording)
    try:
        with pytest.raises(ValueError, match="frame range"):
            export_static_html(rec, first, last, tmp_path)
    finally:
        rec.close()
