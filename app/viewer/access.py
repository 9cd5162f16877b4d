"""Who may talk to the app's server: the checks on every HTTP request and websocket handshake.

A browser lets any web page open a websocket to any address, the app's included, and sends
the page's ``Origin`` with the handshake; the server must refuse what it did not serve
itself. And a page of a name the attacker controls can have that name resolve to this
machine (DNS rebinding): the browser then treats the app as that page's own origin, so the
``Host`` header, which carries the name the browser asked for, must be one of the app's.

The rules (:meth:`AccessPolicy.check`):

- ``Host``: a loopback name (``localhost``, ``127.0.0.1``, ``::1``), any IP address literal
  (rebinding needs a name that resolves; a browser sends an address only when the user typed
  it), the address the server was asked to listen on, this machine's own names when it
  listens beyond loopback, and the hosts of the allowed origins. Anything else: 421.
- ``Origin`` (sent by every browser on a websocket handshake; a request without one comes
  from a program, not from a page): the page's own origin (``http(s)://`` + ``Host``), a
  loopback origin at the app's port when the request came over loopback, or one of
  ``allowed_origins`` (``--allow-origin``, for users who put the app behind a proxy).
  Anything else: 403.
- A token, when the policy has one (required when the server listens beyond loopback): in
  the URL (``?token=...``, as the app prints it) or in the cookie the first page load with
  the token sets, compared in constant time. Missing or wrong: 403.

viser's server has no hook for these checks, so :func:`install` wraps the opening handshake
of the websockets library that viser serves with (both its HTTP requests and its websocket
upgrades pass through it), once per process; the wrapper applies the policy registered for
the port the request arrived on (:func:`register`), and leaves connections to every other
port alone.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
import socket
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from http import HTTPStatus
from http.cookies import CookieError, SimpleCookie
from typing import Any
from urllib.parse import parse_qs, urlsplit

from core.errors import HeartTrackerError

LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
TOKEN_COOKIE = "heart_tracker_token"
TOKEN_QUERY = "token"


class AccessError(HeartTrackerError):
    """A server option that cannot work (an origin that is not one, an unusable address)."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address, as ``--host`` takes it) is this machine only."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _is_ip_literal(host: str) -> bool:
    try:
        ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return False
    return True


def split_host(value: str) -> tuple[str, int | None]:
    """``"Example.org:8080"`` -> ``("example.org", 8080)``; ``"[::1]:80"`` -> ``("::1", 80)``.

    Raises ValueError for a value that is not ``host[:port]``.
    """
    v = value.strip().lower()
    if not v or any(c.isspace() for c in v) or "/" in v or "@" in v:
        raise ValueError(f"not a host: {value!r}")
    if v.startswith("["):
        end = v.find("]")
        if end < 0:
            raise ValueError(f"not a host: {value!r}")
        host, rest = v[1:end], v[end + 1:]
        if rest and not rest.startswith(":"):
            raise ValueError(f"not a host: {value!r}")
        port_txt = rest[1:] if rest else None
    elif v.count(":") > 1:  # a bare IPv6 address
        host, port_txt = v, None
    else:
        host, _, port_txt = v.partition(":")
        port_txt = port_txt if ":" in v else None
    if not host:
        raise ValueError(f"not a host: {value!r}")
    port: int | None = None
    if port_txt is not None:
        if not port_txt.isdigit() or not 0 < int(port_txt) < 65536:
            raise ValueError(f"not a port in {value!r}")
        port = int(port_txt)
    return host, port


def normalize_origin(origin: str) -> str:
    """``scheme://host[:port]`` in lower case, the scheme's default port dropped.

    Raises ValueError for anything else (a path, credentials, ``null``, another scheme).
    """
    parts = urlsplit(origin.strip())
    scheme = parts.scheme.lower()
    if scheme not in ("http", "https") or parts.path not in ("", "/") or parts.query \
            or parts.fragment or parts.username is not None or not parts.netloc:
        raise ValueError(f"not an origin: {origin!r}")
    host, port = split_host(parts.netloc)
    if port == (443 if scheme == "https" else 80):
        port = None
    shown = f"[{host}]" if ":" in host else host
    return f"{scheme}://{shown}" + (f":{port}" if port is not None else "")


def generate_token() -> str:
    """A fresh random access token (128 bits, URL-safe)."""
    return secrets.token_urlsafe(16)


@dataclass(frozen=True)
class Refusal:
    """Why a request is refused: the HTTP status and a message for the person (or log)."""

    status: HTTPStatus
    message: str


