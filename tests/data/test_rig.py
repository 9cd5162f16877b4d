"""rig.json: written and read back exactly, and refused with a message naming the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from core.data.calibration import CameraCalibration
from core.data.rig import load_rig, save_rig
from core.errors import OutputError, RecordingError


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def make_rig(n: int = 3, seed: int = 0) -> list[CameraCalibration]:
    """``n`` cameras of 64x48 images with random poses and distortion (seeded)."""
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        K = np.array([[400.0 + 10 * i, 0.3, 31.5 + i], [0, 401.0, 23.5], [0, 0, 1]])
        dist = rng.normal(scale=[0.1, 0.01, 1e-3, 1e-3, 0.01])
        cams.append(CameraCalibration(f"cam{i}", 64, 48, K, dist, _rotation(rng),
                                      rng.normal(scale=100.0, size=3), ""))
    return cams


def assert_same_cameras(a, b, tol: float = 1e-9) -> None:
    assert [c.name for c in a] == [c.name for c in b]
    for x, y in zip(a, b, strict=True):
        assert (x.width, x.height) == (y.width, y.height)
        for f in ("K", "R", "t"):
            np.testing.assert_allclose(getattr(x, f), getattr(y, f), rtol=0, atol=tol)
        n = max(x.dist.size, y.dist.size)
        np.testing.assert_allclose(np.pad(x.dist, (0, n - x.dist.size)),
                                   np.pad(y.dist, (0, n - y.dist.size)), rtol=0, atol=tol)


def test_round_trip_is_exact_and_keeps_the_report(tmp_path: Path) -> None:
    cams = make_rig(3, seed=1)
    report = {"rms_px": {"cam0": 0.21}, "bad": float("nan")}
    out = save_rig(tmp_path / "rig.json", cams, calibration=report,
                   world_frame="camera cam0")
    text = out.read_text()
    assert "NaN" not in text
    meta = json.loads(text)
    assert meta["format"] == "heart-rig" and meta["version"] == 1 and meta["units"] == "mm"
    assert set(meta["cameras"][0]) == {"name", "width", "height", "K", "dist", "R", "t"}
    rig = load_rig(out)
    assert_same_cameras(rig.cameras, cams, tol=0.0)
    assert rig.calibration == {"rms_px": {"cam0": 0.21}, "bad": None}
    assert rig.world_frame == "camera cam0"
    assert rig.names == ("cam0", "cam1", "cam2")
    assert all(c.frames == "" for c in rig.cameras)


def test_a_p_matrix_camera_is_kept_as_p(tmp_path: Path) -> None:
    cams = make_rig(2, seed=2)
    c = cams[1]
    cams[1] = CameraCalibration(c.name, c.width, c.height, c.K, np.zeros(0), c.R, c.t, "", "P")
    rig = load_rig(save_rig(tmp_path / "rig.json", cams))
    assert rig.cameras[1].source == "P"
    assert "P" in json.loads((tmp_path / "rig.json").read_text())["cameras"][1]
    np.testing.assert_allclose(rig.cameras[1].P / rig.cameras[1].P[2, 3],
                               cams[1].P / cams[1].P[2, 3], atol=1e-9)


def test_existing_file_needs_overwrite(tmp_path: Path) -> None:
    p = save_rig(tmp_path / "rig.json", make_rig(2))
    with pytest.raises(OutputError, match="already exists"):
        save_rig(p, make_rig(3))
    assert len(load_rig(p).cameras) == 2
    save_rig(p, make_rig(3), overwrite=True)
    assert len(load_rig(p).cameras) == 3


def test_a_bad_camera_is_refused_before_writing(tmp_path: Path) -> None:
    cams = make_rig(2)
    c = cams[0]
    cams[0] = CameraCalibration(c.name, c.width, c.height, c.K, c.dist, 2 * c.R, c.t, "")
    with pytest.raises(RecordingError, match="not a rotation matrix"):
        save_rig(tmp_path / "rig.json", cams)
    assert list(tmp_path.iterdir()) == []


def _write(tmp_path: Path, meta: object) -> Path:
    p = tmp_path / "rig.json"
    p.write_text(json.dumps(meta))
    return p


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m: m.update(format="heart-recording"), "recording.json"),
    (lambda m: m.update(version=2), "version"),
    (lambda m: m.update(units="m"), "units"),
    (lambda m: m.update(extra=1), "unknown key"),
    (lambda m: m.update(cameras=[]), "non-empty"),
    (lambda m: m["cameras"][0].update(frames="cam0.mp4"), "no frames"),
    (lambda m: m["cameras"][0].update(focal=1), "unknown key"),
    (lambda m: m["cameras"][1].update(name="cam0"), "unique"),
    (lambda m: m["cameras"][1].update(t=m["cameras"][0]["t"], R=m["cameras"][0]["R"]),
     "same place"),
    (lambda m: m["cameras"][0]["K"].__setitem__(0, [0, 0, 1]), "K"),
    (lambda m: m.update(calibration=[1]), "calibration"),
])
def test_bad_rig_files_are_named(tmp_path: Path, edit, message: str) -> None:
    meta = json.loads(json.dumps({"format": "heart-rig", "version": 1, "units": "mm",
                                  "cameras": [
                                      {k: v for k, v in c.to_json().items() if k != "frames"}
                                      for c in make_rig(2)]}))
    edit(meta)
    p = _write(tmp_path, meta)
    with pytest.raises(RecordingError, match=message) as e:
        load_rig(p)
    assert str(e.value).startswith(str(p))


def test_malformed_json_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "rig.json"
    p.write_text('{"format": "heart-rig", ')
    with pytest.raises(RecordingError, match="invalid JSON at line 1"):
        load_rig(p)
    with pytest.raises(RecordingError, match="no such rig file"):
        load_rig(tmp_path / "nope.json")
