"""Writing a command's output safely: checked before the work, moved into place at the end.

Every output path a command takes (``track --out``, ``synth OUT``, ``paper-sim --plot``) goes
through :class:`StagedOutput`:

1. **Checked before any work** (:meth:`StagedOutput.check`): a file where a folder is wanted
   (or the reverse), a parent that is a file, a path under ``/proc``, ``/sys`` or ``/dev``, a
   name or path longer than the file system allows, a name that cannot be encoded, an
   existing output without ``overwrite``, a folder in the way of an output file, too little
   free space for what the run says it will write. Entering the context then creates the
   missing parent folders and a hidden staging folder, which proves the place writable.
2. **Written into the staging folder**, beside the target on the same file system (inside
   the target folder when it exists, else in its parent), so that the final moves are
   renames, never copies.
3. **Moved into place by** :meth:`StagedOutput.commit`: a new folder is one rename; into an
   existing folder, each file replaces its old version by a rename (the old ones are kept
   aside until every new one is in, and put back if a rename fails), and the files this
   command owns but did not write this time (a stale ``metrics.json``) are removed. Files of
   the folder that the command does not own are never touched; :meth:`commit` returns their
   names so that the caller can say so.
4. **On any failure before the commit** (an exception, a full disk, Ctrl-C), the staging
   folder and the parent folders the run created are removed: nothing of the run remains and
   nothing existing was changed. An ``OSError`` while writing becomes one
   :class:`~core.errors.OutputError` line. Only a run killed outright (``SIGKILL``, power
   loss) can leave a hidden ``.heart-tracker-partial-*`` entry, never a partial file under a
   real name.

JSON is written strictly (:func:`write_json`): NaN and infinities become ``null`` and the
encoder runs with ``allow_nan=False``, so every file parses with a strict JSON parser.
"""

from __future__ import annotations

import errno
import json
import math
import os
import secrets
import shutil
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal

import numpy as np

from core.errors import OutputError

STAGE_PREFIX = ".heart-tracker-partial-"
"""Name prefix of the hidden staging folders and temporary files."""
SYSTEM_ROOTS = ("/proc", "/sys", "/dev")
"""Virtual file systems of the kernel: never an output place."""
_TRASH = ".replaced"


def _strerror(e: OSError) -> str:
    return e.strerror or os.strerror(e.errno or 0) or type(e).__name__


def _nearest_existing(path: Path) -> Path:
    p = path
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    return p


def _fs_limit(anchor: Path, name: str, fallback: int) -> int:
    try:
        return int(os.pathconf(anchor, name))
    except (OSError, ValueError):
        return fallback


