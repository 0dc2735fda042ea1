"""One browser's annotator: its player, and the public interface every panel builds on.

A ``ClientSession`` owns one browser's GUI (built with ``client.gui``, so each browser has its own
current frame, playback and speed), its ``RenderLoop`` thread and the player panel. Every other
panel (anchors, import/export, train and review, trajectory, live labelling) is installed by
whoever builds the app (``AnnotatorApp.panel_builders``) and talks to the session only through
the public members below:

- state: ``app``, ``gui``, ``client``, ``author`` (the name on this browser's edits), ``frame``, ``n_frames``, ``snapshot``, ``review_run``,
  ``player_tab`` (to add folders under the player), ``status``;
- actions: ``seek``, ``step``, ``set_view`` / ``zoom`` (the frames the strips and the Frame slider
  span), ``set_review_run``, ``set_lower_strip``, ``set_ghosts``, ``set_status``,
  ``commit`` (after a store write: every browser refreshes, this one says what happened),
  ``deliver`` (a file download);
- wiring: ``attempt`` (run a user action: a ``UserError`` becomes a message), ``add_button``,
  ``add_hotkey``, ``writing()`` (GUI writes under the session's lock, as the app's own, sent at
  once), and the listener lists ``frame_listeners``, ``run_listeners``, ``snapshot_listeners``,
  ``derived_listeners``, ``close_listeners``;
- for tests and benchmarks: ``buttons`` and ``commands`` by the label a user reads, ``panels`` by
  name, ``wait_shown``, ``wait_listeners``, ``last_download``.
"""

from __future__ import annotations

import logging
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterator

import numpy as np
import viser

from annotator.core.errors import UserError
from store import Run

from . import gui as adapter
from .player import SPEEDS, FrameNotifier, RenderLoop, format_frame_time
from .snapshot import VideoSnapshot
from .timeline import DEFAULT_WIDTH as TIMELINE_WIDTH
from .timeline import TimelineRenderer, View, draw_cursor, in_view, stack_strips, whole_view

if TYPE_CHECKING:
    from .app import AnnotatorApp

log = logging.getLogger(__name__)

READY_TEXT = "scenemark ready"
MAX_STATUS_CHARS = 2000
PLAYER_PANEL_WIDTH = 680
SEEK_OPTIONS = ("Start", "-10", "-1", "+1", "+10", "End")
SEEK_DELTAS = {"-10": -10, "-1": -1, "+1": 1, "+10": 10}
SPEED_OPTIONS = tuple(f"{s:g}x" for s in SPEEDS)
ZOOM_OPTIONS = ("Zoom in", "Zoom out", "Whole video")
ZOOM_FACTOR = 2.0  # one zoom step halves (or doubles) the frames in view
MIN_ZOOM_FRAMES = 20  # the narrowest view: 50 strip columns a frame at the default width


class AppError(UserError):
    """A user action the page refuses (bad input, nothing to act on); nothing was changed."""


def status_markdown(message: str, error: bool) -> str:
    """The status line's markdown; an error's (possibly multi-line) message is shown as code."""
    if not error:
        return message
    body = message.replace("```", "'''")
    return f"**Not done:**\n\n```\n{body}\n```"


@dataclass(frozen=True)
class PlayerHandles:
    """The player panel's widgets."""

    panel: viser.PanelHandle
    tab: viser.GuiTabHandle  # other panels add folders under the player here
    image: viser.GuiImageHandle
    timeline: viser.GuiImageHandle
    slider: viser.GuiSliderHandle
    zoom: viser.GuiMultiSliderHandle  # the frames in view, over the whole video
    zoom_buttons: viser.GuiButtonGroupHandle
    frame_box: viser.GuiNumberHandle
    time: viser.GuiMarkdownHandle
    seek: viser.GuiButtonGroupHandle
    play: viser.GuiButtonHandle
    speed: viser.GuiDropdownHandle
    status: viser.GuiMarkdownHandle


