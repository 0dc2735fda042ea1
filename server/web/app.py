"""The browser annotator: a viser app over one stored video, its frame cache and the store.

Structure (so that later panels, e.g. training and review, add to it without rewriting it):

- ``AnnotatorApp`` holds what every browser shares: the store, data folder, video, frame cache,
  the viser server, and the latest ``VideoSnapshot`` (anchors, typical frames, categories, undo
  counts). Every committed write calls ``app.publish()``, which re-reads the snapshot and pushes
  it to every browser; a poll thread does the same when ``store.anchor_revision`` or the
  categories change under it (writes from another process, e.g. the CLI).
- ``ClientSession`` is one browser: its own GUI (built with ``client.gui`` so each browser has
  its own current frame, playback and speed), its own ``RenderLoop`` thread, and one method per
  user action. Extra panels register with ``app.panel_builders``; each is called with the
  session after the built-in panels and receives later snapshots through ``app.listeners``.
  Per session, ``frame_listeners`` hear each newly shown frame (on a notifier thread, newest
  wins, so the render loop never waits on them) and ``run_listeners`` the run under review
  (``review_run``); ``app.tick_listeners`` run on every store poll.
- Training and review (``server.web.review``) are installed by ``AnnotatorApp.start``: a JobManager
  (reconciled at start), the Train/Review/Current-frame panels, and ``switch_video`` to show
  another ingested video in every browser.

Every action commits through the Store (whose methods return after COMMIT) before the page shows
it done. A user error (a ValueError from the store or a file reader) is shown in the status line
and as a notification, and changes nothing.
"""

from __future__ import annotations

import logging
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import cv2
import numpy as np
import viser
from viser import _messages

from annotator.core.anchors import Anchor, repeated_labels
from annotator.core.categories import Category
from annotator.formats.common import FILE_SUFFIX, FormatImport
from annotator.formats.detection import export_anchors, parse_format
from annotator.formats.problems import AnchorFileError, FileProblem
from annotator.formats.scenemark import AnchorSet, VideoInfo, anchor_set_to_json, anchors_to_csv
from annotator.media.framecache import FrameCache
from store import Run, Store, Video

from ..runs.ingest import import_anchors
from ..runs.jobs import JobManager
from ..runs.paths import DataDir
from ..runs.pipeline import PipelineError, video_cache
from .player import SPEEDS, RenderLoop, format_frame_time
from .timeline import DEFAULT_WIDTH as TIMELINE_WIDTH
from .timeline import TimelineRenderer, draw_cursor

log = logging.getLogger(__name__)

MAX_UPLOAD_BYTES = 5 * 1024 * 1024
POLL_INTERVAL_S = 0.5
THUMBNAIL_SIZE = (160, 90)
PLAYER_PANEL_WIDTH = 680
READY_TEXT = "scenemark ready"
# The Other tool dropdown: what the driver reads -> the annotator.formats name.
OTHER_TOOL_FORMATS = {"Label Studio (TimelineLabels JSON)": "labelstudio", "CVAT (tags JSON)": "cvat",
                      "VIA 3 (temporal segments CSV)": "via"}

SEEK_OPTIONS = ("Start", "-10", "-1", "+1", "+10", "End")
SEEK_DELTAS = {"-10": -10, "-1": -1, "+1": 1, "+10": 10}
SPEED_OPTIONS = tuple(f"{s:g}x" for s in SPEEDS)
NO_ANCHOR_OPTION = "(no anchors)"

HELP_MARKDOWN = """
| key | action |
|---|---|
| Space or K | play / pause |
| J / L | back / forward 1 frame |
| Shift+J / Shift+L (or U / O) | back / forward 10 frames |
| Home / End | first / last frame |
| 1 … 9 | drop an anchor here with category 1 … 9 (relabels an anchor already here) |
| X | delete the anchor at or just before this frame |
| Z / Y | undo / redo |
| P / N | previous / next anchor |
| M / B | next / previous mismatch (review) |
| F / G | tag the selected mismatch FN (wrong) / AG (arguable) |
| C | clear the selected mismatch's verdict |

Click an empty part of the page (the 3D view, not a text box) before using keys. W/A/S/D/Q/E and the arrow keys move
the 3D camera, so they are not used.
"""


class AppError(ValueError):
    """A user action the app refuses (bad input, nothing to act on); nothing was changed."""


def color_hex(rgb: tuple[int, int, int]) -> str:
    """(59, 130, 246) -> '#3b82f6'."""
    return "#" + "".join(f"{int(c):02x}" for c in rgb)


def parse_uploaded_anchor_file(
    name: str, content: bytes, *, n_frames: int, fps: float, known_categories: Sequence[Category], fingerprint: str | None
) -> FormatImport:
    """Validate an uploaded anchor file exactly as ``scenemark anchors import`` does.

    The same readers and the same format detection (scenemark JSON or CSV, Label Studio, CVAT,
    VIA 3), with the upload's name as the source; files over MAX_UPLOAD_BYTES are refused with an
    AnchorFileError before they are parsed.
    """
    source = name or "upload"
    if len(content) > MAX_UPLOAD_BYTES:
        message = f"the file is {len(content)} bytes; expected an anchor file of at most {MAX_UPLOAD_BYTES} bytes (5 MB)"
        raise AnchorFileError([FileProblem(source, "", message)])
    return parse_format(
        content, source=source, n_frames=n_frames, fps=fps, known_categories=known_categories, fingerprint=fingerprint
    )


