"""An OpenIGTLink server that streams every tracked frame to robots and to 3D Slicer.

:class:`IgtlServer` is a :class:`~core.live.messages.FrameSink`: the live runner hands it each
tracked frame, each status change and, about once a second, the patch; it sends them, as the
messages of :mod:`core.live.igtl_messages`, to every connected client (OpenIGTLink clients
connect to the server; 3D Slicer's OpenIGTLinkIF connector in client mode, a robot's
controller).

Why a server of its own, and not pyigtl's ``OpenIGTLinkServer`` (pyigtl 0.3.4): that one
serves one client at a time, shares a single outgoing queue between its connections, sends
with a blocking ``sendall`` (a client that stops reading stalls it), and replaces the
process's SIGINT and SIGTERM handlers. The messages are pyigtl's (see
:mod:`core.live.igtl_messages`).

How it never stalls tracking:

- Each call encodes its message once, in the caller's thread, and offers the bytes to every
  client with a non-blocking ``send`` (``landmarks`` before ``landmarks_ahead`` is encoded):
  no thread hand-over (and its wait for the GIL) between the tracker and the socket, and
  nothing that can block.
- What a client's socket does not take at once waits in that client's own backlog, which the
  server's thread sends as the socket drains. A backlog longer than ``max_backlog_messages``
  is dropped whole (the message already half-sent is finished, so the stream stays framed)
  and the current status is queued again, so a slow client skips to the newest frame and
  never holds a stale status; it never delays another client, nor the runner.
- A client that connects late gets the current status and the latest patch first, then the
  frames from then on; a client that disconnects (or whose socket fails) is dropped.
- Bytes a client sends (queries, its own messages) are read and discarded.

Listens on 127.0.0.1 unless asked for another address; a port that is taken or out of range
fails at once, in the constructor, with one line (:class:`IgtlError`).
"""

from __future__ import annotations

import errno
import selectors
import socket
import threading
from collections import deque
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np

from core.errors import HeartTrackerError
from core.live.igtl_messages import (
    ahead_message,
    landmarks_message,
    patch_message,
    status_message,
)
from core.live.messages import LiveFrame, LiveStatus

DEFAULT_PORT = 18944
"""OpenIGTLink's registered port."""

_SEND_BUFFER_BYTES = 64 * 1024
"""Each client socket's kernel send buffer: small, so that a slow client's backlog builds up
where the server drops it, not in the kernel, where it would only grow stale."""


class IgtlError(HeartTrackerError):
    """The OpenIGTLink server cannot listen where it was asked to."""


@dataclass(frozen=True)
class IgtlStats:
    """What the server has done so far.

    Attributes
    ----------
    clients : int
        Clients connected now.
    frames_published : int
        Frames handed to :meth:`IgtlServer.publish`.
    dropped_messages : int
        Messages dropped from slow clients' backlogs, over all clients so far.
    refused_clients : int
        Connections refused because ``max_clients`` were connected.
    """

    clients: int
    frames_published: int
    dropped_messages: int
    refused_clients: int


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    peer: str
    backlog: deque[memoryview] = field(default_factory=deque)
    head_sent: int = 0  # bytes of backlog[0] already sent
    dropped: int = 0
    dead: bool = False
    events: int = selectors.EVENT_READ