class StagedOutput:
    """An output folder (or one output file) written atomically; see the module docstring.

    Parameters
    ----------
    target : Path or str
        The folder (``kind="folder"``) or file (``kind="file"``) as the user named it.
    option : str
        How the user names it, for the message that asks for another one (``"--out
        folder"``, ``"--plot path"``).
    kind : {"folder", "file"}
    owned : sequence of str
        Folder kind: the names of the entries this command writes and may replace or remove
        in ``target``; an existing one refuses the run unless ``overwrite``.
    overwrite : bool
        Replace the owned entries of an earlier run (a file: the file itself).
    need_bytes : int
        Free space the run will need on the target's file system (0: not checked).
    files_only : bool
        The owned entries are files, so a folder of such a name is in the way (a recording's
        image folders are owned folders: False).

    Examples
    --------
    >>> with StagedOutput(out, option="--out folder", owned=("a.json",)) as staged:
    ...     write_json(staged.path("a.json"), {"x": 1.0})
    ...     staged.commit()
    """

    def __init__(self, target: Path | str, *, option: str,
                 kind: Literal["folder", "file"] = "folder", owned: Sequence[str] = (),
                 overwrite: bool = False, need_bytes: int = 0,
                 files_only: bool = True) -> None:
        self.target = Path(target)
        self.option = option
        self.kind = kind
        self.owned = tuple(owned)
        self.overwrite = bool(overwrite)
        self.need_bytes = int(need_bytes)
        self.files_only = bool(files_only)
        self._stage: Path | None = None
        self._created: list[Path] = []
        self._committed = False

    # ------------------------------------------------------------------ checks

    def _error(self, problem: str, path: Path | None = None) -> OutputError:
        return OutputError(self.target if path is None else path, problem)

    def check(self) -> Path:
        """Check the output place without writing anything; returns its absolute path.

        Raises
        ------
        core.errors.OutputError
            With one line that names the path and what to do.
        """
        raw = str(self.target)
        if "\0" in raw:
            raise self._error("contains a NUL character; choose another name")
        try:
            os.fsencode(raw)
        except UnicodeError:
            raise self._error("is not a valid file name on this system (it holds characters "
                              "that cannot be encoded); choose another name") from None
        try:
            abs_path = Path(os.path.abspath(self.target))
            resolved = self.target.resolve()
        except (OSError, RuntimeError) as e:
            raise self._error(f"cannot be resolved ({e}); choose another path") from None
        for root in SYSTEM_ROOTS:
            for p in (abs_path, resolved):
                if p == Path(root) or Path(root) in p.parents:
                    raise self._error(f"lies under {root}, a virtual file system of the "
                                      "kernel; choose a folder on a disk")
        anchor = _nearest_existing(abs_path)
        self._check_lengths(abs_path, anchor)
        if os.path.lexists(abs_path):
            self._check_existing(abs_path)
        elif not anchor.is_dir():
            raise self._error(f"{anchor} is a file, so no folder can be created below it; "
                              "choose another path")
        if self.need_bytes > 0:
            try:
                free = shutil.disk_usage(anchor if anchor.is_dir() else anchor.parent).free
            except OSError:
                free = None
            if free is not None and free < self.need_bytes:
                raise self._error(f"needs about {self.need_bytes / 1e9:.2f} GB but its file "
                                  f"system has {free / 1e9:.2f} GB free; free some space or "
                                  "write a shorter run")
        return abs_path

    def _check_lengths(self, abs_path: Path, anchor: Path) -> None:
        anchor_dir = anchor if anchor.is_dir() else anchor.parent
        name_max = _fs_limit(anchor_dir, "PC_NAME_MAX", 255)
        path_max = _fs_limit(anchor_dir, "PC_PATH_MAX", 4096)
        longest = max((len(n) for n in self.owned), default=0) + 1
        parts = [os.fsencode(p) for p in abs_path.parts]
        total = len(os.fsencode(str(abs_path))) + longest
        for part in parts:
            if len(part) > name_max:
                shown = os.fsdecode(part)
                raise self._error(f"the name {shown[:24]!r}... is {len(part)} bytes long, the "
                                  f"file system allows {name_max}; choose a shorter name")
        if total >= path_max:
            raise self._error(f"the path is {total} bytes long, the file system allows "
                              f"{path_max - 1}; choose a shorter path")

    def _check_existing(self, abs_path: Path) -> None:
        if self.kind == "file":
            if abs_path.is_dir():
                raise self._error("is a folder, not a file; choose another path")
            if not self.overwrite:
                raise self._error(f"already exists; choose another {self.option} or "
                                  "pass --overwrite")
            return
        if not abs_path.is_dir():
            raise self._error("is a file, not a folder; choose another path")
        for name in self.owned:
            p = self.target / name
            if not os.path.lexists(p):
                continue
            if not self.overwrite:
                raise self._error(f"already exists; choose another {self.option} or "
                                  "pass --overwrite", p)
            if self.files_only and p.is_dir() and not p.is_symlink():
                raise self._error(f"is a folder in the way of the output file {name}; move "
                                  "it away", p)

    # ------------------------------------------------------------------ staging

    def __enter__(self) -> StagedOutput:
        abs_path = self.check()
        exists = os.path.lexists(abs_path)
        home = abs_path if exists and self.kind == "folder" else abs_path.parent
        try:
            missing = []
            p = home
            while not os.path.lexists(p):
                missing.append(p)
                p = p.parent
            for d in reversed(missing):
                d.mkdir()
                self._created.append(d)
            self._stage = self._make_stage(home)
        except OSError as e:
            self._cleanup()
            raise self._error(f"cannot write in {home} ({_strerror(e)}); choose a folder you "
                              "may write to") from None
        return self

    @staticmethod
    def _make_stage(home: Path) -> Path:
        for _ in range(100):
            stage = home / f"{STAGE_PREFIX}{secrets.token_hex(4)}"
            try:
                stage.mkdir()  # the umask's permissions, unlike mkdtemp's 0700
                return stage
            except FileExistsError:
                continue
        raise FileExistsError(errno.EEXIST, "no free staging name", str(home))

    @property
    def stage(self) -> Path:
        """The staging folder (inside the context only)."""
        if self._stage is None:
            raise RuntimeError("StagedOutput.stage is used outside its context")
        return self._stage

    def path(self, name: str | None = None) -> Path:
        """Where to write ``name`` (folder kind), or the file (file kind), while staging."""
        if self.kind == "file":
            return self.stage / self.target.name
        if name is None:
            return self.stage
        if self.owned and name not in self.owned:
            raise ValueError(f"{name!r} is not one of this output's files {self.owned}")
        return self.stage / name

    def commit(self) -> list[str]:
        """Move the staged files into place (see the module docstring).

        Returns
        -------
        list of str
            Names of the entries of the target folder that this command does not own and
            therefore left as they are (always empty for a new folder or a file).
        """
        stage = self.stage
        target = Path(os.path.abspath(self.target))
        try:
            if self.kind == "file":
                os.replace(stage / self.target.name, target)
                foreign: list[str] = []
            elif not os.path.lexists(target):
                os.rename(stage, target)
                self._stage = None
                foreign = []
            else:
                foreign = self._commit_into(stage, target)
        except OSError as e:
            raise self._error(f"the finished output could not be moved into place "
                              f"({_strerror(e)}); nothing of this run was kept") from None
        self._committed = True
        return foreign

    def _commit_into(self, stage: Path, target: Path) -> list[str]:
        written = sorted(p.name for p in stage.iterdir())
        stale = [n for n in self.owned if n not in written and os.path.lexists(target / n)]
        trash = stage / _TRASH
        trash.mkdir()
        aside: list[str] = []
        moved: list[str] = []
        try:
            for name in written:
                dst = target / name
                if os.path.lexists(dst):
                    os.rename(dst, trash / name)
                    aside.append(name)
                os.rename(stage / name, dst)
                moved.append(name)
            for name in stale:
                os.rename(target / name, trash / name)
                aside.append(name)
        except OSError:
            for name in reversed(moved):
                _quiet(os.rename, target / name, stage / name)
            for name in reversed(aside):
                _quiet(os.rename, trash / name, target / name)
            raise
        mine = {*written, *self.owned, stage.name}
        return sorted(p.name for p in target.iterdir() if p.name not in mine)

    def _cleanup(self) -> None:
        if self._stage is not None:
            shutil.rmtree(self._stage, ignore_errors=True)
            self._stage = None
        for d in reversed(self._created):
            if not self._committed:
                _quiet(os.rmdir, d)
        self._created = []

    def _public(self, path: Path | str | None) -> Path | None:
        """``path`` with the staging folder replaced by the target (for messages)."""
        if path is None or self._stage is None:
            return None
        p = Path(path)
        if self.kind == "file":
            return self.target if p == self._stage / self.target.name else None
        try:
            return self.target / p.relative_to(self._stage)
        except ValueError:
            return None

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        committed = self._committed
        if isinstance(exc, OutputError):
            where = self._public(exc.path)
            self._cleanup()
            if where is not None:
                raise OutputError(where, exc.problem) from None
            return
        where = self._public(exc.filename) if isinstance(exc, OSError) else None
        self._cleanup()
        if isinstance(exc, OSError) and not committed:
            raise self._error(f"writing failed ({_strerror(exc)}); nothing of this run was "
                              "kept", where) from None


