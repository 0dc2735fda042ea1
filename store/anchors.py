"""Categories, anchors, typical frames and their edit history (undo, redo): methods mixed into Store.

Every anchor or typical-frame change goes through ``_record``, which applies it and logs it in
``anchor_history`` in the caller's transaction; one user action (an import included) is one group,
so undo and redo revert or re-apply it whole.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

from annotator.core.anchors import Anchor
from annotator.core.categories import Category, CategoryError, validate_category

from . import validate as check
from .errors import StoreError
from .records import EDIT_ACTIONS, HistoryEntry, StoredAnchor, TrainingSnapshot, UndoStep, Video

_EDIT_ACTIONS_SQL = "(" + ", ".join(f"'{a}'" for a in EDIT_ACTIONS) + ")"


@dataclass(frozen=True)
class _Change:
    """One anchor or typical-frame change: (frame, label) before -> after; None = absent."""

    target: str
    before: tuple[int, str] | None
    after: tuple[int, str] | None


class AnchorTable:
    """Category, anchor, typical-frame and history methods of :class:`store.Store` (which provides
    ``_read``, ``_write``, ``_row``, ``_rows``, ``_clock`` and ``_video_by_id``)."""

    # ---------------------------------------------------------------- categories

    def categories(self) -> list[Category]:
        """Project categories in display order."""
        with self._read() as conn:
            return self._categories(conn)

    def _categories(self, conn: sqlite3.Connection) -> list[Category]:
        rows = self._rows(conn, "SELECT code, name, color FROM categories ORDER BY position, code")
        return [Category(row["code"], row["name"], row["color"]) for row in rows]

    def _category(self, conn: sqlite3.Connection, code: Any, what: str = "category") -> Category:
        for category in self._categories(conn):
            if category.code == code:
                return category
        raise StoreError(f"unknown {what} {code!r}: expected one of {self._codes(conn)}")

    def _codes(self, conn: sqlite3.Connection) -> list[str]:
        return [c.code for c in self._categories(conn)]

    def add_category(self, code: str, name: str, color: str) -> Category:
        """Add a category after the existing ones; its code must be new."""
        category = self._validated_category(code, name, color)
        with self._write() as conn:
            return self._insert_category(conn, category)

    def _insert_category(self, conn: sqlite3.Connection, category: Category) -> Category:
        if category.code in self._codes(conn):
            raise StoreError(f"category code {category.code!r} already exists: expected a new code")
        position = conn.execute("SELECT COALESCE(MAX(position), -1) + 1 FROM categories").fetchone()[0]
        conn.execute(
            "INSERT INTO categories (code, name, color, position) VALUES (?, ?, ?, ?)",
            (category.code, category.name, category.color, position),
        )
        return category

    def rename_category(self, code: str, name: str) -> Category:
        """Give a category a new display name (its code, used by anchors, stays)."""
        with self._write() as conn:
            current = self._category(conn, code)
            category = self._validated_category(current.code, name, current.color)
            conn.execute("UPDATE categories SET name = ? WHERE code = ?", (category.name, category.code))
            return category

    def recolour_category(self, code: str, color: str) -> Category:
        """Give a category a new colour ('#rrggbb')."""
        with self._write() as conn:
            current = self._category(conn, code)
            category = self._validated_category(current.code, current.name, color)
            conn.execute("UPDATE categories SET color = ? WHERE code = ?", (category.color, category.code))
            return category

    @staticmethod
    def _validated_category(code: str, name: str, color: str) -> Category:
        try:
            return validate_category(code, name, color)
        except CategoryError as exc:
            raise StoreError(str(exc)) from exc

    # ---------------------------------------------------------------- anchors (undoable edits)

    def anchors(self, video_id: int) -> list[Anchor]:
        """The video's anchors, sorted by frame."""
        with self._read() as conn:
            self._video_by_id(conn, video_id)
            return self._anchors(conn, int(video_id))

    def _anchors(self, conn: sqlite3.Connection, video_id: int) -> list[Anchor]:
        rows = conn.execute("SELECT frame, label FROM anchors WHERE video_id = ? ORDER BY frame", (video_id,))
        return [Anchor(int(frame), label) for frame, label in rows]

    def anchor_records(self, video_id: int) -> list[StoredAnchor]:
        """The video's anchors with author and timestamps, sorted by frame."""
        with self._read() as conn:
            self._video_by_id(conn, video_id)
            rows = self._rows(
                conn,
                "SELECT video_id, frame, label, author, created_at, updated_at FROM anchors "
                "WHERE video_id = ? ORDER BY frame",
                (int(video_id),),
            )
            return [StoredAnchor(**dict(row)) for row in rows]

    def set_anchor(self, video_id: int, frame: int, label: str, author: str) -> Anchor:
        """Add an anchor at ``frame``, or relabel the one there; setting the same label changes nothing."""
        who = check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            at = check.frame_in_video(frame, video.frame_count, video.name)
            code = self._category(conn, label, "label").code
            current = self._anchor_label(conn, video.id, at)
            if current is None:
                self._record(conn, video.id, "add", [_Change("anchor", None, (at, code))], who)
            elif current != code:
                self._record(conn, video.id, "relabel", [_Change("anchor", (at, current), (at, code))], who)
            return Anchor(at, code)

    def relabel_anchor(self, video_id: int, frame: int, label: str, author: str) -> Anchor:
        """Give the anchor at ``frame`` the label ``label``; StoreError when there is no anchor there.

        Unlike :meth:`set_anchor` it never creates one: a relabel aimed at an anchor another browser
        just deleted fails instead of bringing it back.
        """
        who = check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            at = check.frame_in_video(frame, video.frame_count, video.name)
            code = self._category(conn, label, "label").code
            current = self._existing_anchor(conn, video, at)
            if current != code:
                self._record(conn, video.id, "relabel", [_Change("anchor", (at, current), (at, code))], who)
            return Anchor(at, code)

    def move_anchor(self, video_id: int, from_frame: int, to_frame: int, author: str) -> Anchor:
        """Move the anchor at ``from_frame`` to the free frame ``to_frame``, keeping its label."""
        who = check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            source = check.frame_in_video(from_frame, video.frame_count, video.name, "from_frame")
            target = check.frame_in_video(to_frame, video.frame_count, video.name, "to_frame")
            label = self._existing_anchor(conn, video, source)
            if target != source:
                occupant = self._anchor_label(conn, video.id, target)
                if occupant is not None:
                    raise StoreError(
                        f"to_frame {target} of video {video.name!r} already has an anchor ({occupant}): "
                        f"expected a frame without one (delete that anchor first)"
                    )
                self._record(conn, video.id, "move", [_Change("anchor", (source, label), (target, label))], who)
            return Anchor(target, label)

    def delete_anchor(self, video_id: int, frame: int, author: str) -> Anchor:
        """Remove the anchor at ``frame``; returns what was removed."""
        who = check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            at = check.frame_in_video(frame, video.frame_count, video.name)
            label = self._existing_anchor(conn, video, at)
            self._record(conn, video.id, "delete", [_Change("anchor", (at, label), None)], who)
            return Anchor(at, label)

    def _anchor_label(self, conn: sqlite3.Connection, video_id: int, frame: int) -> str | None:
        row = conn.execute("SELECT label FROM anchors WHERE video_id = ? AND frame = ?", (video_id, frame)).fetchone()
        return None if row is None else str(row[0])

    def _existing_anchor(self, conn: sqlite3.Connection, video: Video, frame: int) -> str:
        label = self._anchor_label(conn, video.id, frame)
        if label is None:
            frames = [a.frame for a in self._anchors(conn, video.id)]
            shown = ", ".join(map(str, frames[:20])) + (", ..." if len(frames) > 20 else "")
            raise StoreError(
                f"video {video.name!r} has no anchor at frame {frame}: expected one of its anchor frames "
                f"[{shown}]"
            )
        return label

    def replace_anchors(
        self,
        video_id: int,
        anchors: Iterable[Anchor],
        typical_frames: Mapping[str, int] | None,
        author: str,
        new_categories: Iterable[Category] = (),
    ) -> tuple[HistoryEntry, ...]:
        """Make the video's anchors exactly ``anchors`` (an import): all or nothing, one undo step.

        ``typical_frames`` replaces the video's typical frames too (``{}`` clears them); None leaves
        them as they are. ``new_categories`` (declared by the imported file) are created in the same
        transaction, so a rejected import leaves no stray category behind. Returns the changes made
        (empty when nothing differed: no undo step).
        """
        who = check.author(author)
        wanted_anchors = list(anchors)
        to_create = [self._validated_category(c.code, c.name, c.color) for c in new_categories]
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            for category in to_create:
                self._insert_category(conn, category)
            codes = self._codes(conn)
            wanted: dict[int, str] = {}
            for position, anchor in enumerate(wanted_anchors):
                frame = getattr(anchor, "frame", None)
                label = getattr(anchor, "label", None)
                at = check.frame_in_video(frame, video.frame_count, video.name, f"anchor {position} frame")
                if label not in codes:
                    raise StoreError(f"anchor {position} (frame {at}): unknown label {label!r}; expected one of {codes}")
                if at in wanted:
                    raise StoreError(
                        f"anchor {position}: frame {at} appears twice ({wanted[at]!r} and {label!r}); "
                        f"expected at most one anchor per frame"
                    )
                wanted[at] = label
            current = {a.frame: a.label for a in self._anchors(conn, video.id)}
            changes = [_Change("anchor", (f, current[f]), None) for f in sorted(current) if f not in wanted]
            changes += [
                _Change("anchor", (f, current[f]), (f, wanted[f]))
                for f in sorted(current)
                if f in wanted and wanted[f] != current[f]
            ]
            changes += [_Change("anchor", None, (f, wanted[f])) for f in sorted(wanted) if f not in current]
            if typical_frames is not None:
                wanted_typical = self._checked_typical(conn, video, typical_frames, codes)
                current_typical = self._typical_frames(conn, video.id)
                for code in codes:
                    before = (current_typical[code], code) if code in current_typical else None
                    after = (wanted_typical[code], code) if code in wanted_typical else None
                    if before != after:
                        changes.append(_Change("typical", before, after))
            return self._record(conn, video.id, "import", changes, who)

    def _checked_typical(
        self, conn: sqlite3.Connection, video: Video, typical: Mapping[str, int], codes: list[str]
    ) -> dict[str, int]:
        if not isinstance(typical, Mapping):
            raise StoreError(f"typical_frames {typical!r}: expected a mapping of category code to frame, or None")
        checked: dict[str, int] = {}
        for code, frame in typical.items():
            if code not in codes:
                raise StoreError(f"typical frame for unknown category {code!r}: expected one of {codes}")
            checked[code] = check.frame_in_video(frame, video.frame_count, video.name, f"typical frame of {code}")
        return checked

    # ---------------------------------------------------------------- typical frames (undoable edits)

    def typical_frames(self, video_id: int) -> dict[str, int]:
        """The video's typical frame per category (categories without one are absent)."""
        with self._read() as conn:
            self._video_by_id(conn, video_id)
            return self._typical_frames(conn, int(video_id))

    def _typical_frames(self, conn: sqlite3.Connection, video_id: int) -> dict[str, int]:
        rows = conn.execute(
            "SELECT t.category, t.frame FROM typical_frames t JOIN categories c ON c.code = t.category "
            "WHERE t.video_id = ? ORDER BY c.position, c.code",
            (video_id,),
        )
        return {code: int(frame) for code, frame in rows}

    def set_typical_frame(self, video_id: int, category: str, frame: int, author: str) -> int:
        """Make ``frame`` the typical frame of ``category`` in this video (an undoable edit)."""
        who = check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            code = self._category(conn, category).code
            at = check.frame_in_video(frame, video.frame_count, video.name, f"typical frame of {code}")
            current = self._typical_frames(conn, video.id).get(code)
            if current is None:
                self._record(conn, video.id, "add", [_Change("typical", None, (at, code))], who)
            elif current != at:
                self._record(conn, video.id, "move", [_Change("typical", (current, code), (at, code))], who)
            return at

    def clear_typical_frame(self, video_id: int, category: str, author: str) -> bool:
        """Remove the typical frame of ``category``; False when it had none."""
        who = check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            code = self._category(conn, category).code
            current = self._typical_frames(conn, video.id).get(code)
            if current is None:
                return False
            self._record(conn, video.id, "delete", [_Change("typical", (current, code), None)], who)
            return True

    # ---------------------------------------------------------------- history, undo, redo

    def _record(
        self,
        conn: sqlite3.Connection,
        video_id: int,
        action: str,
        changes: Sequence[_Change],
        author: str,
        ref_group: int | None = None,
    ) -> tuple[HistoryEntry, ...]:
        """Apply ``changes`` in order and log them as one history group (inside the caller's transaction)."""
        if not changes:
            return ()
        edit = action in EDIT_ACTIONS
        if edit:  # a new edit empties the redo stack (the partial index holds just that stack)
            conn.execute(
                "UPDATE anchor_history INDEXED BY anchor_history_redo SET discarded = 1 "
                "WHERE video_id = ? AND undone = 1 AND discarded = 0",
                (video_id,),
            )
        group_id = conn.execute("SELECT COALESCE(MAX(group_id), 0) + 1 FROM anchor_history").fetchone()[0]
        last = conn.execute(
            "SELECT video_seq FROM anchor_history WHERE video_id = ? ORDER BY id DESC LIMIT 1", (video_id,)
        ).fetchone()
        seq = (last[0] if last else 0) + 1
        now = self._clock()
        for change in changes:
            self._apply(conn, video_id, change, author, now)
            before = change.before or (None, None)
            after = change.after or (None, None)
            conn.execute(
                "INSERT INTO anchor_history (video_id, group_id, action, target, frame_before, label_before, "
                "frame_after, label_after, author, at, ref_group, video_seq) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (video_id, group_id, action, change.target, *before, *after, author, now, ref_group, seq),
            )
        if edit:
            self._count_undoable(conn, video_id, +1)
        return tuple(self._group(conn, group_id))

    @staticmethod
    def _count_undoable(conn: sqlite3.Connection, video_id: int, delta: int) -> None:
        """Keep ``anchor_undo`` (edit groups undo can revert) in step, in the caller's transaction."""
        # Not an upsert: SQLite checks the inserted row's CHECK (groups >= 0) before the conflict.
        conn.execute("INSERT OR IGNORE INTO anchor_undo (video_id, groups) VALUES (?, 0)", (video_id,))
        conn.execute("UPDATE anchor_undo SET groups = groups + ? WHERE video_id = ?", (delta, video_id))

    def _apply(self, conn: sqlite3.Connection, video_id: int, change: _Change, author: str, now: str) -> None:
        before, after = change.before, change.after
        if change.target == "anchor":
            if before and after:
                cursor = conn.execute(
                    "UPDATE anchors SET frame = ?, label = ?, author = ?, updated_at = ? "
                    "WHERE video_id = ? AND frame = ? AND label = ?",
                    (*after, author, now, video_id, *before),
                )
            elif before:
                cursor = conn.execute(
                    "DELETE FROM anchors WHERE video_id = ? AND frame = ? AND label = ?", (video_id, *before)
                )
            else:
                assert after is not None
                cursor = conn.execute(
                    "INSERT OR IGNORE INTO anchors (video_id, frame, label, author, created_at, updated_at) "
                    "VALUES (?, ?, ?, ?, ?, ?)",
                    (video_id, *after, author, now, now),
                )
        else:  # typical frame: the label is its category
            if before and after:
                cursor = conn.execute(
                    "UPDATE typical_frames SET frame = ? WHERE video_id = ? AND category = ? AND frame = ?",
                    (after[0], video_id, before[1], before[0]),
                )
            elif before:
                cursor = conn.execute(
                    "DELETE FROM typical_frames WHERE video_id = ? AND category = ? AND frame = ?",
                    (video_id, before[1], before[0]),
                )
            else:
                assert after is not None
                cursor = conn.execute(
                    "INSERT OR IGNORE INTO typical_frames (video_id, category, frame) VALUES (?, ?, ?)",
                    (video_id, after[1], after[0]),
                )
        if cursor.rowcount != 1:
            # Only reachable if the file was edited behind the store's back.
            raise StoreError(
                f"video {video_id}: {change.target} change {before} -> {after} does not match the stored "
                f"{change.target}s; expected the state the history describes"
            )

    def _group(self, conn: sqlite3.Connection, group_id: int) -> list[HistoryEntry]:
        rows = self._rows(conn, "SELECT * FROM anchor_history WHERE group_id = ? ORDER BY id", (group_id,))
        return [self._history_entry(row) for row in rows]

    @staticmethod
    def _history_entry(row: sqlite3.Row) -> HistoryEntry:
        values = dict(row)
        values.pop("video_seq", None)  # bookkeeping for edits_since, not part of the entry
        values["undone"] = bool(values["undone"])
        values["discarded"] = bool(values["discarded"])
        return HistoryEntry(**values)

    def undo(self, video_id: int, author: str | None = None) -> UndoStep | None:
        """Revert the video's most recent edit (an import as a whole); None when there is nothing to undo.

        ``author`` defaults to the author of the edit being reverted.
        """
        who = None if author is None else check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            group_id = conn.execute(
                f"SELECT MAX(group_id) FROM anchor_history WHERE video_id = ? AND undone = 0 "
                f"AND action IN {_EDIT_ACTIONS_SQL}",
                (video.id,),
            ).fetchone()[0]
            if group_id is None:
                return None
            reverted = self._group(conn, group_id)
            inverse = [_Change(e.target, e.after, e.before) for e in reversed(reverted)]
            written = self._record(conn, video.id, "undo", inverse, who or reverted[0].author, ref_group=group_id)
            conn.execute("UPDATE anchor_history SET undone = 1 WHERE group_id = ?", (group_id,))
            self._count_undoable(conn, video.id, -1)
            return UndoStep("undo", written[0].group_id, group_id, reverted[0].action, written)

    def redo(self, video_id: int, author: str | None = None) -> UndoStep | None:
        """Re-apply the most recently undone edit; None when the redo stack is empty."""
        who = None if author is None else check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            # Undone groups still redoable are the newest edits, undone newest first: the most
            # recently undone one is the oldest of them.
            group_id = conn.execute(
                f"SELECT MIN(group_id) FROM anchor_history INDEXED BY anchor_history_redo "
                f"WHERE video_id = ? AND undone = 1 AND discarded = 0 AND action IN {_EDIT_ACTIONS_SQL}",
                (video.id,),
            ).fetchone()[0]
            if group_id is None:
                return None
            redone = self._group(conn, group_id)
            forward = [_Change(e.target, e.before, e.after) for e in redone]
            written = self._record(conn, video.id, "redo", forward, who or redone[0].author, ref_group=group_id)
            conn.execute("UPDATE anchor_history SET undone = 0 WHERE group_id = ?", (group_id,))
            self._count_undoable(conn, video.id, +1)
            return UndoStep("redo", written[0].group_id, group_id, redone[0].action, written)

    def undo_counts(self, video_id: int) -> tuple[int, int]:
        """(edits that undo can revert, edits that redo can re-apply) for the video."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            # Neither reads the whole history: the undo count is kept in anchor_undo by every edit,
            # undo and redo; the redo stack is the small partial index (schema 6).
            row = conn.execute("SELECT groups FROM anchor_undo WHERE video_id = ?", (video.id,)).fetchone()
            redo = conn.execute(
                f"SELECT COUNT(DISTINCT group_id) FROM anchor_history INDEXED BY anchor_history_redo "
                f"WHERE video_id = ? AND undone = 1 AND discarded = 0 AND action IN {_EDIT_ACTIONS_SQL}", (video.id,)).fetchone()[0]
            return (int(row[0]) if row else 0), int(redo)

    def history(self, video_id: int) -> list[HistoryEntry]:
        """Every anchor and typical-frame change of the video, oldest first (undo/redo included)."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            rows = self._rows(conn, "SELECT * FROM anchor_history WHERE video_id = ? ORDER BY id", (video.id,))
            return [self._history_entry(row) for row in rows]

    def anchor_revision(self, video_id: int) -> int:
        """Id of the video's latest history row (0 before any edit): what a run records at its start."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            return self._revision(conn, video.id)

    @staticmethod
    def _revision(conn: sqlite3.Connection, video_id: int) -> int:
        row = conn.execute("SELECT COALESCE(MAX(id), 0) FROM anchor_history WHERE video_id = ?", (video_id,))
        return int(row.fetchone()[0])

    def edits_since(self, video_id: int, revision: int) -> int:
        """User actions (edits, imports, undos, redos) on the video after ``revision``: how stale a run is."""
        since = check.as_int(revision, "revision")
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            # video_seq numbers the video's groups: the newest group's number minus that of the group
            # at the revision (two index lookups, however long the history).
            row = conn.execute(
                "SELECT (SELECT video_seq FROM anchor_history WHERE video_id = ?1 ORDER BY id DESC LIMIT 1) - "
                "COALESCE((SELECT video_seq FROM anchor_history WHERE video_id = ?1 AND id <= ?2 ORDER BY id DESC LIMIT 1), 0)",
                (video.id, since),
            ).fetchone()
            return int(row[0] or 0)

    def training_snapshot(self, video_id: int) -> TrainingSnapshot:
        """Anchors, typical frames and the revision they are at, read together (for a training run)."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            return TrainingSnapshot(
                video, self._anchors(conn, video.id), self._typical_frames(conn, video.id), self._revision(conn, video.id)
            )