@dataclass(frozen=True)
class AccessPolicy:
    """The checks of one server (see the module's docstring).

    Parameters
    ----------
    port : int
        The port the server listens on.
    listen_host : str
        The address it was asked to listen on (``--host``).
    allowed_origins : iterable of str
        Further origins whose pages may connect (``http(s)://host[:port]``).
    token : str, optional
        The access token every request must carry; None: no token.
    """

    port: int
    listen_host: str = "127.0.0.1"
    allowed_origins: frozenset[str] = frozenset()
    token: str | None = None
    host_names: frozenset[str] = field(default=frozenset(), init=False)

    def __post_init__(self) -> None:
        origins = frozenset(self.allowed_origins)
        object.__setattr__(self, "allowed_origins", origins)
        names = set(LOOPBACK_NAMES)
        listen = self.listen_host.strip("[]").lower()
        if listen and listen not in ("0.0.0.0", "::"):
            names.add(listen)
        if not is_loopback(self.listen_host):
            for name in (socket.gethostname(), socket.getfqdn()):
                if name:
                    names.add(name.lower())
        for o in origins:
            names.add(split_host(urlsplit(o).netloc)[0])
        object.__setattr__(self, "host_names", frozenset(names))

    @classmethod
    def build(cls, port: int, *, listen_host: str = "127.0.0.1",
              allowed_origins: Iterable[str] = (), token: str | None = None) -> AccessPolicy:
        """A policy from the user's options; every origin is checked and normalized.

        Raises
        ------
        AccessError
            For an allowed origin that is not ``http(s)://host[:port]``, or an empty token.
        """
        norm = set()
        for o in allowed_origins:
            try:
                norm.add(normalize_origin(o))
            except ValueError:
                raise AccessError(f"--allow-origin {o!r}: not an origin; give it as "
                                  "http://host:port or https://host") from None
        if token is not None and (not token or any(c.isspace() for c in token)):
            raise AccessError("--token must be a non-empty word without spaces")
        return cls(port, listen_host, frozenset(norm), token)

    def check(self, path: str, headers: Any, *, peer_loopback: bool) -> Refusal | None:
        """Refuse a request, or None to let it through.

        Parameters
        ----------
        path : str
            The request target (path and query).
        headers : mapping-like with ``get(name)``
            The request's headers.
        peer_loopback : bool
            Whether it came from this machine.
        """
        try:
            host_header = headers.get("Host") or ""
            host, _ = split_host(host_header)
            origin = headers.get("Origin")
        except Exception:  # malformed, or sent twice (websockets raises on .get then)
            return Refusal(HTTPStatus.BAD_REQUEST, "malformed or repeated Host or Origin header")
        if not (host in self.host_names or _is_ip_literal(host)):
            return Refusal(HTTPStatus.MISDIRECTED_REQUEST,
                           f"this server does not answer to the name {host!r}; open it as "
                           f"http://127.0.0.1:{self.port}")
        if origin is not None and not self._origin_ok(origin, host_header, peer_loopback):
            return Refusal(HTTPStatus.FORBIDDEN,
                           f"pages from {origin} may not use this app; start it with "
                           f"--allow-origin {origin} if you serve it through that site")
        if self.token is not None and not self._token_ok(path, headers):
            return Refusal(HTTPStatus.FORBIDDEN,
                           "this heart-tracker server needs its access token: open the URL "
                           "it printed when it started (it ends in ?token=...)")
        return None

    def _origin_ok(self, origin: str, host_header: str, peer_loopback: bool) -> bool:
        try:
            o = normalize_origin(origin)
        except ValueError:
            return False  # "null" (sandboxed frames, files) and anything malformed
        if o in self.allowed_origins:
            return True
        o_host, o_port = split_host(urlsplit(o).netloc)
        if o in (normalize_origin(f"http://{host_header}"),
                 normalize_origin(f"https://{host_header}")):
            return True
        return peer_loopback and o_host in LOOPBACK_NAMES and o_port == self.port

    def _token_ok(self, path: str, headers: Any) -> bool:
        assert self.token is not None
        given = request_token(path)
        if given is None:
            given = cookie_token(headers.get("Cookie"))
        return given is not None and hmac.compare_digest(given.encode(), self.token.encode())

    def cookie_header(self) -> str:
        """The ``Set-Cookie`` value that lets a page that came with the token keep it."""
        assert self.token is not None
        return (f"{TOKEN_COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict; "
                f"Max-Age={7 * 24 * 3600}")


def request_token(path: str) -> str | None:
    """The ``token`` query parameter of a request target, or None."""
    values = parse_qs(urlsplit(path).query).get(TOKEN_QUERY)
    return values[0] if values else None


