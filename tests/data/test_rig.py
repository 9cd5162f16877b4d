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


# ---------------------------------------------------------------------------- other tools' files

FIXTURE = Path(__file__).parent / "fixtures" / "anipose_ammonkey" / "calibration.toml"


@pytest.mark.parametrize(("fmt", "name"), [("anipose", "calibration.toml"),
                                           ("opencv", "rig.yml"), ("opencv", "rig.xml")])
@pytest.mark.parametrize("n", [1, 2, 3])
def test_round_trip_through_other_tools_files(tmp_path: Path, fmt: str, name: str,
                                              n: int) -> None:
    from core.data.rig import Rig
    from core.data.rig_formats import export_rig, read_rig_file

    rig = Rig(tuple(make_rig(n, seed=10 + n)))
    back = read_rig_file(export_rig(rig, tmp_path / name, fmt))
    assert_same_cameras(back.cameras, rig.cameras, tol=1e-9)


def test_round_trip_through_p_matrices(tmp_path: Path) -> None:
    from core.data.rig import Rig
    from core.data.rig_formats import ImportOptions, export_rig, read_rig_file

    cams = [CameraCalibration(c.name, c.width, c.height, c.K, np.zeros(0), c.R, c.t, "")
            for c in make_rig(3, seed=4)]
    path = export_rig(Rig(tuple(cams)), tmp_path / "P.txt", "p-matrices")
    with pytest.raises(RecordingError, match="--size"):
        read_rig_file(path)
    back = read_rig_file(path, options=ImportOptions(size=(64, 48)))
    assert all(c.source == "P" for c in back.cameras)
    assert_same_cameras(back.cameras, cams, tol=1e-9)
    with pytest.raises(RecordingError, match="distortion"):
        export_rig(Rig(tuple(make_rig(2))), tmp_path / "D.txt", "p-matrices")


def _project(X: np.ndarray, cam: CameraCalibration) -> np.ndarray:
    """Pinhole projection with radial k1, k2 only, written out (not through OpenCV)."""
    xc = X @ cam.R.T + cam.t
    x = xc[:, :2] / xc[:, 2:]
    r2 = (x**2).sum(axis=1, keepdims=True)
    x = x * (1 + cam.dist[0] * r2 + cam.dist[1] * r2**2)
    return x @ cam.K[:2, :2].T + cam.K[:2, 2]


def test_a_real_anipose_file_imports_to_sensible_cameras() -> None:
    import tomllib

    import cv2

    from core.data.rig_formats import read_rig_file

    rig = read_rig_file(FIXTURE)
    assert rig.names == ("1", "2", "3", "4")
    assert rig.calibration is not None and rig.calibration["metadata"]["adjusted"] is False
    raw = tomllib.loads(FIXTURE.read_text())
    rng = np.random.default_rng(5)
    X = rng.uniform([-150, -150, 550], [50, 150, 800], size=(20, 3))
    for i, cam in enumerate(rig.cameras):
        t = raw[f"cam_{i}"]
        assert (cam.width, cam.height) == (1920, 1080)
        assert 1300 < cam.K[0, 0] < 1600 and cam.K[0, 2] == 959.5
        # the file's own numbers through OpenCV's projection = the imported camera's, written out
        uv, _ = cv2.projectPoints(X, np.array(t["rotation"]), np.array(t["translation"]),
                                  np.array(t["matrix"]), np.array(t["distortions"]))
        np.testing.assert_allclose(_project(X, cam), uv.reshape(-1, 2), atol=1e-6)
    # the optical axes meet in front of every camera, at a point each camera sees
    A, b = np.zeros((3, 3)), np.zeros(3)
    for cam in rig.cameras:
        proj = np.eye(3) - np.outer(cam.R[2], cam.R[2])
        A, b = A + proj, b + proj @ cam.center_world
    focus = np.linalg.solve(A, b)
    for cam in rig.cameras:
        z = (cam.R @ focus + cam.t)[2]
        u, v = _project(focus[None], cam)[0]
        assert 300 < z < 2000 and 0 < u < 1920 and 0 < v < 1080
    centres = np.array([c.center_world for c in rig.cameras])
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=2)[np.triu_indices(4, 1)]
    assert 100 < gaps.min() and gaps.max() < 2000  # mm: cameras around a tabletop scene


