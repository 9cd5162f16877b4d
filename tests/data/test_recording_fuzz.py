"""Property: whatever is done to a valid recording's files, loading it either works or ends in
one clean RecordingError whose message is one printable line; never another exception.

Hypothesis mutates recording.json (values, types, nesting, keys removed and added, the raw
text), signals.csv (rows, fields, columns, encodings, byte-order marks) and
ground_truth.npz (dtype, shape, NaN and infinite values, foreign members, broken zips). The
examples are derandomized, so every run tries the same ones.
"""

from __future__ import annotations

import io
import json
import shutil
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.data import load_recording
from core.errors import RecordingError
from tests.data.test_recording import FRAMES, write_small

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # two image-folder cameras and one video: every kind of frame source, quick to copy
    return write_small(tmp_path_factory.mktemp("fuzz") / "rec", image_folder_for=2)


def _copy(pristine: Path) -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as tmp:
        yield Path(shutil.copytree(pristine, Path(tmp) / "rec"))


def _loads_or_one_line(folder: Path) -> None:
    try:
        rec = load_recording(folder)
    except RecordingError as e:
        msg = str(e)
        assert msg.strip() and "\n" not in msg and "\r" not in msg, repr(msg)
        msg.encode("utf-8")  # printable: no lone surrogates
        return
    try:
        rec.summary().encode("utf-8")
        for w in rec.warnings:
            assert "\n" not in w
        rec.images(rec.frame_count - 1)
    finally:
        rec.close()


# ---------------------------------------------------------------------------- JSON values

_odd_text = st.sampled_from(["", " ", "cam0", "cam0.mp4", "../x", "/abs", "a" * 300,
                             "\ud800", "x\ny", "\x00", "signals.csv", "ground_truth.npz",
                             "heart-recording", "mm", "cm", "cam2"])
_numbers = st.one_of(
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 2, 3, 1e300, -1e300, 1e-300, 30.0, 64, 48, 10**400]),
)
_scalars = st.one_of(st.none(), st.booleans(), _numbers, _odd_text, st.text(max_size=8))
_values = st.recursive(_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12)


