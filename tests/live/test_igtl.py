"""The OpenIGTLink server: what pyigtl's client and a raw-socket client (written from the
protocol, benchmarks/igtl_client.py) decode equals what was published; slow, late,
disconnecting and many clients never block publish() nor cost another client a frame."""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np
import pyigtl
import pytest

from core.errors import HeartTrackerError
from core.live.igtl import IgtlError, IgtlServer
from core.live.igtl_messages import landmarks_message, patch_message
from core.live.messages import LiveFrame
from tests.benchmark_kit import load_benchmark

raw = load_benchmark("igtl_client")


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0, what: str = "") -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what or pred}")


def make_frame(k: int, rng: np.random.Generator, L: int = 5, horizon: int = 0,
               t: float | None = None) -> LiveFrame:
    valid = rng.random(L) < 0.6
    return LiveFrame(
        frame=k, capture_time_s=time.time() if t is None else t,
        landmark_ids=np.arange(L, dtype=np.int64) * 3 + 1,
        positions_mm=rng.normal(0.0, 80.0, (L, 3)), sigma3_mm=rng.uniform(0.1, 2.0, L),
        valid=valid, ahead_mm=rng.normal(0.0, 80.0, (L, 3)) if horizon else None,
        horizon_frames=horizon, status="tracking" if valid.any() else "occluded",
        cameras_live=(True, False, True))


@pytest.fixture
def server():
    srv = IgtlServer(port=0)
    yield srv
    srv.close()


def _exact(text: str) -> np.ndarray:
    return np.array(text.split(","), dtype=np.float64).reshape(-1, 3)


def test_pyigtl_client_decodes_points_status_and_metadata(server: IgtlServer):
    rng = np.random.default_rng(0)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=server.port)
    try:
        wait_until(lambda: server.client_count == 1, what="pyigtl's client")
        fr = make_frame(41, rng, L=6, horizon=3)
        server.publish_status("tracking", "camera 2 stopped delivering")
        server.publish(fr)
        status = client.wait_for_message("status", timeout=10)
        points = client.wait_for_message("landmarks", timeout=10)
        ahead = client.wait_for_message("landmarks_ahead", timeout=10)
        assert status is not None and points is not None and ahead is not None
        assert status.string == "tracking: camera 2 stopped delivering"
        assert status.metadata == {"status": "tracking", "detail": "camera 2 stopped delivering"}

        assert points.header_version == 2
        assert points.names == [f"L{i}" for i in fr.landmark_ids]
        assert points.groups == ["estimate" if v else "predicted" for v in fr.valid]
        np.testing.assert_array_equal(np.array(points.positions),
                                      fr.positions_mm.astype(np.float32))
        np.testing.assert_array_equal(np.array(points.diameters),
                                      (2 * fr.sigma3_mm).astype(np.float32))
        assert points.metadata["frame"] == "41"
        assert points.metadata["cameras_live"] == "1,0,1"
        np.testing.assert_allclose(_exact(points.metadata["positions_mm"]), fr.positions_mm,
                                   rtol=0, atol=1e-6)
        assert abs(points.timestamp - fr.capture_time_s) < 1e-6
        np.testing.assert_array_equal(np.array(ahead.positions), fr.ahead_mm.astype(np.float32))
        assert ahead.metadata["horizon_frames"] == "3" and set(ahead.groups) == {"ahead"}

        # pyigtl 0.3.4 cannot decode POLYDATA: it must skip it whole and read on
        server.publish_patch(rng.normal(0, 10, (8, 3)), np.array([[0, 1, 2], [2, 3, 4]]))
        nxt = make_frame(42, rng, L=6)
        server.publish(nxt)
        got = None
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and (got is None or got.metadata["frame"] != "42"):
            got = client.wait_for_message("landmarks", timeout=1) or got
        assert got is not None and got.metadata["frame"] == "42"
        np.testing.assert_array_equal(np.array(got.positions),
                                      nxt.positions_mm.astype(np.float32))
    finally:
        client.stop()


