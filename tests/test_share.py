"""``serve --share``: the login proxy in front of viser.

Unit parts (the failure counter, tickets), the HTTP paths against a stand-in page server that
records what reaches it (token check, cookie flags, 401/405/429, nothing forwarded on a refusal, no
token in any log), TLS, the websocket forwarded with the logged-in name (and a forged one ignored,
a direct connection to viser refused, a revoked token's page closed), and the CLI's refusals.
"""

from __future__ import annotations

import logging
import shutil
import ssl
import subprocess
import threading
import urllib.error
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import viser
import websockets.exceptions

from server.cli import main
from server.share import COOKIE_NAME, MAX_CLIENT_MESSAGE_BYTES, MAX_FAILURES, FailedLogins, ShareError, ShareServer, tls_context
from server.web.identity import TICKET_HEADER, Tickets
from server.web.session import READY_TEXT
from store import open_store
from tests.sharing import WireClient, load, shared_server, update_message
from tests.waiting import wait_for


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_failed_logins_wait_out_the_window() -> None:
    clock = FakeClock()
    limiter = FailedLogins(limit=3, window_s=60.0, clock=clock)
    for _ in range(3):
        assert limiter.retry_after("10.0.0.1") == 0.0
        limiter.record("10.0.0.1")
        clock.now += 10.0
    # Failures at 100, 110 and 120; at 130 the first leaves the window at 160.
    assert limiter.retry_after("10.0.0.1") == pytest.approx(30.0)
    assert limiter.retry_after("10.0.0.2") == 0.0  # per address
    clock.now = 160.0
    assert limiter.retry_after("10.0.0.1") == 0.0
    clock.now = 1000.0
    assert limiter.retry_after("10.0.0.1") == 0.0 and limiter._failures == {}  # forgotten once old


def test_tickets_are_good_once_and_expire() -> None:
    clock = FakeClock()
    tickets = Tickets(ttl_s=30.0, clock=clock)
    first, second = tickets.issue("ana"), tickets.issue("bo")
    assert len(first) == 43 and first != second
    assert tickets.redeem(first) == "ana" and tickets.redeem(first) is None  # once
    assert tickets.redeem(None) is None and tickets.redeem("") is None and tickets.redeem("made-up") is None
    clock.now += 30.0
    assert tickets.redeem(second) is None  # expired
    stale = tickets.issue("ana")
    clock.now += 31.0
    tickets.issue("bo")  # purges the stale one
    assert tickets.outstanding() == 1 and tickets.redeem(stale) is None


# ----------------------------------------------------------------------------- HTTP, against a stand-in


class Upstream:
    """A stand-in for viser's page server: records every request that reaches it."""

    def __init__(self) -> None:
        self.requests: list[tuple[str, str, dict[str, str]]] = []
        upstream = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                upstream.requests.append(("GET", self.path, dict(self.headers)))
                body = b"<html>viser page</html>"
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def front(tmp_path):
    """The proxy (its own store of users) in front of the stand-in; yields (proxy, upstream, token)."""
    db = tmp_path / "data" / "scenemark.db"
    with open_store(db) as store:
        _, token = store.add_user("ana")
    upstream = Upstream()
    proxy = ShareServer.start(db, Tickets(), upstream.port, "127.0.0.1", 0)
    yield proxy, upstream, token
    proxy.stop()
    upstream.close()


def fetch(url: str, method: str = "GET", headers: dict[str, str] | None = None, context=None):
    """(status, headers, body) without following anything."""
    request = urllib.request.Request(url, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=10, context=context) as response:
            return response.status, response.headers, response.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers, exc.read()


def test_login_keeps_the_token_in_a_strict_httponly_cookie_and_out_of_the_url(front) -> None:
    proxy, upstream, token = front
    base = f"http://127.0.0.1:{proxy.port}"
    status, headers, body = fetch(f"{base}/?token={token}&view=2")
    assert status == 200 and upstream.requests == []  # the login answer is the proxy's own
    cookie = headers["Set-Cookie"]
    assert cookie.startswith(f"{COOKIE_NAME}={token};")
    assert {"HttpOnly", "Path=/", "SameSite=Strict"} <= {part.strip() for part in cookie.split(";")}
    assert "Secure" not in cookie  # plain HTTP: a Secure cookie would never be sent back
    assert b'<meta http-equiv="refresh" content="0; url=/?view=2">' in body and token.encode() not in body
    assert headers["Referrer-Policy"] == "no-referrer" and headers["Cache-Control"] == "no-store"

    status, headers, body = fetch(f"{base}/assets/app.js?v=1", headers={"Cookie": f"{COOKIE_NAME}={token}", "Accept-Encoding": "gzip"})
    assert (status, body) == (200, b"<html>viser page</html>")
    [(method, path, seen)] = upstream.requests
    assert (method, path) == ("GET", "/assets/app.js?v=1")
    assert "Cookie" not in seen and "Authorization" not in seen and token not in str(seen)
    assert seen["Accept-Encoding"] == "gzip"


