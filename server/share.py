"""``serve --share``: a login proxy (aiohttp) in front of a viser server that listens on loopback only.

Every request needs a valid annotator token (``scenemark users add``): in the query once
(``/?token=…``, the login URL), then in a cookie the proxy sets (HttpOnly, SameSite=Strict, Secure
with TLS). A request without a valid one gets 401 and nothing is forwarded; wrong tokens are counted
per client address and past ``MAX_FAILURES`` in ``FAILURE_WINDOW_S`` every request from that address
gets 429 until the window passes. A valid request is forwarded: GET to viser's page server, a
websocket to viser's websocket with a one-use ticket naming the user (``server.web.identity``), so
that the name on every edit is the logged-in one. Pages of a revoked token are closed within
``RECHECK_S`` seconds.

Tokens never reach a log: the access log is off, and the token is taken out of the address bar
(the login answer sets the cookie and moves to the same path without it), out of forwarded URLs and
headers (no Cookie is passed to viser).
"""

from __future__ import annotations

import asyncio
import collections
import html
import logging
import socket
import ssl
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable
from urllib.parse import urlencode, urlsplit

import aiohttp
from aiohttp import WSMsgType, web

from annotator.core.errors import UserError
from store import Store, open_store

from .web.identity import TICKET_HEADER, Tickets

log = logging.getLogger(__name__)

COOKIE_NAME = "scenemark_token"
COOKIE_MAX_AGE_S = 30 * 24 * 3600  # a bookmark of the page keeps working; revoking ends it at once
MAX_FAILURES = 10
FAILURE_WINDOW_S = 60.0
MAX_TRACKED_ADDRESSES = 10_000  # a spray from many addresses cannot grow the counter without bound
# The largest message a browser may send through the proxy. viser's client sends uploads in parts
# far smaller than this; the annotator refuses any upload over 5 MB as it starts (gui.limit_uploads).
MAX_CLIENT_MESSAGE_BYTES = 8 * 1024 * 1024
RECHECK_S = 2.0
# Request headers worth passing to viser's page server (never Cookie or Authorization).
_FORWARDED_REQUEST_HEADERS = ("Accept", "Accept-Encoding", "Accept-Language", "User-Agent", "If-None-Match",
                              "If-Modified-Since")
_FORWARDED_RESPONSE_HEADERS = ("Content-Type", "Content-Encoding", "Cache-Control", "ETag", "Last-Modified")

LOGIN_HINT = ("log in with the URL that `scenemark users add NAME` printed (it ends in ?token=...); "
              "ask whoever runs this server for one")


class ShareError(UserError):
    """A --share setting a user can get wrong (certificate, port)."""


@dataclass
class FailedLogins:
    """Wrong tokens per client address in a sliding window: past ``limit`` the address waits."""

    limit: int = MAX_FAILURES
    window_s: float = FAILURE_WINDOW_S
    clock: Callable[[], float] = time.monotonic
    _failures: dict[str, collections.deque[float]] = field(default_factory=dict, repr=False)

    def retry_after(self, address: str) -> float:
        """Seconds ``address`` must wait before its next attempt (0: it may try now)."""
        failures = self._recent(address)
        if failures is None or len(failures) < self.limit:
            return 0.0
        return max(0.001, failures[0] + self.window_s - self.clock())

    def record(self, address: str) -> None:
        """Count one wrong token from ``address``."""
        failures = self._recent(address)
        if failures is None:
            if len(self._failures) >= MAX_TRACKED_ADDRESSES:
                self._failures.pop(next(iter(self._failures)))  # the longest-tracked address
            failures = self._failures[address] = collections.deque()
        failures.append(self.clock())
        while len(failures) > self.limit:
            failures.popleft()

    def _recent(self, address: str) -> collections.deque[float] | None:
        failures = self._failures.get(address)
        if failures is None:
            return None
        cutoff = self.clock() - self.window_s
        while failures and failures[0] <= cutoff:
            failures.popleft()
        if not failures:
            del self._failures[address]
            return None
        return failures


