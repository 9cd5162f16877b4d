"""Live sources: the replay, OpenCV cameras' refusals, fault injection, grouping by time,
the growing recording and the pressure streams."""

from __future__ import annotations

import math
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from core.data import load_recording
from core.data.live_groups import FrameGroup, FrameGrouper
from core.data.live_recording import LiveRecording
from core.data.live_signals import (
    ReplaySignal,
    SerialSignal,
    SignalSource,
    StreamSignal,
    UdpSignal,
    open_signal,
    parse_sample,
)
from core.data.live_sources import (
    CameraDrop,
    OpenCVCameras,
    ReplaySource,
    SourceFrame,
    parse_camera_specs,
)
from core.errors import LiveError

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "standard"


@pytest.fixture(scope="module")
def sample():
    rec = load_recording(SAMPLE)
    yield rec
    rec.close()


# ---------------------------------------------------------------------------- drops, specs


@pytest.mark.parametrize("text, expected", [
    ("1@10:13", CameraDrop(1, 10.0, 13.0)),
    ("all@0:0.5", CameraDrop(None, 0.0, 0.5)),
    (" 2 @ 1.5 : 2 ", CameraDrop(2, 1.5, 2.0)),
])
def test_drop_parses(text: str, expected: CameraDrop) -> None:
    assert CameraDrop.parse(text, 3) == expected


@pytest.mark.parametrize("text, match", [
    ("1:10:13", "CAMERA@A:B"), ("x@1:2", "CAMERA@A:B"), ("1@3:2", "0 <= A < B"),
    ("1@2:2", "0 <= A < B"), ("3@1:2", "no camera 3"), ("1@nan:2", "CAMERA@A:B|0 <= A"),
])
def test_drop_refuses(text: str, match: str) -> None:
    with pytest.raises(LiveError, match=match):
        CameraDrop.parse(text, 3)


def test_drop_covers_its_span_only() -> None:
    d = CameraDrop(1, 10.0, 13.0)
    assert d.covers(1, 10.0) and d.covers(1, 12.99)
    assert not d.covers(1, 13.0) and not d.covers(1, 9.99) and not d.covers(0, 11.0)
    assert CameraDrop(None, 1, 2).covers(2, 1.5)


def test_camera_specs() -> None:
    assert parse_camera_specs(["0,1,2"]) == [0, 1, 2]
    assert parse_camera_specs(["0", "1,2"]) == [0, 1, 2]
    pipe = "v4l2src ! video/x-raw,width=640,height=480 ! videoconvert ! appsink"
    assert parse_camera_specs([pipe, "rtsp://cam/1", "2"]) == [pipe, "rtsp://cam/1", 2]
    with pytest.raises(LiveError, match="0 or more"):
        parse_camera_specs(["0,-1"])
    with pytest.raises(LiveError, match="name the cameras"):
        parse_camera_specs([""])


# ---------------------------------------------------------------------------- OpenCV cameras


def test_camera_that_does_not_open(tmp_path: Path) -> None:
    with pytest.raises(LiveError, match="camera URL .* does not open"):
        OpenCVCameras([str(tmp_path / "none.mp4")], [(640, 480)], 30.0)
    with pytest.raises(LiveError, match="2 camera\\(s\\) given, but the rig has 3"):
        OpenCVCameras([0, 1], [(640, 480)] * 3, 30.0)


def test_camera_of_the_wrong_size() -> None:
    with pytest.raises(LiveError, match="delivers 640x480 frames, but the rig calibrates it "
                                        "at 320x240"):
        OpenCVCameras([str(SAMPLE / "cam0.mp4")], [(320, 240)], 30.0)


