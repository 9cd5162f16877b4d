"""Which recording folders (and tracks files) the app may open.

A browser can ask the server to open any folder path typed into a text field, so the server
only opens folders inside the *roots* it was started with (the bundled ``sample_data`` is
always allowed). Paths are resolved (symbolic links and ``..`` included) before the check,
so ``root/../elsewhere`` and a link pointing out of a root are refused. A 3D point tracks
file (``.csv`` or ``.npz``, :mod:`core.data.tracks`) passes the same check; a bundled sample
may be a folder holding one (:func:`tracks_file`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from core.errors import RecordingError

REPO_ROOT = Path(__file__).resolve().parents[2]
SAMPLE_ROOT = REPO_ROOT / "sample_data"
DEFAULT_SAMPLE = SAMPLE_ROOT / "standard"
TRACKS_SUFFIXES = (".csv", ".npz")
TRACKS_NAMES = ("tracks.csv", "tracks.npz")
"""A folder without a ``recording.json`` that holds one of these is a tracks sample."""


def tracks_file(path: Path) -> Path | None:
    """The tracks file that ``path`` stands for, or None for a recording folder.

    ``path`` itself when it is a ``.csv`` or ``.npz`` file (any case); a folder's
    ``tracks.csv`` (or ``tracks.npz``) when it has no ``recording.json``; else None.
    """
    if path.suffix.lower() in TRACKS_SUFFIXES and not path.is_dir():
        return path
    if path.is_dir() and not (path / "recording.json").is_file():
        for name in TRACKS_NAMES:
            if (path / name).is_file():
                return path / name
    return None


def list_samples(sample_root: Path = SAMPLE_ROOT) -> list[Path]:
    """The bundled samples: sub-folders of ``sample_root`` holding a ``recording.json``, or
    a tracks file (:data:`TRACKS_NAMES`).

    Returned sorted by name (natural order of digits is not needed: names are words).
    """
    if not sample_root.is_dir():
        return []
    return sorted(p for p in sample_root.iterdir()
                  if p.is_dir() and ((p / "recording.json").is_file()
                                     or tracks_file(p) is not None))


def resolve_sample(name: str, sample_root: Path = SAMPLE_ROOT) -> Path:
    """The bundled sample called ``name`` (a value of the app's Sample dropdown).

    A browser can send any value for a dropdown (viser does not check it against the
    options), so ``name`` must be one of :func:`list_samples`' names, and the folder then
    passes :func:`resolve_recording_folder`'s check like any other path from a browser.

    Raises
    ------
    RecordingError
        For a name that is not one of the bundled samples.
    """
    names = {p.name: p for p in list_samples(sample_root)}
    if name not in names:
        shown = name if len(name) <= 60 else name[:57] + "..."
        raise RecordingError(None, f"{shown!r} is not one of the bundled samples "
                                   f"({', '.join(sorted(names)) or 'none'})")
    return resolve_recording_folder(names[name], (), sample_root=sample_root)


def is_inside(path: Path, root: Path) -> bool:
    """Whether ``path`` is ``root`` or lies below it, after resolving both."""
    try:
        path.resolve().relative_to(root.resolve())
    except ValueError:
        return False
    return True


def resolve_recording_folder(
    text: str | Path,
    roots: Sequence[Path],
    *,
    sample_root: Path = SAMPLE_ROOT,
    base: Path | None = None,
) -> Path:
    """The folder a user asked for, if the server may open it.

    Parameters
    ----------
    text : str or Path
        What the user typed: an absolute path, ``~/...``, or a path relative to ``base``.
    roots : sequence of Path
        Folders whose contents may be opened (besides ``sample_root``).
    sample_root : Path
        The bundled samples' folder, always allowed.
    base : Path, optional
        Folder that relative paths start from (default: the current working folder).

    Raises
    ------
    RecordingError
        For an empty path, one with control characters (a NUL byte included), one the
        file system cannot resolve (too long, a loop of links), or one outside every
        allowed folder.
    """
    raw = str(text).strip()
    if not raw:
        raise RecordingError(None, "no folder given: type the path of a recording folder")
    bad = next((c for c in raw if ord(c) < 32 or ord(c) == 127), None)
    if bad is not None:
        raise RecordingError(None, f"the folder path contains the control character "
                                   f"{bad!r}; type a plain path")
    try:
        p = Path(raw).expanduser()
        if not p.is_absolute():
            p = (base or Path.cwd()) / p
        resolved = p.resolve()
    except (OSError, RuntimeError, ValueError) as e:
        raise RecordingError(None, f"cannot use the folder path {raw[:80]!r}: {e}") from None
    allowed = [sample_root, *roots]
    if not any(is_inside(resolved, r) for r in allowed):
        names = ", ".join(str(r) for r in allowed)
        raise RecordingError(
            p, f"outside the folders this server may open ({names}); restart the server "
               "with this folder as a root to allow it")
    return resolved
