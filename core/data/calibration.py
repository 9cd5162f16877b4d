"""The rig's calibration in ``recording.json``: one camera's entry, parsed and checked.

OpenCV's pinhole convention: a world point X (mm) maps to camera coordinates ``R @ X + t``,
then to pixels through ``K`` and the distortion ``dist``; or a 3x4 projection matrix ``P``,
decomposed on load. Every number is checked against the plausible ranges of
:mod:`core.data.checks`, with a message naming the camera and the field.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from core.data import checks
from core.data.checks import integer, number_list, numeric_array, plain_text
from core.errors import RecordingError

_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """One camera of the rig, OpenCV convention: ``x_c = R @ X + t``, then ``K`` and ``dist``.

    Attributes
    ----------
    name : str
        Camera name, unique in the recording.
    width, height : int
        Image size, pixels.
    K : (3, 3) float64
        Intrinsic matrix, pixels; pixel (0, 0) is the centre of the top-left pixel.
    dist : (D,) float64
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]); empty for none.
    R : (3, 3) float64
        Rotation world -> camera (``R_cam_world``).
    t : (3,) float64
        Translation world -> camera, mm.
    frames : str
        Video file or image folder, relative to the recording folder.
    source : {"KRt", "P"}
        How the calibration is (or will be) written in ``recording.json``: as ``K/R/t`` or as a
        3x4 projection matrix ``P`` (then ``dist`` must be empty).
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    frames: str
    source: Literal["KRt", "P"] = "KRt"

    @property
    def P(self) -> np.ndarray:
        """(3, 4) float64 projection matrix ``K [R | t]`` (ignores distortion)."""
        return self.K @ np.hstack([self.R, self.t.reshape(3, 1)])

    @property
    def center_world(self) -> np.ndarray:
        """(3,) float64, mm: the camera centre in world coordinates."""
        return -self.R.T @ self.t

    def to_json(self) -> dict[str, Any]:
        """The camera's entry in ``recording.json``."""
        out: dict[str, Any] = {"name": self.name, "width": int(self.width),
                               "height": int(self.height)}
        if self.source == "P":
            if self.dist.size and np.any(self.dist != 0):
                raise ValueError(f"camera {self.name!r}: a P-matrix camera has no distortion")
            out["P"] = self.P.tolist()
        else:
            out["K"] = self.K.tolist()
            out["dist"] = self.dist.tolist()
            out["R"] = self.R.tolist()
            out["t"] = self.t.tolist()
        out["frames"] = self.frames
        return out


def parse_camera(c: Any, i: int, where: Path) -> CameraCalibration:
    """Camera ``i`` of ``recording.json`` (the JSON object ``c``), checked.

    Raises
    ------
    RecordingError
        Naming ``where`` (recording.json), the camera and the field at fault.
    """
    if not isinstance(c, dict):
        raise RecordingError(where, f"cameras[{i}] must be an object")
    name = plain_text(c.get("name", f"cam{i}"), f"cameras[{i}].name", where, max_length=64)
    label = f"camera {name!r}"
    width = integer(c.get("width"), f"{label}: width", where, *checks.IMAGE_SIZE_RANGE)
    height = integer(c.get("height"), f"{label}: height", where, *checks.IMAGE_SIZE_RANGE)
    frames = plain_text(c.get("frames"), f"{label}: frames", where, max_length=4096)
    if "P" in c:
        if any(k in c for k in ("K", "R", "t")):
            raise RecordingError(where, f"{label}: give either P or K/R/t, not both")
        P = numeric_array(c["P"], (3, 4), f"{label}: P", where)
        scale = float(np.abs(P).max())
        if scale == 0.0:
            raise RecordingError(where, f"{label}: P is all zeros")
        K, R, t = decompose_projection(P / scale, where=where, label=label)  # P is scale-free
        dist = np.zeros(0)
        if c.get("dist"):
            raise RecordingError(where, f"{label}: a P-matrix camera cannot carry distortion")
        source: Literal["KRt", "P"] = "P"
    else:
        for key in ("K", "R", "t"):
            if key not in c:
                raise RecordingError(where, f"{label}: missing {key!r} (or give a 3x4 'P')")
        K = numeric_array(c["K"], (3, 3), f"{label}: K", where)
        R = numeric_array(c["R"], (3, 3), f"{label}: R", where)
        t = numeric_array(c["t"], (3,), f"{label}: t", where)
        raw = c.get("dist")
        dist = np.zeros(0) if raw is None else number_list(raw, f"{label}: dist", where)
        if dist.size not in _DIST_LENGTHS:
            raise RecordingError(where, f"{label}: dist must hold 0, 4, 5, 8, 12 or 14 numbers "
                                        f"(OpenCV order), found {dist.size}")
        _check_distortion(dist, where, label)
        source = "KRt"
    _check_intrinsics(K, where, label)
    _check_intrinsic_ranges(K, width, height, where, label)
    _check_rotation(R, where, label)
    lim = checks.TRANSLATION_MAX_MM
    if np.abs(t).max() > lim:
        raise RecordingError(where, f"{label}: t = {np.array2string(t, precision=4)} mm; each "
                                    f"component must lie in -{lim:g}..{lim:g} mm (t is in mm: "
                                    "check its unit)")
    return CameraCalibration(name=name, width=width, height=height, K=K, dist=dist, R=R, t=t,
                             frames=frames, source=source)


