"""What the OpenIGTLink server sends: the bytes of a tracked frame, a status and the patch.

Every message is an OpenIGTLink version 3 message (header version 2: the 58-byte header, the
12-byte extended header, the content, then the metadata), encoded with pyigtl's message
classes, which write the header, the extended header, the metadata and the CRC-64 (ECMA-182)
the protocol asks for, and the STRING and POLYDATA contents; the POINT elements are packed
here with numpy, byte for byte as pyigtl's ``PointMessage`` packs them but without its loop
over the points (it is on the tracker's thread at every frame). The messages, as
docs/openigtlink.md describes them for users:

- ``landmarks`` (POINT), one per tracked frame: one point per landmark with a finite
  estimate, in landmark-id order, named ``L<id>``; its position is the filtered estimate in
  mm (world frame of the rig); its diameter is ``2 * sigma3_mm``, the diameter of the sphere
  that holds the estimate's 3-sigma ellipsoid; its group says whether it is valid this
  frame: ``estimate`` where the landmark was measured and accepted, ``predicted`` where the
  estimate is the model's prediction only. The header's timestamp is the frame's capture
  time. Metadata: ``frame`` (the frame index), ``status``, ``cameras_live`` (one ``1``/``0``
  per camera), and ``positions_mm``, the positions again as decimal text with 17
  significant digits (exact float64): the POINT fields are float32 by the protocol, which
  rounds a coordinate near 200 mm by up to 7.6e-6 mm.
- ``landmarks_ahead`` (POINT), beside ``landmarks`` when the runner has a horizon: the
  predictions ``horizon_frames`` ahead, group ``ahead``, diameter 0 (the runner hands no
  covariance for them); metadata ``frame``, ``horizon_frames``, ``positions_mm``.
- ``status`` (STRING), when the status changes: ``<status>`` or ``<status>: <detail>``;
  metadata ``status`` and ``detail``. ASCII (the protocol recommends it): other characters
  are written as backslash escapes.
- ``patch`` (POLYDATA): the patch surface, its vertices (float32, mm) and its triangles
  (one polygon cell ``3, i, j, k`` each).

Metadata keys are written in sorted order: the OpenIGTLink C++ library (3D Slicer's) reads
the entries' sizes in the order they come and the keys in sorted order, so only sorted keys
reach it intact.
"""

from __future__ import annotations

import time

import numpy as np
import pyigtl

from core.live.messages import LiveFrame, LiveStatus

LANDMARKS_DEVICE = "landmarks"
AHEAD_DEVICE = "landmarks_ahead"
STATUS_DEVICE = "status"
PATCH_DEVICE = "patch"

GROUP_MEASURED = "estimate"
"""POINT group of a landmark measured (and accepted) at this frame."""
GROUP_PREDICTED = "predicted"
"""POINT group of a landmark not measured at this frame: the model's prediction only."""
GROUP_AHEAD = "ahead"
"""POINT group of every point of ``landmarks_ahead``."""

RGBA_MEASURED = (40, 200, 90, 255)
RGBA_PREDICTED = (245, 150, 30, 255)
RGBA_AHEAD = (80, 140, 255, 255)

HEADER_VERSION = 2
"""The header version of OpenIGTLink version 3 messages (extended header and metadata)."""
ASCII = 3
"""IANA MIBenum of US-ASCII, the encoding of every text this server sends."""


def _ascii(text: str) -> str:
    return text.encode("ascii", "backslashreplace").decode("ascii")


def _exact_text(values: np.ndarray) -> str:
    """Comma-separated decimal text that reads back to the same float64 values."""
    flat = np.asarray(values, dtype=np.float64).ravel().tolist()
    return ",".join(["%.17g"] * len(flat)) % tuple(flat) if flat else ""


def _finalize(message: pyigtl.MessageBase, metadata: dict[str, str]) -> bytes:
    message.header_version = HEADER_VERSION
    message.metadata = {key: _ascii(metadata[key]) for key in sorted(metadata)}
    return bytes(message.pack())


_POINT_ELEMENT = np.dtype([("name", "S64"), ("group", "S32"), ("rgba", "u1", (4,)),
                           ("xyz", ">f4", (3,)), ("diameter", ">f4"), ("owner", "S20")])
"""One POINT element as the protocol lays it out (136 bytes, big-endian)."""


class _PointMessage(pyigtl.MessageBase):
    """A POINT message whose elements are packed with numpy: the same bytes as pyigtl's
    ``PointMessage`` (a test checks it), which packs them point by point in Python, about
    ten times slower (0.25 ms for 26 points, on the tracker's thread at every frame). pyigtl
    writes the rest: header, extended header, metadata, CRC. Also a POINT without points,
    which pyigtl's class refuses (an empty content is a valid POINT message)."""

    def __init__(self, content: bytes, timestamp: float, device_name: str) -> None:
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "POINT"
        self._content = content
        self._valid_message = True

    def _pack_content(self) -> bytes:
        return self._content


def _points(device: str, timestamp_s: float, ids: np.ndarray, positions_mm: np.ndarray,
            groups: list[str], rgba: np.ndarray, diameters_mm: np.ndarray,
            metadata: dict[str, str]) -> bytes:
    elements = np.zeros(len(ids), dtype=_POINT_ELEMENT)
    elements["name"] = [f"L{int(i)}".encode("ascii") for i in ids]
    elements["group"] = [g.encode("ascii") for g in groups]
    elements["rgba"] = rgba
    elements["xyz"] = positions_mm
    elements["diameter"] = diameters_mm
    return _finalize(_PointMessage(elements.tobytes(), timestamp_s, device), metadata)


