"""A raw-socket OpenIGTLink client: reads the stream itself, stamps each message's receipt.

Written from the protocol's description (openigtlink.org: the 58-byte header, the version-3
extended header and metadata, the POINT, STRING and POLYDATA contents, the 64-bit
timestamp, CRC-64 ECMA-182), independently of pyigtl, so that the tests can check the
server's bytes against the protocol and not only against the library that wrote them.

As a program it is the benchmark's client process (``benchmarks/live.py`` starts it)::

    python benchmarks/igtl_client.py --port P --out received.npz [--seconds S]

It connects (retrying until the server listens), reads until the server closes the
connection, a ``status`` STRING ``stopped`` arrives, or ``--seconds`` pass, recording
``time.time()`` the moment each message's last byte arrived. Decoding (and the CRC check)
happens after the stream ends, so that it does not delay the receipt of the next message.
The output ``.npz`` holds, per ``landmarks`` message: the frame index (metadata ``frame``),
the header's timestamp, the receipt time, the positions from the POINT fields (float32) and
from the ``positions_mm`` metadata (float64), the groups; and the counts of every message
type and of CRC failures.
"""

from __future__ import annotations

import argparse
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

HEADER_SIZE = 58
_HEADER = struct.Struct(">H12s20sIIQQ")
_EXT = struct.Struct(">HHII")
_POINT = struct.Struct(">64s32s4B3ff20s")
_POLY_HEADER = struct.Struct(">10I")

# CRC-64 ECMA-182: polynomial 0x42F0E1EBA9EA3693, MSB first, initial value 0, no final xor.
_POLY = 0x42F0E1EBA9EA3693
_MASK = (1 << 64) - 1


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & _MASK if crc & (1 << 63) else (crc << 1) & _MASK
        table.append(crc)
    return table


_TABLE = _crc_table()


def crc64(data: bytes) -> int:
    """CRC-64 ECMA-182 of ``data``, as OpenIGTLink computes it over a message's body."""
    crc = 0
    for b in data:
        crc = _TABLE[((crc >> 56) ^ b) & 0xFF] ^ ((crc << 8) & _MASK)
    return crc


def frac_to_seconds(frac: int) -> float:
    """The 32-bit fraction of the OpenIGTLink timestamp, in seconds (frac / 2^32)."""
    return frac / 4294967296.0


@dataclass
class RawMessage:
    """One message as it came off the wire, split into the protocol's sections."""

    header_version: int
    type: str
    device: str
    timestamp_s: float
    body: bytes
    crc: int
    received_s: float
    message_id: int = 0
    content: bytes = b""
    metadata: dict[str, str] = field(default_factory=dict)

    def crc_ok(self) -> bool:
        return crc64(self.body) == self.crc