def test_units_names_and_size_options(tmp_path: Path) -> None:
    from core.data.rig_formats import ImportOptions, read_rig_file

    rig = read_rig_file(FIXTURE, options=ImportOptions(units_mm=10.0, names=tuple("abcd"),
                                                       size=(1920, 1080)))
    plain = read_rig_file(FIXTURE)
    assert rig.names == ("a", "b", "c", "d")
    for a, b in zip(rig.cameras, plain.cameras, strict=True):
        np.testing.assert_allclose(a.t, 10.0 * b.t)
        np.testing.assert_allclose(a.center_world, 10.0 * b.center_world)
    with pytest.raises(RecordingError, match="--size says 640x480"):
        read_rig_file(FIXTURE, options=ImportOptions(size=(640, 480)))
    with pytest.raises(RecordingError, match="2 names"):
        read_rig_file(FIXTURE, options=ImportOptions(names=("a", "b")))


# as OpenCV's stereo sample and its camera-calibration sample write them (OpenCV 3/4 style)
_STEREO_YML = """%YAML:1.0
---
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 800., 0., 319.5, 0., 801., 239.5, 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.1, 0.05, 0., 0., 0. ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 805., 0., 321., 0., 806., 241., 0., 0., 1. ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.11, 0.04, 0.001, 0., 0. ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ {r} ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -6.0, 0.1, 0.2 ]
"""

_SINGLE_XML = """<?xml version="1.0"?>
<opencv_storage>
<calibration_time>"Thu Dec 17 2026"</calibration_time>
<image_width>640</image_width>
<image_height>480</image_height>
<camera_matrix type_id="opencv-matrix">
  <rows>3</rows>
  <cols>3</cols>
  <dt>d</dt>
  <data>
    810. 0. 320. 0. 811. 240. 0. 0. 1.</data></camera_matrix>
<distortion_coefficients type_id="opencv-matrix">
  <rows>5</rows>
  <cols>1</cols>
  <dt>d</dt>
  <data>
    -0.2 0.1 0. 0. 0.</data></distortion_coefficients>
<avg_reprojection_error>0.25</avg_reprojection_error>
</opencv_storage>
"""


def test_opencv_stereo_file_as_stereo_calibrate_writes_it(tmp_path: Path) -> None:
    import cv2

    from core.data.rig_formats import ImportOptions, read_rig_file

    R, _ = cv2.Rodrigues(np.array([0.01, -0.2, 0.02]))
    p = tmp_path / "extrinsics.yml"
    p.write_text(_STEREO_YML.format(r=", ".join(repr(float(x)) for x in R.ravel())))
    with pytest.raises(RecordingError, match="--size"):
        read_rig_file(p)
    rig = read_rig_file(p, options=ImportOptions(size=(640, 480), units_mm=10.0))
    c0, c1 = rig.cameras
    np.testing.assert_array_equal(c0.R, np.eye(3))
    np.testing.assert_array_equal(c0.t, np.zeros(3))
    np.testing.assert_allclose(c1.R, R, atol=1e-15)
    np.testing.assert_allclose(c1.t, [-60.0, 1.0, 2.0])  # the board's cm, in mm
    np.testing.assert_allclose(c1.K[0], [805.0, 0.0, 321.0])
    np.testing.assert_allclose(c1.dist, [-0.11, 0.04, 0.001, 0, 0])
    # the second camera's centre is 6 cm from the first's (the baseline |T|)
    assert np.linalg.norm(c1.center_world) == pytest.approx(np.linalg.norm([60.0, 1, 2]))


def test_opencv_single_camera_file(tmp_path: Path) -> None:
    from core.data.rig_formats import read_rig_file

    p = tmp_path / "left.xml"
    p.write_text(_SINGLE_XML)
    rig = read_rig_file(p)
    (cam,) = rig.cameras
    assert cam.name == "left" and (cam.width, cam.height) == (640, 480)
    np.testing.assert_allclose(cam.dist, [-0.2, 0.1, 0, 0, 0])
    np.testing.assert_array_equal(cam.R, np.eye(3))
    assert rig.calibration is not None and rig.calibration["avg_reprojection_error"] == 0.25