@dataclass(frozen=True)
class VideoSnapshot:
    """What every browser shows about the video, read from the store in one go."""

    revision: int
    anchors: tuple[Anchor, ...]
    typical_frames: dict[str, int]
    categories: tuple[Category, ...]
    undo_count: int
    redo_count: int

    @property
    def colors(self) -> dict[str, str]:
        """Category code -> '#rrggbb'."""
        return {c.code: c.color for c in self.categories}

    @property
    def codes(self) -> list[str]:
        """Category codes in display order."""
        return [c.code for c in self.categories]


def read_snapshot(store: Store, video_id: int) -> VideoSnapshot:
    """The video's anchors, typical frames, categories and undo counts, with the revision read first
    (a write landing in between only makes the next poll refresh once more)."""
    revision = store.anchor_revision(video_id)
    undo, redo = store.undo_counts(video_id)
    return VideoSnapshot(
        revision,
        tuple(store.anchors(video_id)),
        store.typical_frames(video_id),
        tuple(store.categories()),
        undo,
        redo,
    )


def anchor_table_markdown(snapshot: VideoSnapshot, fps: float) -> str:
    """The anchor list as a markdown table: #, frame, time, label, and a same-label flag."""
    if not snapshot.anchors:
        return "No anchors yet: go to a frame and press a digit (or a category button)."
    names = {c.code: c.name for c in snapshot.categories}
    flagged = set(repeated_labels(snapshot.anchors))
    lines = ["| # | frame | time | label | note |", "|---|---|---|---|---|"]
    for i, a in enumerate(snapshot.anchors, start=1):
        time_text = format_frame_time(a.frame, fps).split(" · ")[1]
        note = "same label as previous" if a.frame in flagged else ""
        lines.append(f"| {i} | {a.frame} | {time_text} | {a.label} {names.get(a.label, '')} | {note} |")
    return "\n".join(lines)


def anchor_option(anchor: Anchor) -> str:
    """The anchor dropdown's text for an anchor: 'frame · label'."""
    return f"{anchor.frame} · {anchor.label}"


def option_frame(option: str) -> int | None:
    """The frame an anchor dropdown option names (None for the no-anchor placeholder)."""
    head = option.split(" · ", 1)[0]
    return int(head) if head.isdigit() else None


def slider_marks(anchors: tuple[Anchor, ...], n_frames: int) -> tuple[_messages.GuiSliderMark, ...]:
    """Slider marks: the first and last frame labelled, one unlabelled mark per anchor."""
    ends = (_messages.GuiSliderMark(0.0, "0"), _messages.GuiSliderMark(float(n_frames - 1), str(n_frames - 1)))
    inner = tuple(_messages.GuiSliderMark(float(a.frame), None) for a in anchors if 0 < a.frame < n_frames - 1)
    return (ends[0], *inner, ends[1])


def categories_markdown(snapshot: VideoSnapshot) -> str:
    """Categories with their digit key, colour and typical frame."""
    lines = ["| key | code | name | colour | typical frame |", "|---|---|---|---|---|"]
    for i, c in enumerate(snapshot.categories, start=1):
        key = str(i) if i <= 9 else ""
        typical = snapshot.typical_frames.get(c.code)
        lines.append(f"| {key} | {c.code} | {c.name} | {c.color} | {'' if typical is None else typical} |")
    return "\n".join(lines)


def _status_markdown(message: str, error: bool) -> str:
    if not error:
        return message
    # Multi-line messages (file errors list their problems one per line) stay readable as code.
    body = message.replace("```", "'''")
    return f"**Not done:**\n\n```\n{body}\n```"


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


_applying = threading.local()  # set while the app itself writes GUI values: their callbacks are echoes


@contextmanager
def _programmatic() -> Iterator[None]:
    previous = getattr(_applying, "active", False)
    _applying.active = True
    try:
        yield
    finally:
        _applying.active = previous


def _is_echo() -> bool:
    return getattr(_applying, "active", False)


