"""A hostile web page in a real browser: it cannot open the app's websocket, a rebound name
does not reach the app, and the access token lets the user's own browser in.

Playwright drives Debian's Chromium. The hostile page is served by a second local server
(another origin); ``--host-resolver-rules`` makes the browser resolve a foreign name to this
machine, as DNS rebinding would.
"""

from __future__ import annotations

import http.server
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from viser import __version__ as VISER_VERSION

from app.server import App
from tests.app.browser_kit import NEEDS_CHROMIUM, chromium, wait_until

pytestmark = [
    pytest.mark.browser,
    NEEDS_CHROMIUM,
]

REBOUND = "rebind.test"

# The hostile page: opens the app's websocket as viser's own client does and says, in its
# title, whether it got through.
HOSTILE_PAGE = """<!doctype html><html><head><title>waiting</title></head><body><script>
const ws = new WebSocket("ws://127.0.0.1:%(port)d/", ["viser-v%(version)s"]);
ws.onopen = () => { document.title = "open"; };
ws.onclose = (e) => { if (document.title !== "open") document.title = "refused " + e.code; };
</script></body></html>"""


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with chromium(f"--host-resolver-rules=MAP {REBOUND} 127.0.0.1") as b:
        yield b


class _HostileSite:
    """A web server on another port: another origin, as any site on the internet is."""

    def __init__(self) -> None:
        self.app_port = 0
        site = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - the standard library's name
                body = (HOSTILE_PAGE % {"port": site.app_port, "version": VISER_VERSION}
                        ).encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/html; charset=utf-8")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: object) -> None:
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def hostile() -> Iterator[_HostileSite]:
    site = _HostileSite()
    yield site
    site.close()


def _title_after_connecting(browser: Any, site: _HostileSite, app: App) -> str:
    site.app_port = app.port
    page = browser.new_page()
    try:
        page.goto(site.url)
        page.wait_for_function("() => document.title !== 'waiting'", timeout=10_000)
        title: str = page.title()
        return title
    finally:
        page.close()


def test_a_page_of_another_site_cannot_connect(browser: Any, hostile: _HostileSite,
                                               small_recording: Path, tmp_path: Path) -> None:
    app = App(small_recording, port=0, export_dir=tmp_path)
    app.start()
    try:
        before = len(app.server.get_clients())  # type: ignore[union-attr]
        assert _title_after_connecting(browser, hostile, app).startswith("refused")
        time.sleep(0.3)
        assert len(app.server.get_clients()) == before  # type: ignore[union-attr]
    finally:
        app.stop()


def test_the_same_page_connects_once_its_origin_is_allowed(browser: Any, hostile: _HostileSite,
                                                           small_recording: Path,
                                                           tmp_path: Path) -> None:
    """The page above is able to connect: it is the guard that refuses it."""
    app = App(small_recording, port=0, export_dir=tmp_path,
              allow_origins=[hostile.url.rstrip("/")])
    app.start()
    try:
        assert _title_after_connecting(browser, hostile, app) == "open"
    finally:
        app.stop()


def test_a_rebound_name_does_not_reach_the_app(browser: Any, small_recording: Path,
                                               tmp_path: Path) -> None:
    app = App(small_recording, port=0, export_dir=tmp_path)
    app.start()
    try:
        page = browser.new_page()
        try:
            response = page.goto(f"http://{REBOUND}:{app.port}/")
            assert response is not None and response.status == 421
            assert "does not answer to the name" in page.content()
            # the name resolves here: the same page by address is served
            response = page.goto(f"http://127.0.0.1:{app.port}/")
            assert response is not None and response.status == 200
        finally:
            page.close()
    finally:
        app.stop()


def test_the_printed_url_with_its_token_opens_the_app(browser: Any, small_recording: Path,
                                                      tmp_path: Path) -> None:
    app = App(small_recording, host="0.0.0.0", port=0, export_dir=tmp_path)
    app.start()
    try:
        context = browser.new_context()
        page = context.new_page()
        response = page.goto(f"http://127.0.0.1:{app.port}/")
        assert response is not None and response.status == 403
        assert "access token" in page.content()
        page.goto(app.url)  # ...?token=...: sets the cookie the websocket then carries
        page.wait_for_function(
            "() => document.querySelectorAll(\"img[src^='blob:']\").length >= 3",
            timeout=30_000)
        wait_until(lambda: len(app.server.get_clients()) >= 1,  # type: ignore[union-attr]
                   what="the page's connection")
        page.reload()  # without the token in the URL now? the cookie still carries it
        page.goto(f"http://127.0.0.1:{app.port}/")
        page.wait_for_function(
            "() => document.querySelectorAll(\"img[src^='blob:']\").length >= 3",
            timeout=30_000)
        context.close()
    finally:
        app.stop()
