"""The Anchors, Typical frames and Categories panels: the driver's edits, each one store transaction.

Installed on every session by the app; it reads the video's state from the session's snapshot
and writes through the store, then ``session.commit`` refreshes every browser.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
import viser

from annotator.core.anchors import Anchor, repeated_labels

from .gui import set_content
from .player import format_frame_time
from .session import AppError, ClientSession
from .snapshot import VideoSnapshot

THUMBNAIL_SIZE = (160, 90)
NO_ANCHOR_OPTION = "(no anchors)"


def color_hex(rgb: tuple[int, int, int]) -> str:
    """(59, 130, 246) -> '#3b82f6'."""
    return "#" + "".join(f"{int(c):02x}" for c in rgb)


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


def categories_markdown(snapshot: VideoSnapshot) -> str:
    """Categories with their digit key, colour and typical frame."""
    lines = ["| key | code | name | colour | typical frame |", "|---|---|---|---|---|"]
    for i, c in enumerate(snapshot.categories, start=1):
        key = str(i) if i <= 9 else ""
        typical = snapshot.typical_frames.get(c.code)
        lines.append(f"| {key} | {c.code} | {c.name} | {c.color} | {'' if typical is None else typical} |")
    return "\n".join(lines)


@dataclass(frozen=True)
class AnchorHandles:
    """The anchor, typical-frame and category widgets (buttons are in ``session.buttons``)."""

    drop: viser.GuiButtonGroupHandle
    category: viser.GuiDropdownHandle
    anchor: viser.GuiDropdownHandle
    nav: viser.GuiButtonGroupHandle
    history: viser.GuiButtonGroupHandle
    undo_counts: viser.GuiMarkdownHandle
    anchor_table: viser.GuiMarkdownHandle
    typical_folder: viser.GuiFolderHandle
    categories_table: viser.GuiMarkdownHandle
    code: viser.GuiTextHandle
    name: viser.GuiTextHandle
    colour: viser.GuiRgbHandle


@dataclass
class AnchorPanel:
    """One browser's anchor editing: drop, move, relabel, delete, undo/redo, typical frames, categories."""

    session: ClientSession
    handles: AnchorHandles | None = None
    thumbnails: dict[str, viser.GuiImageHandle] = field(default_factory=dict)
    thumbnail_texts: dict[str, viser.GuiMarkdownHandle] = field(default_factory=dict)
    _thumbnail_codes: tuple[str, ...] = ()
    _thumbnail_frames: dict[str, int | None] = field(default_factory=dict)  # what each thumbnail shows

    @classmethod
    def attach(cls, session: ClientSession) -> "AnchorPanel":
        """Build the panels on ``session`` and follow its snapshots."""
        panel = cls(session)
        panel.handles = panel._build()
        session.snapshot_listeners.append(panel.apply_snapshot)
        session.panels["anchors"] = panel
        return panel

    def _build(self) -> AnchorHandles:
        s, gui, codes = self.session, self.session.gui, self.session.snapshot.codes
        with gui.add_folder("Anchors"):
            drop = gui.add_button_group("Drop anchor here", codes or ["-"])
            drop.on_click(lambda _: s.attempt(lambda: self.drop_anchor(drop.value)))
            category = gui.add_dropdown("Category", codes or ["-"])
            anchor = gui.add_dropdown("Anchor", [NO_ANCHOR_OPTION])
            s.add_button("Go to anchor", self.go_to_selected)
            s.add_button("Move anchor here", self.move_selected_here)
            s.add_button("Relabel anchor", self.relabel_selected)
            s.add_button("Delete anchor", self.delete_selected)
            nav = gui.add_button_group("Anchors", ("Previous", "Next", "Delete at or before"))
            nav.on_click(lambda _: s.attempt({"Previous": self.previous_anchor, "Next": self.next_anchor,
                                              "Delete at or before": self.delete_at_or_before}[nav.value]))
            history = gui.add_button_group("History", ("Undo", "Redo"))
            history.on_click(lambda _: s.attempt(self.undo if history.value == "Undo" else self.redo))
            undo_counts = gui.add_markdown("")
            anchor_table = gui.add_markdown("")
        with gui.add_folder("Typical frames", expand_by_default=False):
            s.add_button("Use this frame as typical", self.set_typical_here, hint="for the category chosen under Anchors")
            s.add_button("Clear typical", self.clear_typical, hint="of the category chosen under Anchors")
            typical_folder = gui.add_folder("Thumbnails")
        with gui.add_folder("Categories", expand_by_default=False):
            categories_table = gui.add_markdown("")
            code = gui.add_text("Code", "")
            name = gui.add_text("Name", "")
            colour = gui.add_rgb("Colour", (100, 116, 139))
            s.add_button("Add category", self.add_category_from_fields)
            s.add_button("Rename category", self.rename_category_from_fields)
            s.add_button("Recolour category", self.recolour_category_from_fields)
        keys: list[tuple[str, str, Callable[[], None]]] = [
            ("Delete anchor at or before this frame", "X", self.delete_at_or_before),
            ("Undo", "Z", self.undo),
            ("Redo", "Y", self.redo),
            ("Previous anchor", "P", self.previous_anchor),
            ("Next anchor", "N", self.next_anchor),
            ("Nudge anchor 1 frame earlier", "R", lambda: self.nudge(-1)),
            ("Nudge anchor 1 frame later", "T", lambda: self.nudge(1)),
            ("Snap anchor to the run's change", "H", self.snap_to_change),
        ]
        keys += [(f"Drop anchor with category {i}", str(i), (lambda i=i: self.drop_anchor_by_index(i))) for i in range(1, 10)]
        for label, key, action in keys:
            s.add_hotkey(label, key, action)
        # viser binds letters, digits and a few named keys only (no "[" or "]"), and W A S D Q E move
        # its 3D camera: R / T, side by side, nudge earlier / later.
        s.add_hotkey("Nudge anchor 10 frames earlier", "R", lambda: self.nudge(-10), modifier="shift")
        s.add_hotkey("Nudge anchor 10 frames later", "T", lambda: self.nudge(10), modifier="shift")
        return AnchorHandles(drop, category, anchor, nav, history, undo_counts, anchor_table, typical_folder,
                             categories_table, code, name, colour)

    # ------------------------------------------------------------------ showing state

    def apply_snapshot(self, snapshot: VideoSnapshot) -> None:
        """Show new anchors, categories and counts (the session holds its lock, writes are the app's own)."""
        h = self.handles
        codes = tuple(snapshot.codes) or ("-",)
        if tuple(h.drop.options) != tuple(codes):
            h.drop.options = codes
            h.category.options = codes
            for i in range(9):
                category = snapshot.categories[i] if i < len(snapshot.categories) else None
                command = self.session.commands[f"Drop anchor with category {i + 1}"]
                command.description = None if category is None else f"{category.code} {category.name}"
        options = [anchor_option(a) for a in snapshot.anchors] or [NO_ANCHOR_OPTION]
        if tuple(h.anchor.options) != tuple(options):
            h.anchor.options = options
        set_content(h.anchor_table, anchor_table_markdown(snapshot, self.session.app.cache.fps))
        set_content(h.undo_counts, f"Undo: {snapshot.undo_count} · Redo: {snapshot.redo_count}")
        set_content(h.categories_table, categories_markdown(snapshot))
        self._apply_thumbnails(snapshot)

    def _apply_thumbnails(self, snapshot: VideoSnapshot) -> None:
        codes = tuple(snapshot.codes)
        gui = self.session.gui
        if codes != self._thumbnail_codes:
            for code in self._thumbnail_codes:
                self.thumbnails.pop(code).remove()
                self.thumbnail_texts.pop(code).remove()
            with self.handles.typical_folder:
                for code in codes:
                    self.thumbnail_texts[code] = gui.add_markdown("")
                    self.thumbnails[code] = gui.add_image(self._thumbnail(None), format="jpeg")
            self._thumbnail_codes = codes
            self._thumbnail_frames = {}
        names = {c.code: c.name for c in snapshot.categories}
        for code in codes:
            frame = snapshot.typical_frames.get(code)
            set_content(self.thumbnail_texts[code], f"**{code}** {names[code]}: " + ("no typical frame" if frame is None else f"frame {frame}"))
            if code not in self._thumbnail_frames or self._thumbnail_frames[code] != frame:
                self.thumbnails[code].image = self._thumbnail(frame)
                self._thumbnail_frames[code] = frame

    def _thumbnail(self, frame: int | None) -> np.ndarray:
        width, height = THUMBNAIL_SIZE
        if frame is None:
            return np.full((height, width, 3), 48, np.uint8)
        return cv2.resize(self.session.app.cache.display_frame(frame), (width, height), interpolation=cv2.INTER_AREA)

    # ------------------------------------------------------------------ anchor actions

    def _commit(self, message: str, select: int | None = None) -> None:
        """After a committed write: every browser refreshes (this one first); with ``select``, that
        anchor is chosen here."""
        self.session.app.publish(origin=self.session)
        if select is not None:
            self._select_now(select)
        self.session.set_status(message)

    @property
    def _edit(self):
        """(store, video id, author) for a write: the author is this browser's (its login on a shared server)."""
        app = self.session.app
        return app.store, app.video.id, self.session.author

    def drop_anchor(self, code: str) -> None:
        """Anchor the current frame with category ``code`` (relabels an anchor already there)."""
        store, video_id, author = self._edit
        frame = self.session.frame
        before = {a.frame: a.label for a in self.session.snapshot.anchors}.get(frame)
        anchor = store.set_anchor(video_id, frame, code, author)
        verb = "anchored" if before is None else ("relabelled" if before != anchor.label else "unchanged:")
        self._commit(f"{verb} frame {anchor.frame} as {anchor.label}", select=anchor.frame)

    def drop_anchor_by_index(self, index: int) -> None:
        """Digit key ``index`` (1-based): drop an anchor with the index-th category."""
        categories = self.session.snapshot.categories
        if not 1 <= index <= len(categories):
            raise AppError(f"key {index}: expected 1..{len(categories)} (there are {len(categories)} categories)")
        self.drop_anchor(categories[index - 1].code)

    def selected_frame(self) -> int:
        """The frame of the anchor chosen in the Anchor dropdown; AppError when there is none."""
        frame = option_frame(self.handles.anchor.value)
        if frame is None:
            raise AppError("no anchor selected: expected an anchor chosen in the Anchor list (there are none yet)")
        return frame

    def go_to_selected(self) -> None:
        """Make the selected anchor's frame the current frame."""
        self.session.seek(self.selected_frame())

    def move_selected_here(self) -> None:
        """Move the selected anchor to the current frame, keeping its label."""
        store, video_id, author = self._edit
        source = self.selected_frame()
        anchor = store.move_anchor(video_id, source, self.session.frame, author)
        self._commit(f"moved the anchor at frame {source} to frame {anchor.frame}", select=anchor.frame)

    def relabel_selected(self) -> None:
        """Give the selected anchor the category chosen in the Category dropdown."""
        store, video_id, author = self._edit
        anchor = store.set_anchor(video_id, self.selected_frame(), self.handles.category.value, author)
        self._commit(f"relabelled frame {anchor.frame} as {anchor.label}", select=anchor.frame)

    def delete_selected(self) -> None:
        """Delete the selected anchor."""
        store, video_id, author = self._edit
        removed = store.delete_anchor(video_id, self.selected_frame(), author)
        self._commit(f"deleted the anchor at frame {removed.frame} ({removed.label})")

    def _anchor_and_room(self, verb: str) -> tuple[int, int, int]:
        """The anchor at or before the current frame, and the first and last frame it may move to
        without reaching a neighbour: (its frame, low, high); AppError when there is none."""
        frame = self.session.frame
        anchors = self.session.snapshot.anchors
        earlier = [i for i, a in enumerate(anchors) if a.frame <= frame]
        if not earlier:
            raise AppError(f"no anchor at or before frame {frame}: expected one to {verb}")
        i = earlier[-1]
        low = anchors[i - 1].frame + 1 if i > 0 else 0
        high = anchors[i + 1].frame - 1 if i + 1 < len(anchors) else self.session.n_frames - 1
        return anchors[i].frame, low, high

    def nudge(self, by: int) -> None:
        """Move the anchor at or before the current frame ``by`` frames (one undo step), stopping
        short of its neighbours and the video's ends; the cursor follows it, so the next press moves
        the same anchor."""
        store, video_id, author = self._edit
        source, low, high = self._anchor_and_room("nudge")
        target = min(max(source + int(by), low), high)
        if target == source:
            limit = "the start of the video" if target == 0 else "the end of the video" \
                if target == self.session.n_frames - 1 else f"the anchor at frame {low - 1 if by < 0 else high + 1}"
            raise AppError(f"the anchor at frame {source} cannot move {'earlier' if by < 0 else 'later'}: {limit} is next to it")
        store.move_anchor(video_id, source, target, author)
        self._commit(f"nudged the anchor at frame {source} to frame {target}", select=target)
        self.session.seek(target)

    def snap_to_change(self) -> None:
        """Move the anchor at or before the current frame to the nearest change of the reviewed
        run's labels within ±1 s (not past its neighbours), one undo step."""
        from annotator.method.suggestions import nearest_change

        store, video_id, author = self._edit
        run = self.session.review_run
        labels = None if run is None else self._run_labels(run, video_id)
        if labels is None:
            raise AppError("snapping needs a run's labels of this video: train one, or label this video with one")
        source, low, high = self._anchor_and_room("snap")
        window = int(round(self.session.app.video.fps))
        target = nearest_change(labels, source, window, low, high)
        if target is None:
            raise AppError(f"run {run.id} changes label nowhere within 1 s of the anchor at frame {source}")
        if target == source:
            raise AppError(f"the anchor at frame {source} is already on run {run.id}'s change")
        store.move_anchor(video_id, source, target, author)
        self._commit(f"snapped the anchor at frame {source} to run {run.id}'s change at frame {target}", select=target)
        self.session.seek(target)

    def _run_labels(self, run, video_id: int):
        """The run's label index per frame of the video: the review's cached copy when the page has
        one (a long video's predictions are a big read), else from the store (None: no labels)."""
        hub = self.session.app.review
        data = None if hub is None else hub.review_data(run, video_id)
        if data is not None:
            return data.pred
        stored = self.session.app.store.predictions(run.id, video_id)
        return None if stored is None else stored.label_index

    def delete_at_or_before(self) -> None:
        """Delete the anchor at the current frame, or else the nearest one before it."""
        store, video_id, author = self._edit
        frame = self.session.frame
        earlier = [a for a in self.session.snapshot.anchors if a.frame <= frame]
        if not earlier:
            raise AppError(f"no anchor at or before frame {frame}: expected one to delete")
        removed = store.delete_anchor(video_id, earlier[-1].frame, author)
        self._commit(f"deleted the anchor at frame {removed.frame} ({removed.label})")

    def next_anchor(self) -> None:
        """Go to the first anchor after the current frame."""
        frame = self.session.frame
        later = [a.frame for a in self.session.snapshot.anchors if a.frame > frame]
        if not later:
            raise AppError(f"no anchor after frame {frame}")
        self.session.seek(later[0])
        self._select_now(later[0])

    def previous_anchor(self) -> None:
        """Go to the last anchor before the current frame."""
        frame = self.session.frame
        earlier = [a.frame for a in self.session.snapshot.anchors if a.frame < frame]
        if not earlier:
            raise AppError(f"no anchor before frame {frame}")
        self.session.seek(earlier[-1])
        self._select_now(earlier[-1])

    def _select_now(self, frame: int) -> None:
        option = next((anchor_option(a) for a in self.session.snapshot.anchors if a.frame == frame), None)
        if option is not None:
            with self.session.writing():
                self.handles.anchor.value = option

    def undo(self) -> None:
        """Revert the video's most recent anchor or typical-frame edit (from the stored history)."""
        self._history_step("undo", "undid")

    def redo(self) -> None:
        """Re-apply the most recently undone edit."""
        self._history_step("redo", "redid")

    def _history_step(self, direction: str, verb: str) -> None:
        store, video_id, author = self._edit
        step = getattr(store, direction)(video_id, author)
        if step is None:
            raise AppError(f"nothing to {direction}")
        changes = len(step.changes)
        self._commit(f"{verb} {step.reverted_action} ({changes} change{'s' if changes != 1 else ''})")

    # ------------------------------------------------------------------ typical frames and categories

    def set_typical_here(self) -> None:
        """Make the current frame the typical frame of the category chosen in the Category dropdown."""
        store, video_id, author = self._edit
        code = self.handles.category.value
        frame = store.set_typical_frame(video_id, code, self.session.frame, author)
        self._commit(f"frame {frame} is now the typical frame of {code}")

    def clear_typical(self) -> None:
        """Remove the typical frame of the category chosen in the Category dropdown."""
        store, video_id, author = self._edit
        code = self.handles.category.value
        if not store.clear_typical_frame(video_id, code, author):
            raise AppError(f"category {code} has no typical frame to clear")
        self._commit(f"cleared the typical frame of {code}")

    def _category_fields(self) -> tuple[str, str, str]:
        h = self.handles
        return h.code.value.strip(), h.name.value.strip(), color_hex(h.colour.value)

    def add_category_from_fields(self) -> None:
        """Add the category typed into Code, Name and Colour."""
        code, name, color = self._category_fields()
        category = self.session.app.store.add_category(code, name, color)
        self._commit(f"added category {category.code} ({category.name}, {category.color})")

    def rename_category_from_fields(self) -> None:
        """Give the category whose code is in Code the name in Name."""
        code, name, _ = self._category_fields()
        category = self.session.app.store.rename_category(code, name)
        self._commit(f"renamed category {category.code} to {category.name!r}")

    def recolour_category_from_fields(self) -> None:
        """Give the category whose code is in Code the colour in Colour."""
        code, _, color = self._category_fields()
        category = self.session.app.store.recolour_category(code, color)
        self._commit(f"category {category.code} is now {category.color}")
