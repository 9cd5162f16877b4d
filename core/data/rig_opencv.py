"""OpenCV FileStorage calibration files (YAML or XML), read and written with ``cv2.FileStorage``.

Two layouts are read (described for users in ``docs/rig-format.md``):

- as ``stereoCalibrate`` results are written: ``K1``/``D1``/``K2``/``D2`` (or ``M1``/``M2``,
  ``cameraMatrix1`` ...) and ``R``/``T`` mapping camera 1's coordinates to camera 2's
  (``x_2 = R x_1 + T``); further cameras ``K3``/``D3`` with ``R13``/``T13`` relative to
  camera 1; camera 1's own pose as ``R_world``/``T_world`` (else it is the world frame);
- as a single camera's calibration is written: ``camera_matrix``,
  ``distortion_coefficients``, ``image_width``, ``image_height``; its pose is the identity
  unless ``R``/``T`` or ``rvec``/``tvec`` give one.

:func:`write_opencv` writes the same layouts, so a rig survives the round trip. The cameras
come out as plain dicts (the keys of a rig camera), for :mod:`core.data.rig_formats` to check.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.data.checks import one_line, os_reason
from core.data.rig import MAX_RIG_CAMERAS, Rig
from core.errors import OutputError, RecordingError


def read_text(path: Path) -> str:
    """The UTF-8 text of ``path`` (RecordingError naming it otherwise)."""
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise RecordingError(path, f"cannot be read ({os_reason(e)})") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise RecordingError(path, f"not UTF-8 text (byte {e.start})") from None


def rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    """(3, 3) float64 rotation of a (3,) Rodrigues vector (axis times angle, rad)."""
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return np.asarray(R, dtype=np.float64)


def matrix_to_rodrigues(R: np.ndarray) -> np.ndarray:
    """(3,) float64 Rodrigues vector (axis times angle, rad) of a (3, 3) rotation."""
    import cv2

    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return np.asarray(rvec, dtype=np.float64).reshape(3)


# OpenCV FileStorage keys, first found wins
_K_KEYS = ("K{i}", "M{i}", "cameraMatrix{i}", "camera_matrix{i}")
_D_KEYS = ("D{i}", "distCoeffs{i}", "dist_coeffs{i}", "distortion_coefficients{i}")
_SINGLE_K = ("camera_matrix", "cameraMatrix", "K", "M")
_SINGLE_D = ("distortion_coefficients", "distCoeffs", "dist_coeffs", "D")


class Storage:
    """A FileStorage file read into a dict of name -> value (matrices, numbers, strings)."""

    def __init__(self, path: Path) -> None:
        import cv2

        read_text(path)  # readable UTF-8 (FileStorage itself says little on failure)
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_AUTO)
            opened = fs.isOpened()
        except (cv2.error, SystemError) as e:
            raise RecordingError(path, f"not a valid OpenCV FileStorage file "
                                       f"({_cv_message(e, path)})") from None
        if not opened:
            raise RecordingError(path, "OpenCV cannot read it as a FileStorage file (YAML or "
                                       "XML as cv2.FileStorage writes it)")
        self.path = path
        self.values: dict[str, Any] = {}
        try:
            root = fs.root()
            if not root.isMap():
                raise RecordingError(path, "its top level must map names to values (K1: ..., "
                                           "D1: ..., or camera_matrix: ...)")
            for key in root.keys():
                node = root.getNode(key)
                if node.isMap() and node.getNode("data").isSeq():
                    m = node.mat()
                    if m is None:
                        raise ValueError(f"{key} is not a readable matrix")
                    self.values[key] = np.asarray(m, dtype=np.float64)
                elif node.isReal() or node.isInt():
                    self.values[key] = float(node.real())
                elif node.isString():
                    self.values[key] = node.string()
                elif node.isSeq():
                    items = [node.at(i) for i in range(node.size())]
                    if all(x.isString() for x in items):
                        self.values[key] = [x.string() for x in items]
                    elif all(x.isReal() or x.isInt() for x in items):
                        self.values[key] = np.array([x.real() for x in items])
        except (cv2.error, SystemError, TypeError, ValueError) as e:
            raise RecordingError(path, f"not a valid OpenCV FileStorage file "
                                       f"({_cv_message(e, path)})") from None
        finally:
            fs.release()

    def first(self, keys: Sequence[str]) -> tuple[str, Any] | None:
        for k in keys:
            if k in self.values:
                return k, self.values[k]
        return None

    def matrix(self, key: str, value: Any, shape: tuple[int, ...] | None) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            raise RecordingError(self.path, f"{key} must be a matrix (!!opencv-matrix)")
        arr = value.reshape(-1) if shape is None or len(shape) == 1 else value
        if not np.all(np.isfinite(arr)):
            raise RecordingError(self.path, f"{key} holds a non-finite number")
        if shape is not None and len(shape) == 1:
            if arr.size != shape[0]:
                raise RecordingError(self.path, f"{key} must hold {shape[0]} numbers, found "
                                                f"{arr.size}")
            return arr.reshape(shape)
        if shape is not None and arr.shape != shape:
            raise RecordingError(self.path, f"{key} must be {'x'.join(map(str, shape))}, found "
                                            f"{'x'.join(map(str, arr.shape))}")
        return arr

    def size(self, suffix: str) -> tuple[int, int] | None:
        """Image size from image_width{s}/image_height{s}, image_width/height, image_size."""
        for w_key, h_key in ((f"image_width{suffix}", f"image_height{suffix}"),
                             ("image_width", "image_height")):
            w, h = self.values.get(w_key), self.values.get(h_key)
            if isinstance(w, float) and isinstance(h, float):
                return self._int_size(w, h, w_key)
        for key in (f"image_size{suffix}", f"imageSize{suffix}", "image_size", "imageSize"):
            v = self.values.get(key)
            if isinstance(v, np.ndarray) and v.size == 2:
                return self._int_size(float(v.reshape(-1)[0]), float(v.reshape(-1)[1]), key)
        return None

    def _int_size(self, w: float, h: float, key: str) -> tuple[int, int]:
        if w != round(w) or h != round(h):
            raise RecordingError(self.path, f"{key}: the image size must be whole pixels")
        return int(w), int(h)


def _cv_message(e: BaseException, path: Path) -> str:
    """OpenCV's error in words, without its source file and line: ``Missing , between ...``."""
    msg = str(e.__cause__ or e)
    m = re.search(r"\(-\d+:([^)]*)\)\s*(.*)", msg)
    detail = (f"{m.group(2)} ({m.group(1).strip()})" if m and "Assertion" in m.group(1)
              else m.group(2) if m else msg)
    return one_line(detail).replace(str(path), path.name)[:160]


