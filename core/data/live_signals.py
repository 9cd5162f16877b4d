"""Live signal sources, the pressure's and the ECG's: a serial line or a UDP stream of
``time_s,value`` lines, or a replayed recording's signal.

Each line of a stream is ``time_s,value``: the sample's time in seconds and the value, the
pressure in kPa or the ECG in mV (decimal numbers; ``\\r\\n`` or ``\\n``). ``time_s`` is the
sender's clock: a value above 1e9 is taken as wall-clock time (``time.time()``, the frames'
clock); a smaller one as seconds of the sender's own clock, put on the wall clock by the
arrival time of the first sample (the stream's latency is then taken as constant). A line
that is not of that form, or whose numbers are not finite, is garbage: it is counted
(:attr:`garbage_lines`, with the last one kept for the message) and skipped; tracking
carries on.

A frame's pressure (:meth:`SignalSource.value_for`) is the samples' linear interpolation at
the frame's capture time, the last sample held after it (a sample that has not arrived yet
is not waited for), rounded to 6 decimals as ``signals.csv`` keeps it (so that a recorded
run tracks offline to the same numbers). A frame's ECG is the mean of the samples over the
frame's interval (the frame period up to its capture time), as the recording format asks
(a narrow R wave is not missed at camera frame rates); the interpolation where none fell in
it.

``pyserial`` is needed for a serial line only, and imported only then.
"""

from __future__ import annotations

import math
import re
import socket
import threading
from collections import deque
from collections.abc import Iterator

import numpy as np

from core.data.recording import Recording
from core.errors import LiveError

QUANTITIES = ("pressure", "ECG")
"""What a source delivers: the pressure in kPa or the ECG in mV."""
WALL_CLOCK_AFTER_S = 1e9
"""A sample time above this is wall-clock time (s since the epoch), else the sender's own."""
SAMPLES_KEPT = 4096
"""Samples kept for interpolation (over two minutes at 30 samples/s)."""
_LINE = re.compile(r"\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*,\s*"
                   r"([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*")


def parse_sample(line: str) -> tuple[float, float] | None:
    """``(time_s, value)`` of one ``time_s,value`` line, or None for garbage."""
    m = _LINE.fullmatch(line)
    if m is None:
        return None
    t, v = float(m.group(1)), float(m.group(2))
    if not (math.isfinite(t) and math.isfinite(v)):
        return None
    return t, v


class SignalSource:
    """Base class: no signal. Without a pressure the tracker runs on the latent load;
    without an ECG the latent load finds the beat in the motion alone."""

    kind = "none"
    has_signal = False
    """Whether the source delivers its quantity (a replayed recording may lack it)."""

    def __init__(self, quantity: str = "pressure") -> None:
        """``quantity``: "pressure" (kPa) or "ECG" (mV)."""
        if quantity not in QUANTITIES:
            raise ValueError(f"quantity must be one of {QUANTITIES}, got {quantity!r}")
        self.quantity = quantity
        self.garbage_lines = 0
        self.last_garbage = ""
        self.samples = 0
        self.started = False

    def start(self) -> None:
        self.started = True

    def stop(self) -> None:
        pass

    def value_for(self, frame: int, capture_time_s: float) -> float:
        """The signal's value for one frame, kPa or mV (NaN: none)."""
        return math.nan

    def describe(self) -> str:
        return "no pressure (the latent load)" if self.quantity == "pressure" else "no ECG"


class ReplaySignal(SignalSource):
    """A replayed recording's own pressure samples (or, with ``quantity="ECG"``, its ECG
    samples), by frame index."""

    kind = "replay"

    def __init__(self, recording: Recording, quantity: str = "pressure") -> None:
        super().__init__(quantity)
        sig = recording.signals
        if quantity == "ECG":
            self._p = (np.full(sig.frame.size, np.nan) if sig.ecg_mv is None
                       else np.asarray(sig.ecg_mv, np.float64))
            self.has_signal = sig.has_ecg
        else:
            self._p = np.asarray(sig.pressure_kpa, np.float64)
            self.has_signal = sig.has_pressure

    def value_for(self, frame: int, capture_time_s: float) -> float:
        if not 0 <= frame < self._p.size:
            return math.nan
        return float(self._p[frame])

    def describe(self) -> str:
        if not self.has_signal:
            return super().describe()
        return f"the recording's {self.quantity}"


