"""Playback for one browser: a real-time clock and a "latest request wins" render loop.

The loop is one thread per browser. Seeks only record the newest wanted frame and wake the
thread, so a burst of slider messages collapses into showing the last one (never an older frame
after a newer one). While playing, the frame is always ``start + elapsed * fps * speed`` on the
wall clock: when showing a frame takes longer than a frame period, the loop shows whatever frame
is due next and counts the ones it skipped; time is never stretched.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from annotator.core.errors import UserError

SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0)

log = logging.getLogger(__name__)


class PlayerError(UserError):
    """A playback setting outside what the player supports."""


def format_frame_time(frame: int, fps: float) -> str:
    """``'frame 45 · 00:01.50'``: the frame and its time as mm:ss.ff (hundredths of a second)."""
    if fps <= 0:
        raise PlayerError(f"fps {fps}: expected a positive frame rate")
    centiseconds = int(round(frame * 100 / fps))
    minutes, rest = divmod(centiseconds, 6000)
    seconds, hundredths = divmod(rest, 100)
    return f"frame {frame} · {minutes:02d}:{seconds:02d}.{hundredths:02d}"


def check_speed(speed: float) -> float:
    """``speed`` if it is one of SPEEDS, else PlayerError naming the allowed ones."""
    if speed not in SPEEDS:
        raise PlayerError(f"playback speed {speed}: expected one of {', '.join(f'{s:g}' for s in SPEEDS)}")
    return float(speed)


@dataclass(frozen=True)
class PlaybackClock:
    """Maps wall time to a frame: ``start_frame + floor((now - start_time) * fps * speed)``, clipped to the end."""

    start_frame: int
    start_time: float
    fps: float
    speed: float
    n_frames: int

    def frame_at(self, now: float) -> int:
        """The frame due at wall time ``now``."""
        elapsed = max(0.0, now - self.start_time)
        return min(self.n_frames - 1, self.start_frame + int(elapsed * self.fps * self.speed))

    def time_of(self, frame: int) -> float:
        """The wall time at which ``frame`` becomes due."""
        return self.start_time + (frame - self.start_frame) / (self.fps * self.speed)


@dataclass
class PlaybackStats:
    """What a render loop did: frames shown, frames skipped while playing, seek requests coalesced."""

    shown: int = 0
    skipped: int = 0
    requests: int = 0
    coalesced: int = 0


@dataclass
class RenderLoop:
    """One thread that shows frames through ``show(frame)``: the newest seek wins; playback keeps time.

    ``on_stop(frame)`` is called (from the loop thread) when playback reaches the last frame.
    """

    show: Callable[[int], None]
    n_frames: int
    fps: float
    on_stop: Callable[[int], None] | None = None
    clock: Callable[[], float] = time.monotonic
    stats: PlaybackStats = field(default_factory=PlaybackStats)
    _cond: threading.Condition = field(default_factory=threading.Condition, init=False, repr=False)
    _pending: int | None = field(default=None, init=False, repr=False)
    _playback: PlaybackClock | None = field(default=None, init=False, repr=False)
    _last_shown: int | None = field(default=None, init=False, repr=False)
    _stopped: bool = field(default=False, init=False, repr=False)
    _busy: bool = field(default=False, init=False, repr=False)  # show() running for a taken request
    _thread: threading.Thread | None = field(default=None, init=False, repr=False)

    def start(self) -> "RenderLoop":
        """Start the loop thread (a daemon: it never keeps the process alive)."""
        self._thread = threading.Thread(target=self._run, name="scenemark-render", daemon=True)
        self._thread.start()
        return self

    @property
    def playing(self) -> bool:
        """True while playback runs."""
        with self._cond:
            return self._playback is not None

    @property
    def last_shown(self) -> int | None:
        """The frame ``show`` was last called with (None before the first)."""
        with self._cond:
            return self._last_shown

    def request(self, frame: int) -> None:
        """Show ``frame`` as soon as possible; an older request not yet shown is dropped. During
        playback the clock restarts from ``frame``."""
        with self._cond:
            self.stats.requests += 1
            if self._pending is not None:
                self.stats.coalesced += 1
            if self._playback is not None:
                self._playback = PlaybackClock(frame, self.clock(), self.fps, self._playback.speed, self.n_frames)
            self._pending = frame
            self._cond.notify_all()

    def play(self, from_frame: int, speed: float) -> None:
        """Play from ``from_frame`` at ``speed`` times real time."""
        check_speed(speed)
        with self._cond:
            self._playback = PlaybackClock(from_frame, self.clock(), self.fps, speed, self.n_frames)
            self._pending = None
            self._cond.notify_all()

    def set_speed(self, speed: float, current_frame: int) -> None:
        """Change the speed; playback continues from ``current_frame`` without a jump."""
        check_speed(speed)
        with self._cond:
            if self._playback is not None:
                self._playback = PlaybackClock(current_frame, self.clock(), self.fps, speed, self.n_frames)
                self._cond.notify_all()

    def pause(self) -> None:
        """Stop playback where it is."""
        with self._cond:
            self._playback = None
            self._cond.notify_all()

    def stop(self, timeout: float = 2.0) -> None:
        """End the loop thread and wait for it."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until no seek is pending and ``show`` has returned for it (tests, benchmarks)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._pending is not None or self._busy:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def _next_target(self) -> int | None:
        """Under the lock: the frame to show now, or None after waiting for something to do."""
        if self._pending is not None:
            target, self._pending = self._pending, None
            return target
        playback = self._playback
        if playback is None:
            self._cond.wait()
            return None
        now = self.clock()
        due = playback.frame_at(now)
        if due != self._last_shown:
            return due
        if due >= self.n_frames - 1:
            self._playback = None
            return None
        self._cond.wait(max(0.0, playback.time_of(due + 1) - now))
        return None

    def _run(self) -> None:
        while True:
            with self._cond:
                if self._stopped:
                    return
                target = self._next_target()
                if target is None:
                    continue
                playing = self._playback is not None
                previous = self._last_shown
                self._busy = True
            try:
                self.show(target)
            finally:
                with self._cond:
                    self._busy = False
                    self._last_shown = target
                    self.stats.shown += 1
                    if playing and previous is not None and target > previous + 1:
                        self.stats.skipped += target - previous - 1
                    reached_end = playing and self._playback is not None and target >= self.n_frames - 1
                    if reached_end:
                        self._playback = None
                    self._cond.notify_all()
            if reached_end and self.on_stop is not None:
                self.on_stop(target)