def test_wrong_or_missing_tokens_get_401_forward_nothing_and_are_rate_limited(front) -> None:
    proxy, upstream, token = front
    base = f"http://127.0.0.1:{proxy.port}"
    status, headers, body = fetch(f"{base}/")
    assert status == 401 and b"not logged in" in body and headers["WWW-Authenticate"] == 'Token realm="scenemark"'
    wrong = token[:-1] + ("A" if token[-1] != "A" else "B")
    status, headers, body = fetch(f"{base}/?token={wrong}")
    assert status == 401 and b"wrong or was revoked" in body and "Set-Cookie" not in headers
    status, headers, _ = fetch(f"{base}/", headers={"Cookie": f"{COOKIE_NAME}={wrong}"})
    assert status == 401 and headers["Set-Cookie"].startswith(f'{COOKIE_NAME}=""')  # the bad cookie is dropped
    status, headers, _ = fetch(f"{base}/", method="POST", headers={"Cookie": f"{COOKIE_NAME}={token}"})
    assert status == 405 and headers["Allow"] == "GET"
    assert upstream.requests == []
    for _ in range(MAX_FAILURES - 2):  # two wrong tokens so far
        assert fetch(f"{base}/?token=guess{_}")[0] == 401
    # Past the limit this address waits, even with the right token; nothing is forwarded meanwhile.
    status, headers, body = fetch(f"{base}/", headers={"Cookie": f"{COOKIE_NAME}={token}"})
    assert status == 429 and 1 <= int(headers["Retry-After"]) <= 60 and b"too many wrong tokens" in body
    assert upstream.requests == [] and proxy.proxy.refused[401] == MAX_FAILURES + 1 and proxy.proxy.refused[429] == 1


def test_tokens_never_reach_the_log(front, caplog) -> None:
    proxy, _, token = front
    caplog.set_level(logging.DEBUG)
    base = f"http://127.0.0.1:{proxy.port}"
    assert fetch(f"{base}/?token={token}")[0] == 200
    assert fetch(f"{base}/x", headers={"Cookie": f"{COOKIE_NAME}={token}"})[0] == 200
    assert fetch(f"{base}/?token={token[:-2]}zz")[0] == 401
    assert token not in caplog.text and token[:-2] not in caplog.text


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make a certificate")
def test_tls_serves_https_with_a_secure_cookie(tmp_path) -> None:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "2", "-subj", "/CN=localhost"], check=True, capture_output=True)
    db = tmp_path / "scenemark.db"
    with open_store(db) as store:
        _, token = store.add_user("ana")
    upstream = Upstream()
    proxy = ShareServer.start(db, Tickets(), upstream.port, "127.0.0.1", 0, tls=tls_context(str(cert), str(key)))
    try:
        assert proxy.url == f"https://localhost:{proxy.port}"
        trust = ssl.create_default_context(cafile=str(cert))
        trust.check_hostname = False
        status, headers, _ = fetch(f"https://127.0.0.1:{proxy.port}/?token={token}", context=trust)
        assert status == 200 and "Secure" in {p.strip() for p in headers["Set-Cookie"].split(";")}
        with pytest.raises((urllib.error.URLError, ConnectionError)):  # no plain HTTP on the TLS port
            fetch(f"http://127.0.0.1:{proxy.port}/?token={token}")
    finally:
        proxy.stop()
        upstream.close()
    with pytest.raises(ShareError, match=rf"--tls {tmp_path}/nope.pem {key}: the certificate {tmp_path}/nope.pem does not exist"):
        tls_context(str(tmp_path / "nope.pem"), str(key))
    with pytest.raises(ShareError, match=r"cannot load them .*expected a PEM certificate and the PEM private key"):
        tls_context(str(key), str(cert))  # the two swapped


# ----------------------------------------------------------------------------- the websocket, with the real app