def _check_intrinsics(K: np.ndarray, where: Path, label: str) -> None:
    if abs(np.linalg.det(K)) < 1e-9 or np.linalg.cond(K) > 1e12:
        raise RecordingError(where, f"{label}: K is not invertible; check the focal lengths "
                                    f"(K[0][0], K[1][1]) and that K[2] is [0, 0, 1]")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise RecordingError(where, f"{label}: K must be upper triangular with last row [0, 0, 1]")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RecordingError(where, f"{label}: K must have positive focal lengths")


def _check_intrinsic_ranges(K: np.ndarray, width: int, height: int, where: Path,
                            label: str) -> None:
    side = max(width, height)
    lo, hi = (side * f for f in checks.FOCAL_PER_SIDE_RANGE)
    for name, f in (("fx (K[0][0])", K[0, 0]), ("fy (K[1][1])", K[1, 1])):
        if not lo <= f <= hi:
            raise RecordingError(where, f"{label}: focal length {name} = {f:g} px; for "
                                        f"{width}x{height} images it must lie in {lo:g}..{hi:g} "
                                        "px (0.05 to 1000 times the larger side)")
    aspect = K[1, 1] / K[0, 0]
    if not checks.ASPECT_RANGE[0] <= aspect <= checks.ASPECT_RANGE[1]:
        raise RecordingError(where, f"{label}: fy / fx = {aspect:.3g}; pixels are not that far "
                                    "from square (0.1..10)")
    if abs(K[0, 1]) > checks.SKEW_MAX * K[0, 0]:
        raise RecordingError(where, f"{label}: skew K[0][1] = {K[0, 1]:g} exceeds fx")
    m = checks.PRINCIPAL_POINT_MARGIN
    for name, c, size in (("cx (K[0][2])", K[0, 2], width), ("cy (K[1][2])", K[1, 2], height)):
        if not -m * size <= c <= (1 + m) * size:
            raise RecordingError(where, f"{label}: principal point {name} = {c:g} px lies more "
                                        f"than one image size outside the {width}x{height} "
                                        f"image ({-m * size:g}..{(1 + m) * size:g} px)")


def _check_distortion(dist: np.ndarray, where: Path, label: str) -> None:
    # OpenCV order: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]]
    names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x",
             "tau_y")
    for i, v in enumerate(dist):
        if names[i] in ("p1", "p2"):
            lim, unit = checks.DIST_TANGENTIAL_MAX, ""
        elif names[i].startswith("tau"):
            lim, unit = checks.DIST_TILT_MAX, " rad"
        else:
            lim, unit = checks.DIST_RADIAL_MAX, ""
        if abs(v) > lim:
            raise RecordingError(where, f"{label}: distortion {names[i]} (dist[{i}]) = {v:g}; "
                                        f"it must lie in -{lim:g}..{lim:g}{unit}")


def _check_rotation(R: np.ndarray, where: Path, label: str) -> None:
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > 1e-6 or abs(det - 1.0) > 1e-6:
        raise RecordingError(
            where,
            f"{label}: R is not a rotation matrix (|R R^T - I| = {err:.2g}, det R = {det:.4g}); "
            "it must be orthonormal with determinant +1",
        )


def check_baselines(cameras: Sequence[CameraCalibration], where: Path) -> None:
    """Refuse two cameras at the same place: 3D reconstruction needs a baseline."""
    for i in range(len(cameras)):
        for j in range(i + 1, len(cameras)):
            d = float(np.linalg.norm(cameras[i].center_world - cameras[j].center_world))
            if d < checks.MIN_BASELINE_MM:
                raise RecordingError(where, f"cameras {cameras[i].name!r} and "
                                            f"{cameras[j].name!r} sit at the same place "
                                            f"(centres {d:.3g} mm apart); 3D reconstruction "
                                            f"needs at least {checks.MIN_BASELINE_MM:g} mm")


def decompose_projection(
    P: np.ndarray, *, where: Path | None = None, label: str = "camera"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a 3x4 projection matrix into ``K`` (upper triangular, K[2,2]=1), ``R``, ``t``.

    Uses an RQ decomposition of the left 3x3 block with the signs fixed so that ``K`` has a
    positive diagonal and ``det R = +1``; the overall scale and sign of ``P`` are free.

    Parameters
    ----------
    P : (3, 4) float64
        Projection matrix mapping homogeneous world points (mm) to homogeneous pixels.
    """
    import scipy.linalg

    M = P[:, :3]
    if not np.all(np.isfinite(P)) or abs(np.linalg.det(M)) < 1e-12 * max(
            1.0, float(np.abs(M).max())) ** 3:
        raise RecordingError(where, f"{label}: P is degenerate (its left 3x3 block is singular)")
    # Make the scale such that the camera looks along +z for points in front of it.
    if np.linalg.det(M) < 0:
        P = -P
        M = P[:, :3]
    K, R = scipy.linalg.rq(M)
    S = np.diag(np.sign(np.diag(K)))
    K = K @ S
    R = S @ R
    t = np.linalg.solve(K, P[:, 3])
    scale = K[2, 2]
    K = K / scale
    if np.linalg.det(R) < 0:  # cannot happen after the sign fix above, kept as a guard
        R, t = -R, -t
    return K, R, t