def test_cameras_deliver_stamped_frames_in_their_threads() -> None:
    src = OpenCVCameras([str(SAMPLE / f"cam{c}.mp4") for c in range(3)], [(640, 480)] * 3,
                        30.0)
    got: list[SourceFrame] = []
    lock = threading.Lock()

    def deliver(f: SourceFrame) -> None:
        with lock:
            got.append(f)
            if len(got) >= 30:
                src._stop.set()

    t0 = time.time()
    src.start(deliver)
    deadline = time.monotonic() + 20
    while len(got) < 30 and time.monotonic() < deadline:
        time.sleep(0.01)
    src.stop()
    assert len(got) >= 30
    assert {f.camera for f in got} == {0, 1, 2}
    assert all(f.index is None and f.image.shape == (480, 640, 3) for f in got)
    assert all(f.capture_time_s >= t0 for f in got)
    for c in range(3):  # each camera's frames in order, the video's frames one by one
        mine = [f for f in got if f.camera == c]
        assert np.all(np.diff([f.capture_time_s for f in mine]) >= 0)


# ---------------------------------------------------------------------------- replay


def _collect(src: ReplaySource, timeout_s: float = 20.0) -> list[SourceFrame]:
    got: list[SourceFrame] = []
    lock = threading.Lock()
    ended = threading.Event()

    def deliver(f: SourceFrame) -> None:
        with lock:
            got.append(f)

    src.start(deliver, ended.set)
    assert ended.wait(timeout_s)
    src.stop()
    return got


def test_replay_releases_every_frame_with_its_index(sample) -> None:
    src = ReplaySource(sample, speed=30.0, stop=20)
    assert src.fps == pytest.approx(sample.fps * 30.0)
    got = _collect(src)
    assert src.finished
    for c in range(3):
        mine = [f for f in got if f.camera == c]
        assert [f.index for f in mine] == list(range(20))
        # stamped with its release instant (as a camera stamps its exposure), not with
        # when the thread woke
        np.testing.assert_allclose([f.capture_time_s for f in mine],
                                   src.start_time_s + np.arange(20) / src.fps, rtol=0,
                                   atol=1e-9)
        np.testing.assert_array_equal(mine[7].image, sample.image(c, 7))


def test_replay_drops_a_camera_over_a_span(sample) -> None:
    # camera 1 off for frames 6..11 (0.2 s .. 0.4 s at 30 fps), every camera for 15..16
    drops = [CameraDrop(1, 0.2, 0.4), CameraDrop(None, 15 / 30, 17 / 30)]
    src = ReplaySource(sample, speed=30.0, drops=drops, stop=20)
    got = _collect(src)
    idx = {c: [f.index for f in got if f.camera == c and f.image is not None]
           for c in range(3)}
    both = [k for k in range(20) if k not in (15, 16)]
    assert idx[0] == idx[2] == both
    assert idx[1] == [k for k in both if not 6 <= k < 12]
    assert src.dropped_frames == 6 + 3 * 2
    # a replay says which frames a camera has not, so grouping never waits on a clock
    said = {c: [f.index for f in got if f.camera == c] for c in range(3)}
    assert all(said[c] == list(range(20)) for c in range(3))


def test_grouping_a_replay_never_waits_on_a_clock() -> None:
    out = _Groups()
    g = FrameGrouper(2, 30.0, out, wait_s=math.inf)
    g._started_s = 0.0
    g.add(SourceFrame(0, 1.0, _img(0), 0), 1.0)
    g.emit_ready(1e9)  # camera 1 is late, however long: frame 0 waits for it
    assert out.groups == []
    g.add(SourceFrame(1, 1.0, None, 0), 1e9)  # camera 1 has no frame 0
    g.add(SourceFrame(0, 1.1, None, 1), 1e9)
    g.add(SourceFrame(1, 1.2, None, 1), 1e9)  # neither camera has frame 1
    g.emit_ready(1e9)
    assert [x.frame for x in out.groups] == [0, 1]
    assert out.groups[0].cameras_live == (True, False)
    assert out.groups[1].cameras_live == (False, False)
    assert out.groups[1].capture_time_s == 1.1