@dataclass
class ClientSession:
    """One browser's annotator: its GUI handles, current frame, playback and actions."""

    app: "AnnotatorApp"
    gui: viser.GuiApi
    client: viser.ClientHandle | None
    speed: float = 1.0
    status: str = ""
    last_download: tuple[str, bytes] | None = None
    handles: dict[str, Any] = field(default_factory=dict)  # GUI handles by label
    _target: int = 0
    _seek_source: str = "other"  # the control behind the newest seek
    _seek_lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _snapshot: VideoSnapshot | None = field(default=None, repr=False)
    _thumbnail_codes: tuple[str, ...] = field(default=(), repr=False)
    _thumbnail_frames: dict[str, int | None] = field(default_factory=dict, repr=False)  # what each thumbnail shows
    _closed: bool = field(default=False, repr=False)
    # Hooks for extra panels (review, trajectory): called after a new current frame is shown (on
    # a notifier thread, newest frame wins, off the render path) and when the reviewed run changes.
    frame_listeners: list[Callable[[int], None]] = field(default_factory=list)
    run_listeners: list[Callable[[Run | None], None]] = field(default_factory=list)
    panels: dict[str, Any] = field(default_factory=dict)  # extra panels by name (e.g. "review")
    close_listeners: list[Callable[[], None]] = field(default_factory=list)  # panels' cleanup on close
    _review_run: Run | None = field(default=None, repr=False)
    _lower_strip: np.ndarray | None = field(default=None, repr=False)  # static strip under the timeline

    def __post_init__(self) -> None:
        cache = self.app.cache
        self.clips = self.app.store.clips(self.app.video.id)  # a joined video's clips: cuts drawn on the strip
        self.timeline = TimelineRenderer(cache.n_frames, TIMELINE_WIDTH, cuts=tuple(c.start_frame for c in self.clips[1:]))
        self.loop = RenderLoop(self._show, cache.n_frames, cache.fps, on_stop=self._playback_ended)
        self.frame_notifier = FrameNotifier(self.frame_listeners)

    # ------------------------------------------------------------------ properties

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

    def set_lower_strip(self, strip: np.ndarray | None) -> None:
        """Show ``strip`` (same width as the timeline; e.g. the predicted labels) under the timeline strip."""
        self._lower_strip = strip
        shown = self.loop.last_shown
        if shown is not None:
            image = self._timeline_image(shown)
            with self._lock, _programmatic(), self._sending():
                if not self._closed:
                    self.handles["timeline"].image = image

    def _timeline_image(self, frame: int) -> np.ndarray:
        """The reference strip, and under it the lower strip (if any), both with the cursor at ``frame``."""
        reference = self.timeline.render(frame)
        lower = self._lower_strip
        if lower is None:
            return reference
        from .review import stack_strips  # review builds on this module

        return stack_strips(reference, draw_cursor(lower, frame, self.n_frames))

    def wait_shown(self, timeout: float = 5.0) -> bool:
        """Wait until the newest requested frame is on screen (tests and benchmarks)."""
        return self.loop.wait_idle(timeout)

    def wait_listeners(self, timeout: float = 5.0) -> bool:
        """Wait until every frame listener has seen the newest shown frame (tests)."""
        return self.wait_shown(timeout) and self.frame_notifier.wait_idle(timeout)

    # ------------------------------------------------------------------ GUI construction

    def build(self) -> "ClientSession":
        """Create this browser's panels, show frame 0 and start its render loop."""
        with self._lock, _programmatic():
            self._snapshot = self.app.snapshot
            self._build_player_panel()
            self.handles["status"] = self.gui.add_markdown("Loading…")
            with self.gui.add_folder("Anchors"):
                self._build_anchor_panel()
            with self.gui.add_folder("Typical frames", expand_by_default=False):
                self._build_typical_panel()
            with self.gui.add_folder("Categories", expand_by_default=False):
                self._build_category_panel()
            with self.gui.add_folder("Import / export", expand_by_default=False):
                self._build_transfer_panel()
            with self.gui.add_folder("Keyboard", expand_by_default=False):
                self.gui.add_markdown(HELP_MARKDOWN)
            self._build_hotkeys()
            for builder in self.app.panel_builders:
                builder(self)
            self._apply_snapshot(self.snapshot)
        self.frame_notifier.start()
        self.loop.start()
        self.seek(0)
        joined = (f"; joined from {len(self.clips)} clips, cuts at frames "
                  + ", ".join(str(c.start_frame) for c in self.clips[1:]) if len(self.clips) > 1 else "")
        self._set_status(f"{READY_TEXT}: {self.app.video.name}, {self.n_frames} frames at {self.app.cache.fps:g} fps{joined}")
        return self

    def _build_player_panel(self) -> None:
        gui, cache = self.gui, self.app.cache
        panel = gui.add_panel()
        self.handles["player_panel"] = panel
        tab = panel.add_tab("Player", viser.Icon.MOVIE)
        self.handles["player_tab"] = tab  # extra panels (review) add folders under the player
        with tab:
            blank = np.zeros((cache.display_size[1], cache.display_size[0], 3), np.uint8)
            self.handles["image"] = gui.add_image(blank, label=None, format="jpeg")
            self.handles["timeline"] = gui.add_image(self.timeline.render(0), label=None, format="png")
            slider = gui.add_slider("Frame", min=0, max=max(self.n_frames - 1, 1), step=1, initial_value=0)
            slider.on_update(lambda _: None if _is_echo() else self._attempt(lambda: self._seek_to_control("slider")))
            self.handles["slider"] = slider
            box = gui.add_number("Go to frame", initial_value=0, min=0, max=self.n_frames - 1, step=1)
            box.on_update(lambda _: None if _is_echo() else self._attempt(lambda: self._seek_to_control("frame_box")))
            self.handles["frame_box"] = box
            self.handles["time"] = gui.add_markdown(format_frame_time(0, cache.fps))
            seek = gui.add_button_group("Seek", SEEK_OPTIONS)
            seek.on_click(lambda _: self._attempt(lambda: self._seek_option(seek.value)))
            self.handles["seek"] = seek
            play = gui.add_button("Play / pause", icon=viser.Icon.PLAYER_PLAY, hint="Space or K")
            play.on_click(lambda _: self._attempt(self.toggle_play))
            self.handles["play"] = play
            speed = gui.add_dropdown("Speed", SPEED_OPTIONS, initial_value="1x")
            speed.on_update(lambda _: None if _is_echo() else self._attempt(lambda: self.set_speed(float(speed.value[:-1]))))
            self.handles["speed"] = speed
        panel.dock_left()
        panel.set_width(PLAYER_PANEL_WIDTH)

    def _build_anchor_panel(self) -> None:
        gui, codes = self.gui, self.snapshot.codes
        drop = gui.add_button_group("Drop anchor here", codes or ["-"])
        drop.on_click(lambda _: self._attempt(lambda: self.drop_anchor(drop.value)))
        self.handles["drop"] = drop
        self.handles["category"] = gui.add_dropdown("Category", codes or ["-"])
        anchors = gui.add_dropdown("Anchor", [NO_ANCHOR_OPTION])
        self.handles["anchor"] = anchors
        buttons: list[tuple[str, Callable[[], None]]] = [
            ("Go to anchor", self.go_to_selected),
            ("Move anchor here", self.move_selected_here),
            ("Relabel anchor", self.relabel_selected),
            ("Delete anchor", self.delete_selected),
        ]
        for label, action in buttons:
            self._button(label, action)
        nav = gui.add_button_group("Anchors", ("Previous", "Next", "Delete at or before"))
        nav.on_click(lambda _: self._attempt({"Previous": self.previous_anchor, "Next": self.next_anchor,
                                              "Delete at or before": self.delete_at_or_before}[nav.value]))
        self.handles["nav"] = nav
        history = gui.add_button_group("History", ("Undo", "Redo"))
        history.on_click(lambda _: self._attempt(self.undo if history.value == "Undo" else self.redo))
        self.handles["history"] = history
        self.handles["undo_counts"] = gui.add_markdown("")
        self.handles["anchor_table"] = gui.add_markdown("")

    def _build_typical_panel(self) -> None:
        self._button("Use this frame as typical", self.set_typical_here, hint="for the category chosen under Anchors")
        self._button("Clear typical", self.clear_typical, hint="of the category chosen under Anchors")
        self.handles["typical_folder"] = self.gui.add_folder("Thumbnails")

    def _build_category_panel(self) -> None:
        gui = self.gui
        self.handles["categories_table"] = gui.add_markdown("")
        self.handles["code"] = gui.add_text("Code", "")
        self.handles["name"] = gui.add_text("Name", "")
        self.handles["colour"] = gui.add_rgb("Colour", (100, 116, 139))
        self._button("Add category", self.add_category_from_fields)
        self._button("Rename category", self.rename_category_from_fields)
        self._button("Recolour category", self.recolour_category_from_fields)

    def _build_transfer_panel(self) -> None:
        self._button("Download JSON", self.download_json, icon=viser.Icon.DOWNLOAD)
        self._button("Download CSV", self.download_csv, icon=viser.Icon.DOWNLOAD)
        self.handles["other_tool"] = self.gui.add_dropdown("Other tool", tuple(OTHER_TOOL_FORMATS))
        self._button("Download for the other tool", self.download_for_tool, icon=viser.Icon.DOWNLOAD,
                     hint="Label Studio TimelineLabels, CVAT tags or VIA 3 CSV (docs/formats.md)")
        upload = self.gui.add_upload_button(
            "Upload anchors", icon=viser.Icon.UPLOAD, mime_type="*/*",
            hint="scenemark JSON or CSV, Label Studio, CVAT or VIA 3 (detected); replaces all anchors",
        )
        upload.on_upload(lambda _: self._attempt(lambda: self.upload(upload.value.name, upload.value.content)))
        self.handles["upload"] = upload

    def _button(self, label: str, action: Callable[[], None], **kwargs) -> viser.GuiButtonHandle:
        button = self.gui.add_button(label, **kwargs)
        button.on_click(lambda _: self._attempt(action))
        self.handles[label] = button
        return button

    def _build_hotkeys(self) -> None:
        commands: list[tuple[str, str, str | None, Callable[[], None]]] = [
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
            ("Delete anchor at or before this frame", "X", None, self.delete_at_or_before),
            ("Undo", "Z", None, self.undo),
            ("Redo", "Y", None, self.redo),
            ("Previous anchor", "P", None, self.previous_anchor),
            ("Next anchor", "N", None, self.next_anchor),
        ]
        commands += [
            (f"Drop anchor with category {i}", str(i), None, (lambda i=i: self.drop_anchor_by_index(i)))
            for i in range(1, 10)
        ]
        self.commands: dict[str, viser.CommandHandle] = {}
        for label, key, modifier, action in commands:
            command = self.gui.add_command(label, hotkey=key, modifier=modifier)
            command.on_trigger(lambda _, action=action: self._attempt(action))
            self.commands[label] = command

    # ------------------------------------------------------------------ showing state

    @contextmanager
    def _sending(self) -> Iterator[None]:
        """Group this browser's updates and send them at once (flush: no wait for viser's batch tick)."""
        target = self.client if self.client is not None else self.app.server
        with target.atomic():
            yield
        target.flush()

    def _show(self, frame: int) -> None:
        """Put ``frame`` on screen (called only by the render loop thread)."""
        jpeg = self.app.cache.display_jpeg(frame)
        strip = self._timeline_image(frame)
        with self._lock, _programmatic():
            if self._closed:
                return
            if self.loop.playing:
                self._target = frame
            with self._sending():
                # The cached JPEG bytes go out as they are: no decode, no re-encode.
                self.handles["image"]._data = jpeg
                self.handles["timeline"].image = strip
                # The control the user is moving is not written back: its value is already newer
                # than this frame, and an echo would drag it back (and lose the newer request).
                driver = None if self.loop.playing else self._seek_source
                for control in ("slider", "frame_box"):
                    if control != driver:
                        self.handles[control].value = frame
                self.handles["time"].content = format_frame_time(frame, self.app.cache.fps)
        self.frame_notifier.notify(frame)

    def _set_status(self, message: str, error: bool = False) -> None:
        self.status = message
        with self._lock:
            if not self._closed:
                self.handles["status"].content = _status_markdown(message, error)
        if error and self.client is not None:
            self.client.add_notification("Not done", message, color="red", auto_close_seconds=8.0)

    def _attempt(self, action: Callable[[], None]) -> None:
        """Run a user action; a ValueError (user error) becomes a message and changes nothing."""
        try:
            action()
        except ValueError as exc:
            self._set_status(str(exc), error=True)

    def apply_snapshot(self, snapshot: VideoSnapshot) -> None:
        """Show new anchors, categories and counts (called after every change, from any thread)."""
        with self._lock, _programmatic():
            if self._closed:
                return
            self._apply_snapshot(snapshot)
        shown = self.loop.last_shown
        if shown is not None:
            strip = self._timeline_image(shown)
            with self._lock, _programmatic(), self._sending():
                self.handles["timeline"].image = strip

    def _apply_snapshot(self, snapshot: VideoSnapshot) -> None:
        self._snapshot = snapshot
        self.timeline.set_anchors(snapshot.anchors, snapshot.colors)
        codes = tuple(snapshot.codes) or ("-",)
        h = self.handles
        if tuple(h["drop"].options) != tuple(codes):
            h["drop"].options = codes
            h["category"].options = codes
            for i, command in enumerate(self.commands[f"Drop anchor with category {j}"] for j in range(1, 10)):
                category = snapshot.categories[i] if i < len(snapshot.categories) else None
                command.description = None if category is None else f"{category.code} {category.name}"
        options = [anchor_option(a) for a in snapshot.anchors] or [NO_ANCHOR_OPTION]
        if tuple(h["anchor"].options) != tuple(options):
            h["anchor"].options = options
        h["anchor_table"].content = anchor_table_markdown(snapshot, self.app.cache.fps)
        # Anchor ticks on the slider itself: aligned with the seek control by construction (the
        # strip above spans the full panel width, the slider's track does not).
        h["slider"]._marks = slider_marks(snapshot.anchors, self.n_frames)
        h["undo_counts"].content = f"Undo: {snapshot.undo_count} · Redo: {snapshot.redo_count}"
        h["categories_table"].content = categories_markdown(snapshot)
        self._apply_thumbnails(snapshot)

    def _apply_thumbnails(self, snapshot: VideoSnapshot) -> None:
        codes = tuple(snapshot.codes)
        folder = self.handles["typical_folder"]
        if codes != self._thumbnail_codes:
            for code in self._thumbnail_codes:
                self.handles.pop(f"thumbnail:{code}").remove()
                self.handles.pop(f"thumbnail_text:{code}").remove()
            with folder:
                for code in codes:
                    self.handles[f"thumbnail_text:{code}"] = self.gui.add_markdown("")
                    self.handles[f"thumbnail:{code}"] = self.gui.add_image(self._thumbnail(None), format="jpeg")
            self._thumbnail_codes = codes
            self._thumbnail_frames = {}
        names = {c.code: c.name for c in snapshot.categories}
        for code in codes:
            frame = snapshot.typical_frames.get(code)
            text = f"**{code}** {names[code]}: " + ("no typical frame" if frame is None else f"frame {frame}")
            self.handles[f"thumbnail_text:{code}"].content = text
            if code not in self._thumbnail_frames or self._thumbnail_frames[code] != frame:
                self.handles[f"thumbnail:{code}"].image = self._thumbnail(frame)
                self._thumbnail_frames[code] = frame

    def _thumbnail(self, frame: int | None) -> np.ndarray:
        width, height = THUMBNAIL_SIZE
        if frame is None:
            return np.full((height, width, 3), 48, np.uint8)
        return cv2.resize(self.app.cache.display_frame(frame), (width, height), interpolation=cv2.INTER_AREA)

    def _playback_ended(self, frame: int) -> None:
        self._target = frame
        self._set_status(f"playback reached the last frame ({frame})")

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
        with self._seek_lock:
            self.seek(int(self.handles[name].value), source=name)

    def step(self, delta: int) -> None:
        """Move ``delta`` frames from the current one, stopping at the first and last frame."""
        with self._seek_lock:  # two quick key presses on two pool threads must both count
            self.seek(min(self.n_frames - 1, max(0, self.frame + delta)))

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
            self._set_status(f"paused at frame {self._target}")
        else:
            start = 0 if self.frame >= self.n_frames - 1 else self.frame
            self.loop.play(start, self.speed)
            self._set_status(f"playing at {self.speed:g}x from frame {start}")

    def set_speed(self, speed: float) -> None:
        """Playback speed, one of 0.25, 0.5, 1, 2, 4 times real time."""
        if speed not in SPEEDS:
            raise AppError(f"speed {speed}: expected one of {', '.join(SPEED_OPTIONS)}")
        self.speed = speed
        self.loop.set_speed(speed, self.frame)
        with self._lock, _programmatic():
            self.handles["speed"].value = f"{speed:g}x"

    # ------------------------------------------------------------------ anchor actions

    def _commit(self, message: str, select: int | None = None) -> None:
        """After a committed write: every browser gets the new state, this one a status line
        (and, with ``select``, that anchor chosen in its Anchor list)."""
        self.app.publish()
        if select is not None:
            self._select_now(select)
        self._set_status(message)

    def drop_anchor(self, code: str) -> None:
        """Anchor the current frame with category ``code`` (relabels an anchor already there)."""
        frame = self.frame
        before = {a.frame: a.label for a in self.snapshot.anchors}.get(frame)
        anchor = self.app.store.set_anchor(self.app.video.id, frame, code, self.app.author)
        verb = "anchored" if before is None else ("relabelled" if before != anchor.label else "unchanged:")
        self._commit(f"{verb} frame {anchor.frame} as {anchor.label}", select=anchor.frame)

    def drop_anchor_by_index(self, index: int) -> None:
        """Digit key ``index`` (1-based): drop an anchor with the index-th category."""
        categories = self.snapshot.categories
        if not 1 <= index <= len(categories):
            raise AppError(f"key {index}: expected 1..{len(categories)} (there are {len(categories)} categories)")
        self.drop_anchor(categories[index - 1].code)

    def selected_frame(self) -> int:
        """The frame of the anchor chosen in the Anchor dropdown; AppError when there is none."""
        frame = option_frame(self.handles["anchor"].value)
        if frame is None:
            raise AppError("no anchor selected: expected an anchor chosen in the Anchor list (there are none yet)")
        return frame

    def go_to_selected(self) -> None:
        """Make the selected anchor's frame the current frame."""
        self.seek(self.selected_frame())

    def move_selected_here(self) -> None:
        """Move the selected anchor to the current frame, keeping its label."""
        source = self.selected_frame()
        anchor = self.app.store.move_anchor(self.app.video.id, source, self.frame, self.app.author)
        self._commit(f"moved the anchor at frame {source} to frame {anchor.frame}", select=anchor.frame)

    def relabel_selected(self) -> None:
        """Give the selected anchor the category chosen in the Category dropdown."""
        frame = self.selected_frame()
        anchor = self.app.store.set_anchor(self.app.video.id, frame, self.handles["category"].value, self.app.author)
        self._commit(f"relabelled frame {anchor.frame} as {anchor.label}", select=anchor.frame)

    def delete_selected(self) -> None:
        """Delete the selected anchor."""
        removed = self.app.store.delete_anchor(self.app.video.id, self.selected_frame(), self.app.author)
        self._commit(f"deleted the anchor at frame {removed.frame} ({removed.label})")

    def delete_at_or_before(self) -> None:
        """Delete the anchor at the current frame, or else the nearest one before it."""
        earlier = [a for a in self.snapshot.anchors if a.frame <= self.frame]
        if not earlier:
            raise AppError(f"no anchor at or before frame {self.frame}: expected one to delete")
        removed = self.app.store.delete_anchor(self.app.video.id, earlier[-1].frame, self.app.author)
        self._commit(f"deleted the anchor at frame {removed.frame} ({removed.label})")

    def next_anchor(self) -> None:
        """Go to the first anchor after the current frame."""
        later = [a.frame for a in self.snapshot.anchors if a.frame > self.frame]
        if not later:
            raise AppError(f"no anchor after frame {self.frame}")
        self.seek(later[0])
        self._select_now(later[0])

    def previous_anchor(self) -> None:
        """Go to the last anchor before the current frame."""
        earlier = [a.frame for a in self.snapshot.anchors if a.frame < self.frame]
        if not earlier:
            raise AppError(f"no anchor before frame {self.frame}")
        self.seek(earlier[-1])
        self._select_now(earlier[-1])

    def _select_now(self, frame: int) -> None:
        option = next((anchor_option(a) for a in self.snapshot.anchors if a.frame == frame), None)
        if option is not None:
            with self._lock, _programmatic():
                self.handles["anchor"].value = option

    def undo(self) -> None:
        """Revert the video's most recent anchor or typical-frame edit (from the stored history)."""
        step = self.app.store.undo(self.app.video.id, self.app.author)
        if step is None:
            raise AppError("nothing to undo")
        self._commit(f"undid {step.reverted_action} ({len(step.changes)} change{'s' if len(step.changes) != 1 else ''})")

    def redo(self) -> None:
        """Re-apply the most recently undone edit."""
        step = self.app.store.redo(self.app.video.id, self.app.author)
        if step is None:
            raise AppError("nothing to redo")
        self._commit(f"redid {step.reverted_action} ({len(step.changes)} change{'s' if len(step.changes) != 1 else ''})")

    # ------------------------------------------------------------------ typical frames and categories

    def set_typical_here(self) -> None:
        """Make the current frame the typical frame of the category chosen in the Category dropdown."""
        code = self.handles["category"].value
        frame = self.app.store.set_typical_frame(self.app.video.id, code, self.frame, self.app.author)
        self._commit(f"frame {frame} is now the typical frame of {code}")

    def clear_typical(self) -> None:
        """Remove the typical frame of the category chosen in the Category dropdown."""
        code = self.handles["category"].value
        if not self.app.store.clear_typical_frame(self.app.video.id, code, self.app.author):
            raise AppError(f"category {code} has no typical frame to clear")
        self._commit(f"cleared the typical frame of {code}")

    def _category_fields(self) -> tuple[str, str, str]:
        h = self.handles
        return h["code"].value.strip(), h["name"].value.strip(), color_hex(h["colour"].value)

    def add_category_from_fields(self) -> None:
        """Add the category typed into Code, Name and Colour."""
        code, name, color = self._category_fields()
        category = self.app.store.add_category(code, name, color)
        self._commit(f"added category {category.code} ({category.name}, {category.color})")

    def rename_category_from_fields(self) -> None:
        """Give the category whose code is in Code the name in Name."""
        code, name, _ = self._category_fields()
        category = self.app.store.rename_category(code, name)
        self._commit(f"renamed category {category.code} to {category.name!r}")

    def recolour_category_from_fields(self) -> None:
        """Give the category whose code is in Code the colour in Colour."""
        code, _, color = self._category_fields()
        category = self.app.store.recolour_category(code, color)
        self._commit(f"category {category.code} is now {category.color}")

    # ------------------------------------------------------------------ import / export

    def _deliver(self, name: str, content: bytes) -> None:
        self.last_download = (name, content)
        if self.client is not None:
            # Saved at once, as a download button should; viser's default only offers a link.
            self.client.send_file_download(name, content, save_immediately=True)

    def download_json(self) -> None:
        """Send the anchor set as scenemark JSON (the bytes ``scenemark anchors export`` writes)."""
        name = f"{Path(self.app.video.name).stem}.anchors.json"
        self._deliver(name, anchor_set_to_json(self.app.anchor_set()).encode("utf-8"))
        self._set_status(f"sent {name}")

    def download_csv(self) -> None:
        """Send the anchors as CSV frame,label (the bytes ``scenemark anchors export --format csv`` writes)."""
        name = f"{Path(self.app.video.name).stem}.anchors.csv"
        self._deliver(name, anchors_to_csv(self.app.store.anchors(self.app.video.id)).encode("utf-8"))
        self._set_status(f"sent {name}")

    def upload(self, name: str, content: bytes) -> None:
        """Replace the anchors by an uploaded file's, validated as ``scenemark anchors import`` does."""
        app = self.app
        read = parse_uploaded_anchor_file(
            name, content, n_frames=app.video.frame_count, fps=app.video.fps,
            known_categories=app.store.categories(), fingerprint=app.video.fingerprint,
        )
        count = import_anchors(app.store, app.video, read.imported, author=app.author)
        notes = "".join(f"; {note}" for note in read.notes)
        self._commit(f"imported {count} anchors from {name} ({read.format}){notes}")

    def download_for_tool(self) -> None:
        """Send the anchors in the format chosen in Other tool (Label Studio, CVAT or VIA 3)."""
        fmt = OTHER_TOOL_FORMATS[self.handles["other_tool"].value]
        name = f"{Path(self.app.video.name).stem}.anchors{FILE_SUFFIX[fmt]}"
        self._deliver(name, export_anchors(self.app.anchor_set(), fmt).encode("utf-8"))
        self._set_status(f"sent {name}")