class StreamSignal(SignalSource):
    """``time_s,value`` lines read in a thread (see the module docstring); a subclass opens
    the stream (:meth:`_lines`)."""

    kind = "stream"
    has_signal = True

    def __init__(self, quantity: str = "pressure", frame_period_s: float = 0.0) -> None:
        """``quantity``: "pressure" (kPa; a frame's value interpolated at its capture time)
        or "ECG" (mV; a frame's value the mean over its ``frame_period_s``)."""
        super().__init__(quantity)
        self.frame_period_s = float(frame_period_s) if quantity == "ECG" else 0.0
        self._t: deque[float] = deque(maxlen=SAMPLES_KEPT)
        self._v: deque[float] = deque(maxlen=SAMPLES_KEPT)
        self._offset_s = math.nan
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.started = True
        self._thread = threading.Thread(target=self._run, name=f"live-{self.quantity}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:  # its reads time out: it sees the stop, then the
            self._thread.join(timeout=2.0)  # stream is closed (not under a read)
        self._close()

    def check_start(self, timeout_s: float = 2.0, garbage_limit: int = 3) -> None:
        """Wait up to ``timeout_s`` for the stream's first lines (after :meth:`start`):
        refuse a stream that sends only garbage. A silent stream passes (the runner says so
        later: a sender may start after the tracker).

        Raises
        ------
        LiveError
            ``garbage_limit`` lines arrived and none was a ``time_s,value`` sample.
        """
        import time

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.samples:
                return
            if self.garbage_lines >= garbage_limit:
                what = "the pressure in kPa" if self.quantity == "pressure" else "the ECG in mV"
                raise LiveError(f"{self.describe()}: the stream sends lines that are not "
                                f"'time_s,value' (e.g. {self.last_garbage!r}); send the "
                                f"sample time in seconds and {what}, one pair a line")
            time.sleep(0.02)

    def feed(self, line: str, arrival_s: float) -> None:
        """One line of the stream, arrived at ``arrival_s`` (wall clock)."""
        got = parse_sample(line)
        if got is None:
            if line.strip():
                self.garbage_lines += 1
                self.last_garbage = line.strip()[:60]
            return
        t, v = got
        with self._lock:
            if math.isnan(self._offset_s):
                self._offset_s = 0.0 if t > WALL_CLOCK_AFTER_S else arrival_s - t
            tw = t + self._offset_s
            if self._t and tw <= self._t[-1]:
                self.garbage_lines += 1  # out of order: not a usable sample
                self.last_garbage = line.strip()[:60]
                return
            self._t.append(tw)
            self._v.append(v)
            self.samples += 1

    def value_for(self, frame: int, capture_time_s: float) -> float:
        with self._lock:
            if not self._t:
                return math.nan
            t = np.fromiter(self._t, np.float64)
            v = np.fromiter(self._v, np.float64)
        if self.frame_period_s > 0:  # the mean over the frame's interval
            inside = (t > capture_time_s - self.frame_period_s) & (t <= capture_time_s)
            if inside.any():
                return round(float(v[inside].mean()), 6)
        return round(float(np.interp(capture_time_s, t, v)), 6)

    def _run(self) -> None:
        import time

        try:
            for line in self._lines():
                if self._stop.is_set():
                    break
                self.feed(line, time.time())
        except OSError:
            pass  # the stream closed: the last sample is held

    def _lines(self) -> Iterator[str]:
        raise NotImplementedError

    def describe(self) -> str:
        return f"the {self.quantity} stream"

    def _close(self) -> None:
        pass


class UdpSignal(StreamSignal):
    """``time_s,value`` lines in UDP datagrams (one or more lines each) on ``host:port``.

    Raises
    ------
    LiveError
        The address cannot be bound (in use, not this machine's, out of range).
    """

    kind = "udp"

    def __init__(self, host: str, port: int, quantity: str = "pressure",
                 frame_period_s: float = 0.0) -> None:
        super().__init__(quantity, frame_period_s)
        opt = _option(quantity)
        if not 0 <= port <= 65535:
            raise LiveError(f"{opt} udp:{host}:{port}: a port lies in 0..65535")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            raise LiveError(f"{opt} udp:{host}:{port}: cannot listen there "
                            f"({e.strerror})") from None
        self.sock.settimeout(0.2)
        self.address = self.sock.getsockname()

    def _lines(self) -> Iterator[str]:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            yield from data.decode("utf-8", "replace").splitlines()

    def _close(self) -> None:
        self.sock.close()

    def describe(self) -> str:
        return f"{self.quantity} from UDP {self.address[0]}:{self.address[1]}"


class SerialSignal(StreamSignal):
    """``time_s,value`` lines on a serial line (``pyserial``).

    Raises
    ------
    LiveError
        pyserial is not installed, or the port does not open.
    """

    kind = "serial"

    def __init__(self, device: str, baud: int = 115200, quantity: str = "pressure",
                 frame_period_s: float = 0.0) -> None:
        super().__init__(quantity, frame_period_s)
        opt = _option(quantity)
        try:
            import serial  # type: ignore[import-not-found,import-untyped]
        except ImportError:
            raise LiveError(f"{opt} serial:{device}: reading a serial line needs the "
                            "pyserial package (pip install pyserial)") from None
        try:
            self.port = serial.Serial(device, baud, timeout=0.2)
        except (serial.SerialException, ValueError, OSError) as e:
            raise LiveError(f"{opt} serial:{device}: does not open ({e})") from None
        self.device = device

    def _lines(self) -> Iterator[str]:
        buf = b""
        while not self._stop.is_set():
            buf += self.port.read(256)
            *lines, buf = buf.split(b"\n")
            for raw in lines:
                yield raw.decode("utf-8", "replace")

    def _close(self) -> None:
        self.port.close()

    def describe(self) -> str:
        return f"{self.quantity} from serial line {self.device}"


def _option(quantity: str) -> str:
    return "--ecg" if quantity == "ECG" else "--pressure"


def open_signal(spec: str | None, quantity: str = "pressure", frame_period_s: float = 0.0
                  ) -> SignalSource:
    """The source ``--pressure`` (or, with ``quantity="ECG"``, ``--ecg``) names:
    ``udp:PORT``, ``udp:HOST:PORT``, ``serial:DEVICE[@BAUD]``, ``none`` (or None).
    ``frame_period_s``: an ECG frame's interval (see the module docstring).

    Raises
    ------
    LiveError
        An unknown form, or a source that cannot be opened.
    """
    opt = _option(quantity)
    if spec is None or spec == "none":
        return SignalSource(quantity)
    kind, _, rest = spec.partition(":")
    if kind == "udp":
        host, _, port = rest.rpartition(":")
        try:
            p = int(port)
        except ValueError:
            raise LiveError(f"{opt} {spec!r}: write udp:PORT or udp:HOST:PORT") from None
        return UdpSignal(host or "127.0.0.1", p, quantity, frame_period_s)
    if kind == "serial" and rest:
        dev, _, baud = rest.partition("@")
        try:
            b = int(baud) if baud else 115200
        except ValueError:
            raise LiveError(f"{opt} {spec!r}: the baud rate must be an integer") from None
        return SerialSignal(dev, b, quantity, frame_period_s)
    raise LiveError(f"{opt} {spec!r}: write udp:PORT, udp:HOST:PORT, serial:DEVICE[@BAUD] "
                    "or none")