def test_raw_client_decodes_every_message_by_the_protocol(server: IgtlServer):
    rng = np.random.default_rng(1)
    sock = raw.connect("127.0.0.1", server.port)
    try:
        wait_until(lambda: server.client_count == 1)
        fr = make_frame(7, rng, L=9, horizon=2)
        verts = rng.normal(0, 30, (12, 3))
        faces = rng.integers(0, 12, (15, 3))
        server.publish_status("occluded", "no landmark measured")
        server.publish(fr)
        server.publish_patch(verts, faces)
        msgs = [raw.read_message(sock) for _ in range(4)]
    finally:
        sock.close()
    assert all(m is not None for m in msgs)
    for m in msgs:
        assert m.crc_ok(), f"{m.type} {m.device}: CRC-64 does not match its body"
        assert m.header_version == 2
        raw.split_body(m)
        assert m.message_id == 0
        # metadata entries in sorted key order (what the C++ library reads back intact)
        assert list(m.metadata) == sorted(m.metadata)
    status, points, ahead, patch = msgs
    assert (status.type, status.device) == ("STRING", "status")
    assert raw.decode_string(status.content) == "occluded: no landmark measured"

    assert (points.type, points.device) == ("POINT", "landmarks")
    decoded = raw.decode_point(points.content)
    assert [p["name"] for p in decoded] == [f"L{i}" for i in fr.landmark_ids]
    assert [p["group"] for p in decoded] == ["estimate" if v else "predicted" for v in fr.valid]
    np.testing.assert_array_equal(np.array([p["xyz"] for p in decoded]),
                                  fr.positions_mm.astype(np.float32))
    np.testing.assert_array_equal(np.array([p["diameter"] for p in decoded]),
                                  (2 * fr.sigma3_mm).astype(np.float32))
    assert {p["rgba"][3] for p in decoded} == {255}
    assert points.metadata["frame"] == "7" and points.metadata["status"] == fr.status
    np.testing.assert_allclose(_exact(points.metadata["positions_mm"]), fr.positions_mm,
                               rtol=0, atol=1e-6)
    assert abs(points.timestamp_s - fr.capture_time_s) < 1e-6

    assert (ahead.type, ahead.device) == ("POINT", "landmarks_ahead")
    np.testing.assert_allclose(_exact(ahead.metadata["positions_mm"]), fr.ahead_mm,
                               rtol=0, atol=1e-6)
    assert ahead.metadata["horizon_frames"] == "2"

    assert (patch.type, patch.device) == ("POLYDATA", "patch")
    pts, tri = raw.decode_polydata(patch.content)
    np.testing.assert_array_equal(pts, verts.astype(np.float32))
    np.testing.assert_array_equal(tri, faces)


def test_crc_and_timestamp_agree_with_pyigtl():
    rng = np.random.default_rng(2)
    data = rng.integers(0, 256, 3000, dtype=np.uint8).tobytes()
    assert raw.crc64(data) == pyigtl.messages.CRC64(data)
    t = 1_790_000_000.123456789
    fr = make_frame(0, rng, t=t)
    msg, _ = raw.parse_header(landmarks_message(fr)[:raw.HEADER_SIZE])
    assert msg.timestamp_s == pytest.approx(t, abs=1e-6)


def test_points_without_an_estimate_are_left_out_and_an_empty_frame_is_valid():
    rng = np.random.default_rng(3)
    fr = make_frame(3, rng, L=4)
    fr.positions_mm[1] = np.nan
    body = landmarks_message(fr)
    msg, size = raw.parse_header(body[:raw.HEADER_SIZE])
    msg.body = body[raw.HEADER_SIZE:]
    assert size == len(msg.body) and msg.crc_ok()
    raw.split_body(msg)
    assert [p["name"] for p in raw.decode_point(msg.content)] == ["L1", "L7", "L10"]
    assert _exact(msg.metadata["positions_mm"]).shape == (3, 3)

    empty = LiveFrame(frame=4, capture_time_s=time.time(), landmark_ids=np.zeros(0, np.int64),
                      positions_mm=np.zeros((0, 3)), sigma3_mm=np.zeros(0),
                      valid=np.zeros(0, bool), ahead_mm=None, horizon_frames=0,
                      status="initializing", cameras_live=(True, True, True))
    body = landmarks_message(empty)
    msg, _ = raw.parse_header(body[:raw.HEADER_SIZE])
    msg.body = body[raw.HEADER_SIZE:]
    raw.split_body(msg)
    assert msg.type == "POINT" and raw.decode_point(msg.content) == []
    assert msg.metadata["frame"] == "4" and msg.metadata["positions_mm"] == ""


