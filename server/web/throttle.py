"""Run an action at most once per interval, the latest request always served: the fan-out of
changes to every browser under load.

``request()`` marks the action pending and returns at once; the throttle's own thread runs it at
once when it has not run for ``interval_s`` (an edit after a quiet spell reaches every page within
a thread switch), else once the interval has passed, however many requests came meanwhile. The
caller never runs it: the browser that made an edit is not kept waiting while every other page is
redrawn. The action never runs twice at the same time, and a request made while it runs is served
by a later run (so the newest state is always shown).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Callable

log = logging.getLogger(__name__)

# Under load (many browsers editing at once) the other browsers get the newest state at most this
# often, not once per edit: each fan-out costs every page a redraw; the editing browser itself is
# updated at once.
FAN_OUT_INTERVAL_S = 0.1


class Throttle:
    """``action`` at most once per ``interval_s``, leading and trailing edge."""

    def __init__(self, action: Callable[[], None], interval_s: float, name: str = "throttle") -> None:
        self._action = action
        self._interval = interval_s
        self._cond = threading.Condition()
        self._pending = False
        self._running = False
        self._last = -math.inf
        self._closed = False
        self.runs = 0  # how many times the action ran (tests and benchmarks)
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def request(self) -> None:
        """Ask for the action: the throttle's thread runs it at once if it is due, else once the
        interval has passed. Returns without waiting."""
        with self._cond:
            if self._closed:
                return
            self._pending = True
            self._cond.notify_all()

    def _run(self) -> None:
        try:
            self._action()
        except Exception:  # a failed fan-out must not stop later ones
            log.exception("throttled action failed")
        finally:
            with self._cond:
                self._running = False
                self.runs += 1
                self._cond.notify_all()

    def _loop(self) -> None:
        with self._cond:
            while not self._closed:
                if not self._pending or self._running:
                    self._cond.wait()
                    continue
                wait = self._last + self._interval - time.monotonic()
                if wait > 0:
                    self._cond.wait(wait)
                    continue
                self._pending, self._running, self._last = False, True, time.monotonic()
                self._cond.release()
                try:
                    self._run()
                finally:
                    self._cond.acquire()

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until no request is pending or running (tests); False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._pending and not self._running, timeout)

    def close(self) -> None:
        """Stop the thread; pending requests are dropped."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(2.0)