def _paths(obj: Any, at: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key/index path of a JSON tree (the root excluded), to a depth of 6."""
    out: list[tuple[Any, ...]] = []
    if len(at) >= 6:
        return out
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) \
        if isinstance(obj, list) else ()
    for k, v in items:
        out.append((*at, k))
        out += _paths(v, (*at, k))
    return out


def _parent(meta: Any, path: tuple[Any, ...]) -> Any:
    for k in path[:-1]:
        meta = meta[k]
    return meta


@st.composite
def json_mutations(draw: st.DrawFn, meta: dict[str, Any]) -> str:
    meta = json.loads(json.dumps(meta))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(meta)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = _parent(meta, path)
        action = draw(st.sampled_from(["replace", "delete", "add", "nest", "deep"]))
        if action == "replace":
            parent[path[-1]] = draw(_values)
        elif action == "delete":
            del parent[path[-1]]
        elif action == "add":
            if isinstance(parent, dict):
                parent[draw(st.text(max_size=6))] = draw(_values)
            else:
                parent.insert(path[-1], draw(_values))
        elif action == "nest":
            parent[path[-1]] = [parent[path[-1]]]
        else:
            v: Any = parent[path[-1]]
            for _ in range(draw(st.sampled_from([70, 2000]))):
                v = [v]
            parent[path[-1]] = v
    try:
        text = json.dumps(meta)
    except RecursionError:
        text = '{"deep": ' + "[" * 5000 + "]" * 5000 + "}"
    raw = draw(st.sampled_from(["as is", "truncate", "bom", "junk"]))
    if raw == "truncate":
        text = text[:draw(st.integers(0, max(0, len(text) - 1)))]
    elif raw == "bom":
        text = "\ufeff" + text
    elif raw == "junk":
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.sampled_from(["}", ",", "\x00", "NaN", "\\ud800"])) + text[i:]
    return text


@SETTINGS
@given(data=st.data())
def test_mutated_recording_json(pristine: Path, data: st.DataObject) -> None:
    meta = json.loads((pristine / "recording.json").read_text())
    text = data.draw(json_mutations(meta))
    for folder in _copy(pristine):
        (folder / "recording.json").write_text(text, encoding="utf-8", errors="surrogatepass")
        _loads_or_one_line(folder)


# ---------------------------------------------------------------------------- CSV

_fields = st.one_of(
    st.sampled_from(["", " ", "0", "-0", "1e999", "-1e999", "nan", "NaN", "inf", "1e300",
                     "12.5", "0x10", "1_0", "\"3\"", "'", "\x00", "１２", "1,5", "-1",
                     "99999999999999999999999"]),
    st.text(max_size=6),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)


@st.composite
def csv_mutations(draw: st.DrawFn, text: str) -> bytes:
    rows = [r.split(",") for r in text.splitlines()]
    for _ in range(draw(st.integers(1, 3))):
        action = draw(st.sampled_from(["field", "delete row", "duplicate row", "add column",
                                       "drop column", "rename", "blank line"]))
        i = draw(st.integers(0, len(rows) - 1)) if rows else 0
        if not rows:
            break
        if action == "field":
            j = draw(st.integers(0, len(rows[i]) - 1)) if rows[i] else 0
            if rows[i]:
                rows[i][j] = draw(_fields)
        elif action == "delete row":
            del rows[i]
        elif action == "duplicate row":
            rows.insert(i, list(rows[i]))
        elif action == "add column":
            for r in rows:
                r.append(draw(_fields))
        elif action == "drop column":
            j = draw(st.integers(0, 2))
            for r in rows:
                if j < len(r):
                    del r[j]
        elif action == "rename":
            rows[0] = [draw(st.sampled_from(["frame", "time_s", "pressure_kpa", "ecg_mv", "",
                                             "Frame", "time"])) for _ in rows[0]]
        else:
            rows.insert(i, [])
    out = "\n".join(",".join(r) for r in rows) + "\n"
    enc = draw(st.sampled_from(["utf-8", "utf-8-sig", "utf-16", "latin-1", "crlf", "bytes"]))
    if enc == "crlf":
        return out.replace("\n", "\r\n").encode("utf-8", "surrogatepass")
    if enc == "bytes":
        return out.encode("utf-8", "surrogatepass") + draw(st.binary(max_size=8))
    return out.encode(enc, "replace")


@SETTINGS
@given(data=st.data())
def test_mutated_signals_csv(pristine: Path, data: st.DataObject) -> None:
    raw = data.draw(csv_mutations((pristine / "signals.csv").read_text()))
    for folder in _copy(pristine):
        (folder / "signals.csv").write_bytes(raw)
        _loads_or_one_line(folder)


# ---------------------------------------------------------------------------- NPZ

_dtypes = st.sampled_from([np.float64, np.float32, np.float16, np.int64, np.int8, np.uint16,
                           np.bool_, np.complex128, "U3", "S2", "V8"])
_shapes = st.sampled_from([(FRAMES, 2, 3), (FRAMES, 1, 3), (FRAMES, 2), (FRAMES - 1, 2, 3),
                           (FRAMES, 0, 3), (FRAMES, 2, 4), (), (0,), (FRAMES, 2, 3, 1)])


@st.composite
def npz_mutations(draw: st.DrawFn) -> bytes:
    kind = draw(st.sampled_from(["arrays", "not a zip", "truncated", "foreign member"]))
    if kind == "not a zip":
        return draw(st.binary(max_size=64))
    arrays: dict[str, np.ndarray] = {}
    if draw(st.booleans()) or kind != "arrays":
        shape = draw(_shapes)
        values = np.zeros(shape)
        if values.size:
            fill = draw(st.sampled_from([0.0, np.nan, np.inf, 1e300, -3.5, 1.0]))
            values.reshape(-1)[draw(st.integers(0, values.size - 1)):] = fill
        with np.errstate(invalid="ignore", over="ignore"):
            try:
                arrays["positions"] = values.astype(draw(_dtypes))
            except (ValueError, TypeError):
                arrays["positions"] = values
    if draw(st.booleans()):
        arrays["visible"] = np.ones(draw(st.sampled_from([(FRAMES, 3, 2), (FRAMES, 2, 2),
                                                          (FRAMES,)])),
                                    draw(st.sampled_from([np.bool_, np.int8])))
    if draw(st.booleans()):
        arrays[draw(st.sampled_from(["time_s", "extra", "positions.npy"]))] = np.arange(4.0)
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    data = buf.getvalue()
    if kind == "truncated":
        return data[:draw(st.integers(0, max(0, len(data) - 1)))]
    if kind == "foreign member":
        out = io.BytesIO(data)
        with zipfile.ZipFile(out, "a") as zf:
            zf.writestr(draw(st.sampled_from(["notes.txt", "x.npy"])), b"hello")
        return out.getvalue()
    return data


@SETTINGS
@given(raw=npz_mutations())
def test_mutated_ground_truth_npz(pristine: Path, raw: bytes) -> None:
    for folder in _copy(pristine):
        (folder / "ground_truth.npz").write_bytes(raw)
        _loads_or_one_line(folder)


# ---------------------------------------------------------------------------- frames


@st.composite
def png_mutations(draw: st.DrawFn, data: bytes) -> bytes:
    b = bytearray(data)
    action = draw(st.sampled_from(["flip", "truncate", "replace", "append"]))
    if action == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] ^= 1 << draw(st.integers(0, 7))
    elif action == "truncate":
        del b[draw(st.integers(0, len(b) - 1)):]
    elif action == "replace":
        b = bytearray(draw(st.binary(max_size=64)))
    else:
        b += draw(st.binary(min_size=1, max_size=16))
    return bytes(b)


@settings(SETTINGS, suppress_health_check=[HealthCheck.too_slow,
                                           HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_image_frame(pristine: Path, data: st.DataObject,
                             capfd: pytest.CaptureFixture) -> None:
    frame = sorted((pristine / "cam2").glob("*.png"))[FRAMES // 2]
    raw = data.draw(png_mutations(frame.read_bytes()))
    for folder in _copy(pristine):
        (folder / "cam2" / frame.name).write_bytes(raw)
        _loads_or_one_line(folder)
        rec = None
        try:
            rec = load_recording(folder, check_frames=False)
            rec.image(2, FRAMES // 2)  # the tracker's reading
        except RecordingError as e:
            assert "\n" not in str(e) and frame.name in str(e) and f"frame {FRAMES // 2}" \
                in str(e)
        finally:
            if rec is not None:
                rec.close()
    assert capfd.readouterr().err == ""  # no decoder's complaint reaches stderr