def _cstr(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii")


def split_body(msg: RawMessage) -> None:
    """Fill ``content``, ``metadata`` and ``message_id`` from ``body`` (header version 2:
    extended header, content, metadata header, metadata body; version 1: all content)."""
    if msg.header_version < 2:
        msg.content = msg.body
        return
    ext_size, meta_header_size, meta_size, msg.message_id = _EXT.unpack_from(msg.body, 0)
    end = len(msg.body) - meta_header_size - meta_size
    msg.content = msg.body[ext_size:end]
    meta = msg.body[end:]
    if meta_header_size == 0:
        return
    (count,) = struct.unpack_from(">H", meta, 0)
    if meta_header_size != 2 + 8 * count:
        raise ValueError(f"metadata header of {meta_header_size} bytes for {count} entries")
    offset = meta_header_size
    for i in range(count):
        key_size, encoding, value_size = struct.unpack_from(">HHI", meta, 2 + 8 * i)
        key = meta[offset:offset + key_size].decode("utf-8")
        offset += key_size
        value = meta[offset:offset + value_size]
        offset += value_size
        msg.metadata[key] = value.decode("ascii" if encoding == 3 else "utf-8")
    if offset != len(meta):
        raise ValueError("metadata sizes do not add up")


def parse_header(header: bytes, received_s: float = 0.0) -> tuple[RawMessage, int]:
    """The header's fields, and the body size to read."""
    version, mtype, device, sec, frac, body_size, crc = _HEADER.unpack(header)
    msg = RawMessage(version, _cstr(mtype), _cstr(device), sec + frac_to_seconds(frac), b"",
                     crc, received_s)
    return msg, body_size


def decode_point(content: bytes) -> list[dict]:
    """The POINT elements: name, group, rgba, xyz (float32 as float), diameter, owner."""
    if len(content) % _POINT.size:
        raise ValueError(f"POINT content of {len(content)} bytes is not n * {_POINT.size}")
    out = []
    for i in range(len(content) // _POINT.size):
        name, group, r, g, b, a, x, y, z, d, owner = _POINT.unpack_from(content, i * _POINT.size)
        out.append({"name": _cstr(name), "group": _cstr(group), "rgba": (r, g, b, a),
                    "xyz": (x, y, z), "diameter": d, "owner": _cstr(owner)})
    return out


def decode_string(content: bytes) -> str:
    encoding, length = struct.unpack_from(">HH", content, 0)
    raw = content[4:4 + length]
    if len(raw) != length:
        raise ValueError("STRING shorter than its LENGTH")
    return raw.decode("ascii" if encoding == 3 else "utf-8")


def decode_polydata(content: bytes) -> tuple[np.ndarray, np.ndarray]:
    """POLYDATA points (N, 3) float32 and triangles (F, 3) (polygons of 3 vertices only)."""
    (npoints, nvert, size_vert, nlines, size_lines, npoly, size_poly, nstrips, size_strips,
     nattr) = _POLY_HEADER.unpack_from(content, 0)
    off = _POLY_HEADER.size
    points = np.frombuffer(content, dtype=">f4", count=3 * npoints, offset=off).reshape(-1, 3)
    off += 12 * npoints + size_vert + size_lines
    cells = np.frombuffer(content, dtype=">u4", count=size_poly // 4, offset=off)
    off += size_poly + size_strips
    if nvert or nlines or nstrips or nattr:
        raise ValueError("expected polygons only")
    tri = cells.reshape(-1, 4) if npoly else np.zeros((0, 4), dtype=">u4")
    if len(tri) != npoly or (npoly and not (tri[:, 0] == 3).all()):
        raise ValueError("expected triangles only")
    if off != len(content):
        raise ValueError(f"POLYDATA sizes add up to {off}, content has {len(content)} bytes")
    return points.astype(np.float32), tri[:, 1:].astype(np.int64)


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    chunks = []
    while n:
        chunk = sock.recv(n)
        if not chunk:
            return None
        chunks.append(chunk)
        n -= len(chunk)
    return b"".join(chunks)


def read_message(sock: socket.socket) -> RawMessage | None:
    """The next message, its receipt stamped when its last byte arrived; None at the end."""
    header = _recv_exact(sock, HEADER_SIZE)
    if header is None:
        return None
    msg, body_size = parse_header(header)
    body = _recv_exact(sock, body_size) if body_size else b""
    if body is None:
        return None
    msg.received_s = time.time()
    msg.body = body
    return msg


def connect(host: str, port: int, timeout_s: float = 30.0) -> socket.socket:
    """A connection to the server, retried until it listens (at most ``timeout_s``)."""
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            sock = socket.create_connection((host, port), timeout=5.0)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(None)
            return sock
        except OSError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.05)


def receive(host: str, port: int, seconds: float | None = None) -> list[RawMessage]:
    """Every message until the server closes, ``stopped`` arrives, or ``seconds`` pass."""
    sock = connect(host, port)
    messages = []
    t_end = None if seconds is None else time.monotonic() + seconds
    try:
        while t_end is None or time.monotonic() < t_end:
            if t_end is not None:
                sock.settimeout(max(0.01, t_end - time.monotonic()))
            try:
                msg = read_message(sock)
            except TimeoutError:
                break
            if msg is None:
                break
            messages.append(msg)
            if msg.type == "STRING" and msg.device == "status":
                split_body(msg)
                if msg.metadata.get("status") == "stopped":
                    break
    finally:
        sock.close()
    return messages


def summarize(messages: list[RawMessage]) -> dict[str, np.ndarray]:
    """The arrays the benchmark needs, from the raw messages (decoding and CRC here)."""
    frames, sent, received, pos32, pos64, groups = [], [], [], [], [], []
    statuses, cameras = [], []
    counts: dict[str, int] = {}
    crc_failures = 0
    for msg in messages:
        if not msg.crc_ok():
            crc_failures += 1
            continue
        if not msg.content and msg.body:
            split_body(msg)
        key = f"{msg.type}:{msg.device}"
        counts[key] = counts.get(key, 0) + 1
        if msg.type != "POINT" or msg.device != "landmarks":
            continue
        points = decode_point(msg.content)
        frames.append(int(msg.metadata["frame"]))
        sent.append(msg.timestamp_s)
        received.append(msg.received_s)
        pos32.append([p["xyz"] for p in points])
        text = msg.metadata.get("positions_mm", "")
        pos64.append(np.array(text.split(","), dtype=np.float64).reshape(-1, 3) if text
                     else np.zeros((0, 3)))
        groups.append([p["group"] for p in points])
        statuses.append(msg.metadata.get("status", ""))
        cameras.append(msg.metadata.get("cameras_live", ""))
    L = max((len(p) for p in pos32), default=0)

    def pad(rows: list, fill: object, dtype: object) -> np.ndarray:
        out = np.full((len(rows), L, 3) if fill is np.nan else (len(rows), L), fill, dtype=dtype)
        for i, r in enumerate(rows):
            if len(r):
                out[i, :len(r)] = r
        return out

    return {
        "frame": np.array(frames, dtype=np.int64),
        "timestamp_s": np.array(sent, dtype=np.float64),
        "received_s": np.array(received, dtype=np.float64),
        "positions_f32": pad(pos32, np.nan, np.float64),
        "positions_mm": pad(pos64, np.nan, np.float64),
        "groups": pad(groups, "", "<U16"),
        "status": np.array(statuses, dtype="<U32"),
        "cameras_live": np.array(cameras, dtype="<U64"),
        "count_keys": np.array(sorted(counts), dtype="<U64"),
        "count_values": np.array([counts[k] for k in sorted(counts)], dtype=np.int64),
        "crc_failures": np.array(crc_failures),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--out", type=Path, required=True, help="output .npz")
    ap.add_argument("--seconds", type=float, default=None, help="stop after this long")
    args = ap.parse_args(argv)
    messages = receive(args.host, args.port, args.seconds)
    np.savez(args.out, **summarize(messages))
    return 0


if __name__ == "__main__":
    sys.exit(main())
