"""The fan-out throttle: at most once per interval, the newest request always served, never in the
caller's thread."""

from __future__ import annotations

import threading
import time

from server.web.throttle import Throttle


class Recorder:
    """An action that records when and where it ran, and whether two runs overlapped."""

    def __init__(self, seconds: float = 0.0) -> None:
        self.seconds = seconds
        self.starts: list[float] = []
        self.threads: set[str] = set()
        self.overlapped = False
        self._running = 0
        self._lock = threading.Lock()

    def __call__(self) -> None:
        with self._lock:
            self._running += 1
            self.overlapped |= self._running > 1
            self.starts.append(time.monotonic())
            self.threads.add(threading.current_thread().name)
        time.sleep(self.seconds)
        with self._lock:
            self._running -= 1


def test_a_request_after_a_quiet_spell_runs_at_once_on_the_throttles_thread() -> None:
    action = Recorder()
    throttle = Throttle(action, 1.0, name="fan-out-test")
    try:
        asked = time.monotonic()
        throttle.request()
        assert throttle.flush(2.0)
        assert len(action.starts) == 1 and action.starts[0] - asked < 0.5  # not held back by the interval
        assert action.threads == {"fan-out-test"}  # the caller never runs it
    finally:
        throttle.close()


def test_many_requests_run_once_per_interval_and_the_last_one_is_served() -> None:
    action = Recorder(seconds=0.01)
    throttle = Throttle(action, 0.1)
    try:
        began = time.monotonic()
        last = began
        while time.monotonic() - began < 0.55:  # requests every 2 ms for about half a second
            throttle.request()
            last = time.monotonic()
            time.sleep(0.002)
        assert throttle.flush(2.0)
        runs = len(action.starts)
        assert 4 <= runs <= 8, runs  # ~0.55 s / 0.1 s, leading and trailing edge, not ~250
        gaps = [b - a for a, b in zip(action.starts, action.starts[1:])]
        assert min(gaps) >= 0.1 - 0.005
        assert action.starts[-1] >= last - 0.011  # a run started after (or during) the newest request's wait
        assert not action.overlapped and throttle.runs == runs
    finally:
        throttle.close()


def test_a_request_made_while_the_action_runs_gets_a_later_run() -> None:
    action = Recorder(seconds=0.15)
    throttle = Throttle(action, 0.05)
    try:
        throttle.request()
        time.sleep(0.05)  # the first run is under way
        throttle.request()
        assert throttle.flush(2.0)
        assert len(action.starts) == 2 and not action.overlapped
    finally:
        throttle.close()


def test_a_failing_action_does_not_stop_later_runs(caplog) -> None:
    calls: list[int] = []

    def action() -> None:
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("boom")

    throttle = Throttle(action, 0.01)
    try:
        throttle.request()
        assert throttle.flush(2.0)
        throttle.request()
        assert throttle.flush(2.0)
        assert len(calls) == 2 and "throttled action failed" in caplog.text
    finally:
        throttle.close()


def test_close_drops_pending_requests() -> None:
    action = Recorder()
    throttle = Throttle(action, 10.0)
    throttle.request()
    assert throttle.flush(2.0) and len(action.starts) == 1
    throttle.request()  # due only in 10 s
    throttle.close()
    throttle.request()  # after close: ignored
    time.sleep(0.05)
    assert len(action.starts) == 1
