"""Anchor sets kept per annotator (issue 17): methods mixed into Store.

A video's stored anchors (``store.anchors``, with their edit history and undo) are the one
reference that trains runs and that review compares with. Beside it each annotator may keep a set
of their own per video: a copy of the anchors as they marked them, saved under their name. Sets
are compared (``annotator.method.agreement``), merged, and one of them, or a merge, becomes the
reference (``replace_anchors``: one undo step).
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from typing import Iterable

from annotator.core.anchors import Anchor

from . import validate as check
from .errors import StoreError


@dataclass(frozen=True)
class AnchorSetRecord:
    """One annotator's anchor set of one video."""

    video_id: int
    author: str
    anchors: tuple[Anchor, ...]
    saved_at: str


class AnchorSetTable:
    """Anchor-set methods of :class:`store.Store` (which provides ``_read``, ``_write``, ``_rows``,
    ``_clock``, ``_video_by_id``, ``_anchors`` and ``_codes``)."""

    def save_anchor_set(self, video_id: int, author: str, anchors: Iterable[Anchor] | None = None) -> AnchorSetRecord:
        """Keep ``anchors`` (default: the video's stored anchors now) as ``author``'s set of the
        video, replacing the one saved before. On a project with annotators (``users``) the author
        must be one of them. Frames must lie in the video and labels be known categories."""
        who = check.author(author)
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            known = [r[0] for r in conn.execute("SELECT name FROM users ORDER BY name COLLATE NOCASE")]
            if known and who.lower() not in {k.lower() for k in known}:
                raise StoreError(f"author {who!r} is not an annotator of this project: expected one of {known}")
            chosen = self._anchors(conn, video.id) if anchors is None else sorted(anchors, key=lambda a: a.frame)
            codes = self._codes(conn)
            frames = [int(a.frame) for a in chosen]
            if len(set(frames)) != len(frames):
                raise StoreError(f"anchor set of {who!r}: two anchors on one frame; expected one per frame")
            for a in chosen:
                if not 0 <= int(a.frame) < video.frame_count:
                    raise StoreError(f"anchor set of {who!r}: frame {a.frame} is outside video {video.id} "
                                     f"(0..{video.frame_count - 1})")
                if a.label not in codes:
                    raise StoreError(f"anchor set of {who!r}: unknown label {a.label!r}; expected one of {codes}")
            doc = json.dumps([[int(a.frame), a.label] for a in chosen], separators=(",", ":"))
            now = self._clock()
            conn.execute("INSERT INTO anchor_sets (video_id, author, anchors_json, saved_at) VALUES (?, ?, ?, ?) "
                         "ON CONFLICT (video_id, author) DO UPDATE SET anchors_json = excluded.anchors_json, "
                         "saved_at = excluded.saved_at", (video.id, who, doc, now))
            return self._anchor_set(conn, video.id, who)

    def anchor_sets(self, video_id: int) -> list[AnchorSetRecord]:
        """Every annotator's set of the video, by author."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            rows = conn.execute("SELECT author FROM anchor_sets WHERE video_id = ? ORDER BY author COLLATE NOCASE",
                                (video.id,)).fetchall()
            return [self._anchor_set(conn, video.id, r[0]) for r in rows]

    def anchor_set(self, video_id: int, author: str) -> AnchorSetRecord:
        """``author``'s set of the video; StoreError naming the sets there are when it has none."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            return self._anchor_set(conn, video.id, check.author(author))

    def delete_anchor_set(self, video_id: int, author: str) -> None:
        """Forget ``author``'s set of the video (StoreError when there is none)."""
        with self._write() as conn:
            video = self._video_by_id(conn, video_id)
            found = self._anchor_set(conn, video.id, check.author(author))
            conn.execute("DELETE FROM anchor_sets WHERE video_id = ? AND author = ?", (video.id, found.author))

    @staticmethod
    def _anchor_set(conn: sqlite3.Connection, video_id: int, author: str) -> AnchorSetRecord:
        row = conn.execute("SELECT author, anchors_json, saved_at FROM anchor_sets WHERE video_id = ? AND author = ?",
                           (video_id, author)).fetchone()
        if row is None:
            names = [r[0] for r in conn.execute("SELECT author FROM anchor_sets WHERE video_id = ? ORDER BY author",
                                                (video_id,))]
            raise StoreError(f"video {video_id} has no anchor set by {author!r}; its sets: "
                             f"{', '.join(names) if names else 'none (save one first)'}")
        anchors = tuple(Anchor(int(f), str(label)) for f, label in json.loads(row[1]))
        return AnchorSetRecord(video_id, row[0], anchors, row[2])