def test_each_page_edits_under_its_login_and_a_forged_name_is_ignored(tmp_path) -> None:
    with shared_server(tmp_path) as s:
        # ana adds a ticket header and a user query of her own: the proxy builds viser's handshake
        # from nothing of hers, so neither reaches viser.
        ana = WireClient(s.proxy_ws + "?user=bo", s.tokens["ana"], headers={TICKET_HEADER: "forged", "X-Scenemark-User": "bo"})
        bo = WireClient(s.proxy_ws + f"?token={s.tokens['bo']}")
        try:
            wait_for(lambda: len(s.app.sessions) == 2, 30, "two pages")
            assert sorted(x.author for x in s.app.sessions.values()) == ["ana", "bo"]
            for wire, frame, code in ((ana, 7, "TR"), (bo, 20, "AT")):
                slider = wire.find("GuiSliderMessage", "Frame")
                box = wire.find("GuiNumberMessage", "Go to frame")
                drop = wire.find("GuiButtonGroupMessage", "Drop anchor here")
                status = wire.find("GuiMarkdownMessage", content_prefix=READY_TEXT)
                after = wire.seq
                wire.send(update_message(slider.uuid, value=frame))
                assert wire.wait_update(box.uuid, after, lambda u, f=frame: u.get("value") == f) is not None
                after = wire.seq
                wire.send(update_message(drop.uuid, value=code))
                said = f"anchored frame {frame} as {code}"  # the page's ack: its status line
                assert wire.wait_update(status.uuid, after, lambda u, t=said: u.get(load.MARKDOWN) == t) is not None
            wait_for(lambda: len(s.store.anchors(s.video.id)) == 2, 10, "both anchors")
            # Each page has shown the other's anchor before they close (else the fan-out would
            # write to a page that is gone, and viser would warn of it).
            assert all(page.wait_listeners(10) for page in list(s.app.sessions.values()))
            assert [(r.frame, r.label, r.author) for r in s.store.anchor_records(s.video.id)] == [(7, "TR", "ana"), (20, "AT", "bo")]
            assert s.identities.refused == 0 and s.identities.tickets.outstanding() == 0
        finally:
            ana.close()
            bo.close()


def test_a_websocket_straight_to_viser_is_closed_before_it_is_sent_anything(tmp_path) -> None:
    with shared_server(tmp_path) as s:
        for headers in ({}, {TICKET_HEADER: "made-up"}):
            wire = WireClient(s.viser_ws, headers=headers)
            try:
                wait_for(lambda: wire.closed is not None, 10, "viser to close the connection")
                assert wire.closed.startswith("1008") and wire.received_messages == 0
            finally:
                wire.close()
        assert s.identities.refused == 2 and s.app.sessions == {}
        # A ticket (what the proxy sends) is good once: the same one again is refused.
        ticket = s.identities.tickets.issue("ana")
        first = WireClient(s.viser_ws, headers={TICKET_HEADER: ticket})
        again = WireClient(s.viser_ws, headers={TICKET_HEADER: ticket})
        try:
            first.find("GuiSliderMessage", "Frame")
            wait_for(lambda: again.closed is not None, 10, "the replayed ticket's connection to close")
            assert again.closed.startswith("1008") and again.received_messages == 0 and first.closed is None
            # The session is registered once its page is built (after the widgets we saw arrive).
            wait_for(lambda: [x.author for x in s.app.sessions.values()] == ["ana"], 30, "ana's session")
            assert s.identities.refused == 3
        finally:
            first.close()
            again.close()


def test_a_message_over_the_size_limit_is_refused_from_its_header_before_it_is_read(tmp_path) -> None:
    import base64
    import os
    import socket
    import struct

    with shared_server(tmp_path) as s:
        # A raw socket: the upgrade, then only the header of a frame declaring 9 MiB (never sent).
        with socket.create_connection(("127.0.0.1", s.front.port), timeout=10) as raw:
            key = base64.b64encode(os.urandom(16)).decode()
            raw.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{s.front.port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                         f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: viser-v{viser.__version__}\r\n"
                         f"Cookie: {COOKIE_NAME}={s.tokens['ana']}\r\n\r\n").encode())
            answer = b""
            while b"\r\n\r\n" not in answer:
                answer += raw.recv(4096)
            assert answer.startswith(b"HTTP/1.1 101")
            raw.sendall(bytes([0x82, 0x80 | 127]) + struct.pack("!Q", MAX_CLIENT_MESSAGE_BYTES + 1) + os.urandom(4))
            buffer = answer.split(b"\r\n\r\n", 1)[1]

            def take(n: int) -> bytes:
                nonlocal buffer
                while len(buffer) < n:
                    chunk = raw.recv(1 << 20)
                    assert chunk, "the proxy closed the socket without a close frame"
                    buffer += chunk
                out, buffer = buffer[:n], buffer[n:]
                return out

            while True:  # viser's frames (unmasked) until the proxy's close frame
                opcode, length = take(2)
                length &= 0x7F
                if length == 126:
                    length = struct.unpack("!H", take(2))[0]
                elif length == 127:
                    length = struct.unpack("!Q", take(8))[0]
                payload = take(length)
                if opcode & 0x0F == 8:
                    break
            assert struct.unpack("!H", payload[:2])[0] == 1009


