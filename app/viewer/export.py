"""Export a frame range of a recording as one static, self-contained HTML page.

The scene is rebuilt on a temporary, private viser server (bound to 127.0.0.1 on a free
port, never shown to anyone), so that exporting neither disturbs the browsers watching the
live app nor races with its playback. Its scene serializer records one update per frame
with ``insert_sleep(1 / fps)`` in between; ``as_html()`` embeds viser's client and the
recorded scene in a single file that opens offline (GUI panels are not part of it).

An existing file is never overwritten: the name gets a ``-2``, ``-3``, ... suffix.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2

from app.viewer.overlay import FrameAnnotations, FrameAnnotator, draw_annotations
from app.viewer.scene import (
    RecordingScene,
    plain_lighting,
    quiet_server,
    set_initial_camera,
    stop_quietly,
)
from core.data import Recording

MAX_EXPORT_FRAMES = 300


def fresh_path(folder: Path, stem: str, suffix: str) -> Path:
    """``folder/stem+suffix``, or with the first free ``-N`` suffix if that exists."""
    candidate = folder / f"{stem}{suffix}"
    n = 2
    while candidate.exists():
        candidate = folder / f"{stem}-{n}{suffix}"
        n += 1
    return candidate


def export_static_html(
    recording: Recording,
    first: int,
    last: int,
    folder: Path,
    *,
    annotators: tuple[FrameAnnotator, ...] = (),
    progress: Callable[[float], None] | None = None,
) -> Path:
    """Write frames ``first..last`` (inclusive) of ``recording`` as a static HTML scene.

    Parameters
    ----------
    recording : Recording
        The recording.
    first, last : int
        Frame range, inclusive; at most :data:`MAX_EXPORT_FRAMES` frames.
    folder : Path
        Export folder (created if needed).
    annotators : tuple of FrameAnnotator
        Overlays drawn on the images and 3D landmarks shown, as in the app.
    progress : callable (float) -> None, optional
        Told the fraction done (0..1) after every frame.

    Returns
    -------
    Path
        The written file.
    """
    n = recording.frame_count
    if not (0 <= first <= last < n):
        raise ValueError(f"frame range {first}..{last} is not inside 0..{n - 1}")
    if last - first + 1 > MAX_EXPORT_FRAMES:
        raise ValueError(f"at most {MAX_EXPORT_FRAMES} frames can be exported at once, "
                         f"asked for {last - first + 1}")
    folder.mkdir(parents=True, exist_ok=True)
    server = quiet_server("127.0.0.1", 0)
    try:
        plain_lighting(server)
        view = RecordingScene(server.scene, recording)
        set_initial_camera(server, view.view)
        serializer = server.get_scene_serializer()
        for k in range(first, last + 1):
            ann = FrameAnnotations.empty(recording.camera_count)
            for a in annotators:
                ann = ann.merged(a.annotate(recording, k))
            images = [cv2.cvtColor(draw_annotations(img, ann, c), cv2.COLOR_BGR2RGB)
                      for c, img in enumerate(recording.images(k))]
            view.set_images(images)
            view.set_landmarks(ann.landmarks)
            serializer.insert_sleep(1.0 / recording.fps)
            if progress is not None:
                progress((k - first + 1) / (last - first + 1))
        html = serializer.as_html()
    finally:
        stop_quietly(server)
    stem = f"{recording.path.name}-frames-{first:05d}-{last:05d}"
    while True:
        out = fresh_path(folder, stem, ".html")
        try:
            with out.open("x", encoding="utf-8") as f:  # "x": never replace a file
                f.write(html)
        except FileExistsError:  # another export took the name meanwhile
            continue
        return out