@dataclass
class ClientSession:
    """One browser's annotator: its player, current frame and playback, and the panels' interface."""

    app: "AnnotatorApp" = field(repr=False)
    gui: viser.GuiApi = field(repr=False)
    client: viser.ClientHandle | None = field(repr=False)
    author: str = "browser"  # the name stored with this browser's edits (the logged-in user on a shared server)
    speed: float = 1.0
    status: str = ""
    last_download: tuple[str, bytes] | None = None
    # Other panels by name ("anchors", "transfer", "review", "trajectory", "live"), and the
    # buttons and hotkeys of every panel by the label a user reads (tests press them).
    panels: dict[str, Any] = field(default_factory=dict, repr=False)
    buttons: dict[str, viser.GuiButtonHandle] = field(default_factory=dict, repr=False)
    commands: dict[str, viser.CommandHandle] = field(default_factory=dict, repr=False)
    # Hooks: a newly shown frame (on a notifier thread, newest wins, off the render path), the
    # reviewed run, every new snapshot of the video's state, and the session's close.
    frame_listeners: list[Callable[[int], None]] = field(default_factory=list, repr=False)
    run_listeners: list[Callable[[Run | None], None]] = field(default_factory=list, repr=False)
    snapshot_listeners: list[Callable[[VideoSnapshot], None]] = field(default_factory=list, repr=False)
    # What is derived from the anchors rather than showing them (the review's reference labels,
    # mismatch spans, Table I): in the browser that made the edit it follows with the app's
    # fan-out, so that browser's edit is confirmed without waiting for it; elsewhere it comes with
    # the snapshot itself.
    derived_listeners: list[Callable[[], None]] = field(default_factory=list, repr=False)
    close_listeners: list[Callable[[], None]] = field(default_factory=list, repr=False)
    player: PlayerHandles | None = field(default=None, repr=False)
    _target: int = 0
    _seek_source: str = "other"  # the control behind the newest seek
    _seek_lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _snapshot: VideoSnapshot | None = field(default=None, repr=False)
    _closed: bool = field(default=False, repr=False)
    _review_run: Run | None = field(default=None, repr=False)
    _lower_draw: Callable[[View], np.ndarray] | None = field(default=None, repr=False)  # draws the strip under the timeline
    _lower_strip: np.ndarray | None = field(default=None, repr=False)  # ... as drawn for the current view

    def __post_init__(self) -> None:
        cache = self.app.cache
        self.clips = self.app.store.clips(self.app.video.id)  # a joined video's clips: cuts drawn on the strip
        self.timeline = TimelineRenderer(cache.n_frames, TIMELINE_WIDTH, cuts=tuple(c.start_frame for c in self.clips[1:]))
        self.loop = RenderLoop(self._show, cache.n_frames, cache.fps, on_stop=self._playback_ended)
        self.frame_notifier = FrameNotifier(self.frame_listeners)

    # ------------------------------------------------------------------ state

    @property
    def n_frames(self) -> int:
        """Frames in the video."""
        return self.app.cache.n_frames

    @property
    def frame(self) -> int:
        """The current frame: the newest one asked for, or the one playback shows."""
        return self._target

    @property
    def shown_frame(self) -> int | None:
        """The frame the player image shows now (None before the first)."""
        return self.loop.last_shown

    @property
    def playing(self) -> bool:
        """True while this browser plays the video."""
        return self.loop.playing

    @property
    def snapshot(self) -> VideoSnapshot:
        """The anchors, categories and counts this browser shows."""
        assert self._snapshot is not None
        return self._snapshot

    @property
    def player_tab(self) -> viser.GuiTabHandle:
        """The player's tab: panels that belong beside the video (review) add their folders here."""
        assert self.player is not None
        return self.player.tab

    @property
    def review_run(self) -> Run | None:
        """The run this browser reviews (None before the first model)."""
        return self._review_run

    def set_review_run(self, run: Run | None) -> None:
        """Review ``run`` from now on; every run listener is told (its errors are logged, not raised)."""
        self._review_run = run
        for listener in list(self.run_listeners):
            try:
                listener(run)
            except Exception:
                log.exception("run listener failed for run %s", None if run is None else run.id)

    def set_lower_strip(self, draw: Callable[[View], np.ndarray] | None) -> None:
        """Show the strip ``draw(view)`` returns (same width as the timeline, e.g. the predicted
        labels of the frames in view) under the timeline strip; it is drawn again when the view
        changes. None removes it."""
        strip = None if draw is None else draw(self.view)
        with self._lock:
            self._lower_draw = draw
            previous = self._lower_strip
            if previous is strip or (previous is not None and strip is not None and np.array_equal(previous, strip)):
                return  # each redraw re-encodes the strip for this browser: only when it changed
            self._lower_strip = strip
        self._refresh_timeline()

    def set_ghosts(self, ghosts: list[tuple[int, str]]) -> None:
        """Mark suggested anchors on the timeline: (frame, "add" | "check")."""
        if self.timeline.set_ghosts(ghosts):
            self._refresh_timeline()

    # ------------------------------------------------------------------ the view (zoom)

    @property
    def view(self) -> View:
        """The frames the strips and the Frame slider span: (first, last), the whole video unless zoomed."""
        return self.timeline.view

    def set_view(self, first: int, last: int, source: str = "other") -> None:
        """Zoom the strips and the Frame slider to frames ``first``..``last`` (at least
        MIN_ZOOM_FRAMES of them, or the whole video when shorter); the current frame moves into the
        view when it lies outside. ``source`` "zoom": the Zoom slider asked, and is not written back."""
        n = self.n_frames
        if not 0 <= int(first) <= int(last) < n:
            raise AppError(f"view {first}..{last}: expected frames 0 <= first <= last <= {n - 1}")
        first, last = self._widened(int(first), int(last))
        with self._seek_lock:
            self._apply_view((first, last), write_zoom=source != "zoom")
            frame = self.frame
            if not in_view(frame, (first, last)):
                self.seek(min(max(frame, first), last))

    def zoom(self, factor: float) -> None:
        """Show ``factor`` times fewer frames (a factor below 1 shows more), keeping the current frame
        where it is on the strip."""
        first, last = self.view
        frame = min(max(self.frame, first), last)
        span = last - first
        new_span = min(max(int(round(span / factor)), 1), self.n_frames - 1)
        offset = 0 if span == 0 else int(round((frame - first) * new_span / span))
        start = min(max(frame - offset, 0), self.n_frames - 1 - new_span)
        self.set_view(*self._widened(start, start + new_span))
        first, last = self.view
        self.set_status(f"showing frames {first}-{last} ({last - first + 1} of {self.n_frames})")

    def _widened(self, first: int, last: int) -> View:
        """``first..last`` widened (around its middle, inside the video) to MIN_ZOOM_FRAMES frames."""
        n = self.n_frames
        want = min(MIN_ZOOM_FRAMES, n) - 1
        if last - first >= want:
            return first, last
        start = min(max((first + last - want) // 2, 0), n - 1 - want)
        return start, start + want

    def _move_view(self, view: View) -> bool:
        """Make ``view`` the strips' view and redraw the lower strip for it; True when it changed."""
        if not self.timeline.set_view(view):
            return False
        with self._lock:
            draw = self._lower_draw
            self._lower_strip = None if draw is None else draw(view)
        return True

    def _apply_view(self, view: View, write_zoom: bool = True) -> bool:
        """Redraw the strips for ``view`` and put the Frame slider's range (and marks) on it; True
        when the view changed."""
        if not self._move_view(view):
            return False
        with self.writing() as open_:
            if open_:
                self._write_view(view, write_zoom)
        self._refresh_timeline()
        return True

    def _write_view(self, view: View, write_zoom: bool) -> None:
        p = self.player
        first, last = view
        frame = min(max(self.frame, first), last)
        p.slider.min, p.slider.max = first, max(last, first + 1)  # a slider needs max > min
        p.slider.value = frame
        adapter.set_slider_marks(p.slider, self.snapshot.anchors, self.n_frames, view)
        if write_zoom:
            p.zoom.value = (first, last)

    def _follow(self, frame: int) -> View | None:
        """The view to switch to so ``frame`` is in it (same span; playback pages forward, leaving
        a tenth of the view behind the frame), or None when it is in view already."""
        first, last = self.view
        if in_view(frame, (first, last)):
            return None
        span = last - first
        start = frame - span // 10 if frame > last else frame - span + span // 10
        start = min(max(start, 0), self.n_frames - 1 - span)
        return start, start + span

    def _timeline_image(self, frame: int) -> np.ndarray:
        """The reference strip, and under it the lower strip (if any), both with the cursor at ``frame``."""
        reference = self.timeline.render(frame)
        lower = self._lower_strip
        if lower is None:
            return reference
        return stack_strips(reference, draw_cursor(lower, frame, self.n_frames, self.view))

    def _refresh_timeline(self) -> None:
        shown = self.loop.last_shown
        if shown is not None:
            image = self._timeline_image(shown)
            with self.writing() as open_:
                if open_:
                    self.player.timeline.image = image

    def wait_shown(self, timeout: float = 5.0) -> bool:
        """Wait until the newest requested frame is on screen (tests and benchmarks)."""
        return self.loop.wait_idle(timeout)

    def wait_listeners(self, timeout: float = 5.0) -> bool:
        """Wait until the app's fan-out has run (every browser shows the newest state, and what is
        derived from it) and every frame listener has seen the newest shown frame (tests)."""
        return self.wait_shown(timeout) and self.app.wait_fan_out(timeout) and self.frame_notifier.wait_idle(timeout)

    # ------------------------------------------------------------------ the interface for panels

    @contextmanager
    def writing(self) -> Iterator[bool]:
        """GUI writes under the session's lock, marked as the app's own and sent at once; yields
        False (write nothing) once the session is closed."""
        with self._lock, adapter.programmatic():
            if self._closed:
                yield False
                return
            target = self.client if self.client is not None else self.app.server
            with target.atomic():
                yield True
            target.flush()  # no wait for viser's batch tick

    def attempt(self, action: Callable[[], None]) -> None:
        """Run a user action: a ``UserError`` becomes the status message (and a notification) and
        changes nothing; any other exception is a bug: logged with its traceback, and the page says
        so briefly."""
        try:
            action()
        except UserError as exc:
            self.set_status(str(exc), error=True)
        except Exception as exc:
            log.exception("internal error in a page action")
            self.set_status(f"internal error ({type(exc).__name__}: {exc}); the server log has the traceback", error=True)

    def guarded(self, action: Callable[[], None]) -> Callable[[Any], None]:
        """A widget callback for ``action``: ignores the app's own writes (echoes), else ``attempt``s it."""
        return lambda _: None if adapter.is_echo() else self.attempt(action)

    def add_button(self, label: str, action: Callable[[], None], **kwargs: Any) -> viser.GuiButtonHandle:
        """A button whose click ``attempt``s ``action``; kept in ``buttons`` under its label."""
        button = self.gui.add_button(label, **kwargs)
        button.on_click(lambda _: self.attempt(action))
        self.buttons[label] = button
        return button

    def add_hotkey(self, label: str, key: str, action: Callable[[], None], modifier: str | None = None) -> viser.CommandHandle:
        """A keyboard command listed under ``label``; kept in ``commands``."""
        command = self.gui.add_command(label, hotkey=key, modifier=modifier)
        command.on_trigger(lambda _: self.attempt(action))
        self.commands[label] = command
        return command

    def set_status(self, message: str, error: bool = False) -> None:
        """The status line under the player (an error also as a notification in this browser)."""
        if len(message) > MAX_STATUS_CHARS:  # an error quoting a huge hostile value need not go back whole
            message = message[:MAX_STATUS_CHARS] + f"… ({len(message) - MAX_STATUS_CHARS} more characters)"
        self.status = message
        with self._lock:
            if not self._closed and self.player is not None:
                self.player.status.content = status_markdown(message, error)
        if error and self.client is not None:
            self.client.add_notification("Not done", message, color="red", auto_close_seconds=8.0)

    def notify(self, title: str, body: str, color: str) -> None:
        """A notification in this browser (none in tests without one)."""
        if self.client is not None:
            self.client.add_notification(title, body, color=color, auto_close_seconds=8.0)

    def commit(self, message: str) -> None:
        """After a committed write: every browser gets the new state, this one a status line."""
        self.app.publish(origin=self)
        self.set_status(message)

    def deliver(self, name: str, content: bytes) -> None:
        """Send a file download to this browser (kept in ``last_download`` for tests)."""
        self.last_download = (name, content)
        if self.client is not None:
            # Saved at once, as a download button should; viser's default only offers a link.
            self.client.send_file_download(name, content, save_immediately=True)

    # ------------------------------------------------------------------ building

    def build(self) -> "ClientSession":
        """Create this browser's player and installed panels, show frame 0 and start its render loop."""
        with self._lock, adapter.programmatic():
            self._snapshot = self.app.snapshot
            self.player = self._build_player_panel()
            self._build_player_hotkeys()
            for builder in self.app.panel_builders:
                builder(self)
            self._apply_snapshot(self.snapshot)
        self.frame_notifier.start()
        self.loop.start()
        self.seek(0)
        joined = (f"; joined from {len(self.clips)} clips, cuts at frames "
                  + ", ".join(str(c.start_frame) for c in self.clips[1:]) if len(self.clips) > 1 else "")
        self.set_status(f"{READY_TEXT}: {self.app.video.name}, {self.n_frames} frames at {self.app.cache.fps:g} fps{joined}")
        return self

    def _build_player_panel(self) -> PlayerHandles:
        gui, cache = self.gui, self.app.cache
        panel = gui.add_panel()
        tab = panel.add_tab("Player", viser.Icon.MOVIE)
        with tab:
            blank = np.zeros((cache.display_size[1], cache.display_size[0], 3), np.uint8)
            image = gui.add_image(blank, label=None, format="jpeg")
            timeline = gui.add_image(self.timeline.render(0), label=None, format="png")
            slider = gui.add_slider("Frame", min=0, max=max(self.n_frames - 1, 1), step=1, initial_value=0,
                                    hint="spans the frames in view: zoom with I / Shift+I or the Zoom range")
            slider.on_update(self.guarded(lambda: self._seek_to_control("slider")))
            last = max(self.n_frames - 1, 1)
            zoom = gui.add_multi_slider("Zoom", min=0, max=last, step=1, initial_value=(0, last),
                                        min_range=min(MIN_ZOOM_FRAMES - 1, last),
                                        hint="the frames the strips and the Frame slider show")
            zoom.on_update(self.guarded(lambda: self.set_view(*sorted(int(v) for v in zoom.value[:2]), source="zoom")))
            zoom_buttons = gui.add_button_group("View", ZOOM_OPTIONS)
            zoom_buttons.on_click(lambda _: self.attempt(lambda: self._zoom_option(zoom_buttons.value)))
            box = gui.add_number("Go to frame", initial_value=0, min=0, max=self.n_frames - 1, step=1)
            box.on_update(self.guarded(lambda: self._seek_to_control("frame_box")))
            time = gui.add_markdown(format_frame_time(0, cache.fps))
            seek = gui.add_button_group("Seek", SEEK_OPTIONS)
            seek.on_click(lambda _: self.attempt(lambda: self._seek_option(seek.value)))
            play = self.add_button("Play / pause", self.toggle_play, icon=viser.Icon.PLAYER_PLAY, hint="Space or K")
            speed = gui.add_dropdown("Speed", SPEED_OPTIONS, initial_value="1x")
            speed.on_update(self.guarded(lambda: self.set_speed(float(speed.value[:-1]))))
        panel.dock_left()
        panel.set_width(PLAYER_PANEL_WIDTH)
        status = gui.add_markdown("Loading…")
        return PlayerHandles(panel, tab, image, timeline, slider, zoom, zoom_buttons, box, time, seek, play, speed, status)

    def _build_player_hotkeys(self) -> None:
        keys: list[tuple[str, str, str | None, Callable[[], None]]] = [
            ("Play / pause", "space", None, self.toggle_play),
            ("Play / pause (K)", "K", None, self.toggle_play),
            ("Back 1 frame", "J", None, lambda: self.step(-1)),
            ("Forward 1 frame", "L", None, lambda: self.step(1)),
            ("Back 10 frames", "J", "shift", lambda: self.step(-10)),
            ("Forward 10 frames", "L", "shift", lambda: self.step(10)),
            ("Back 10 frames (U)", "U", None, lambda: self.step(-10)),
            ("Forward 10 frames (O)", "O", None, lambda: self.step(10)),
            ("First frame", "home", None, lambda: self.seek(0)),
            ("Last frame", "end", None, lambda: self.seek(self.n_frames - 1)),
            ("Zoom in", "I", None, lambda: self.zoom(ZOOM_FACTOR)),
            ("Zoom out", "I", "shift", lambda: self.zoom(1 / ZOOM_FACTOR)),
            ("Whole video", "0", None, lambda: self._zoom_option("Whole video")),
            ("Slower playback", "U", "shift", lambda: self.change_speed(-1)),
            ("Faster playback", "O", "shift", lambda: self.change_speed(1)),
        ]
        for label, key, modifier, action in keys:
            self.add_hotkey(label, key, action, modifier)

    # ------------------------------------------------------------------ showing state

    def _show(self, frame: int) -> None:
        """Put ``frame`` on screen (called only by the render loop thread)."""
        jpeg = self.app.cache.display_jpeg(frame)
        follow = self._follow(frame)  # a frame outside the view (playback, a key, the frame box) pans it
        if follow is not None:
            self._move_view(follow)
        strip = self._timeline_image(frame)
        with self.writing() as open_:
            if not open_:
                return
            if self.loop.playing:
                self._target = frame
            p = self.player
            if follow is not None:
                self._write_view(follow, write_zoom=True)
            adapter.show_jpeg(p.image, jpeg)  # the cached JPEG bytes go out as they are
            p.timeline.image = strip
            # The control the user is moving is not written back: its value is already newer
            # than this frame, and an echo would drag it back (and lose the newer request).
            driver = None if self.loop.playing else self._seek_source
            for name, control in (("slider", p.slider), ("frame_box", p.frame_box)):
                if name != driver:
                    control.value = frame
            p.time.content = format_frame_time(frame, self.app.cache.fps)
        self.frame_notifier.notify(frame)

    def apply_snapshot(self, snapshot: VideoSnapshot, edited_here: bool = False) -> None:
        """Show new anchors, categories and counts (called after every change, from any thread); a
        snapshot older than the one shown (a lower ``seq``) is ignored. With ``edited_here`` (this
        browser made the change) the ``derived_listeners`` run with the app's next fan-out instead
        of before this returns."""
        with self._lock, adapter.programmatic():
            if self._closed:
                return
            shown = self._snapshot
            if shown is not None and (snapshot is shown or 0 < snapshot.seq < shown.seq):
                return
            self._apply_snapshot(snapshot)
        self._refresh_timeline()
        if edited_here:
            self.app.later(self.refresh_derived)
        else:
            self.refresh_derived()

    def refresh_derived(self) -> None:
        """Run the ``derived_listeners`` (they read the newest state themselves)."""
        if self._closed:
            return
        for listener in list(self.derived_listeners):
            listener()

    def _apply_snapshot(self, snapshot: VideoSnapshot) -> None:
        self._snapshot = snapshot
        self.timeline.set_anchors(snapshot.anchors, snapshot.colors)
        # Anchor ticks on the slider itself: aligned with the seek control by construction (the
        # strip above spans the full panel width, the slider's track does not).
        adapter.set_slider_marks(self.player.slider, snapshot.anchors, self.n_frames, self.view)
        for listener in list(self.snapshot_listeners):
            listener(snapshot)

    def _playback_ended(self, frame: int) -> None:
        self._target = frame
        self.set_status(f"playback reached the last frame ({frame})")

    def close(self, wait: bool = True) -> None:
        """Stop this browser's render loop (its GUI goes with its connection)."""
        with self._lock:
            self._closed = True
        self.loop.stop(timeout=2.0 if wait else 0.0)
        self.frame_notifier.stop(timeout=2.0 if wait else 0.0)
        for listener in list(self.close_listeners):
            try:
                listener()
            except Exception:  # one panel's cleanup must not keep the others from theirs
                log.exception("close listener failed")

    # ------------------------------------------------------------------ player actions

    def seek(self, frame: int, source: str = "other") -> None:
        """Make ``frame`` the current frame (shown as soon as the render loop gets to it).

        ``source`` names the control that asked ('slider', 'frame_box'); that control is not
        written back when the frame is shown.
        """
        if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)):
            raise AppError(f"frame {frame!r}: expected an integer frame 0..{self.n_frames - 1}")
        if not 0 <= frame < self.n_frames:
            raise AppError(f"frame {frame}: expected 0..{self.n_frames - 1} (the video has {self.n_frames} frames)")
        self._target = int(frame)
        self._seek_source = source
        self.loop.request(int(frame))

    def _seek_to_control(self, name: str) -> None:
        """Seek to the value a control holds now. viser runs callbacks on a thread pool, possibly out
        of order: reading the value and requesting the frame under one lock keeps the requests in
        the order the values were read, so the last request is always the newest value."""
        control = self.player.slider if name == "slider" else self.player.frame_box
        with self._seek_lock:
            self.seek(int(control.value), source=name)

    def step(self, delta: int) -> None:
        """Move ``delta`` frames from the current one, stopping at the first and last frame."""
        with self._seek_lock:  # two quick key presses on two pool threads must both count
            self.seek(min(self.n_frames - 1, max(0, self.frame + delta)))

    def _zoom_option(self, option: str) -> None:
        if option == "Zoom in":
            self.zoom(ZOOM_FACTOR)
        elif option == "Zoom out":
            self.zoom(1 / ZOOM_FACTOR)
        else:
            self.set_view(*whole_view(self.n_frames))
            self.set_status(f"showing the whole video ({self.n_frames} frames)")

    def _seek_option(self, option: str) -> None:
        if option == "Start":
            self.seek(0)
        elif option == "End":
            self.seek(self.n_frames - 1)
        else:
            self.step(SEEK_DELTAS[option])

    def toggle_play(self) -> None:
        """Play from the current frame, or pause where playback is."""
        if self.loop.playing:
            self.loop.pause()
            self.loop.wait_idle(1.0)  # let a frame being shown finish, so the pause frame is the one on screen
            shown = self.loop.last_shown
            self._target = self._target if shown is None else shown
            self.set_status(f"paused at frame {self._target}")
        else:
            start = 0 if self.frame >= self.n_frames - 1 else self.frame
            self.loop.play(start, self.speed)
            self.set_status(f"playing at {self.speed:g}x from frame {start}")

    def change_speed(self, steps: int) -> None:
        """Play ``steps`` speeds faster (negative: slower) along 0.25x … 4x, stopping at the ends."""
        at = SPEEDS.index(self.speed) if self.speed in SPEEDS else SPEEDS.index(1.0)
        self.set_speed(SPEEDS[min(max(at + steps, 0), len(SPEEDS) - 1)])
        self.set_status(f"playback speed {self.speed:g}x")

    def set_speed(self, speed: float) -> None:
        """Playback speed, one of 0.25, 0.5, 1, 2, 4 times real time."""
        if speed not in SPEEDS:
            raise AppError(f"speed {speed}: expected one of {', '.join(SPEED_OPTIONS)}")
        self.speed = speed
        self.loop.set_speed(speed, self.frame)
        with self._lock, adapter.programmatic():
            self.player.speed.value = f"{speed:g}x"