def test_replay_refuses_a_bad_speed(sample) -> None:
    with pytest.raises(LiveError, match="speed"):
        ReplaySource(sample, speed=0.0)


# ---------------------------------------------------------------------------- grouping


class _Groups:
    def __init__(self) -> None:
        self.groups: list[FrameGroup] = []

    def __call__(self, g: FrameGroup) -> None:
        self.groups.append(g)


def _img(v: int) -> np.ndarray:
    return np.full((2, 2, 3), v, np.uint8)


def test_grouping_by_index_in_slot_order() -> None:
    out = _Groups()
    g = FrameGrouper(3, 30.0, out, wait_s=0.05)
    t0 = 1000.0
    g._started_s = t0
    # camera 2 is late for frame 0; frame 1 arrives complete first
    for c in (0, 1):
        g.add(SourceFrame(c, t0 + 0.001 * c, _img(c), 0), t0)
    for c in range(3):
        g.add(SourceFrame(c, t0 + 0.034, _img(10 + c), 1), t0 + 0.034)
    g.emit_ready(t0 + 0.035)
    # camera 2 moved past frame 0: frame 0 goes out without it, then frame 1
    assert [x.frame for x in out.groups] == [0, 1]
    assert out.groups[0].cameras_live == (True, True, False)
    assert out.groups[0].capture_time_s == t0
    assert out.groups[1].cameras_live == (True, True, True)
    assert int(out.groups[1].images[2][0, 0, 0]) == 12
    g.add(SourceFrame(2, t0 + 0.036, _img(2), 0), t0 + 0.036)
    assert g.late == 1


def test_grouping_waits_for_a_silent_camera_then_goes_on() -> None:
    out = _Groups()
    g = FrameGrouper(3, 30.0, out, wait_s=0.05)
    t0 = 1000.0
    g._started_s = t0
    for c in (0, 2):
        g.add(SourceFrame(c, t0, _img(c), 0), t0)
    g.add(SourceFrame(1, t0 - 0.001, _img(1), 0), t0)
    g.emit_ready(t0)
    assert len(out.groups) == 1  # complete: out at once
    for c in (0, 2):
        g.add(SourceFrame(c, t0 + 0.033, _img(c), 1), t0 + 0.033)
    g.emit_ready(t0 + 0.04)
    assert len(out.groups) == 1  # camera 1 heard from 40 ms ago: still waited for
    g.emit_ready(t0 + 0.06)
    assert len(out.groups) == 2 and out.groups[1].cameras_live == (True, False, True)


def test_grouping_emits_empty_groups_when_every_camera_stopped() -> None:
    out = _Groups()
    g = FrameGrouper(2, 10.0, out, wait_s=0.05)
    t0 = 1000.0
    g._started_s = t0
    for c in range(2):
        g.add(SourceFrame(c, t0, _img(c), 0), t0)
    g.emit_ready(t0)
    g.emit_ready(t0 + 0.1 + 0.04)  # frame 1 due at +0.1: not yet overdue
    assert [x.frame for x in out.groups] == [0]
    g.emit_ready(t0 + 0.34)  # frames 1 and 2 overdue by more than 50 ms, 3 not yet
    assert [x.frame for x in out.groups] == [0, 1, 2]
    assert all(x.cameras_live == (False, False) for x in out.groups[1:])
    assert out.groups[2].capture_time_s == pytest.approx(t0 + 0.2)  # the due time
    for c in range(2):  # a camera back: its frame joins the next slot
        g.add(SourceFrame(c, t0 + 0.5, _img(c), 5), t0 + 0.5)
    g.emit_ready(t0 + 0.5)
    assert [x.frame for x in out.groups] == [0, 1, 2, 3, 4, 5]
    assert out.groups[-1].cameras_live == (True, True)


