"""``rig.json``: a calibrated camera rig on its own, before there is a recording.

A rig file holds what ``recording.json`` holds about the cameras, and nothing about frames:

```json
{"format": "heart-rig", "version": 1, "units": "mm",
 "world_frame": "the first camera's frame (cam0)",
 "cameras": [{"name": "cam0", "width": 640, "height": 480,
              "K": [[...], [...], [...]], "dist": [...], "R": [[...], ...], "t": [...]}],
 "calibration": {...}}
```

Each camera has exactly the keys of a camera in ``recording.json`` except ``frames`` (``K``,
``dist``, ``R``, ``t``, or a 3x4 ``P``), parsed and checked by
:func:`core.data.calibration.parse_camera` with the same ranges and messages. ``calibration``
(optional) is the report of the command that made the rig; ``world_frame`` (optional) says in
words what the world frame is. The format is described for users in ``docs/rig-format.md``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from core.data.calibration import CameraCalibration, check_baselines, parse_camera
from core.data.checks import _show, escaped, integer, os_reason, plain_text, read_json_object
from core.data.output import StagedOutput, write_json
from core.errors import RecordingError

RIG_FORMAT = "heart-rig"
RIG_VERSION = 1
#: most cameras a rig file may hold (a recording uses 2 or 3 of them)
MAX_RIG_CAMERAS = 16
_TOP_KEYS = ("format", "version", "units", "cameras", "calibration", "world_frame")
_CAMERA_KEYS = ("name", "width", "height", "K", "dist", "R", "t", "P")
_NO_FRAMES = "-"  # what parse_camera is given for the frames a rig camera has not


@dataclass(frozen=True, eq=False)
class Rig:
    """A calibrated rig read from ``rig.json``.

    Attributes
    ----------
    cameras : tuple of CameraCalibration
        The cameras in file order; each camera's ``frames`` is empty (a rig has no frames).
        OpenCV convention: ``x_c = R @ X + t``, world X and ``t`` in mm.
    calibration : dict or None
        The calibration report stored with the rig (plain JSON values), or None.
    world_frame : str or None
        What the world frame is, in words (``"camera cam0"``), or None when not said.
    """

    cameras: tuple[CameraCalibration, ...]
    calibration: dict[str, Any] | None = None
    world_frame: str | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The camera names, in file order."""
        return tuple(c.name for c in self.cameras)

    def camera(self, name: str) -> CameraCalibration:
        """The camera called ``name`` (KeyError if there is none)."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_json(self) -> dict[str, Any]:
        """The content of ``rig.json`` (plain JSON values)."""
        return rig_json(self.cameras, calibration=self.calibration,
                        world_frame=self.world_frame)


def camera_json(cam: CameraCalibration) -> dict[str, Any]:
    """One camera's entry in ``rig.json``: its ``recording.json`` entry without ``frames``."""
    out = cam.to_json()
    out.pop("frames", None)
    return out


def rig_json(cameras: Sequence[CameraCalibration], *, calibration: dict[str, Any] | None = None,
             world_frame: str | None = None) -> dict[str, Any]:
    """The content of ``rig.json`` for ``cameras`` (see the module docstring)."""
    out: dict[str, Any] = {"format": RIG_FORMAT, "version": RIG_VERSION, "units": "mm"}
    if world_frame is not None:
        out["world_frame"] = world_frame
    out["cameras"] = [camera_json(c) for c in cameras]
    if calibration is not None:
        out["calibration"] = calibration
    return out


