"""Who is behind each browser of a shared server (``serve --share``).

The login proxy (``server.share``) checks a browser's token, then opens its own websocket to viser
on loopback carrying a **ticket**: 32 random bytes it has just registered here under the user's
name, in the ``X-Scenemark-Ticket`` request header. As viser accepts that websocket, and before it
sends the page anything, ``Identities`` reads the header of the handshake (``gui.on_websocket_open``),
redeems the ticket (once: it is then gone, and it expires after ``TICKET_TTL_S`` anyway) and records
the name under viser's client id; every edit from that browser is stored under that name.

Why this cannot be forged: a browser never sees a ticket (the proxy makes it per connection, sends it
only over loopback to viser, and builds the upstream handshake itself, so a header or query the
browser sends is not passed on); a ticket is good once, for seconds; and a websocket that reaches
viser without a valid one (a local process connecting to viser's loopback port directly) is closed
before viser sends it any message, so it neither reads the data nor acts as anyone.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import viser

from . import gui as adapter

log = logging.getLogger(__name__)

TICKET_HEADER = "X-Scenemark-Ticket"
TICKET_TTL_S = 30.0


@dataclass
class Tickets:
    """One-use tickets: the proxy issues one per websocket it forwards, viser's connect redeems it."""

    ttl_s: float = TICKET_TTL_S
    clock: Callable[[], float] = time.monotonic
    _pending: dict[str, tuple[str, float]] = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def issue(self, user: str) -> str:
        """A fresh ticket naming ``user``, good once within ``ttl_s`` seconds."""
        ticket = secrets.token_urlsafe(32)
        now = self.clock()
        with self._lock:
            for stale in [t for t, (_, expires) in self._pending.items() if expires <= now]:
                del self._pending[stale]  # a proxy whose upstream connect failed never redeems its ticket
            self._pending[ticket] = (user, now + self.ttl_s)
        return ticket

    def redeem(self, ticket: str | None) -> str | None:
        """The user a ticket names, once (None for a missing, unknown, used or expired ticket)."""
        if not ticket:
            return None
        with self._lock:
            entry = self._pending.pop(ticket, None)
        if entry is None or entry[1] <= self.clock():
            return None
        return entry[0]

    def outstanding(self) -> int:
        """Tickets issued and not yet redeemed or purged (tests)."""
        with self._lock:
            return len(self._pending)


@dataclass
class Identities:
    """The logged-in user of every websocket of one viser server."""

    tickets: Tickets = field(default_factory=Tickets)
    _users: dict[int, str] = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    refused: int = 0  # websockets closed for want of a valid ticket

    def attach(self, server: viser.ViserServer) -> None:
        """Check every websocket that opens on ``server`` from now on (call before it serves anyone)."""
        adapter.on_websocket_open(server, self._opened)
        adapter.on_websocket_close(server, self._closed)

    def user_of(self, client_id: int) -> str | None:
        """The name a connected client logged in as (None: unknown, e.g. already gone)."""
        with self._lock:
            return self._users.get(client_id)

    def _opened(self, client_id: int, headers: Mapping[str, str]) -> bool:
        user = self.tickets.redeem(headers.get(TICKET_HEADER))
        if user is None:
            with self._lock:
                self.refused += 1
            log.warning("closed websocket %d: no valid login ticket (not opened through the login proxy)", client_id)
            return False
        with self._lock:
            self._users[client_id] = user
        return True

    def _closed(self, client_id: int) -> None:
        with self._lock:
            self._users.pop(client_id, None)