@dataclass
class AnnotatorApp:
    """The annotator for one video: shared state, the viser server and one session per browser."""

    store: Store
    data: DataDir
    video: Video
    cache: FrameCache
    server: viser.ViserServer
    author: str = "browser"
    poll_interval_s: float = POLL_INTERVAL_S
    panel_builders: list[Callable[[ClientSession], None]] = field(default_factory=list)
    listeners: list[Callable[[VideoSnapshot], None]] = field(default_factory=list)
    tick_listeners: list[Callable[[], None]] = field(default_factory=list)  # called on every store poll
    sessions: dict[int, ClientSession] = field(default_factory=dict)
    jobs: JobManager | None = None
    review: Any = None  # the ReviewHub (server.web.review) when background jobs are on
    snapshot: VideoSnapshot | None = None
    _publish_lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _stop: threading.Event = field(default_factory=threading.Event, repr=False)
    _poller: threading.Thread | None = field(default=None, repr=False)
    _next_local_id: int = -1

    @classmethod
    def start(
        cls,
        store: Store,
        data: DataDir,
        video: Video,
        cache: FrameCache,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        author: str = "browser",
        per_client: bool = True,
        poll_interval_s: float = POLL_INTERVAL_S,
        server: viser.ViserServer | None = None,
        jobs: JobManager | None = None,
        background_jobs: bool = True,
        train_overrides: dict[str, Any] | None = None,
    ) -> "AnnotatorApp":
        """Start a viser server on ``host:port`` (0: any free port) serving the annotator; ``server``:
        use one already started by ``start_server`` instead (e.g. one that showed ingest progress).

        With ``per_client`` every browser gets its own GUI on connect (the normal case); without it
        no GUI is built on connect and the caller opens sessions with ``open_session`` (tests).

        With ``background_jobs`` (the default) the page trains and reviews models: ``jobs`` (else a
        JobManager on the app's store, which first marks dead workers' jobs failed) runs them;
        ``train_overrides`` are TrainConfig fields every Train press uses (tests: ``steps=2``).
        """
        if cache.n_frames != video.frame_count:
            raise AppError(
                f"frame cache {cache.path} has {cache.n_frames} frames: expected {video.frame_count}, as video {video.id} "
                "(rebuild it with scenemark ingest)"
            )
        if server is None:
            server = start_server(host, port)
        server.gui.set_panel_label(f"scenemark · {video.name}")
        app = cls(store, data, video, cache, server, author=author, poll_interval_s=poll_interval_s)
        app.snapshot = read_snapshot(store, video.id)
        if background_jobs:
            from . import review

            app.jobs = jobs if jobs is not None else JobManager(data, store=store, reconcile_every_s=10.0)
            app.review = review.install(app, app.jobs, train_overrides)
        from .live_view import LiveView  # a stored video played "as a camera", labelled online
        from .trajectory_view import TrajectoryView  # the 3D view: the drive's track, coloured

        app.panel_builders.append(TrajectoryView.attach)
        app.panel_builders.append(LiveView.attach)
        if per_client:
            server.on_client_connect(lambda client: app.open_session(client.gui, client))
            # async: viser runs it on its event loop, not its thread pool (which is already shut
            # down when server.stop() disconnects the remaining browsers).
            async def on_disconnect(client: viser.ClientHandle) -> None:
                app.close_session(client.client_id, wait=False)

            server.on_client_disconnect(on_disconnect)
        app._poller = threading.Thread(target=app._poll, name="scenemark-poll", daemon=True)
        app._poller.start()
        return app

    @property
    def url(self) -> str:
        """Where the page is served."""
        host = self.server.get_host()
        shown = "localhost" if host in ("127.0.0.1", "localhost", "::1") else host
        return f"http://{shown}:{self.server.get_port()}"

    def open_session(self, gui: viser.GuiApi, client: viser.ClientHandle | None) -> ClientSession:
        """Build one browser's annotator on ``gui`` (``client.gui``, or ``server.gui`` for tests)."""
        if client is None:
            key, self._next_local_id = self._next_local_id, self._next_local_id - 1
        else:
            key = client.client_id
        session = ClientSession(self, gui, client).build()
        with self._publish_lock:
            self.sessions[key] = session
            if session.snapshot is not self.snapshot and self.snapshot is not None:
                session.apply_snapshot(self.snapshot)  # a change landed while the GUI was being built
        return session

    def close_session(self, key: int, wait: bool = True) -> None:
        """Stop the session of a browser that went away (``wait``: until its render thread ends)."""
        with self._publish_lock:
            session = self.sessions.pop(key, None)
        if session is not None:
            session.close(wait)

    def anchor_set(self) -> AnchorSet:
        """The video's anchor set as ``scenemark anchors export`` writes it."""
        v = self.video
        return AnchorSet(
            video=VideoInfo(v.name, v.frame_count, v.fps, v.fingerprint),
            categories=self.store.categories(),
            anchors=self.store.anchors(v.id),
            typical_frames=self.store.typical_frames(v.id),
        )

    def publish(self) -> VideoSnapshot:
        """Re-read the video's state and show it in every browser (after each committed write)."""
        # Read and apply under one lock: two publishes (a callback's and the poll's) must not
        # show an older snapshot after a newer one.
        with self._publish_lock:
            snapshot = read_snapshot(self.store, self.video.id)
            self.snapshot = snapshot
            for session in list(self.sessions.values()):
                session.apply_snapshot(snapshot)
            for listener in self.listeners:
                listener(snapshot)
        return snapshot

    def switch_video(self, video_id: int) -> None:
        """Show another ingested video in every browser: each page is rebuilt on it (same connection)."""
        video = self.store.get_video(video_id)
        try:
            cache = video_cache(self.data, video)
        except PipelineError as exc:
            raise AppError(str(exc)) from exc
        with self._publish_lock:
            old = dict(self.sessions)
            for session in old.values():
                session.close()  # its render and listener threads end before its GUI goes
            self.video, self.cache = video, cache
            self.snapshot = read_snapshot(self.store, video.id)
            if self.review is not None:
                self.review.reset_for_video()
            self.server.gui.set_panel_label(f"scenemark · {video.name}")
            for key, session in old.items():
                session.gui.reset()
                self.sessions[key] = ClientSession(self, session.gui, session.client).build()

    def _poll(self) -> None:
        """Pick up writes made by other processes: a cheap revision and category check twice a second;
        then the tick listeners (job progress)."""
        while not self._stop.wait(self.poll_interval_s):
            try:
                current = self.snapshot
                revision = self.store.anchor_revision(self.video.id)
                categories = tuple(self.store.categories())
            except ValueError:  # the store was closed under us: the app is shutting down
                return
            if current is None or revision != current.revision or categories != current.categories:
                self.publish()
            for listener in list(self.tick_listeners):
                try:
                    listener()
                except ValueError:  # closed store during shutdown, or a job row gone: next tick retries
                    if self._stop.is_set():
                        return
                    log.exception("tick listener failed")
                except Exception:
                    log.exception("tick listener failed")

    def close(self) -> None:
        """Stop the poll thread, every render loop and the viser server."""
        self._stop.set()
        if self._poller is not None:
            self._poller.join(2.0)
        for key in list(self.sessions):
            self.close_session(key)
        if self.jobs is not None:
            self.jobs.close()  # workers keep running; a restarted server picks their jobs up
        self.server.stop()