def _listen(host: str, port: int) -> socket.socket:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise IgtlError(f"OpenIGTLink port {port!r}: a port lies in 0..65535 (0: any free "
                        "port)")
    if not isinstance(host, str) or not host.strip("[] "):
        raise IgtlError(f"OpenIGTLink host {host!r}: give an address (127.0.0.1 for this "
                        "machine only, 0.0.0.0 for every network)")
    bare = host.strip().strip("[]")
    try:
        infos = socket.getaddrinfo(bare, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise IgtlError(f"OpenIGTLink host {host!r}: not an address of this machine "
                        f"({e})") from None
    family, _, _, _, sockaddr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        # SO_REUSEADDR lets a restarted server take its port while old connections linger
        # in TIME_WAIT; on Linux it still refuses a port another socket listens on.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(sockaddr)
        sock.listen(16)
    except OSError as e:
        sock.close()
        if e.errno == errno.EADDRINUSE:
            raise IgtlError(f"OpenIGTLink port {port} on {host} is in use (another server, "
                            "or another heart-tracker live?): choose another port, or 0 "
                            "for any free one") from None
        if e.errno == errno.EACCES:
            raise IgtlError(f"OpenIGTLink port {port}: permission denied (ports below 1024 "
                            "need privileges): choose one from 1024 up") from None
        if e.errno == errno.EADDRNOTAVAIL:
            raise IgtlError(f"OpenIGTLink host {host!r}: not an address of this machine; "
                            "use 127.0.0.1 for this machine only or 0.0.0.0 for every "
                            "network") from None
        raise IgtlError(f"OpenIGTLink server cannot listen on {host}:{port} "
                        f"({e.strerror})") from None
    sock.setblocking(False)
    return sock


class IgtlServer:
    """An OpenIGTLink server for the live runner's frames (a :class:`FrameSink`).

    Parameters
    ----------
    host : str
        The address to listen on: ``127.0.0.1`` (this machine only) unless the user asks
        for another (``0.0.0.0`` for every network).
    port : int
        The TCP port, 0..65535; 0 asks the OS for a free one (read :attr:`port`).
    max_clients : int, keyword-only
        Connections beyond this many are closed at once.
    max_backlog_messages : int, keyword-only
        A client whose unsent backlog would exceed this many messages has it dropped (30:
        a second of frames at 30 fps, half a second with ``landmarks_ahead``).

    Raises
    ------
    IgtlError
        For a port out of range or in use, or an address that is not this machine's.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 max_clients: int = 32, max_backlog_messages: int = 30) -> None:
        if max_clients < 1 or max_backlog_messages < 1:
            raise ValueError("max_clients and max_backlog_messages must be at least 1")
        self._listener = _listen(host, port)
        self._host = host
        self._port = int(self._listener.getsockname()[1])
        self._max_clients = int(max_clients)
        self._max_backlog = int(max_backlog_messages)
        self._lock = threading.Lock()
        self._clients: list[_Client] = []
        self._last_status: memoryview | None = None
        self._last_patch: memoryview | None = None
        self._last_status_key: tuple[str, str] | None = None
        self._frames = 0
        self._dropped = 0
        self._refused = 0
        self._closed = False
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, "listen")
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._serve, name="igtl-server", daemon=True)
        self._thread.start()

    # -- what the runner calls ---------------------------------------------------------

    @property
    def host(self) -> str:
        """The address the server listens on."""
        return self._host

    @property
    def port(self) -> int:
        """The port the server listens on (the OS's choice when asked for 0)."""
        return self._port

    def publish(self, frame: LiveFrame) -> None:
        """Send one tracked frame: ``landmarks``, and ``landmarks_ahead`` with a horizon.

        Raises ValueError for a frame whose arrays disagree in shape."""
        points = memoryview(landmarks_message(frame))
        with self._lock:
            if self._closed:
                return
            self._frames += 1
            self._broadcast([points])
        ahead = ahead_message(frame)  # encoded once ``landmarks`` is on its way
        if ahead is not None:
            with self._lock:
                if not self._closed:
                    self._broadcast([memoryview(ahead)])

    def publish_status(self, status: LiveStatus, detail: str = "") -> None:
        """Send the ``status`` STRING (an exact repeat of the last one is not sent again)."""
        if (status, detail) == self._last_status_key:
            return
        message = memoryview(status_message(status, detail))
        with self._lock:
            if self._closed:
                return
            self._last_status_key = (status, detail)
            self._last_status = message
            self._broadcast([message])

    def publish_patch(self, vertices_mm: np.ndarray, faces: np.ndarray) -> None:
        """Send the ``patch`` POLYDATA (``vertices_mm`` (V, 3) float64 mm world frame,
        ``faces`` (F, 3) int64); a client that connects later gets the latest one first."""
        message = memoryview(patch_message(vertices_mm, faces))
        with self._lock:
            if self._closed:
                return
            self._last_patch = message
            self._broadcast([message])

    def close(self) -> None:
        """Stop serving: close every connection, the listening socket and the thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._wake()
        self._thread.join(timeout=5.0)
        with self._lock:
            for client in self._clients:
                self._close_socket(client.sock)
            self._clients.clear()
        self._selector.close()
        for s in (self._listener, self._wake_r, self._wake_w):
            s.close()

    def __enter__(self) -> IgtlServer:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- figures -----------------------------------------------------------------------

    @property
    def client_count(self) -> int:
        """Clients connected now."""
        with self._lock:
            return sum(not c.dead for c in self._clients)

    def stats(self) -> IgtlStats:
        """The server's figures so far (see :class:`IgtlStats`)."""
        with self._lock:
            return IgtlStats(clients=sum(not c.dead for c in self._clients),
                             frames_published=self._frames, dropped_messages=self._dropped,
                             refused_clients=self._refused)

    # -- sending (under self._lock) ----------------------------------------------------

    def _broadcast(self, messages: list[memoryview]) -> None:
        wake = False
        for client in self._clients:
            if client.dead:
                continue
            for message in messages:
                self._enqueue(client, message)
            self._flush(client)
            wake |= client.dead or bool(client.backlog) != bool(
                client.events & selectors.EVENT_WRITE)
        if wake:
            self._wake()

    def _enqueue(self, client: _Client, message: memoryview) -> None:
        if len(client.backlog) >= self._max_backlog:
            keep = 1 if client.head_sent else 0  # finish the half-sent message: keep framing
            dropped = len(client.backlog) - keep
            head = client.backlog[0] if keep else None
            client.backlog.clear()
            if head is not None:
                client.backlog.append(head)
            client.dropped += dropped
            self._dropped += dropped
            if self._last_status is not None and message is not self._last_status:
                client.backlog.append(self._last_status)
        client.backlog.append(message)

    def _flush(self, client: _Client) -> None:
        while client.backlog and not client.dead:
            head = client.backlog[0]
            try:
                n = client.sock.send(head[client.head_sent:])
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                client.dead = True
                return
            client.head_sent += n
            if client.head_sent < len(head):
                return
            client.backlog.popleft()
            client.head_sent = 0

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except (BlockingIOError, InterruptedError):
            pass  # a wake-up is already pending
        except OSError:
            pass  # closing

    @staticmethod
    def _close_socket(sock: socket.socket) -> None:
        try:
            sock.close()
        except OSError:
            pass

    # -- the server's thread -----------------------------------------------------------

    def _serve(self) -> None:
        while True:
            with self._lock:
                if self._closed:
                    return
            for key, mask in self._selector.select(timeout=0.5):
                if key.data == "listen":
                    self._accept()
                elif key.data == "wake":
                    self._drain_wake()
                else:
                    self._service(key.data, mask)
            self._sync()

    def _accept(self) -> None:
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            with self._lock:
                if sum(not c.dead for c in self._clients) >= self._max_clients:
                    self._refused += 1
                    self._close_socket(sock)
                    continue
                sock.setblocking(False)
                try:
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SEND_BUFFER_BYTES)
                except OSError:
                    pass
                client = _Client(sock, f"{addr[0]}:{addr[1]}")
                for message in (self._last_status, self._last_patch):
                    if message is not None:
                        client.backlog.append(message)
                self._flush(client)
                self._clients.append(client)
                self._selector.register(sock, selectors.EVENT_READ, client)

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            pass

    def _service(self, client: _Client, mask: int) -> None:
        if mask & selectors.EVENT_READ:
            try:
                data = client.sock.recv(65536)  # what clients send is not used: discard it
                if not data:
                    client.dead = True  # the client closed its end
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                client.dead = True
        if mask & selectors.EVENT_WRITE:
            with self._lock:
                self._flush(client)

    def _sync(self) -> None:
        """Drop dead clients; watch writability of those with a backlog, and only those."""
        with self._lock:
            alive = []
            for client in self._clients:
                if client.dead:
                    self._selector.unregister(client.sock)
                    self._close_socket(client.sock)
                    continue
                want = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.backlog else 0)
                if want != client.events:
                    self._selector.modify(client.sock, want, client)
                    client.events = want
                alive.append(client)
            self._clients = alive