def test_a_malformed_frame_or_patch_is_refused_in_the_caller(server: IgtlServer):
    rng = np.random.default_rng(4)
    fr = make_frame(0, rng, L=3)
    bad = LiveFrame(**{**fr.__dict__, "sigma3_mm": np.ones(4)})
    with pytest.raises(ValueError, match="sigma3_mm"):
        server.publish(bad)
    with pytest.raises(ValueError, match="faces index"):
        patch_message(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="vertices_mm"):
        patch_message(np.zeros((3, 2)), np.array([[0, 1, 2]]))


def test_a_late_client_gets_the_current_status_and_patch_then_new_frames(server: IgtlServer):
    rng = np.random.default_rng(5)
    server.publish_status("initializing")
    server.publish_status("tracking", "3 cameras")
    server.publish_status("tracking", "3 cameras")  # an exact repeat is not sent again
    server.publish_patch(rng.normal(0, 10, (4, 3)), np.array([[0, 1, 2], [1, 2, 3]]))
    for k in range(5):
        server.publish(make_frame(k, rng))
    sock = raw.connect("127.0.0.1", server.port)
    try:
        wait_until(lambda: server.client_count == 1)
        server.publish(make_frame(5, rng))
        msgs = [raw.read_message(sock) for _ in range(3)]
    finally:
        sock.close()
    for m in msgs:
        raw.split_body(m)
    assert [(m.type, m.device) for m in msgs] == [
        ("STRING", "status"), ("POLYDATA", "patch"), ("POINT", "landmarks")]
    assert raw.decode_string(msgs[0].content) == "tracking: 3 cameras"
    assert msgs[2].metadata["frame"] == "5"


class _Reader(threading.Thread):
    """Reads one socket to its end in the background, keeping the landmarks' frame indices."""

    def __init__(self, sock: socket.socket, check_crc: bool = True) -> None:
        super().__init__(daemon=True)
        self.sock = sock
        self.check_crc = check_crc
        self.frames: list[int] = []
        self.types: list[str] = []
        self.crc_failures = 0

    def run(self) -> None:
        try:
            while (m := raw.read_message(self.sock)) is not None:
                if self.check_crc and not m.crc_ok():
                    self.crc_failures += 1
                raw.split_body(m)
                self.types.append(f"{m.type}:{m.device}")
                if m.device == "landmarks":
                    self.frames.append(int(m.metadata["frame"]))
        except OSError:
            pass


def test_a_client_that_never_reads_neither_blocks_publish_nor_costs_another_a_frame():
    rng = np.random.default_rng(6)
    n, L = 150, 300  # ~60 kB a frame: 9 MB, far beyond the kernel's socket buffers
    with IgtlServer(port=0, max_backlog_messages=4) as srv:
        slow = socket.socket()
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.connect(("127.0.0.1", srv.port))
        good = _Reader(raw.connect("127.0.0.1", srv.port), check_crc=False)  # pure Python: slow
        good.start()
        wait_until(lambda: srv.client_count == 2)
        srv.publish_status("tracking")
        frames = [make_frame(k, rng, L=L) for k in range(n)]

        def feed() -> None:
            for k, fr in enumerate(frames):
                srv.publish(fr)  # in lockstep with the good client: it can lose nothing
                wait_until(lambda k=k: len(good.frames) > k, what=f"frame {k}")

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        feeder.join(timeout=60)
        blocked = feeder.is_alive()
        if blocked:
            slow.close()  # unblock the server, so that the test fails instead of hanging
        assert not blocked, "publish() blocked on the client that never reads"
        assert good.frames == list(range(n))
        assert srv.stats().dropped_messages > 0

        # the slow client, reading at last, finds a framed stream that skipped to the newest
        slow_reader = _Reader(slow)
        slow_reader.start()
        wait_until(lambda: slow_reader.frames[-1:] == [n - 1], what="the newest frame")
        assert slow_reader.crc_failures == 0
        assert slow_reader.frames == sorted(set(slow_reader.frames))
        assert len(slow_reader.frames) < n
        assert slow_reader.types.count("STRING:status") >= 2  # re-sent after each drop
    slow.close()
    good.sock.close()