def tls_context(cert: str, key: str) -> ssl.SSLContext:
    """A server TLS context from a PEM certificate (chain) and its private key; ShareError naming
    the file when either cannot be read or they do not belong together."""
    for what, path in (("certificate", cert), ("key", key)):
        if not Path(path).is_file():
            raise ShareError(f"--tls {cert} {key}: the {what} {path} does not exist or is not a file; "
                             "expected a PEM certificate and its PEM private key")
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        context.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as exc:
        raise ShareError(f"--tls {cert} {key}: cannot load them ({exc}); expected a PEM certificate and the PEM "
                         "private key it was made for (unencrypted)") from exc
    return context


def _without_token(request: web.Request) -> str:
    """The request's path and query, less any token parameter."""
    query = [(k, v) for k, v in request.query.items() if k != "token"]
    return request.path + (f"?{urlencode(query)}" if query else "")


def _text(status: int, message: str, headers: dict[str, str] | None = None) -> web.Response:
    return web.Response(status=status, text=f"scenemark: {message}\n", headers={"Cache-Control": "no-store", **(headers or {})})


@dataclass(eq=False)  # one per connection, kept in a set by identity
class _Pipe:
    """One forwarded websocket: the browser's side, viser's side and the token that opened it."""

    token: str
    user: str
    browser: web.WebSocketResponse
    viser: aiohttp.ClientWebSocketResponse


