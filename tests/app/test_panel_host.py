"""The tracking panel uses of the app only what PanelHost names, and the app provides it."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest

from app.server import App
from app.viewer import tracking_panel
from app.viewer.panel_host import PanelHost, PanelWorker


def _members(protocol: type) -> dict[str, bool]:
    """Name -> whether it is a method (else a read-only property) of a protocol."""
    out = {}
    for name, value in vars(protocol).items():
        if isinstance(value, property):
            out[name] = False
        elif inspect.isfunction(value) and not name.startswith("_"):
            out[name] = True
    return out


def _app_uses(source: str) -> set[str]:
    """Attributes read off the panel's app: ``self.app.X`` and ``app.X`` (``app = self.app``)."""
    used = set()
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Attribute):
            continue
        v = node.value
        if (isinstance(v, ast.Attribute) and v.attr == "app" and isinstance(v.value, ast.Name)
                and v.value.id == "self") or (isinstance(v, ast.Name) and v.id == "app"):
            used.add(node.attr)
    return used


def test_the_panel_uses_only_what_panel_host_names() -> None:
    used = _app_uses(Path(tracking_panel.__file__).read_text(encoding="utf-8"))
    assert used, "the panel's uses of its app were not found"
    assert used <= set(_members(PanelHost)), sorted(used - set(_members(PanelHost)))


def test_the_check_sees_a_use_outside_the_protocol() -> None:
    src = ("class P:\n    def f(self):\n        self.app._slider.value = 3\n"
           "        app = self.app\n        app.notify(None, 'a', 'b')\n")
    assert _app_uses(src) == {"_slider", "notify"}


@pytest.mark.parametrize("protocol", [PanelHost, PanelWorker])
def test_the_app_provides_every_member(protocol: type, tmp_path: Path) -> None:
    app = App(tmp_path, port=0, export_dir=tmp_path)
    target = app if protocol is PanelHost else app.worker
    for name, is_method in _members(protocol).items():
        assert hasattr(target, name), name
        assert callable(getattr(target, name)) == is_method, name
