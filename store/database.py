"""The scenemark store: one SQLite file (WAL) shared by the UI process and training processes.

Every public method that writes is one ``BEGIN IMMEDIATE ... COMMIT`` transaction and returns after
the commit. IMMEDIATE takes the write lock before the first read, so a second process waits (busy
timeout) instead of failing with "database is locked" when it upgrades a read to a write. A Store
may be shared by threads (viser runs callbacks on a pool): a lock serialises its transactions.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from itertools import repeat
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np
from sqlite_utils import Database

from annotator.core.anchors import Anchor
from annotator.core.categories import Category, CategoryError, validate_category

from . import validate as check
from .errors import StoreError
from .jobs import JobTable
from .records import (
    EDIT_ACTIONS,
    FINISHED_RUN_STATUSES,
    RUN_STATUSES,
    RUN_TRANSITIONS,
    VERDICTS,
    VIDEO_KINDS,
    Clip,
    HistoryEntry,
    Predictions,
    Run,
    StoredAnchor,
    TrainingSnapshot,
    Trajectory,
    UndoStep,
    Verdict,
    Video,
)
from .schema import MIGRATIONS, Migration, migrate

DEFAULT_DB_PATH = Path("./scenemark-data/scenemark.db")
BUSY_TIMEOUT_S = 10.0

_EDIT_ACTIONS_SQL = "(" + ", ".join(f"'{a}'" for a in EDIT_ACTIONS) + ")"
_VIDEO_COLUMNS = "id, path, name, fingerprint, fps, frame_count, width, height, kind, cache_dir, created_at"


def _json_rows(values: np.ndarray) -> list[str]:
    """Each row of a 2-D float array as a JSON list, exact (repr) floats.

    One json.dumps over the whole array, then split: per-row dumps calls cost 3x as much.
    A float's repr never contains ']', so splitting on '],[' is safe.
    """
    if values.shape[0] == 0:
        return []
    if values.shape[1] == 0:
        return ["[]"] * values.shape[0]
    whole = json.dumps(values.tolist(), separators=(",", ":"), allow_nan=False)
    return ["[" + part + "]" for part in whole[2:-2].split("],[")]


def utc_now() -> str:
    """The current time as ISO 8601 UTC with milliseconds (the store's timestamp format)."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


@dataclass(frozen=True)
class _Change:
    """One anchor or typical-frame change: (frame, label) before -> after; None = absent."""

    target: str
    before: tuple[int, str] | None
    after: tuple[int, str] | None


def open_store(
    path: str | os.PathLike[str] = DEFAULT_DB_PATH,
    *,
    migrations: Sequence[Migration] = MIGRATIONS,
    clock: Callable[[], str] = utc_now,
    busy_timeout_s: float = BUSY_TIMEOUT_S,
) -> "Store":
    """Open (creating parent folders and the file if needed) and migrate the store at ``path``.

    The connection uses WAL, ``synchronous=NORMAL``, ``foreign_keys=ON`` and a busy timeout, so a
    UI process and a training process can both write. ``migrations`` and ``clock`` are injectable
    for tests.
    """
    file_path = Path(path)
    file_path.parent.mkdir(parents=True, exist_ok=True)
    # isolation_level=None: the driver opens no implicit transactions; the store's are explicit.
    conn = sqlite3.connect(
        str(file_path), timeout=busy_timeout_s, isolation_level=None, check_same_thread=False
    )
    try:
        conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
        db = Database(conn, execute_plugins=False)
        db.enable_wal()
        conn.execute("PRAGMA synchronous = NORMAL")
        migrate(conn, migrations)
        conn.execute("PRAGMA foreign_keys = ON")
    except BaseException:
        conn.close()
        raise
    return Store(db, file_path, clock)


class Store(JobTable):
    """Videos, categories, anchors with undo/redo, trajectories, runs, predictions, verdicts and jobs."""

    def __init__(self, db: Database, path: Path, clock: Callable[[], str] = utc_now) -> None:
        self.db = db
        self.path = path
        self._clock = clock
        self._lock = threading.RLock()
        self._depth = 0  # >0 while this Store has a transaction open
        self._closed = False

    # ---------------------------------------------------------------- lifecycle and transactions

    def close(self) -> None:
        """Close the connection (idempotent)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self.db.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _connection(self) -> sqlite3.Connection:
        if self._closed:
            raise StoreError(f"store {str(self.path)!r} is closed")
        return self.db.conn

    @contextmanager
    def _transaction(self, begin: str) -> Iterator[sqlite3.Connection]:
        with self._lock:
            conn = self._connection()
            if self._depth:  # called from inside another of this Store's transactions: join it
                yield conn
                return
            conn.execute(begin)
            self._depth = 1
            try:
                yield conn
                conn.execute("COMMIT")
            except sqlite3.IntegrityError as exc:
                # Validation should have caught it; still report it as a refused input.
                self._rollback(conn)
                raise StoreError(f"the database refused the change: {exc}") from exc
            except BaseException:
                self._rollback(conn)
                raise
            finally:
                self._depth = 0

    @staticmethod
    def _rollback(conn: sqlite3.Connection) -> None:
        if conn.in_transaction:
            conn.execute("ROLLBACK")

    def _write(self) -> AbstractContextManager[sqlite3.Connection]:
        return self._transaction("BEGIN IMMEDIATE")

    def _read(self) -> AbstractContextManager[sqlite3.Connection]:
        # One snapshot for methods that read several statements.
        return self._transaction("BEGIN")

    @staticmethod
    def _rows(conn: sqlite3.Connection, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        cursor = conn.cursor()
        cursor.row_factory = sqlite3.Row
        return cursor.execute(sql, params).fetchall()

    def _row(self, conn: sqlite3.Connection, sql: str, params: Sequence[Any] = ()) -> sqlite3.Row | None:
        rows = self._rows(conn, sql, params)
        return rows[0] if rows else None

    # ---------------------------------------------------------------- videos

    def add_video(
        self,
        path: str | os.PathLike[str],
        name: str,
        fingerprint: str,
        fps: float,
        frame_count: int,
        width: int,
        height: int,
        kind: str = "file",
        cache_dir: str | os.PathLike[str] | None = None,
    ) -> Video:
        """Add a video; the same fingerprint again returns the existing row with its path updated."""
        path_text = check.text(os.fspath(path), "video path", max_len=4096)
        name_text = check.text(name, "video name")
        fingerprint_text = check.text(fingerprint, "video fingerprint")
        fps_value = check.positive_number(fps, "video fps")
        frames = check.as_int(frame_count, "video frame_count")
        if frames < 1:
            raise StoreError(f"video frame_count {frames}: expected at least 1 frame")
        width_px = check.as_int(width, "video width")
        height_px = check.as_int(height, "video height")
        if width_px < 1 or height_px < 1:
            raise StoreError(f"video size {width_px}x{height_px}: expected width and height >= 1")
        kind_text = check.one_of(kind, VIDEO_KINDS, "video kind")
        cache_text = None if cache_dir is None else check.text(os.fspath(cache_dir), "cache_dir", 4096)
        with self._write() as conn:
            row = self._row(conn, f"SELECT {_VIDEO_COLUMNS} FROM videos WHERE fingerprint = ?", (fingerprint_text,))
            if row is not None:
                existing = Video(**dict(row))
                if (existing.frame_count, existing.width, existing.height) != (frames, width_px, height_px):
                    raise StoreError(
                        f"fingerprint {fingerprint_text!r} already belongs to video {existing.name!r} "
                        f"({existing.frame_count} frames, {existing.width}x{existing.height}); "
                        f"expected the same frame count and size, got {frames} frames, {width_px}x{height_px}"
                    )
                conn.execute("UPDATE videos SET path = ? WHERE id = ?", (path_text, existing.id))
                return self._video_by_id(conn, existing.id)
            video_id = self.db.table("videos").insert(
                {
                    "path": path_text,
                    "name": name_text,
                    "fingerprint": fingerprint_text,
                    "fps": fps_value,
                    "frame_count": frames,
                    "width": width_px,
                    "height": height_px,
                    "kind": kind_text,
                    "cache_dir": cache_text,
                    "created_at": self._clock(),
                }
            ).last_pk
            return self._video_by_id(conn, int(video_id))

    def update_video(
        self,
        video_id: int,
        *,
        path: str | os.PathLike[str] | None = None,
        name: str | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
    ) -> Video:
        """Change a video's path, display name or cache folder (None leaves a field as it is)."""
        updates: dict[str, str] = {}
        if path is not None:
            updates["path"] = check.text(os.fspath(path), "video path", max_len=4096)
        if name is not None:
            updates["name"] = check.text(name, "video name")
        if cache_dir is not None:
            updates["cache_dir"] = check.text(os.fspath(cache_dir), "cache_dir", max_len=4096)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            if updates:
                assignments = ", ".join(f"{column} = ?" for column in updates)
                conn.execute(f"UPDATE videos SET {assignments} WHERE id = ?", (*updates.values(), video.id))
            return self._video_by_id(conn, video.id)

    def get_video(self, ref: int | str | os.PathLike[str]) -> Video:
        """The video with this id, path (as stored, or resolved to absolute) or name."""
        with self._read() as conn:
            if isinstance(ref, (int, np.integer)) and not isinstance(ref, bool):
                return self._video_by_id(conn, int(ref))
            if not isinstance(ref, (str, os.PathLike)):
                raise StoreError(f"video {ref!r}: expected an id (int), a path or a name")
            text = os.fspath(ref)
            candidates = [text, str(Path(text).expanduser().resolve())]
            for column, values in (("path", candidates), ("name", [text])):
                marks = ", ".join("?" for _ in values)
                rows = self._rows(
                    conn, f"SELECT {_VIDEO_COLUMNS} FROM videos WHERE {column} IN ({marks}) ORDER BY id", values
                )
                if len(rows) == 1:
                    return Video(**dict(rows[0]))
                if len(rows) > 1:
                    ids = [row["id"] for row in rows]
                    raise StoreError(f"video {text!r} matches the {column} of videos {ids}: expected one; use an id")
            if text.isdigit():
                return self._video_by_id(conn, int(text))
            raise StoreError(f"unknown video {text!r}: expected {self._known_videos(conn)}")

    def list_videos(self) -> list[Video]:
        """All videos, oldest first."""
        with self._read() as conn:
            return [Video(**dict(row)) for row in self._rows(conn, f"SELECT {_VIDEO_COLUMNS} FROM videos ORDER BY id")]

    def _video_by_id(self, conn: sqlite3.Connection, video_id: Any) -> Video:
        identifier = check.as_int(video_id, "video id")
        row = self._row(conn, f"SELECT {_VIDEO_COLUMNS} FROM videos WHERE id = ?", (identifier,))
        if row is None:
            raise StoreError(f"unknown video id {identifier}: expected {self._known_videos(conn)}")
        return Video(**dict(row))

    def _known_videos(self, conn: sqlite3.Connection) -> str:
        rows = self._rows(conn, "SELECT id, name FROM videos ORDER BY id LIMIT 11")
        if not rows:
            return "a video in the store, but it has none (add one first)"
        listed = ", ".join(f"{row['id']} ({row['name']!r})" for row in rows[:10])
        return f"one of the stored videos: {listed}{', ...' if len(rows) > 10 else ''}"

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
        if action in EDIT_ACTIONS:  # a new edit empties the redo stack
            conn.execute(
                "UPDATE anchor_history SET discarded = 1 WHERE video_id = ? AND undone = 1 AND discarded = 0",
                (video_id,),
            )
        group_id = conn.execute("SELECT COALESCE(MAX(group_id), 0) + 1 FROM anchor_history").fetchone()[0]
        now = self._clock()
        for change in changes:
            self._apply(conn, video_id, change, author, now)
            before = change.before or (None, None)
            after = change.after or (None, None)
            conn.execute(
                "INSERT INTO anchor_history (video_id, group_id, action, target, frame_before, label_before, "
                "frame_after, label_after, author, at, ref_group) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (video_id, group_id, action, change.target, *before, *after, author, now, ref_group),
            )
        return tuple(self._group(conn, group_id))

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
            return UndoStep("undo", written[0].group_id, group_id, reverted[0].action, written)

    def redo(self, video_id: int, author: str | None = None) -> UndoStep | None:
        """Re-apply the most recently undone edit; None when the redo stack is empty."""
        who = None if author is None else check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            # Undone groups still redoable are the newest edits, undone newest first: the most
            # recently undone one is the oldest of them.
            group_id = conn.execute(
                f"SELECT MIN(group_id) FROM anchor_history WHERE video_id = ? AND undone = 1 AND discarded = 0 "
                f"AND action IN {_EDIT_ACTIONS_SQL}",
                (video.id,),
            ).fetchone()[0]
            if group_id is None:
                return None
            redone = self._group(conn, group_id)
            forward = [_Change(e.target, e.before, e.after) for e in redone]
            written = self._record(conn, video.id, "redo", forward, who or redone[0].author, ref_group=group_id)
            conn.execute("UPDATE anchor_history SET undone = 0 WHERE group_id = ?", (group_id,))
            return UndoStep("redo", written[0].group_id, group_id, redone[0].action, written)

    def undo_counts(self, video_id: int) -> tuple[int, int]:
        """(edits that undo can revert, edits that redo can re-apply) for the video."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            row = conn.execute(
                f"SELECT COUNT(DISTINCT CASE WHEN undone = 0 THEN group_id END), "
                f"COUNT(DISTINCT CASE WHEN undone = 1 AND discarded = 0 THEN group_id END) "
                f"FROM anchor_history WHERE video_id = ? AND action IN {_EDIT_ACTIONS_SQL}",
                (video.id,),
            ).fetchone()
            return int(row[0]), int(row[1])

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
            row = conn.execute(
                "SELECT COUNT(DISTINCT group_id) FROM anchor_history WHERE video_id = ? AND id > ?",
                (video.id, since),
            ).fetchone()
            return int(row[0])

    def training_snapshot(self, video_id: int) -> TrainingSnapshot:
        """Anchors, typical frames and the revision they are at, read together (for a training run)."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            return TrainingSnapshot(
                video, self._anchors(conn, video.id), self._typical_frames(conn, video.id), self._revision(conn, video.id)
            )

    # ---------------------------------------------------------------- trajectories

    def set_trajectory(self, video_id: int, frames: Any, xs: Any, ys: Any, source: str) -> int:
        """Replace the video's trajectory with positions (x, y metres) at ``frames``; returns the row count."""
        source_text = check.trajectory_source(source)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            frame_array = check.frame_array(frames, video.frame_count, video.name, "trajectory frames")
            x = check.finite_floats(xs, "trajectory xs", frame_array.shape)
            y = check.finite_floats(ys, "trajectory ys", frame_array.shape)
            order = np.argsort(frame_array, kind="stable")
            conn.execute("DELETE FROM trajectories WHERE video_id = ?", (video.id,))
            conn.executemany(
                "INSERT INTO trajectories (video_id, frame, x, y, source) VALUES (?, ?, ?, ?, ?)",
                zip(repeat(video.id), frame_array[order].tolist(), x[order].tolist(), y[order].tolist(),
                    repeat(source_text)),
            )
            return int(frame_array.size)

    def trajectory(self, video_id: int) -> Trajectory | None:
        """The video's trajectory sorted by frame, or None when it has none."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            rows = conn.execute(
                "SELECT frame, x, y, source FROM trajectories WHERE video_id = ? ORDER BY frame", (video.id,)
            ).fetchall()
            if not rows:
                return None
            frames, xs, ys, sources = zip(*rows)
            return Trajectory(
                video.id,
                np.asarray(frames, dtype=np.int64),
                np.asarray(xs, dtype=np.float64),
                np.asarray(ys, dtype=np.float64),
                sources[0],
            )

    def set_clips(self, video_id: int, clips: Sequence[tuple[str, str, str, int, int]]) -> list[Clip]:
        """Record the clips (path, name, fingerprint, start_frame, frame_count) a video was joined from.

        They must tile the video exactly, in order, from frame 0 to its last frame.
        """
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            rows, expected_start = [], 0
            for position, (path, name, fingerprint, start, count) in enumerate(clips):
                start_i, count_i = check.as_int(start, "clip start_frame"), check.as_int(count, "clip frame_count")
                if start_i != expected_start or count_i < 1:
                    raise StoreError(
                        f"clip {position + 1} ({name}): starts at frame {start_i} with {count_i} frames; expected "
                        f"to start at frame {expected_start} with at least 1 frame (clips tile the video in order)"
                    )
                rows.append((video.id, position, check.text(path, "clip path", 4096), check.text(name, "clip name"),
                             check.text(fingerprint, "clip fingerprint"), start_i, count_i))
                expected_start += count_i
            if rows and expected_start != video.frame_count:
                raise StoreError(
                    f"clips of video {video.name!r} cover {expected_start} frames; expected its {video.frame_count}"
                )
            conn.execute("DELETE FROM clips WHERE video_id = ?", (video.id,))
            conn.executemany("INSERT INTO clips VALUES (?, ?, ?, ?, ?, ?, ?)", rows)
            return [Clip(*row) for row in rows]

    def clips(self, video_id: int) -> list[Clip]:
        """The clips a joined video was made of, in order (empty for an ordinary video)."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            rows = conn.execute(
                "SELECT video_id, position, path, name, fingerprint, start_frame, frame_count FROM clips "
                "WHERE video_id = ? ORDER BY position",
                (video.id,),
            ).fetchall()
            return [Clip(*row) for row in rows]

    # ---------------------------------------------------------------- runs

    def create_run(
        self, video_id: int, preset: str, config: Mapping[str, Any], anchor_revision: int | None = None
    ) -> Run:
        """Queue a training run on ``video_id``; ``anchor_revision`` defaults to the video's current one."""
        preset_text = check.text(preset, "run preset", max_len=80)
        config_json = check.json_object(config, "run config")
        if config_json is None:
            raise StoreError("run config None: expected a mapping (dict)")
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            revision = self._revision(conn, video.id) if anchor_revision is None else self._checked_revision(anchor_revision)
            cursor = conn.execute(
                "INSERT INTO runs (video_id, preset, config_json, status, created_at, anchor_revision) "
                "VALUES (?, ?, ?, 'queued', ?, ?)",
                (video.id, preset_text, config_json, self._clock(), revision),
            )
            return self._run(conn, int(cursor.lastrowid))

    @staticmethod
    def _checked_revision(revision: Any) -> int:
        value = check.as_int(revision, "anchor_revision")
        if value < 0:
            raise StoreError(f"anchor_revision {value}: expected a history id >= 0")
        return value

    def update_run(
        self,
        run_id: int,
        *,
        status: str | None = None,
        error: str | None = None,
        checkpoint_path: str | os.PathLike[str] | None = None,
        embeddings_path: str | os.PathLike[str] | None = None,
        metrics: Mapping[str, Any] | None = None,
        anchor_revision: int | None = None,
    ) -> Run:
        """Change a run's status (queued -> running -> done|failed|cancelled) and results; None = unchanged.

        Entering 'running' stamps ``started_at``; entering a finished status stamps ``finished_at``.
        """
        updates: dict[str, Any] = {}
        if error is not None:
            updates["error"] = check.text(error, "run error", max_len=20000)
        if checkpoint_path is not None:
            updates["checkpoint_path"] = check.text(os.fspath(checkpoint_path), "checkpoint_path", 4096)
        if embeddings_path is not None:
            updates["embeddings_path"] = check.text(os.fspath(embeddings_path), "embeddings_path", 4096)
        if metrics is not None:
            updates["metrics_json"] = check.json_object(metrics, "run metrics")
        if anchor_revision is not None:
            updates["anchor_revision"] = self._checked_revision(anchor_revision)
        if status is not None:
            check.one_of(status, RUN_STATUSES, "run status")
        with self._write() as conn:
            run = self._run(conn, run_id)
            if status is not None:
                allowed = RUN_TRANSITIONS[run.status]
                if status not in allowed:
                    raise StoreError(
                        f"run {run.id} is {run.status!r}: cannot become {status!r}; expected one of {list(allowed)}"
                    )
                updates["status"] = status
                now = self._clock()
                if status == "running":
                    updates["started_at"] = now
                if status in FINISHED_RUN_STATUSES:
                    updates["finished_at"] = now
            if updates:
                assignments = ", ".join(f"{column} = ?" for column in updates)
                conn.execute(f"UPDATE runs SET {assignments} WHERE id = ?", (*updates.values(), run.id))
            if status is not None:
                # Its training job (if any) follows in the same transaction: the two never disagree.
                self._sync_training_job(conn, run.id, status, updates.get("error"), now)
            return self._run(conn, run.id)

    def get_run(self, run_id: int) -> Run:
        """The run with this id."""
        with self._read() as conn:
            return self._run(conn, run_id)

    def list_runs(self, video_id: int | None = None, status: str | None = None) -> list[Run]:
        """Runs, newest first, optionally only those trained on ``video_id`` and/or with ``status``."""
        where, params = [], []
        if status is not None:
            where.append("status = ?")
            params.append(check.one_of(status, RUN_STATUSES, "run status"))
        with self._read() as conn:
            if video_id is not None:
                where.append("video_id = ?")
                params.append(self._video_by_id(conn, video_id).id)
            clause = f"WHERE {' AND '.join(where)}" if where else ""
            rows = self._rows(conn, f"SELECT * FROM runs {clause} ORDER BY id DESC", params)
            return [self._run_from_row(row) for row in rows]

    def _run(self, conn: sqlite3.Connection, run_id: Any) -> Run:
        identifier = check.as_int(run_id, "run id")
        row = self._row(conn, "SELECT * FROM runs WHERE id = ?", (identifier,))
        if row is None:
            ids = [r[0] for r in conn.execute("SELECT id FROM runs ORDER BY id DESC LIMIT 10")]
            raise StoreError(f"unknown run id {identifier}: expected one of the stored runs (latest: {ids})")
        return self._run_from_row(row)

    @staticmethod
    def _run_from_row(row: sqlite3.Row) -> Run:
        values = dict(row)
        values["config"] = json.loads(values.pop("config_json"))
        metrics_json = values.pop("metrics_json")
        values["metrics"] = None if metrics_json is None else json.loads(metrics_json)
        return Run(**values)

    # ---------------------------------------------------------------- predictions

    def put_predictions(
        self,
        run_id: int,
        video_id: int,
        labels: Any,
        divergences: Any,
        codes: Sequence[str] | None = None,
        frames: Any = None,
    ) -> int:
        """Replace run ``run_id``'s predictions for ``video_id``; returns the row count.

        ``labels``: per frame, a category code or an index into ``codes``. ``divergences``: shape
        (n, len(codes)), column j for ``codes[j]`` (default: the project categories in order).
        ``frames`` defaults to 0..n-1.
        """
        with self._write() as conn:
            run = self._run(conn, run_id)
            video = self._video_by_id(conn, video_id)
            known = self._codes(conn)
            code_list = list(known if codes is None else codes)
            for code in code_list:
                if code not in known:
                    raise StoreError(f"prediction codes: unknown category {code!r}; expected codes from {known}")
            if len(set(code_list)) != len(code_list) or not code_list:
                raise StoreError(f"prediction codes {code_list}: expected at least one code, each once")
            label_index = self._label_index(labels, code_list)
            count = label_index.size
            frame_array = check.frame_array(
                np.arange(count) if frames is None else frames, video.frame_count, video.name, "prediction frames"
            )
            if frame_array.size != count:
                raise StoreError(f"prediction frames: expected {count} frames (one per label), got {frame_array.size}")
            values = check.finite_floats(divergences, "prediction divergences", (count, len(code_list)))
            conn.execute("DELETE FROM prediction_sets WHERE run_id = ? AND video_id = ?", (run.id, video.id))
            conn.execute(
                "INSERT INTO prediction_sets (run_id, video_id, codes_json, created_at) VALUES (?, ?, ?, ?)",
                (run.id, video.id, json.dumps(code_list), self._clock()),
            )
            label_codes = np.asarray(code_list, dtype=object)[label_index].tolist()
            # One prepared statement over all rows: 1.5x faster than sqlite-utils' insert_all (which
            # re-checks every value and splits into 199-row statements), measured on 36,924 rows.
            conn.executemany(
                "INSERT INTO predictions (run_id, video_id, frame, label, divergences_json) VALUES (?, ?, ?, ?, ?)",
                zip(repeat(run.id), repeat(video.id), frame_array.tolist(), label_codes, _json_rows(values)),
            )
            return count

    @staticmethod
    def _label_index(labels: Any, codes: list[str]) -> np.ndarray:
        array = np.asarray(labels)
        if array.ndim != 1:
            raise StoreError(f"prediction labels: expected a 1-D sequence, got shape {array.shape}")
        if array.size and np.issubdtype(array.dtype, np.integer) and not np.issubdtype(array.dtype, np.bool_):
            bad = array[(array < 0) | (array >= len(codes))]
            if bad.size:
                raise StoreError(f"prediction label index {int(bad[0])}: expected 0..{len(codes) - 1} (into {codes})")
            return array.astype(np.int64)
        position = {code: i for i, code in enumerate(codes)}
        index = np.empty(array.size, dtype=np.int64)
        for value in np.unique(array):
            key = value.item() if isinstance(value, np.generic) else value
            if key not in position:
                raise StoreError(f"prediction label {key!r}: expected one of {codes}")
            index[array == value] = position[key]
        return index

    def predictions(self, run_id: int, video_id: int) -> Predictions | None:
        """Run ``run_id``'s predictions for ``video_id`` sorted by frame, or None when it has none."""
        with self._read() as conn:
            run = self._run(conn, run_id)
            video = self._video_by_id(conn, video_id)
            row = conn.execute(
                "SELECT codes_json FROM prediction_sets WHERE run_id = ? AND video_id = ?", (run.id, video.id)
            ).fetchone()
            if row is None:
                return None
            codes = tuple(json.loads(row[0]))
            rows = conn.execute(
                "SELECT frame, label, divergences_json FROM predictions WHERE run_id = ? AND video_id = ? "
                "ORDER BY frame",
                (run.id, video.id),
            ).fetchall()
        frames = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
        labels = np.asarray([r[1] for r in rows], dtype=f"<U{max(map(len, codes))}")
        position = {code: i for i, code in enumerate(codes)}
        label_index = np.fromiter((position[r[1]] for r in rows), dtype=np.int64, count=len(rows))
        # One json.loads over the whole column is much faster than one per row.
        divergences = np.asarray(json.loads("[" + ",".join(r[2] for r in rows) + "]"), dtype=np.float64)
        return Predictions(run.id, video.id, codes, frames, labels, label_index, divergences.reshape(len(rows), len(codes)))

    def predicted_videos(self, run_id: int) -> list[int]:
        """Ids of the videos run ``run_id`` has predictions for."""
        with self._read() as conn:
            run = self._run(conn, run_id)
            rows = conn.execute("SELECT video_id FROM prediction_sets WHERE run_id = ? ORDER BY video_id", (run.id,))
            return [int(r[0]) for r in rows]

    # ---------------------------------------------------------------- verdicts

    def set_verdict(
        self,
        run_id: int,
        video_id: int,
        start_frame: int,
        end_frame: int,
        verdict: str,
        note: str,
        author: str,
    ) -> Verdict:
        """Judge the mismatch span [start_frame, end_frame] of a run: 'FN' (wrong) or 'AG' (arguable)."""
        verdict_text = check.one_of(verdict, VERDICTS, "verdict")
        note_text = check.text(note, "verdict note", max_len=2000, allow_empty=True)
        who = check.author(author)
        with self._write() as conn:
            run = self._run(conn, run_id)
            video = self._video_by_id(conn, video_id)
            start, end = self._span(video, start_frame, end_frame)
            now = self._clock()
            conn.execute(
                "INSERT INTO verdicts (run_id, video_id, start_frame, end_frame, verdict, note, author, "
                "created_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (run_id, video_id, start_frame, end_frame) DO UPDATE SET "
                "verdict = excluded.verdict, note = excluded.note, author = excluded.author, "
                "updated_at = excluded.updated_at",
                (run.id, video.id, start, end, verdict_text, note_text, who, now, now),
            )
            row = self._row(
                conn,
                "SELECT * FROM verdicts WHERE run_id = ? AND video_id = ? AND start_frame = ? AND end_frame = ?",
                (run.id, video.id, start, end),
            )
            assert row is not None
            return Verdict(**dict(row))

    def clear_verdict(self, run_id: int, video_id: int, start_frame: int, end_frame: int) -> bool:
        """Remove the verdict on that span; False when there was none."""
        with self._write() as conn:
            run = self._run(conn, run_id)
            video = self._video_by_id(conn, video_id)
            start, end = self._span(video, start_frame, end_frame)
            cursor = conn.execute(
                "DELETE FROM verdicts WHERE run_id = ? AND video_id = ? AND start_frame = ? AND end_frame = ?",
                (run.id, video.id, start, end),
            )
            return cursor.rowcount == 1

    def verdicts(self, run_id: int, video_id: int | None = None) -> list[Verdict]:
        """A run's verdicts (optionally on one video), by video and start frame."""
        with self._read() as conn:
            run = self._run(conn, run_id)
            sql, params = "SELECT * FROM verdicts WHERE run_id = ?", [run.id]
            if video_id is not None:
                sql += " AND video_id = ?"
                params.append(self._video_by_id(conn, video_id).id)
            rows = self._rows(conn, sql + " ORDER BY video_id, start_frame, end_frame", params)
            return [Verdict(**dict(row)) for row in rows]

    @staticmethod
    def _span(video: Video, start_frame: Any, end_frame: Any) -> tuple[int, int]:
        start = check.frame_in_video(start_frame, video.frame_count, video.name, "start_frame")
        end = check.frame_in_video(end_frame, video.frame_count, video.name, "end_frame")
        if end < start:
            raise StoreError(f"verdict span {start}..{end}: expected start_frame <= end_frame")
        return start, end