class LoginProxy:
    """The aiohttp application: authenticate, then forward to viser at ``127.0.0.1:upstream_port``."""

    def __init__(self, authenticate: Callable[[str], str | None], tickets: Tickets, upstream_port: int,
                 secure_cookie: bool = False, failures: FailedLogins | None = None) -> None:
        self.authenticate = authenticate
        self.tickets = tickets
        self.upstream = f"127.0.0.1:{upstream_port}"
        self.secure_cookie = secure_cookie
        self.failures = failures or FailedLogins()
        self.pipes: set[_Pipe] = set()
        self.refused = collections.Counter()  # status -> count (tests and the bench read it)
        self._client: aiohttp.ClientSession | None = None
        self._recheck: asyncio.Task | None = None

    def application(self) -> web.Application:
        """The aiohttp app: one catch-all route."""
        app = web.Application(client_max_size=64 * 1024)  # viser's page server takes GET requests only
        app.router.add_route("*", "/{tail:.*}", self.handle)
        app.on_startup.append(self._startup)
        app.on_shutdown.append(self._shutdown)
        return app

    async def _startup(self, _app: web.Application) -> None:
        # auto_decompress=False: viser's gzip bodies pass through as they are, with their header.
        self._client = aiohttp.ClientSession(auto_decompress=False, cookie_jar=aiohttp.DummyCookieJar())
        self._recheck = asyncio.get_running_loop().create_task(self._recheck_tokens())

    async def _shutdown(self, _app: web.Application) -> None:
        if self._recheck is not None:
            self._recheck.cancel()
        for pipe in list(self.pipes):
            await pipe.browser.close(code=1001, message=b"server shutting down")
            await pipe.viser.close()
        if self._client is not None:
            await self._client.close()

    def _refuse(self, status: int, message: str, headers: dict[str, str] | None = None) -> web.Response:
        self.refused[status] += 1
        return _text(status, message, headers)

    async def handle(self, request: web.Request) -> web.StreamResponse:
        """Every request: refuse (429, 401, 403, 405) or forward."""
        address = request.remote or "unknown"
        wait = self.failures.retry_after(address)
        if wait > 0:
            return self._refuse(429, f"too many wrong tokens from {address}; try again in {wait:.0f} s",
                                {"Retry-After": str(max(1, round(wait)))})
        query_token = request.query.get("token")
        token = query_token if query_token is not None else request.cookies.get(COOKIE_NAME)
        if token is None:
            return self._refuse(401, f"not logged in: {LOGIN_HINT}", {"WWW-Authenticate": 'Token realm="scenemark"'})
        user = self.authenticate(token)
        if user is None:
            self.failures.record(address)
            response = self._refuse(401, f"that token is wrong or was revoked: {LOGIN_HINT}",
                                    {"WWW-Authenticate": 'Token realm="scenemark"'})
            if query_token is None:
                response.del_cookie(COOKIE_NAME, path="/")
            return response
        if request.headers.get("Upgrade", "").lower() == "websocket":
            return await self._forward_websocket(request, token, user)
        if request.method != "GET":
            return self._refuse(405, f"{request.method} is not served here: expected GET", {"Allow": "GET"})
        if query_token is not None:
            return self._login(request, token)
        return await self._forward_http(request)

    def _login(self, request: web.Request, token: str) -> web.Response:
        """Keep the token in a cookie and go to the same page without it in the address bar.

        A page that moves on by itself rather than a redirect: after a redirect from a link on another
        site the browser would not send a SameSite=Strict cookie; from this page it does.
        """
        target = html.escape(_without_token(request), quote=True)
        body = (f'<!doctype html><meta charset="utf-8"><meta http-equiv="refresh" content="0; url={target}">'
                f'<title>scenemark</title><p>Logged in. <a href="{target}">Open the annotator</a>.</p>')
        response = web.Response(text=body, content_type="text/html",
                                headers={"Cache-Control": "no-store", "Referrer-Policy": "no-referrer"})
        response.set_cookie(COOKIE_NAME, token, max_age=COOKIE_MAX_AGE_S, path="/", httponly=True,
                            samesite="Strict", secure=self.secure_cookie)
        return response

    async def _forward_http(self, request: web.Request) -> web.Response:
        assert self._client is not None
        headers = {k: request.headers[k] for k in _FORWARDED_REQUEST_HEADERS if k in request.headers}
        try:
            async with self._client.get(f"http://{self.upstream}{_without_token(request)}", headers=headers,
                                        allow_redirects=False) as upstream:
                body = await upstream.read()
                passed = {k: upstream.headers[k] for k in _FORWARDED_RESPONSE_HEADERS if k in upstream.headers}
                return web.Response(status=upstream.status, body=body, headers=passed)
        except aiohttp.ClientError as exc:
            log.warning("viser did not answer a page request: %s", exc)
            return self._refuse(502, "the annotator behind this proxy did not answer")

    async def _forward_websocket(self, request: web.Request, token: str, user: str) -> web.StreamResponse:
        assert self._client is not None
        origin = request.headers.get("Origin")
        if origin is not None and urlsplit(origin).netloc != request.host:
            return self._refuse(403, f"websocket from origin {origin}: expected this server's own page ({request.host})")
        offered = [p.strip() for p in request.headers.get("Sec-WebSocket-Protocol", "").split(",")]
        protocols = [p for p in offered if p.startswith("viser-v")]
        if not web.WebSocketResponse(protocols=protocols).can_prepare(request).ok:
            return self._refuse(400, "not a valid websocket handshake")  # before anything is opened to viser
        # The upstream handshake is built here from nothing but the protocol and a fresh ticket: no
        # header, query or cookie of the browser's reaches viser, so none can claim a name.
        ticket = self.tickets.issue(user)
        try:
            upstream = await self._client.ws_connect(
                f"ws://{self.upstream}{request.path}", protocols=protocols, headers={TICKET_HEADER: ticket},
                max_msg_size=0, compress=0, autoping=True,
            )
        except (aiohttp.ClientError, asyncio.TimeoutError) as exc:
            self.tickets.redeem(ticket)  # never used: drop it now
            log.warning("viser refused a websocket: %s", exc)
            return self._refuse(502, "the annotator behind this proxy refused the connection")
        browser = web.WebSocketResponse(protocols=[upstream.protocol] if upstream.protocol else (),
                                        max_msg_size=MAX_CLIENT_MESSAGE_BYTES, compress=False, autoping=True)
        try:
            await browser.prepare(request)
        except Exception:
            await upstream.close()
            raise
        pipe = _Pipe(token, user, browser, upstream)
        self.pipes.add(pipe)
        try:
            await _pump(browser, upstream)
        finally:
            self.pipes.discard(pipe)
            await upstream.close()
            await browser.close()
        return browser

    async def _recheck_tokens(self) -> None:
        """Close the pages of tokens revoked (or users removed) since they logged in."""
        while True:
            await asyncio.sleep(RECHECK_S)
            for pipe in list(self.pipes):
                try:
                    still = self.authenticate(pipe.token)
                except Exception:  # a locked or closing database: check again next time
                    log.exception("token recheck failed")
                    continue
                if still is None:
                    await pipe.browser.close(code=1008, message=b"token revoked")
                    await pipe.viser.close()