def test_grouping_by_capture_time_for_cameras() -> None:
    out = _Groups()
    g = FrameGrouper(2, 30.0, out, wait_s=0.05)
    t0 = 500.0
    g._started_s = t0
    rng = np.random.default_rng(3)
    for k in range(10):
        for c in range(2):
            t = t0 + k / 30.0 + rng.uniform(-0.008, 0.008) * (k > 0)
            g.add(SourceFrame(c, t, _img(k), None), t)
        g.emit_ready(t0 + k / 30.0 + 0.009)
    assert [x.frame for x in out.groups] == list(range(10))
    assert all(x.cameras_live == (True, True) for x in out.groups)
    assert [int(x.images[1][0, 0, 0]) for x in out.groups] == list(range(10))


def test_grouper_thread_and_end() -> None:
    out = _Groups()
    g = FrameGrouper(2, 100.0, out, wait_s=0.2)
    g.start()
    t = time.time()
    for k in range(5):
        for c in range(2):
            g.deliver(SourceFrame(c, t + k / 100, _img(k), k))
    g.deliver(SourceFrame(0, t + 0.05, _img(5), 5))  # camera 1 never sends frame 5
    g.end()
    assert g.done.wait(5.0)
    assert [x.frame for x in out.groups] == [0, 1, 2, 3, 4, 5]
    assert out.groups[5].cameras_live == (True, False)


# ---------------------------------------------------------------------------- the recording


def test_live_recording_grows(sample) -> None:
    rec = LiveRecording(sample.cameras, sample.fps, 10, markers=sample.markers)
    img = sample.images(0)
    assert rec.arrived == 0 and rec.frame_count == 10
    with pytest.raises(IndexError, match="has not arrived"):
        rec.image(0, 0)
    with pytest.raises(ValueError, match="frame 1 arrived, frame 0 was due"):
        rec.append(FrameGroup(1, 1.0, tuple(img)))
    assert rec.append(FrameGroup(0, 5.0, tuple(img)), 12.3456789)
    assert rec.append(FrameGroup(1, 5.04, (img[0], None, img[2])))
    np.testing.assert_array_equal(rec.image(2, 0), img[2])
    writeable = np.ascontiguousarray(img[0]).copy()  # a camera's frame is writeable
    assert rec.append(FrameGroup(2, 5.08, (writeable, None, img[2])))
    assert not any(im.flags.writeable for im in rec.images(2))  # one array type for the
    # tracker's compiled kernels, as a recording's frames
    black = rec.image(1, 1)
    assert black.shape == (480, 640, 3) and not black.any() and not black.flags.writeable
    assert rec.cameras_live[1].tolist() == [True, False, True]
    assert rec.signals.pressure_kpa[0] == 12.345679 and math.isnan(rec.signals.pressure_kpa[1])
    assert rec.signals.time_s[3] == round(3 / sample.fps, 6)
    assert rec.signals_until(1).has_pressure and rec.signals_until(1).frame.size == 1
    rec.release_before(1)
    with pytest.raises(IndexError, match="no longer kept"):
        rec.image(0, 0)
    assert rec.wait_for(3, 0.0) and not rec.wait_for(4, 0.01)


# ---------------------------------------------------------------------------- pressure


def test_parse_sample() -> None:
    assert parse_sample("1.5,12.25") == (1.5, 12.25)
    assert parse_sample(" 3 , -4e-1 \r") == (3.0, -0.4)
    for bad in ("", "1.5", "a,b", "1,2,3", "nan,1", "1,inf", "1;2"):
        assert parse_sample(bad) is None