class FrameNotifier:
    """Calls frame listeners with the newest shown frame on a thread of its own ("latest wins").

    The render loop only records the frame and wakes this thread, so a slow listener (a DS plot,
    a trajectory recolour) never delays the next frame; frames shown while a listener runs
    collapse into the newest. A listener's exception is logged, not raised.
    """

    def __init__(self, listeners: list[Callable[[int], None]]) -> None:
        self.listeners = listeners
        self._cond = threading.Condition()
        self._pending: int | None = None
        self._busy = False
        self._stopped = False
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the notifier thread."""
        self._thread = threading.Thread(target=self._run, name="scenemark-frame-listeners", daemon=True)
        self._thread.start()

    def notify(self, frame: int) -> None:
        """Frame ``frame`` is on screen: the listeners get it (or a newer one) soon."""
        with self._cond:
            self._pending = frame
            self._cond.notify()

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until no frame is pending or being handled; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._pending is None and not self._busy, timeout)

    def stop(self, timeout: float = 2.0) -> None:
        """End the thread (``timeout`` 0: do not wait for it)."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        if self._thread is not None and timeout > 0 and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._stopped)
                if self._stopped:
                    return
                frame, self._pending, self._busy = self._pending, None, True
            for listener in list(self.listeners):
                try:
                    listener(frame)
                except Exception:
                    log.exception("frame listener failed on frame %d", frame)
            with self._cond:
                self._busy = False
                self._cond.notify_all()
