from __future__ import annotations

from pathlib import Path

import pytest

from app.viewer.paths import is_inside, list_samples, resolve_recording_folder
from core.errors import RecordingError


@pytest.fixture
def tree(tmp_path: Path) -> dict[str, Path]:
    root = tmp_path / "root"
    (root / "rec").mkdir(parents=True)
    samples = tmp_path / "samples"
    (samples / "beta").mkdir(parents=True)
    (samples / "alpha").mkdir()
    (samples / "not_a_recording").mkdir()
    (samples / "beta" / "recording.json").write_text("{}")
    (samples / "alpha" / "recording.json").write_text("{}")
    outside = tmp_path / "outside"
    outside.mkdir()
    return {"root": root, "samples": samples, "outside": outside}


def test_inside_a_root_is_allowed(tree: dict[str, Path]) -> None:
    got = resolve_recording_folder(str(tree["root"] / "rec"), [tree["root"]],
                                   sample_root=tree["samples"])
    assert got == (tree["root"] / "rec").resolve()


def test_relative_paths_start_from_base(tree: dict[str, Path]) -> None:
    got = resolve_recording_folder("rec", [tree["root"]], sample_root=tree["samples"],
                                   base=tree["root"])
    assert got == (tree["root"] / "rec").resolve()


def test_samples_are_always_allowed(tree: dict[str, Path]) -> None:
    got = resolve_recording_folder(tree["samples"] / "alpha", [], sample_root=tree["samples"])
    assert got.name == "alpha"


@pytest.mark.parametrize("rel", ["outside", "root/../outside", "root/rec/../../outside"])
def test_outside_every_root_is_refused(tree: dict[str, Path], rel: str) -> None:
    base = tree["root"].parent
    with pytest.raises(RecordingError, match="outside the folders"):
        resolve_recording_folder(str(base / rel), [tree["root"]], sample_root=tree["samples"])


def test_a_link_out_of_a_root_is_refused(tree: dict[str, Path]) -> None:
    link = tree["root"] / "escape"
    link.symlink_to(tree["outside"], target_is_directory=True)
    with pytest.raises(RecordingError, match="outside the folders"):
        resolve_recording_folder(str(link), [tree["root"]], sample_root=tree["samples"])


def test_a_sibling_with_a_common_prefix_is_refused(tree: dict[str, Path]) -> None:
    sibling = tree["root"].parent / "root2"
    sibling.mkdir()
    assert not is_inside(sibling, tree["root"])
    with pytest.raises(RecordingError):
        resolve_recording_folder(str(sibling), [tree["root"]], sample_root=tree["samples"])


def test_empty_text_is_refused(tree: dict[str, Path]) -> None:
    with pytest.raises(RecordingError, match="no folder given"):
        resolve_recording_folder("  ", [tree["root"]], sample_root=tree["samples"])


def test_samples_are_listed_by_name(tree: dict[str, Path]) -> None:
    assert [p.name for p in list_samples(tree["samples"])] == ["alpha", "beta"]
    assert list_samples(tree["samples"] / "missing") == []