async def _pump(browser: web.WebSocketResponse, upstream: aiohttp.ClientWebSocketResponse) -> None:
    """Copy binary messages both ways until either side closes; a text message (viser never sends
    or expects one) closes the browser's side (1003)."""

    async def from_browser() -> None:
        async for message in browser:
            if message.type == WSMsgType.BINARY:
                await upstream.send_bytes(message.data)
            elif message.type == WSMsgType.TEXT:
                await browser.close(code=1003, message=b"binary messages only")
                return

    async def from_viser() -> None:
        async for message in upstream:
            if message.type == WSMsgType.BINARY:
                await browser.send_bytes(message.data)

    tasks = [asyncio.ensure_future(from_browser()), asyncio.ensure_future(from_viser())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


class ShareServer:
    """The login proxy serving on ``host:port`` from its own thread and event loop."""

    def __init__(self, proxy: LoginProxy, host: str, port: int, tls: ssl.SSLContext | None = None) -> None:
        self.proxy = proxy
        self.host = host
        self.tls = tls
        self.port = port
        self._loop = asyncio.new_event_loop()
        self._runner: web.AppRunner | None = None
        self._store: Store | None = None  # the tokens' store connection, closed by stop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="scenemark-share", daemon=True)

    @classmethod
    def start(cls, db: str | Path, tickets: Tickets, upstream_port: int, host: str = "127.0.0.1", port: int = 8080,
              tls: ssl.SSLContext | None = None, failures: FailedLogins | None = None) -> "ShareServer":
        """Serve the proxy for viser at ``127.0.0.1:upstream_port``, checking tokens against the store at
        ``db`` (its own connection); ShareError when ``host:port`` cannot be bound."""
        store = open_store(db)

        def authenticate(token: str) -> str | None:
            user = store.user_for_token(token)
            return None if user is None else user.name

        proxy = LoginProxy(authenticate, tickets, upstream_port, secure_cookie=tls is not None, failures=failures)
        server = cls(proxy, host, port, tls)
        server._store = store
        server._thread.start()
        try:
            asyncio.run_coroutine_threadsafe(server._serve(), server._loop).result(timeout=30)
        except OSError as exc:
            server.stop()
            raise ShareError(f"--host {host} --port {port}: cannot listen there ({exc.strerror or exc}); "
                             "expected a free port on an address of this machine") from exc
        except BaseException:
            server.stop()
            raise
        return server

    async def _serve(self) -> None:
        # access_log=None: an access log line would carry the login URL's token.
        self._runner = web.AppRunner(self.proxy.application(), access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, ssl_context=self.tls)
        await site.start()
        if self._runner.addresses:
            self.port = self._runner.addresses[0][1]  # port 0: the one the OS chose

    @property
    def url(self) -> str:
        """Where the team opens the annotator (add ``?token=…`` to log in)."""
        shown = "localhost" if self.host in ("127.0.0.1", "localhost", "::1") else self.host
        if shown in ("0.0.0.0", "::", ""):
            shown = socket.getfqdn()  # every address of this machine: name it as the team would
        if ":" in shown:
            shown = f"[{shown}]"
        return f"{'https' if self.tls else 'http'}://{shown}:{self.port}"

    def stop(self) -> None:
        """Close every forwarded websocket and stop serving (idempotent)."""
        if self._loop.is_closed():
            return
        if self._runner is not None and self._thread.is_alive():
            try:
                asyncio.run_coroutine_threadsafe(self._runner.cleanup(), self._loop).result(timeout=10)
            except Exception:
                log.exception("login proxy shutdown")
        self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread.is_alive():
            self._thread.join(5)
        self._loop.close()
        if self._store is not None:
            self._store.close()