def check_frame(frame: LiveFrame) -> None:
    """Raise ValueError where ``frame``'s arrays disagree in shape (a runner bug)."""
    L = np.shape(frame.landmark_ids)[0] if np.ndim(frame.landmark_ids) == 1 else -1
    if L < 0:
        raise ValueError(f"landmark_ids must be (L,), got shape {np.shape(frame.landmark_ids)}")
    for name, shape in (("positions_mm", (L, 3)), ("sigma3_mm", (L,)), ("valid", (L,))):
        if np.shape(getattr(frame, name)) != shape:
            raise ValueError(f"{name} must be {shape}, got {np.shape(getattr(frame, name))}")
    if frame.ahead_mm is not None and np.shape(frame.ahead_mm) != (L, 3):
        raise ValueError(f"ahead_mm must be ({L}, 3), got {np.shape(frame.ahead_mm)}")
    if not np.isfinite(frame.capture_time_s) or frame.capture_time_s < 0:
        raise ValueError(f"capture_time_s must be a time since the epoch, got "
                         f"{frame.capture_time_s}")


def landmarks_message(frame: LiveFrame) -> bytes:
    """The ``landmarks`` POINT message of one tracked frame (see the module's docstring).

    A landmark whose estimate is not finite (NaN: it has none yet) is left out.
    """
    check_frame(frame)
    pos = np.asarray(frame.positions_mm, dtype=np.float64)
    keep = np.isfinite(pos).all(axis=1)
    ids = np.asarray(frame.landmark_ids)[keep]
    pos = pos[keep]
    valid = np.asarray(frame.valid, dtype=bool)[keep]
    sigma3 = np.asarray(frame.sigma3_mm, dtype=np.float64)[keep]
    diam = np.where(np.isfinite(sigma3), 2.0 * sigma3, 0.0)
    metadata = {
        "frame": str(int(frame.frame)),
        "status": frame.status,
        "cameras_live": ",".join("1" if c else "0" for c in frame.cameras_live),
        "positions_mm": _exact_text(pos),
    }
    return _points(LANDMARKS_DEVICE, frame.capture_time_s, ids, pos,
                   [GROUP_MEASURED if v else GROUP_PREDICTED for v in valid],
                   np.where(valid[:, None], RGBA_MEASURED, RGBA_PREDICTED), diam, metadata)


def ahead_message(frame: LiveFrame) -> bytes | None:
    """The ``landmarks_ahead`` POINT message, or None when ``frame`` has no horizon."""
    if frame.ahead_mm is None or frame.horizon_frames <= 0:
        return None
    check_frame(frame)
    ahead = np.asarray(frame.ahead_mm, dtype=np.float64)
    keep = np.isfinite(ahead).all(axis=1)
    ids = np.asarray(frame.landmark_ids)[keep]
    ahead = ahead[keep]
    metadata = {"frame": str(int(frame.frame)), "horizon_frames": str(int(frame.horizon_frames)),
                "positions_mm": _exact_text(ahead)}
    n = len(ids)
    return _points(AHEAD_DEVICE, frame.capture_time_s, ids, ahead, [GROUP_AHEAD] * n,
                   np.array([RGBA_AHEAD] * n, dtype=np.uint8).reshape(n, 4), np.zeros(n),
                   metadata)


def status_text(status: LiveStatus, detail: str = "") -> str:
    """The content of the ``status`` STRING: ``status`` or ``status: detail``."""
    return f"{status}: {detail}" if detail else str(status)


def status_message(status: LiveStatus, detail: str = "", *,
                   timestamp_s: float | None = None) -> bytes:
    """The ``status`` STRING message (``timestamp_s``: when the status changed; now if None)."""
    text = _ascii(status_text(status, detail))
    if len(text) > 65535:
        text = text[:65535]
    message = pyigtl.StringMessage(text, timestamp=time.time() if timestamp_s is None
                                   else timestamp_s, device_name=STATUS_DEVICE)
    return _finalize(message, {"status": str(status), "detail": detail})


def patch_message(vertices_mm: np.ndarray, faces: np.ndarray, *,
                  timestamp_s: float | None = None) -> bytes:
    """The ``patch`` POLYDATA message.

    Parameters
    ----------
    vertices_mm : (V, 3) float64, mm, world frame
    faces : (F, 3) int64, vertex indices of the triangles
    timestamp_s : float, optional
        The header's timestamp (s since the epoch); now if None.

    Raises
    ------
    ValueError
        For arrays of the wrong shape, non-finite vertices, or face indices outside 0..V-1.
    """
    v = np.asarray(vertices_mm, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise ValueError(f"vertices_mm must be finite (V, 3), got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and not np.issubdtype(f.dtype, np.integer)):
        raise ValueError(f"faces must be (F, 3) integer indices, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices 0..{len(v) - 1}; got {f.min()}..{f.max()}")
    cells = np.empty((len(f), 4), dtype=np.uint32)
    cells[:, 0] = 3
    cells[:, 1:] = f
    message = pyigtl.PolyDataMessage(
        points=v.astype(np.float32), polygons=cells.ravel() if len(f) else None,
        timestamp=time.time() if timestamp_s is None else timestamp_s, device_name=PATCH_DEVICE)
    return _finalize(message, {"vertices": str(len(v)), "triangles": str(len(f))})
