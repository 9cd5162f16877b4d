"""The app tells the user what the loader warns about when it opens a recording."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from app.server import App


class _Client:
    def __init__(self) -> None:
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title: str, body: str, **_: object) -> None:
        self.notes.append((title, body))


def test_opening_a_recording_shows_its_warnings(recording_factory: Callable[..., Path],
                                                tmp_path: Path) -> None:
    first = recording_factory("first", frames=6)
    other = recording_factory("other", frames=8)  # frame 3 lacks its pressure sample
    a = App(first, port=0, roots=[tmp_path], export_dir=tmp_path / "exports")
    a.start()
    try:
        client = _Client()
        a.worker.submit(lambda: a._open_recording(other, client))  # type: ignore[arg-type]
        t_end = time.monotonic() + 10.0
        while len(client.notes) < 2 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert [n[0] for n in client.notes] == ["Recording opened", "Recording warnings"]
        assert "1 frame(s) lack a pressure sample (frames 3)" in client.notes[1][1]
        assert a.recording.warnings and client.notes[1][1] == "\n".join(a.recording.warnings)
    finally:
        a.stop()