def cookie_token(cookie_header: str | None) -> str | None:
    """The access token in a ``Cookie`` header, or None."""
    if not cookie_header:
        return None
    jar: SimpleCookie = SimpleCookie()
    try:
        jar.load(cookie_header)
    except CookieError:
        return None
    morsel = jar.get(TOKEN_COOKIE)
    return morsel.value if morsel is not None else None


# ---------------------------------------------------------------------- the server's hook

_policies: dict[int, AccessPolicy] = {}
_lock = threading.Lock()
_installed = False


def register(policy: AccessPolicy) -> None:
    """Apply ``policy`` to every request that arrives on its port (replacing an earlier one)."""
    install()
    with _lock:
        _policies[policy.port] = policy


def unregister(port: int) -> None:
    """Stop checking requests to ``port`` (its server stopped)."""
    with _lock:
        _policies.pop(port, None)


def policy_for(port: int) -> AccessPolicy | None:
    with _lock:
        return _policies.get(port)


def _guarded(process_request: Any, policy: AccessPolicy) -> Any:
    """viser's request handler, behind ``policy``."""

    def guarded(connection: Any, request: Any) -> Any:
        peer = connection.remote_address
        refusal = policy.check(request.path, request.headers,
                               peer_loopback=bool(peer) and is_loopback(str(peer[0])))
        if refusal is not None:
            return connection.respond(refusal.status, refusal.message + "\n")
        response = process_request(connection, request) if process_request else None
        if (response is not None and policy.token is not None
                and request_token(request.path) is not None):
            response.headers["Set-Cookie"] = policy.cookie_header()
        return response

    return guarded


def open_guarded(make_server: Callable[[int], Any], policy: AccessPolicy
                 ) -> tuple[Any, AccessPolicy]:
    """Start a viser server (``make_server(port)``) behind ``policy``: the policy is in
    place before the server accepts its first connection; where a busy port moved viser to
    another one, that one is checked instead and any connection it accepted before is
    dropped. Returns the server and the policy in force (unregister its port when the server
    stops)."""
    register(policy)
    try:
        server = make_server(policy.port)
    except BaseException:
        unregister(policy.port)
        raise
    actual = int(server.get_port())
    if actual != policy.port:
        unregister(policy.port)
        policy = replace(policy, port=actual)
        register(policy)
        server._websock_server.disconnect_all_clients()
    return server, policy


def install() -> None:
    """Wrap the websockets library's opening handshake once per process (idempotent)."""
    global _installed
    with _lock:
        if _installed:
            return
        from websockets.asyncio.server import ServerConnection

        original = ServerConnection.handshake

        async def handshake(self: Any, process_request: Any = None, *args: Any,
                            **kwargs: Any) -> None:
            local = self.local_address
            policy = policy_for(int(local[1])) if local else None
            if policy is not None:
                process_request = _guarded(process_request, policy)
            await original(self, process_request, *args, **kwargs)

        ServerConnection.handshake = handshake  # type: ignore[method-assign]
        _installed = True


def free_port(host: str) -> int:
    """A port the OS reports free on ``host`` now (for servers that must know theirs first)."""
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host.strip("[]"), 0))
        return int(s.getsockname()[1])


def check_listen_address(host: str, port: int) -> None:
    """Fail at once, with a message, for an address the server could never listen on.

    (viser retries the next port on any bind error and waits forever when none works: an
    address that is not this machine's, or a port out of range, would hang the app.)

    Raises
    ------
    AccessError
        For a port outside 0..65535, a host name that does not resolve, or an address that
        is not one of this machine's.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise AccessError(f"--port {port}: a port lies in 0..65535 (0: any free port)")
    try:
        infos = socket.getaddrinfo(host.strip("[]") or None, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise AccessError(f"--host {host!r}: not an address of this machine ({e})") from None
    family, _, _, _, sockaddr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((sockaddr[0], 0))
        except OSError as e:
            raise AccessError(f"--host {host!r}: cannot listen there ({e.strerror}); use "
                              "127.0.0.1 for this machine or 0.0.0.0 for every "
                              "network") from None


def disable_share_url(server: Any) -> None:
    """Unregister viser's share-URL requests: the app must never contact an outside server
    (its button is hidden, but a crafted message would still open a tunnel)."""
    from viser import _messages

    connection = server._websock_server
    for message in (_messages.ShareUrlRequest, _messages.ShareUrlDisconnect):
        if message in connection._incoming_handlers:
            connection.unregister_handler(message)