def staged_png(path: Path | str, *, overwrite: bool, option: str = "--plot") -> StagedOutput:
    """A PNG file to write (a ``--plot`` option's), checked before any work: refused with
    :class:`OutputError` unless its name ends in ``.png``, or when it exists and
    ``overwrite`` is False."""
    if Path(path).suffix.lower() != ".png":
        raise OutputError(path, f"{option} writes a PNG; give the file a .png name")
    staged = StagedOutput(path, option=f"{option} path", kind="file", overwrite=overwrite)
    staged.check()
    return staged


def _quiet(fn: Callable[..., Any], *args: Any) -> None:
    try:
        fn(*args)
    except OSError:
        pass


# ---------------------------------------------------------------------------- files


def write_file_atomic(path: Path | str, write: Callable[[IO[bytes]], None]) -> Path:
    """Write ``path`` through a temporary file beside it, renamed over it at the end.

    ``write`` gets the open binary file. On any failure the temporary file is removed and an
    existing ``path`` is unchanged.

    Raises
    ------
    core.errors.OutputError
        ``path`` is a folder, or the file system refuses the write (full disk, permissions).
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(path, "is a folder in the way of this file; move it away")
    tmp = path.with_name(f"{STAGE_PREFIX}{secrets.token_hex(4)}{path.suffix}")
    try:
        with open(tmp, "xb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _quiet(os.unlink, tmp)
        raise OutputError(path, f"cannot be written ({_strerror(e)}); nothing of it was "
                                "kept") from None
    except BaseException:
        _quiet(os.unlink, tmp)
        raise
    return path


def json_safe(value: Any) -> Any:
    """``value`` as plain JSON builtins: numpy scalars and arrays unpacked, tuples as lists,
    and every NaN or infinity as ``None`` (JSON ``null``)."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def dumps_json(value: Any, *, indent: int | None = 2) -> str:
    """Strict JSON text of ``value`` (see :func:`json_safe`; ``allow_nan=False``)."""
    return json.dumps(json_safe(value), indent=indent, allow_nan=False)


def write_json(path: Path | str, value: Any) -> Path:
    """Write ``value`` as strict JSON (see :func:`dumps_json`), atomically."""
    text = (dumps_json(value) + "\n").encode("utf-8")
    return write_file_atomic(path, lambda f: f.write(text))


def entries_named_by(names: Iterable[str]) -> list[str]:
    """The top-level entry names of relative paths (``"cam0/000001.png"`` -> ``"cam0"``)."""
    out = []
    for n in names:
        parts = Path(n).parts
        if parts and parts[0] not in out and parts[0] not in ("..", "/"):
            out.append(parts[0])
    return out


__all__ = ["STAGE_PREFIX", "StagedOutput", "dumps_json", "entries_named_by", "json_safe",
           "write_file_atomic", "write_json"]