def read_opencv(path: Path) -> tuple[list[dict[str, Any]], dict[str, Any], str]:
    """The cameras of an OpenCV file, its report and its world frame in words."""
    return opencv_cameras(Storage(path))


def opencv_cameras(fs: Storage) -> tuple[list[dict[str, Any]], dict[str, Any], str]:
    """The cameras of a read FileStorage (translations in the file's units)."""
    path = fs.path
    names = fs.values.get("camera_names")
    if isinstance(names, str):  # a sequence of one string reads back as the string (XML)
        names = [names]
    calibration: dict[str, Any] = {"imported_from": "OpenCV FileStorage", "file": path.name}
    for key in ("rms", "avg_reprojection_error", "reprojection_error"):
        if isinstance(fs.values.get(key), float):
            calibration[key] = fs.values[key]
    single = fs.first(_SINGLE_K)
    if fs.first([k.format(i=1) for k in _K_KEYS]) is None:
        if single is None:
            raise RecordingError(path, "holds no camera matrix: neither K1/D1/K2/D2 (as "
                                       "stereoCalibrate results are written) nor camera_matrix "
                                       "(a single camera's calibration)")
        cam, posed = _opencv_single(fs, single)
        if isinstance(names, list) and len(names) == 1:
            cam["name"] = names[0]
        return [cam], calibration, ("as given by the camera's R/T in the file" if posed
                                    else "the camera's own frame (the file gives no pose)")
    cams: list[dict[str, Any]] = []
    i = 1
    while fs.first([k.format(i=i) for k in _K_KEYS]) is not None:
        if i > MAX_RIG_CAMERAS:
            break
        kkey, kval = fs.first([k.format(i=i) for k in _K_KEYS])  # type: ignore[misc]
        K = fs.matrix(kkey, kval, (3, 3))
        d = fs.first([k.format(i=i) for k in _D_KEYS])
        dist = fs.matrix(d[0], d[1], None) if d is not None else np.zeros(0)
        size = fs.size(str(i))
        cams.append({"name": f"cam{i - 1}", "K": K.tolist(), "dist": dist.tolist(),
                     **({"width": size[0], "height": size[1]} if size else {})})
        i += 1
    if len(cams) < 2:
        raise RecordingError(path, f"holds {kkey} but no K2: a stereo file has two cameras")
    R1, t1 = np.eye(3), np.zeros(3)
    if "R_world" in fs.values or "T_world" in fs.values:
        R1 = fs.matrix("R_world", fs.values.get("R_world"), (3, 3))
        t1 = fs.matrix("T_world", fs.values.get("T_world"), (3,))
        world = "as given by R_world/T_world in the file"
    else:
        world = "the first camera's frame (camera 1 of the stereo file)"
    cams[0]["R"], cams[0]["t"] = R1.tolist(), t1.tolist()
    for j in range(2, len(cams) + 1):
        rk, tk = ("R", "T") if j == 2 else (f"R1{j}", f"T1{j}")
        if rk not in fs.values or tk not in fs.values:
            raise RecordingError(path, f"holds K{j} but not {rk} and {tk} (camera {j}'s pose "
                                       "relative to camera 1)")
        Rv = fs.values[rk]
        Rr = (rodrigues_to_matrix(fs.matrix(rk, Rv, (3,)))
              if isinstance(Rv, np.ndarray) and Rv.size == 3 else fs.matrix(rk, Rv, (3, 3)))
        Tr = fs.matrix(tk, fs.values[tk], (3,))
        # x_j = Rr x_1 + Tr and x_1 = R1 X + t1
        cams[j - 1]["R"] = (Rr @ R1).tolist()
        cams[j - 1]["t"] = (Rr @ t1 + Tr).tolist()
    if isinstance(names, list):
        if len(names) != len(cams):
            raise RecordingError(path, f"camera_names holds {len(names)} names for "
                                       f"{len(cams)} cameras")
        for c, n in zip(cams, names, strict=True):
            c["name"] = n
    return cams, calibration, world