def test_stream_counts_garbage_and_interpolates() -> None:
    s = StreamSignal()
    s.feed("10.0,1.0", 5000.0)  # sender's clock: +4990 s to the wall clock
    s.feed("garbage!", 5000.1)
    s.feed("10.5,2.0", 5000.5)
    s.feed("10.2,9.0", 5000.6)  # out of order
    s.feed("", 5000.7)  # an empty line is no garbage
    assert s.samples == 2 and s.garbage_lines == 2 and s.last_garbage == "10.2,9.0"
    assert s.value_for(0, 5000.25) == pytest.approx(1.5)
    assert s.value_for(0, 5009.0) == 2.0  # the last sample held
    assert s.value_for(0, 4000.0) == 1.0
    wall = StreamSignal()
    wall.feed(f"{1.7e9:.3f},3.0", 1.7e9 + 10)  # wall-clock times are taken as they are
    assert wall.value_for(0, 1.7e9) == 3.0
    assert math.isnan(StreamSignal().value_for(0, 1.0))


def test_udp_pressure_stream() -> None:
    src = UdpSignal("127.0.0.1", 0)
    src.start()
    try:
        host, port = src.address
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"0.0,10.0\n0.1,11.0\n", (host, port))
            s.sendto(b"\xff\xfe not a sample\n", (host, port))
        deadline = time.monotonic() + 5
        while (src.samples < 2 or src.garbage_lines < 1) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert src.samples == 2 and src.garbage_lines == 1
        with pytest.raises(LiveError, match="cannot listen there"):
            UdpSignal("127.0.0.1", port)
    finally:
        src.stop()


def serial_line() -> tuple[int, int, str]:
    """A pseudo-terminal: the fd a sender writes to, the other end's fd (to close) and its
    device (what a serial reader opens)."""
    pytest.importorskip("serial")
    import os

    sender, device = os.openpty()
    return sender, device, os.ttyname(device)


def test_serial_pressure_line() -> None:
    """A serial line (a pseudo-terminal here): samples in ``\\r\\n`` and ``\\n`` lines, a
    line split across two writes, garbage counted; a device that does not open is refused."""
    import os

    sender, other_end, device = serial_line()
    src = open_signal(f"serial:{device}@9600")
    assert isinstance(src, SerialSignal) and device in src.describe()
    src.start()
    try:
        os.write(sender, b"0.0,10.0\r\n0.1,1")
        time.sleep(0.05)
        os.write(sender, b"1.0\nPRESSURE=12 kPa\n0.2,12.0\n")
        deadline = time.monotonic() + 5
        while (src.samples < 3 or src.garbage_lines < 1) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert src.samples == 3 and src.garbage_lines == 1
        assert src.last_garbage == "PRESSURE=12 kPa"
        t0 = src._t[0]  # the sender's clock put on the wall clock at the first sample
        assert src.value_for(0, t0 + 0.15) == pytest.approx(11.5)
    finally:
        src.stop()
        os.close(sender)
        os.close(other_end)
    with pytest.raises(LiveError, match="does not open"):
        open_signal("serial:/dev/no-such-serial-line")


def test_open_signal_forms(sample) -> None:
    assert type(open_signal(None)) is SignalSource
    assert not open_signal("none").has_signal
    no_ecg = open_signal("none", "ECG")
    assert no_ecg.quantity == "ECG" and not no_ecg.has_signal
    with pytest.raises(ValueError, match="quantity must be one of"):
        SignalSource("ecg")
    for bad, match in (("tcp:1", "write udp:PORT"), ("udp:x", "write udp:PORT"),
                       ("udp:70000", "0..65535"), ("serial:/dev/x@fast", "baud")):
        with pytest.raises(LiveError, match=match):
            open_signal(bad)
    rp = ReplaySignal(sample)
    assert rp.has_signal and rp.value_for(3, 0.0) == sample.signals.pressure_kpa[3]
    assert math.isnan(rp.value_for(10_000, 0.0))


def test_stream_check_start() -> None:
    s = StreamSignal()
    for _ in range(3):
        s.feed("$GPGGA,garbage", 1.0)
    with pytest.raises(LiveError, match="not 'time_s,value'"):
        s.check_start(timeout_s=0.1)
    ok = StreamSignal()
    ok.feed("junk", 1.0)
    ok.feed("0.0,1.0", 1.0)
    ok.check_start(timeout_s=0.1)  # one sample is enough
    StreamSignal().check_start(timeout_s=0.05)  # a silent stream passes