def test_without_a_token_or_from_another_site_no_websocket_opens(tmp_path) -> None:
    with shared_server(tmp_path) as s:
        for url, token, headers, status in ((s.proxy_ws, None, {}, 401), (s.proxy_ws + "?token=guess", None, {}, 401),
                                            (s.proxy_ws, s.tokens["ana"], {"Origin": "http://evil.example"}, 403)):
            with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
                WireClient(url, token, headers=headers)
            assert refused.value.response.status_code == status
        # A logged-in request that says "websocket" but is not a handshake: refused before viser is asked.
        cookie = {"Cookie": f"{COOKIE_NAME}={s.tokens['ana']}", "Upgrade": "websocket", "Connection": "Upgrade"}
        assert fetch(s.proxy_http + "/", headers=cookie)[0] == 400
        assert s.app.sessions == {} and s.identities.tickets.outstanding() == 0 and s.identities.refused == 0


def test_revoking_a_user_closes_their_open_page_and_refuses_the_token(tmp_path) -> None:
    with shared_server(tmp_path) as s:
        ana, bo = WireClient(s.proxy_ws, s.tokens["ana"]), WireClient(s.proxy_ws, s.tokens["bo"])
        try:
            ana.find("GuiSliderMessage", "Frame")
            bo.find("GuiSliderMessage", "Frame")
            s.store.revoke_user("ana")
            wait_for(lambda: ana.closed is not None, 10, "the revoked page to close")
            assert ana.closed == "1008 token revoked" and bo.closed is None
            wait_for(lambda: [x.author for x in s.app.sessions.values()] == ["bo"], 10, "ana's session to end")
            with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
                WireClient(s.proxy_ws, s.tokens["ana"])
            assert refused.value.response.status_code == 401
        finally:
            ana.close()
            bo.close()


# ----------------------------------------------------------------------------- the CLI


def test_share_options_that_do_not_go_together_are_refused_before_anything_opens(tmp_path, capsys) -> None:
    db = tmp_path / "data" / "scenemark.db"
    cases = [
        (["serve", "v.mp4", "--tls", "c.pem", "k.pem"], "scenemark: error: --tls c.pem k.pem: only with --share"),
        (["serve", "v.mp4", "--share", "--author", "me"], "scenemark: error: --author me: not with --share"),
        (["serve", "v.mp4", "--share", "--tls", str(tmp_path / "c.pem"), "k.pem"],
         f"scenemark: error: --tls {tmp_path / 'c.pem'} k.pem: the certificate {tmp_path / 'c.pem'} does not exist"),
        (["serve", "v.mp4", "--host", "0.0.0.0"], "scenemark: error: --host 0.0.0.0: expected a loopback address"),
        (["demo", "--tls", "c.pem", "k.pem"], "scenemark: error: --tls c.pem k.pem: only with --share"),
    ]
    for argv, message in cases:
        assert main([*argv, "--db", str(db)]) == 1, argv
        err = capsys.readouterr().err
        assert err.startswith(message) and err.count("\n") == 1, (argv, err)
    assert not db.exists()  # refused before the store was opened


def test_serve_share_puts_the_login_in_front_and_records_the_logged_in_name(tmp_path, monkeypatch, capsys) -> None:
    import server.web.app
    from tests.test_video import write_barcode_video

    db = tmp_path / "data" / "scenemark.db"
    clip = write_barcode_video(tmp_path / "clip.mp4", 30)
    with open_store(db) as store:
        _, token = store.add_user("ana")
    seen = {}

    def serve_once(app, stop=None) -> None:
        # What a browser does: log in through the proxy, open the page, drop an anchor.
        seen["printed"] = printed = capsys.readouterr()
        wire = WireClient(f"ws://127.0.0.1:{proxy_port(printed.err)}/", token)
        try:
            wire.find("GuiMarkdownMessage", content_prefix="scenemark ready")  # the page is built
            drop = wire.find("GuiButtonGroupMessage", "Drop anchor here")
            wire.send(update_message(drop.uuid, value="TR"))
            wait_for(lambda: app.store.anchors(app.video.id), 10, "the anchor")
            seen["viser_host"] = app.server.get_host()
        finally:
            wire.close()
            app.close()

    monkeypatch.setattr(server.web.app, "serve_forever", serve_once)
    assert main(["serve", str(clip), "--share", "--port", "0", "--db", str(db)]) == 0
    assert seen["viser_host"] == "127.0.0.1"
    assert "behind a token login; 1 active user (ana)" in seen["printed"].err
    with open_store(db) as store:
        assert [(r.frame, r.label, r.author) for r in store.anchor_records(1)] == [(0, "TR", "ana")]


def proxy_port(err: str) -> int:
    """The login proxy's port from the line ``scenemark: sharing at http://localhost:PORT/ ...``."""
    line = next(line for line in err.splitlines() if "sharing at" in line)
    return int(line.split("sharing at http://localhost:")[1].split("/")[0])
