"""Who may talk to the app: Host and Origin checks, the access token, the share URL, and the
values a browser sends (dropdowns, paths), against a running server over real sockets."""

from __future__ import annotations

import http.client
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace

import msgspec
import pytest
import websockets.exceptions
import websockets.sync.client
from viser import __version__ as VISER_VERSION

from app.cli import main as cli_main
from app.server import App
from app.viewer import access
from app.viewer.access import AccessError, AccessPolicy, normalize_origin, split_host
from app.viewer.paths import resolve_recording_folder, resolve_sample
from core.errors import RecordingError
from tests.app.browser_kit import wait_until

SUBPROTOCOL = f"viser-v{VISER_VERSION}"


def handshake(port: int, *, origin: str | None, host: str | None = None,
              headers: dict[str, str] | None = None, path: str = "/"
              ) -> websockets.sync.client.ClientConnection:
    """Open a websocket to the app as a browser would (its Origin, viser's subprotocol)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    return websockets.sync.client.connect(
        f"ws://{host or f'127.0.0.1:{port}'}{path}", sock=sock,
        origin=origin,  # type: ignore[arg-type]
        subprotocols=[SUBPROTOCOL], additional_headers=headers or {}, open_timeout=5)


def refused_status(port: int, **kw: object) -> int | None:
    """The HTTP status the handshake was refused with, or None if it opened."""
    try:
        ws = handshake(port, **kw)  # type: ignore[arg-type]
    except websockets.exceptions.InvalidStatus as e:
        return int(e.response.status_code)
    ws.close()
    return None


def http_get(port: int, path: str = "/", headers: dict[str, str] | None = None
             ) -> tuple[int, dict[str, str], bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.putrequest("GET", path, skip_host=True)
        for k, v in {"Host": f"127.0.0.1:{port}", **(headers or {})}.items():
            conn.putheader(k, v)
        conn.endheaders()
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


@pytest.fixture
def running(small_recording: Path, tmp_path: Path) -> Iterator[App]:
    a = App(small_recording, port=0, roots=[tmp_path], export_dir=tmp_path / "exports")
    a.start()
    wait_until(lambda: a.current_frame == 0)
    yield a
    a.stop()


# ---------------------------------------------------------------------------- the rules


def test_origins_and_hosts_are_normalized() -> None:
    assert normalize_origin("HTTP://LocalHost:8080") == "http://localhost:8080"
    assert normalize_origin("https://lab.example:443/") == "https://lab.example"
    assert normalize_origin("http://[::1]:80") == "http://[::1]"
    for bad in ("null", "file://", "ftp://x", "http://a/b", "http://u@a", "lab.example"):
        with pytest.raises(ValueError):
            normalize_origin(bad)
    assert split_host("[::1]:8080") == ("::1", 8080)
    assert split_host("Example.ORG") == ("example.org", None)
    for bad in ("", "a b", "a:99999", "a/b", "[::1"):
        with pytest.raises(ValueError):
            split_host(bad)


@pytest.mark.parametrize(("host", "origin", "peer_loopback", "allowed"), [
    ("127.0.0.1:8080", "http://127.0.0.1:8080", True, True),     # its own page
    ("localhost:8080", "http://localhost:8080", True, True),
    ("127.0.0.1:8080", "http://localhost:8080", True, True),     # loopback equivalents
    ("127.0.0.1:8080", None, True, True),                         # a program, not a page
    ("127.0.0.1:8080", "http://evil.example", True, False),       # another site's page
    ("127.0.0.1:8080", "http://localhost:9999", True, False),     # another local server
    ("127.0.0.1:8080", "null", True, False),                      # a sandboxed frame, a file
    ("evil.example:8080", "http://evil.example:8080", True, False),  # DNS rebinding
    ("10.0.0.5:8080", "http://10.0.0.5:8080", False, True),       # typed address
    ("10.0.0.5:8080", "http://localhost:8080", False, False),     # loopback origin, remote
])
def test_a_handshake_is_judged_by_host_and_origin(host: str, origin: str | None,
                                                  peer_loopback: bool, allowed: bool) -> None:
    policy = AccessPolicy.build(8080)
    headers = {"Host": host} if origin is None else {"Host": host, "Origin": origin}
    refusal = policy.check("/", headers, peer_loopback=peer_loopback)
    assert (refusal is None) == allowed, refusal


def test_an_allowed_origin_admits_its_pages_and_its_host() -> None:
    policy = AccessPolicy.build(8080, allowed_origins=["https://Tracker.Lab.example"])
    headers = {"Host": "tracker.lab.example", "Origin": "https://tracker.lab.example"}
    assert policy.check("/", headers, peer_loopback=False) is None
    other = {"Host": "tracker.lab.example", "Origin": "https://other.example"}
    assert policy.check("/", other, peer_loopback=False) is not None
    with pytest.raises(AccessError, match="--allow-origin"):
        AccessPolicy.build(8080, allowed_origins=["tracker.lab.example/path"])


def test_the_token_comes_in_the_url_or_the_cookie() -> None:
    policy = AccessPolicy.build(8080, listen_host="0.0.0.0", token="s3cret")
    h = {"Host": "10.0.0.5:8080"}
    assert policy.check("/", h, peer_loopback=False) is not None
    assert policy.check("/?token=wrong", h, peer_loopback=False) is not None
    assert policy.check("/?token=s3cret", h, peer_loopback=False) is None
    cookie = {**h, "Cookie": "a=b; heart_tracker_token=s3cret"}
    assert policy.check("/", cookie, peer_loopback=False) is None
    assert "HttpOnly" in policy.cookie_header() and "SameSite=Strict" in policy.cookie_header()


def test_loopback_is_recognized() -> None:
    assert access.is_loopback("127.0.0.1") and access.is_loopback("localhost")
    assert access.is_loopback("::1") and access.is_loopback("127.1.2.3")
    assert not access.is_loopback("0.0.0.0") and not access.is_loopback("10.0.0.5")


# ------------------------------------------------------------------- the running server


def test_a_page_of_another_origin_cannot_open_the_websocket(running: App) -> None:
    port = running.port
    assert refused_status(port, origin="http://evil.example") == 403
    assert refused_status(port, origin="null") == 403
    assert refused_status(port, origin=f"http://127.0.0.1:{port}") is None
    assert refused_status(port, origin=f"http://localhost:{port}",
                          host=f"localhost:{port}") is None


def test_a_repeated_origin_is_a_bad_request(running: App) -> None:
    port = running.port
    assert refused_status(port, origin=f"http://127.0.0.1:{port}",
                          headers={"Origin": "http://evil.example"}) == 400


def test_a_rebound_name_is_refused_for_pages_and_websockets(running: App) -> None:
    port = running.port
    status, _, body = http_get(port, headers={"Host": f"rebind.example:{port}"})
    assert status == 421 and b"does not answer to the name" in body
    assert refused_status(port, origin=f"http://rebind.example:{port}",
                          host=f"rebind.example:{port}") == 421
    status, headers, _ = http_get(port)
    assert status == 200 and "set-cookie" not in headers


def test_without_the_guard_the_same_handshake_would_open(running: App) -> None:
    """The refusals above come from the guard, not from something else in the stack."""
    port = running.port
    access.unregister(port)
    try:
        assert refused_status(port, origin="http://evil.example") is None
    finally:
        access.register(running._policy)  # type: ignore[arg-type]
    assert refused_status(port, origin="http://evil.example") == 403


def test_beyond_loopback_the_token_is_required(small_recording: Path, tmp_path: Path) -> None:
    app = App(small_recording, host="0.0.0.0", port=0, export_dir=tmp_path)
    app.start()
    try:
        port = app.port
        token = app.token
        assert token and len(token) >= 20
        assert app.url == f"http://127.0.0.1:{port}/?token={token}"
        status, _, body = http_get(port)
        assert status == 403 and b"access token" in body
        assert refused_status(port, origin=f"http://127.0.0.1:{port}") == 403
        status, headers, _ = http_get(port, f"/?token={token}")
        assert status == 200
        cookie = headers["set-cookie"].split(";")[0]
        assert cookie == f"heart_tracker_token={token}"
        assert refused_status(port, origin=f"http://127.0.0.1:{port}",
                              headers={"Cookie": cookie}) is None
        assert refused_status(port, origin=f"http://127.0.0.1:{port}",
                              headers={"Cookie": "heart_tracker_token=guess"}) == 403
    finally:
        app.stop()


def test_a_given_token_is_used_also_on_loopback(small_recording: Path, tmp_path: Path) -> None:
    app = App(small_recording, port=0, export_dir=tmp_path, token="lab-token")
    app.start()
    try:
        assert app.url.endswith("/?token=lab-token")
        assert http_get(app.port)[0] == 403
        assert http_get(app.port, "/?token=lab-token")[0] == 200
    finally:
        app.stop()


def test_the_share_url_request_is_not_handled(running: App,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[object] = []
    server = running.server
    assert server is not None
    monkeypatch.setattr(server, "request_share_url", lambda *a, **k: calls.append(a))
    ws = handshake(running.port, origin=f"http://127.0.0.1:{running.port}")
    try:
        ws.send(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
        time.sleep(0.5)
    finally:
        ws.close()
    assert calls == []
    from viser import _messages

    assert _messages.ShareUrlRequest not in server._websock_server._incoming_handlers


# --------------------------------------------------------------- values from a browser


def test_a_crafted_sample_value_is_refused(running: App, tmp_path: Path) -> None:
    outside = tmp_path.parent / "elsewhere"
    notes: list[tuple[str, str]] = []
    running._notify = lambda c, t, b, **k: notes.append((t, b))  # type: ignore[method-assign]
    before = running.recording
    running._samples.value = "../" * 8 + str(outside).lstrip("/")  # type: ignore[misc]
    running._on_sample(SimpleNamespace(client=object()))  # type: ignore[arg-type]
    time.sleep(0.3)
    assert running.recording is before
    assert notes and notes[0][0] == "Cannot open recording"
    assert "not one of the bundled samples" in notes[0][1]


def test_a_sample_name_must_be_one_of_the_samples(tmp_path: Path,
                                                  recording_factory: Callable[..., Path]
                                                  ) -> None:
    root = tmp_path / "samples"
    root.mkdir()
    recording_factory(root / "alpha")
    assert resolve_sample("alpha", root) == (root / "alpha").resolve()
    for bad in ("beta", "..", "../samples/alpha", str(root / "alpha"), ""):
        with pytest.raises(RecordingError, match="not one of the bundled samples"):
            resolve_sample(bad, root)


@pytest.mark.parametrize("text", ["/tmp/a\x00b", "rec\nording", "x" * 5000 + "/y"])
def test_odd_folder_paths_get_a_message(text: str, tmp_path: Path) -> None:
    with pytest.raises(RecordingError) as e:
        resolve_recording_folder(text, [tmp_path], sample_root=tmp_path)
    assert "\n" not in str(e.value)


def test_a_nul_in_the_folder_field_is_notified(running: App) -> None:
    notes: list[tuple[str, str]] = []
    running._notify = lambda c, t, b, **k: notes.append((t, b))  # type: ignore[method-assign]
    running._folder.value = "/tmp/a\x00b"  # type: ignore[misc]
    running._on_open_folder(SimpleNamespace(client=None))  # type: ignore[arg-type]
    assert notes and notes[0][0] == "Cannot open recording"
    assert "control character" in notes[0][1]


def test_crafted_speed_and_frame_values_are_refused(running: App) -> None:
    notes: list[tuple[str, str]] = []
    running._notify = lambda c, t, b, **k: notes.append((t, b))  # type: ignore[method-assign]
    running._speed.value = "1e300x"  # type: ignore[misc]
    running._on_speed(SimpleNamespace(client=None))  # type: ignore[arg-type]
    assert running.worker.state().speed == 1.0
    assert notes[-1][0] == "Refused" and "Speed" in notes[-1][1]
    running._speed.value = "2x"  # type: ignore[misc]
    running._on_speed(SimpleNamespace(client=None))  # type: ignore[arg-type]
    assert running.worker.state().speed == 2.0
    for value in (float("inf"), float("nan"), "abc", 2.5):
        assert running._browser_int(value, "Frame", None) is None
    assert running._browser_int(7.0, "Frame", None) == 7


# ---------------------------------------------------------------------- the command line


@pytest.mark.parametrize(("args", "message"), [
    (["--port", "70000"], "ports lie in 0..65535"),
    (["--port", "-1"], "ports lie in 0..65535"),
    (["--host", "203.0.113.7", "--port", "0"], "cannot listen there"),
    (["--host", "no-such-host.invalid"], "not an address of this machine"),
    (["--allow-origin", "lab.example/x", "--port", "0"], "--allow-origin"),
])
def test_serve_fails_at_once_on_an_unusable_address(args: list[str], message: str,
                                                    capsys: pytest.CaptureFixture[str]
                                                    ) -> None:
    t0 = time.monotonic()
    try:
        rc = cli_main(["serve", *args])
    except SystemExit as e:  # argparse's own refusal
        rc = int(e.code or 0)
    assert rc == 2
    assert time.monotonic() - t0 < 10
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_server_moved_off_a_busy_port_is_guarded_on_the_one_it_took() -> None:
    """viser takes the next port when the one asked for is busy: the guard moves with it,
    and what the new port accepted before the guard was there is dropped."""
    from types import SimpleNamespace

    dropped: list[int] = []
    moved = SimpleNamespace(get_port=lambda: 40002, _websock_server=SimpleNamespace(
        disconnect_all_clients=lambda: dropped.append(1)))
    asked = access.AccessPolicy.build(40001)
    server, policy = access.open_guarded(lambda port: moved, asked)
    try:
        assert server is moved and policy.port == 40002 and dropped == [1]
        assert access.policy_for(40001) is None and access.policy_for(40002) is policy
    finally:
        access.unregister(40002)

    def fails(port: int) -> None:
        raise OSError("no")

    with pytest.raises(OSError):
        access.open_guarded(fails, asked)
    assert access.policy_for(40001) is None  # nothing left guarding a server that never ran
