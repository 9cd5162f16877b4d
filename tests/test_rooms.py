"""The rooms of core import only from rooms to their left, and only their public modules.

DESIGN.md draws the rooms in the order the data flows: data -> vision -> model ->
estimation -> tracking -> experiments (the paper's experiments, which drive the tracking
session) -> live (tracking from cameras as their frames arrive, and its sinks). A module of
a room may import any module of its own room, the public modules of
the rooms to its left, and the shared modules at the top of ``core`` (``core/errors.py``,
``core/blas.py``); never a room to its right, never the app, and never another room's private
module (a name starting with ``_``). Every import counts, also one inside a function or
under ``TYPE_CHECKING``: each is a dependency a newcomer has to know.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[1] / "core"
ROOMS = ("data", "vision", "model", "estimation", "tracking", "experiments", "live")
ABOVE_CORE = ("app", "benchmarks", "tests", "examples")


def _imports(tree: ast.AST, module: str) -> list[tuple[int, list[str]]]:
    """Per import statement of an AST: its line and the dotted names it may import
    (``from a import b`` gives ``a`` and ``a.b``: b may be a module); relative imports are
    resolved against ``module``."""
    out: list[tuple[int, list[str]]] = []
    package = module.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, [a.name]) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - node.level + 1]
                base = ".".join([*parts, base] if base else parts)
            out.append((node.lineno, [base, *(f"{base}.{a.name}" for a in node.names)]))
    return out


def _problem(room: str | None, name: str) -> str | None:
    """What is wrong with a module of ``room`` (None: a shared module of core) importing
    ``name``, or None."""
    target = name.split(".")
    if target[0] in ABOVE_CORE:
        return "core never imports the app or anything above it"
    if target[0] != "core" or len(target) < 2 or target[1] not in ROOMS:
        return None
    other = target[1]
    if room is None or other == room:
        return None
    if ROOMS.index(other) > ROOMS.index(room):
        return f"the room {other} lies to the right of {room} ({' -> '.join(ROOMS)})"
    if any(p.startswith("_") for p in target[2:]):
        return f"a private module of the room {other}; use what core.{other} exports"
    return None


def violations(module: str, source: str) -> list[str]:
    """What is wrong with the imports of ``module`` (dotted, e.g. ``core.vision.kernels``)
    whose text is ``source``: one line per wrong import statement, empty when none is."""
    parts = module.split(".")
    room = parts[1] if len(parts) > 2 and parts[1] in ROOMS else None
    found: list[str] = []
    for line, names in _imports(ast.parse(source), module):
        for name in names:
            problem = _problem(room, name)
            if problem is not None:
                found.append(f"{module}:{line}: imports {name}: {problem}")
                break
    return found


def _modules() -> list[tuple[str, Path]]:
    root = CORE.parent
    return [(".".join(p.relative_to(root).with_suffix("").parts).removesuffix(".__init__"), p)
            for p in sorted(CORE.rglob("*.py"))]


def test_core_has_the_rooms_design_names() -> None:
    rooms = {p.name for p in CORE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert rooms == set(ROOMS)


def test_no_module_of_core_imports_against_the_rooms() -> None:
    found = [v for module, path in _modules()
             for v in violations(module, path.read_text(encoding="utf-8"))]
    assert not found, "\n".join(found)


@pytest.mark.parametrize(
    ("module", "source", "needle"),
    [
        ("core.tracking.x", "from core.estimation._compiled import mahalanobis_sq",
         "private module of the room estimation"),
        ("core.vision.kernels", "from core.estimation._compiled import mahalanobis_sq",
         "lies to the right of vision"),
        ("core.tracking.x", "from core.estimation import _compiled", "private module"),
        ("core.tracking.x", "import core.vision._hidden.deep", "private module"),
        ("core.vision.x", "def f():\n    from core.tracking.session import TrackingSession",
         "lies to the right of vision"),
        ("core.model.x", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
         "    from core.estimation import KalmanFilter", "lies to the right of model"),
        ("core.tracking.x", "import core.experiments", "lies to the right of tracking"),
        ("core.data.x", "from app.viewer import overlay", "never imports the app"),
        ("core.experiments.x", "from ..tracking._hidden import y", "private module"),
        ("core.estimation.x", "from ..tracking import TrackingSession", "to the right"),
    ],
)
def test_the_check_finds_each_kind_of_wrong_import(module: str, source: str,
                                                   needle: str) -> None:
    found = violations(module, source)
    assert len(found) == 1 and needle in found[0], found


@pytest.mark.parametrize(
    ("module", "source"),
    [
        ("core.estimation.gating", "from core.estimation._compiled import mahalanobis_sq"),
        ("core.estimation.x", "from ._checks import FloatArray"),
        ("core.tracking.x", "from core.estimation import mahalanobis_gate\n"
         "from core.vision import kernels as K\nimport core.data.recording"),
        ("core.experiments.x", "from core.tracking import TrackingSession"),
        ("core.vision.x", "from core.errors import TrackingError\nimport numpy as np"),
    ],
)
def test_the_check_lets_the_rooms_own_imports_pass(module: str, source: str) -> None:
    assert violations(module, source) == []