def test_clients_that_disconnect_or_reset_leave_the_others_untouched(server: IgtlServer):
    rng = np.random.default_rng(7)
    keeper = _Reader(raw.connect("127.0.0.1", server.port))
    keeper.start()
    leavers = [raw.connect("127.0.0.1", server.port) for _ in range(2)]
    wait_until(lambda: server.client_count == 3)
    for k in range(40):
        server.publish(make_frame(k, rng))
        if k == 10:
            leavers[0].close()  # an orderly close
        if k == 20:  # a reset (a crashed client): SO_LINGER 0 sends RST
            leavers[1].setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            leavers[1].close()
        wait_until(lambda k=k: len(keeper.frames) > k)
    wait_until(lambda: server.client_count == 1, what="the leavers to be dropped")
    assert keeper.frames == list(range(40))
    keeper.sock.close()


def test_ten_clients_at_once_each_get_every_frame():
    rng = np.random.default_rng(8)
    # a backlog long enough for the whole run: the readers (Python, CRC in pure Python) may
    # lag on a loaded machine, and must still get every frame
    with IgtlServer(port=0, max_backlog_messages=1000) as server:
        readers = [_Reader(raw.connect("127.0.0.1", server.port)) for _ in range(10)]
        for r in readers:
            r.start()
        wait_until(lambda: server.client_count == 10)
        n = 60
        for k in range(n):
            server.publish(make_frame(k, rng, L=26, horizon=3))
            time.sleep(0.002)
        server.publish_status("stopped")  # the last message
        wait_until(lambda: all(r.types[-1:] == ["STRING:status"] for r in readers),
                   timeout_s=60, what="every client's last message")
        for r in readers:
            assert r.frames == list(range(n)) and r.crc_failures == 0
            assert r.types.count("POINT:landmarks_ahead") == n
            r.sock.close()
        assert server.stats().dropped_messages == 0


@pytest.mark.parametrize("port", [70000, -1, "18944", True, 1.5])
def test_a_port_out_of_range_fails_at_once(port):
    with pytest.raises(IgtlError, match=r"0\.\.65535") as e:
        IgtlServer(port=port)
    assert isinstance(e.value, HeartTrackerError) and "\n" not in str(e.value)


def test_a_port_in_use_or_an_address_not_of_this_machine_fails_at_once():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(IgtlError, match="in use"):
            IgtlServer(port=port)
    with pytest.raises(IgtlError, match="not an address of this machine"):
        IgtlServer(host="192.0.2.1", port=0)  # TEST-NET-1: never this machine's
    with pytest.raises(IgtlError, match="not an address"):
        IgtlServer(host="no-such-host.invalid", port=0)
    with pytest.raises(IgtlError, match="give an address"):
        IgtlServer(host="", port=0)


def test_listens_on_loopback_by_default_and_closes_cleanly():
    srv = IgtlServer(port=0)
    assert srv.host == "127.0.0.1"
    sock = raw.connect("127.0.0.1", srv.port)
    wait_until(lambda: srv.client_count == 1)
    srv.close()
    srv.close()  # idempotent
    srv.publish(make_frame(0, np.random.default_rng(9)))  # after close: nothing, no error
    assert raw.read_message(sock) is None  # the server closed the connection
    sock.close()
    with IgtlServer(port=srv.port):  # the port is free again
        pass


def test_point_messages_are_byte_for_byte_what_pyigtl_writes():
    rng = np.random.default_rng(10)
    fr = make_frame(12, rng, L=7, horizon=2)
    fr.sigma3_mm[2] = np.nan  # no covariance: diameter 0
    ours = landmarks_message(fr)
    ref = pyigtl.PointMessage(
        positions=fr.positions_mm, names=[f"L{i}" for i in fr.landmark_ids],
        groups=["estimate" if v else "predicted" for v in fr.valid],
        rgba_colors=[(40, 200, 90, 255) if v else (245, 150, 30, 255) for v in fr.valid],
        diameters=[0.0 if not np.isfinite(s) else 2 * s for s in fr.sigma3_mm],
        timestamp=fr.capture_time_s, device_name="landmarks")
    ref.header_version = 2
    ref.metadata = {
        "cameras_live": "1,0,1", "frame": "12",
        "positions_mm": ",".join(repr(float(x)) for x in fr.positions_mm.ravel()),
        "status": fr.status}
    # the exact-positions text may spell a float differently; the rest must be identical
    parsed, _ = raw.parse_header(ours[:raw.HEADER_SIZE])
    parsed.body = ours[raw.HEADER_SIZE:]
    raw.split_body(parsed)
    np.testing.assert_array_equal(_exact(parsed.metadata["positions_mm"]), fr.positions_mm)
    ref.metadata["positions_mm"] = parsed.metadata["positions_mm"]
    assert ours == ref.pack()