def start_server(host: str = "127.0.0.1", port: int = 8080) -> viser.ViserServer:
    """A viser server for scenemark: no share-URL button, wide controls, no viser logo."""
    server = viser.ViserServer(host=host, port=port, verbose=False)
    server.gui.configure_theme(show_share_button=False, control_width="large", show_logo=False)
    return server


@contextmanager
def page_progress(server: viser.ViserServer, title: str) -> Iterator[Callable[[int, int | None], None]]:
    """A progress bar in every browser's page while the block runs; yields ``update(done, total)``
    (the frame-cache progress signature). The bar is removed afterwards."""
    text = server.gui.add_markdown(f"{title}…")
    bar = server.gui.add_progress_bar(0.0, animated=True)
    shown = [-1]

    def update(done: int, total: int | None) -> None:
        percent = int(100 * done / total) if total else 0
        if percent != shown[0]:  # one message per percent, not one per frame
            shown[0] = percent
            bar.value = float(min(100, percent))
            text.content = f"{title}: {done} frames" + (f" of about {total}" if total else "")

    try:
        yield update
    finally:
        bar.remove()
        text.remove()


def serve_forever(app: AnnotatorApp, stop: threading.Event | None = None) -> None:
    """Block until Ctrl-C (or ``stop`` is set), then shut the app down cleanly."""
    stop = stop or threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        # A service manager (or `kill`) sends SIGTERM: shut down as cleanly as on Ctrl-C.
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
