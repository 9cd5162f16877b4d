"""Staged output folders and files (core/data/output.py): nothing half-written, ever."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

import core.data.output as output
from core.data.output import STAGE_PREFIX, StagedOutput, dumps_json, json_safe
from core.errors import OutputError


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_new_folder_appears_whole_with_ordinary_permissions(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b"
    with StagedOutput(target, option="--out folder", owned=("x.json", "y.json")) as s:
        output.write_json(s.path("x.json"), {"v": 1.0})
        assert not target.exists()  # nothing visible under the real name while working
        assert s.commit() == []
    assert sorted(p.name for p in target.iterdir()) == ["x.json"]
    assert target.stat().st_mode & 0o777 == 0o777 & ~_umask()
    with pytest.raises(ValueError, match="not one of this output's files"):
        with StagedOutput(tmp_path / "c", option="--out folder", owned=("x.json",)) as s:
            s.path("other.txt")
    assert not (tmp_path / "c").exists()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_a_failed_rename_during_the_commit_puts_the_old_files_back(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "out"
    target.mkdir()
    for name in ("a.json", "b.json", "c.json"):
        (target / name).write_text(f"old {name}\n")
    (target / "mine.txt").write_text("the user's\n")
    before = files(tmp_path)
    real = os.rename
    calls = {"n": 0}

    def flaky(src: object, dst: object) -> None:
        calls["n"] += 1
        if calls["n"] == 4:  # a.json aside and in, b.json aside, then b.json fails to move in
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        real(src, dst)

    with pytest.raises(OutputError, match="could not be moved into place"):
        with StagedOutput(target, option="--out folder",
                          owned=("a.json", "b.json", "c.json"), overwrite=True) as s:
            (s.path("a.json")).write_text("new a\n")
            (s.path("b.json")).write_text("new b\n")
            monkeypatch.setattr(os, "rename", flaky)
            s.commit()
    monkeypatch.setattr(os, "rename", real)
    assert files(tmp_path) == before
    assert not [p for p in tmp_path.rglob("*") if p.name.startswith(STAGE_PREFIX)]


def test_commit_replaces_a_link_not_the_file_it_points_to(tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text("precious\n")
    target = tmp_path / "out"
    target.mkdir()
    (target / "a.json").symlink_to(elsewhere)
    with StagedOutput(target, option="--out folder", owned=("a.json",), overwrite=True) as s:
        s.path("a.json").write_text("new\n")
        s.commit()
    assert elsewhere.read_text() == "precious\n"
    assert not (target / "a.json").is_symlink() and (target / "a.json").read_text() == "new\n"


def test_a_file_output_replaces_the_old_file_only_at_the_end(tmp_path: Path) -> None:
    target = tmp_path / "fig.png"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with StagedOutput(target, option="--plot path", kind="file", overwrite=True) as s:
            s.path().write_bytes(b"half")
            raise RuntimeError("drawing failed")
    assert files(tmp_path) == {"fig.png": b"old"}
    with StagedOutput(target, option="--plot path", kind="file", overwrite=True) as s:
        s.path().write_bytes(b"new")
        s.commit()
    assert files(tmp_path) == {"fig.png": b"new"}


@pytest.mark.parametrize(("target", "needle"), [
    ("with\0nul", "NUL character"),
    ("bad\udc80name\ud800", "not a valid file name"),
    ("/sys/kernel/out", "lies under /sys"),
])
def test_odd_paths_are_one_clear_error(target: str, needle: str) -> None:
    with pytest.raises(OutputError, match=needle) as e:
        StagedOutput(target, option="--out folder").check()
    assert "\n" not in str(e.value)


def test_too_little_free_space_is_refused_before_the_run(tmp_path: Path) -> None:
    free = os.statvfs(tmp_path).f_bavail * os.statvfs(tmp_path).f_frsize
    with pytest.raises(OutputError, match="GB free"):
        StagedOutput(tmp_path / "o", option="output folder", need_bytes=free * 2 + 1).check()
    StagedOutput(tmp_path / "o", option="output folder", need_bytes=1).check()
    assert list(tmp_path.iterdir()) == []


def test_json_is_strict_and_plain() -> None:
    value = {"a": np.float64("nan"), "b": [1.0, float("inf"), -float("inf")],
             "c": np.arange(3), "d": (np.int64(4), np.bool_(True)), 5: Path("x")}
    assert json_safe(value) == {"a": None, "b": [1.0, None, None], "c": [0, 1, 2],
                                "d": [4, True], "5": "x"}
    text = dumps_json(value)
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text)["b"] == [1.0, None, None]