def _opencv_single(fs: Storage, single: tuple[str, Any]) -> tuple[dict[str, Any], bool]:
    K = fs.matrix(single[0], single[1], (3, 3))
    d = fs.first(_SINGLE_D)
    dist = fs.matrix(d[0], d[1], None) if d is not None else np.zeros(0)
    cam: dict[str, Any] = {"name": fs.path.stem, "K": K.tolist(), "dist": dist.tolist()}
    size = fs.size("")
    if size:
        cam["width"], cam["height"] = size
    R, t = np.eye(3), np.zeros(3)
    given = False
    for rk, tk in (("R", "T"), ("rvec", "tvec"), ("R", "t")):
        if rk in fs.values and tk in fs.values:
            Rv = fs.values[rk]
            R = (rodrigues_to_matrix(fs.matrix(rk, Rv, (3,)))
                 if isinstance(Rv, np.ndarray) and Rv.size == 3 else fs.matrix(rk, Rv, (3, 3)))
            t = fs.matrix(tk, fs.values[tk], (3,))
            given = True
            break
    cam["R"], cam["t"] = R.tolist(), t.tolist()
    return cam, given


#: keys that two parts of one OpenCV calibration may both hold
SHARED_KEYS = frozenset({"calibration_time", "image_width", "image_height", "camera_names",
                          "nframes", "nr_of_frames", "rms"})


def write_opencv(rig: Rig, target: Path) -> None:
    """Write ``rig`` to ``target`` (its suffix chooses YAML or XML) in the layouts above."""
    import cv2

    fs = cv2.FileStorage(str(target), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise OutputError(target, "OpenCV cannot write a FileStorage file here")
    try:
        cams = rig.cameras
        sizes = {(c.width, c.height) for c in cams}
        if len(sizes) == 1:
            fs.write("image_width", int(cams[0].width))
            fs.write("image_height", int(cams[0].height))
        fs.startWriteStruct("camera_names", cv2.FileNode_SEQ)
        for c in cams:
            fs.write("", c.name)
        fs.endWriteStruct()
        if len(cams) == 1:
            c = cams[0]
            fs.write("camera_matrix", c.K)
            fs.write("distortion_coefficients", c.dist.reshape(-1, 1) if c.dist.size
                     else np.zeros((5, 1)))
            fs.write("R", c.R)
            fs.write("T", c.t.reshape(3, 1))
        else:
            c1 = cams[0]
            for j, c in enumerate(cams, 1):
                fs.write(f"K{j}", c.K)
                fs.write(f"D{j}", c.dist.reshape(1, -1) if c.dist.size else np.zeros((1, 5)))
                if len(sizes) > 1:
                    fs.write(f"image_width{j}", int(c.width))
                    fs.write(f"image_height{j}", int(c.height))
            for j, c in enumerate(cams[1:], 2):
                Rr = c.R @ c1.R.T
                Tr = c.t - Rr @ c1.t
                rk, tk = ("R", "T") if j == 2 else (f"R1{j}", f"T1{j}")
                fs.write(rk, Rr)
                fs.write(tk, Tr.reshape(3, 1))
            fs.write("R_world", c1.R)
            fs.write("T_world", c1.t.reshape(3, 1))
    finally:
        fs.release()


__all__ = ["SHARED_KEYS", "Storage", "matrix_to_rodrigues", "opencv_cameras", "read_opencv",
           "read_text", "rodrigues_to_matrix", "write_opencv"]