def parse_rig(meta: Any, where: Path) -> Rig:
    """The rig of the JSON object ``meta`` (the content of ``where``), checked.

    Raises
    ------
    RecordingError
        Naming ``where`` and the field at fault.
    """
    if not isinstance(meta, dict):
        raise RecordingError(where, "must hold one JSON object")
    fmt = meta.get("format")
    if fmt != RIG_FORMAT:
        hint = (" (this is a recording's recording.json; give its folder to commands that "
                "take a recording)" if fmt == "heart-recording" else "")
        raise RecordingError(where, f'"format" must be "{RIG_FORMAT}", found {_show(fmt)}'
                                    f"{hint}")
    version = meta.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version != RIG_VERSION:
        raise RecordingError(where, f"unknown rig format version {_show(version)}; this tool "
                                    f"reads version {RIG_VERSION} (the integer {RIG_VERSION})")
    units = meta.get("units", "mm")
    if units != "mm":
        raise RecordingError(where, f'"units" must be "mm" in version 1, found {_show(units)}')
    unknown = [k for k in meta if k not in _TOP_KEYS]
    if unknown:
        raise RecordingError(where, f"unknown key {_show(unknown[0])}; a rig file holds "
                                    f"{', '.join(_TOP_KEYS)}")
    cams = meta.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise RecordingError(where, '"cameras" must be a non-empty list of camera objects')
    integer(len(cams), "the number of cameras", where, 1, MAX_RIG_CAMERAS)
    cameras = []
    for i, c in enumerate(cams):
        if isinstance(c, dict):
            if "frames" in c:
                raise RecordingError(where, f"cameras[{i}] has \"frames\"; a rig has no "
                                            "frames (assemble names the videos)")
            extra = [k for k in c if k not in _CAMERA_KEYS]
            if extra:
                raise RecordingError(where, f"cameras[{i}]: unknown key {_show(extra[0])}; a "
                                            f"camera holds {', '.join(_CAMERA_KEYS)}")
            c = {**c, "frames": _NO_FRAMES}
        cam = parse_camera(c, i, where)
        cameras.append(dataclasses.replace(cam, frames=""))
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise RecordingError(where, f"camera names must be unique, found {names}")
    check_baselines(cameras, where)
    calibration = meta.get("calibration")
    if calibration is not None and not isinstance(calibration, dict):
        raise RecordingError(where, '"calibration" must be an object (a calibration report)')
    world = meta.get("world_frame")
    if world is not None:
        world = plain_text(world, '"world_frame"', where, max_length=1024)
    return Rig(cameras=tuple(cameras), calibration=calibration, world_frame=world)


def load_rig(path: Path | str) -> Rig:
    """Read and check ``rig.json``.

    Raises
    ------
    RecordingError
        Naming the file and the problem, in one line.
    """
    path = Path(path)
    try:
        if path.is_dir():
            raise RecordingError(path, "is a folder; give the rig file (rig.json)")
        if not path.is_file():
            raise RecordingError(path, "no such rig file")
        return parse_rig(read_json_object(path), path)
    except RecordingError as e:
        if escaped(str(e)) == str(e):
            raise
        raise RecordingError(None if e.path is None else escaped(str(e.path)),
                             escaped(e.problem)) from None
    except OSError as e:
        raise RecordingError(path, f"cannot be read ({os_reason(e)})") from None


def check_rig_cameras(cameras: Sequence[CameraCalibration], where: Path | str) -> None:
    """Check cameras about to be written as a rig, through the reading checks.

    Raises
    ------
    RecordingError
        Naming ``where`` and what :func:`parse_rig` would refuse.
    """
    import json

    # the round trip through JSON text is the reader's own check of what will be written
    parse_rig(json.loads(json.dumps(rig_json(cameras))), Path(where))


def save_rig(path: Path | str, cameras: Sequence[CameraCalibration], *,
             calibration: dict[str, Any] | None = None, world_frame: str | None = None,
             overwrite: bool = False) -> Path:
    """Write ``rig.json`` (strict JSON, through :class:`core.data.output.StagedOutput`).

    Parameters
    ----------
    path : Path or str
        The rig file to write.
    cameras : sequence of CameraCalibration
        The rig; each camera's ``frames`` is ignored. ``t`` in mm.
    calibration : dict, optional
        The calibration report to keep with the rig (NaN becomes ``null``).
    world_frame : str, optional
        What the world frame is, in words.
    overwrite : bool
        Replace an existing file.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    RecordingError
        A camera that the reader would refuse (named as in ``rig.json``).
    core.errors.OutputError
        The file exists without ``overwrite``, or cannot be written.
    """
    path = Path(path)
    staged = StagedOutput(path, option="--out file", kind="file", overwrite=overwrite)
    staged.check()
    check_rig_cameras(cameras, path)
    if world_frame is not None:
        plain_text(world_frame, "world_frame", path, max_length=1024)
    with staged:
        write_json(staged.path(), rig_json(cameras, calibration=calibration,
                                           world_frame=world_frame))
        staged.commit()
    return path


__all__ = ["MAX_RIG_CAMERAS", "RIG_FORMAT", "RIG_VERSION", "Rig", "camera_json",
           "check_rig_cameras", "load_rig", "parse_rig", "rig_json", "save_rig"]
