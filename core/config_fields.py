"""Fields of the configuration dataclasses: unit, plausible range, docstring, validation.

A configuration field carries its unit and range beside its default::

    horizon: int = setting(0, unit="frames", low=0, high=HORIZON_MAX_FRAMES)
    \"\"\"Also predict this many frames ahead, with covariance (0: off).\"\"\"

:func:`check_fields` (called by the dataclass's ``__post_init__``) checks every field's type
and range and raises one :class:`~core.errors.ConfigError` naming the field;
:func:`field_docs` reads the docstrings below the fields, so that the command line
(``app/cli.py``) can generate one documented option per field. Nothing here knows a
particular configuration.
"""

from __future__ import annotations

import ast
import inspect
import math
import textwrap
import types
import typing
from dataclasses import MISSING, Field, dataclass, field, fields
from functools import cache
from typing import Any, Literal

import numpy as np

from core.errors import ConfigError

_KEY = "setting"


@dataclass(frozen=True)
class Setting:
    """Unit and plausible range of one configuration field.

    ``low``/``high`` bound the value (or, for a pair such as a frame window, each element);
    ``None`` leaves that side open. ``low_open``/``high_open`` exclude the bound itself.
    """

    unit: str = ""
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def describe(self) -> str:
        """The range in words: ``0..60 frames``, ``(0, 1]``, ``>= 1 frames``."""
        unit = f" {self.unit}" if self.unit else ""
        lo, hi = self.low, self.high
        if lo is None and hi is None:
            return ""
        if lo is None:
            return f"{'<' if self.high_open else '<='} {_num(hi)}{unit}"
        if hi is None:
            return f"{'>' if self.low_open else '>='} {_num(lo)}{unit}"
        if not (self.low_open or self.high_open):
            return f"{_num(lo)}..{_num(hi)}{unit}"
        return (f"{'(' if self.low_open else '['}{_num(lo)}, {_num(hi)}"
                f"{')' if self.high_open else ']'}{unit}")

    def contains(self, v: float) -> bool:
        if not math.isfinite(v):
            return False
        if self.low is not None and (v < self.low or (self.low_open and v == self.low)):
            return False
        return not (self.high is not None
                    and (v > self.high or (self.high_open and v == self.high)))


def _num(v: float | None) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def setting(default: Any, *, unit: str = "", low: float | None = None,
            high: float | None = None, low_open: bool = False,
            high_open: bool = False) -> Any:
    """A dataclass field with a default and its :class:`Setting` (unit and range)."""
    return field(default=default, metadata={_KEY: Setting(unit, low, high, low_open,
                                                          high_open)})


def setting_of(f: Field[Any]) -> Setting:
    """The :class:`Setting` of a field (an empty one for a plain field)."""
    s = f.metadata.get(_KEY)
    return s if isinstance(s, Setting) else Setting()


def field_setting(cls: type, name: str) -> Setting:
    """The :class:`Setting` of field ``name`` of dataclass ``cls``."""
    for f in fields(cls):
        if f.name == name:
            return setting_of(f)
    raise KeyError(f"{cls.__name__} has no field {name!r}")


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstrings written below the fields of dataclass ``cls`` (and its bases), by name,
    with their whitespace collapsed; a field without one is absent."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object:
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        tree = ast.parse(source)
        body = next((n.body for n in tree.body if isinstance(n, ast.ClassDef)), [])
        for prev, node in zip(body, body[1:], strict=False):
            if (isinstance(prev, ast.AnnAssign) and isinstance(prev.target, ast.Name)
                    and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
                    and isinstance(node.value.value, str)):
                docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


@cache
def field_types(cls: type) -> dict[str, Any]:
    """The resolved type annotations of the fields of dataclass ``cls``."""
    return typing.get_type_hints(cls)


def default_of(f: Field[Any]) -> Any:
    """The default value of a field (``MISSING`` when it has none)."""
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def optional_inner(tp: Any) -> tuple[Any, bool]:
    """``(X, True)`` for ``X | None``, else ``(tp, False)``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _is_int(v: Any) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


def _is_real(v: Any) -> bool:
    return _is_int(v) or isinstance(v, float | np.floating)


def _check_scalar(name: str, tp: Any, s: Setting, v: Any) -> None:
    rng = s.describe()
    if tp is bool:
        if not isinstance(v, bool | np.bool_):
            raise ConfigError(name, f"must be true or false, got {v!r}")
        return
    if tp is int:
        if not _is_int(v):
            raise ConfigError(name, f"must be an integer{f' in {rng}' if rng else ''}, "
                                    f"got {v!r}")
    elif tp is float:
        if not _is_real(v) or not math.isfinite(float(v)):
            raise ConfigError(name, f"must be a finite number{f' in {rng}' if rng else ''}, "
                                    f"got {v!r}")
    else:
        return
    if not s.contains(float(v)):
        rule = f"be {rng}" if rng[:1] in "<>" else f"lie in {rng}"
        raise ConfigError(name, f"must {rule}, got {v!r}")


def check_value(cls: type, name: str, value: Any) -> None:
    """Check one value against field ``name`` of ``cls``: type, choices and range.

    Raises
    ------
    core.errors.ConfigError
        Naming the field, the rule and the value.
    """
    f = next((f for f in fields(cls) if f.name == name), None)
    if f is None:
        raise ConfigError(name, f"is not an option of {cls.__name__}")
    tp, optional = optional_inner(field_types(cls)[name])
    if value is None:
        if optional:
            return
        raise ConfigError(name, "must be given (None is not allowed)")
    s = setting_of(f)
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(name, f"must be one of {', '.join(map(repr, choices))}, "
                                    f"got {value!r}")
    elif origin is tuple:
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        if not isinstance(value, tuple | list):
            raise ConfigError(name, f"must be a tuple, got {value!r}")
        if Ellipsis not in typing.get_args(tp) and len(value) != len(args):
            raise ConfigError(name, f"must hold {len(args)} values, got {value!r}")
        elem = args[0] if args else Any
        for v in value:
            _check_scalar(name, elem, s, v)
    else:
        _check_scalar(name, tp, s, value)


def check_fields(obj: Any) -> None:
    """Check every field of dataclass instance ``obj`` (see :func:`check_value`)."""
    cls = type(obj)
    for f in fields(cls):
        check_value(cls, f.name, getattr(obj, f.name))


__all__ = ["Setting", "check_fields", "check_value", "default_of", "field_docs",
           "field_setting", "field_types", "optional_inner", "setting", "setting_of"]