@pytest.mark.parametrize(("name", "text", "message"), [
    ("c.toml", "[cam_0\nname = 1", "invalid TOML"),
    ("c.toml", "[metadata]\nerror = 1.0\n", "no camera table"),
    ("c.toml", '[cam_0]\nname = "a"\nsize = [64, 48]\nmatrix = [[1, 0], [0, 1]]\n'
               "rotation = [0, 0, 0]\ntranslation = [0, 0, 0]\n", "matrix must be 3x3"),
    ("c.toml", '[cam_0]\nname = "a"\nsize = [64, 48]\n', "missing 'matrix'"),
    ("c.toml", '[cam_0]\nfisheye = true\nsize = [64, 48]\n', "fisheye"),
    ("c.yml", "%YAML:1.0\n---\nK1: [1, 2\n  bad: :", "not a valid OpenCV FileStorage"),
    ("c.yml", "%YAML:1.0\n---\nrms: 0.3\n", "no camera matrix"),
    ("c.yml", "%YAML:1.0\n---\n- a\n- b\n", "top level must map names"),
    ("c.yml", "%YAML:1.0\n---\nK1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
              "   data: [ 1, 2 ]\n", "not a valid OpenCV FileStorage"),
    ("c.yml", "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n"
              "   dt: d\n   data: [ .nan, 0, 1, 0, 1, 1, 0, 0, 1 ]\n", "non-finite"),
    ("c.txt", "1 0 0 0\n0 1 0 0\n", "3 rows per camera"),
    ("c.txt", "1 0 0 x\n", "line 1"),
    ("c.cfg", "", "--from"),
])
def test_malformed_files_are_named(tmp_path: Path, name: str, text: str, message: str) -> None:
    from core.data.rig_formats import read_rig_file

    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(RecordingError, match=message) as e:
        read_rig_file(p)
    assert str(e.value).startswith(str(p)) and "\n" not in str(e.value)


def test_opencv_stereo_sample_split_in_intrinsics_and_extrinsics(tmp_path: Path) -> None:
    """OpenCV's stereo sample writes M1/D1/M2/D2 and R/T (with the rectification's R1, R2,
    P1, P2) into two files; given together they are one calibration."""
    import cv2

    from core.data.rig_formats import ImportOptions, read_rig_file, read_rig_files

    R, _ = cv2.Rodrigues(np.array([0.0, 0.3, 0.0]))
    text = _STEREO_YML.format(r=", ".join(repr(float(x)) for x in R.ravel()))
    head, rest = text.split("R: !!opencv-matrix")
    intr = tmp_path / "intrinsics.yml"
    intr.write_text(head)
    extr = tmp_path / "extrinsics.yml"
    rect = "R1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1, 0, 0, 0, 1, " \
           "0, 0, 0, 1 ]\n"
    extr.write_text("%YAML:1.0\n---\nR: !!opencv-matrix" + rest + rect)
    opts = ImportOptions(size=(640, 480))
    with pytest.raises(RecordingError, match="not R and T"):
        read_rig_file(intr, options=opts)
    rig = read_rig_files([intr, extr], options=opts)
    assert rig.names == ("cam0", "cam1")
    np.testing.assert_allclose(rig.cameras[1].R, R, atol=1e-15)
    np.testing.assert_allclose(rig.cameras[1].t, [-6.0, 0.1, 0.2])
    np.testing.assert_allclose(rig.cameras[0].K[0], [800.0, 0.0, 319.5])


@pytest.mark.parametrize(("fmt", "name"), [("anipose", "c.toml"), ("opencv", "c.yml"),
                                           ("opencv", "c.xml")])
def test_odd_camera_names_survive_the_round_trip(tmp_path: Path, fmt: str, name: str) -> None:
    import dataclasses

    from core.data.rig import Rig
    from core.data.rig_formats import export_rig, read_rig_file

    odd = ['left "A"', "back\\slash", "Kamera ü 3"]
    cams = [dataclasses.replace(c, name=n) for c, n in zip(make_rig(3, seed=9), odd,
                                                             strict=True)]
    back = read_rig_file(export_rig(Rig(tuple(cams)), tmp_path / name, fmt))
    assert list(back.names) == odd
