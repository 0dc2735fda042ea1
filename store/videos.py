"""Videos, their trajectories and the clips a joined video was made of: methods mixed into Store."""

from __future__ import annotations

import os
import sqlite3
from itertools import repeat
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import validate as check
from .errors import StoreError
from .records import VIDEO_KINDS, Clip, Trajectory, Video

_VIDEO_COLUMNS = "id, path, name, fingerprint, fps, frame_count, width, height, kind, cache_dir, created_at"


class VideoTable:
    """Video, trajectory and clip methods of :class:`store.Store` (which provides ``db``, ``_read``,
    ``_write``, ``_row``, ``_rows`` and ``_clock``)."""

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