def test_a_camera_that_fails_is_opened_again(tmp_path: Path) -> None:
    import cv2

    for k in range(3):  # an image-sequence "camera" of 3 frames, then it fails
        cv2.imwrite(str(tmp_path / f"f{k:03d}.png"), np.full((48, 64, 3), 40 * k, np.uint8))
    src = OpenCVCameras([str(tmp_path / "f%03d.png")], [(64, 48)], 30.0, retry_s=0.001,
                        reopen_after=3)
    got: list[SourceFrame] = []
    src.start(got.append)
    deadline = time.monotonic() + 10
    while len(got) < 6 and time.monotonic() < deadline:
        time.sleep(0.01)
    src.stop()
    # the sequence ended, the camera was opened again and delivered from its start again
    assert [int(f.image[0, 0, 0]) for f in got[:6]] == [0, 40, 80, 0, 40, 80]
    assert src.read_failures[0] >= 3
    said = list(src.notices)
    assert any("fails to deliver; it is opened again until it does" in n for n in said)
    assert any("delivers frames again" in n for n in said)


def test_frames_of_a_wrong_size_while_running_are_dropped_and_said(tmp_path: Path) -> None:
    import cv2

    cv2.imwrite(str(tmp_path / "f000.png"), np.zeros((48, 64, 3), np.uint8))
    src = OpenCVCameras([str(tmp_path / "f%03d.png")], [(64, 48)], 30.0, retry_s=0.001,
                        reopen_after=1000)
    src._caps[0].release()  # the camera's mode changes to 640x480 after its first frame
    src._caps[0] = cv2.VideoCapture(str(SAMPLE / "cam0.mp4"))
    got: list[SourceFrame] = []
    src.start(got.append)
    deadline = time.monotonic() + 10
    while src.wrong_size[0] < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    src.stop()
    assert len(got) == 1 and got[0].image.shape == (48, 64, 3)  # only the right-size one
    assert src.wrong_size[0] >= 3
    assert [n for n in src.notices if "sent a 640x480 frame" in n] == [
        "camera URL " + repr(str(tmp_path / "f%03d.png")) + " sent a 640x480 frame, the rig "
        "calibrates it at 64x48: such frames are dropped"]


def test_an_ecg_stream_averages_over_the_frame_interval() -> None:
    """A frame's ECG is the mean of the samples over its frame period up to its capture
    time (a narrow R wave sampled at 300 Hz is not missed at 30 fps); interpolated where no
    sample fell in it. Garbage is said to be no ECG sample."""
    s = StreamSignal("ECG", frame_period_s=1 / 30)
    t = 1.7e9 + np.arange(30) / 300.0  # wall-clock stamps, 0.1 s of samples
    v = np.zeros(30)
    v[13] = 1.2  # an R wave one sample wide
    for ti, vi in zip(t, v, strict=True):
        s.feed(f"{ti:.6f},{vi:.3f}", ti)
    frame_end = t[19] + 1e-6  # the frame (t[9], t[19]]: ten samples, one of them the R wave
    assert s.value_for(0, frame_end) == pytest.approx(0.12)
    assert s.value_for(0, t[-1] + 1.0) == 0.0  # after the last sample: held
    pressure = StreamSignal()  # the pressure is the interpolation at the capture time
    for ti, vi in zip(t, v, strict=True):
        pressure.feed(f"{ti:.6f},{vi:.3f}", ti)
    assert pressure.value_for(0, frame_end) == pytest.approx(0.0, abs=1e-3)
    bad = StreamSignal("ECG")
    for _ in range(3):
        bad.feed("junk", 1.0)
    with pytest.raises(LiveError, match="the ECG in mV"):
        bad.check_start(timeout_s=0.1)
