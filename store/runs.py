"""Training runs, their per-frame predictions and the reviewer's verdicts: methods mixed into Store."""

from __future__ import annotations

import json
import os
import sqlite3
from itertools import repeat
from typing import Any, Mapping, Sequence

import numpy as np

from . import validate as check
from .errors import StoreError
from .records import (
    FINISHED_RUN_STATUSES,
    RUN_STATUSES,
    RUN_TRANSITIONS,
    SUGGESTION_KINDS,
    VERDICTS,
    Predictions,
    Run,
    Verdict,
    Video,
)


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


class RunTable:
    """Run, prediction and verdict methods of :class:`store.Store` (which provides ``_read``,
    ``_write``, ``_row``, ``_rows``, ``_clock``, ``_video_by_id``, ``_codes``, ``_revision`` and,
    from JobTable, ``_sync_training_job``)."""

    # ---------------------------------------------------------------- runs

    def create_run(
        self, video_id: int | Sequence[int], preset: str, config: Mapping[str, Any], anchor_revision: int | None = None
    ) -> Run:
        """Queue a training run on ``video_id``, or on several videos (a sequence of ids, the first
        one the run's ``video_id``). ``anchor_revision`` (one video only) defaults to the video's
        current one; each video's revision is recorded in ``run_videos``."""
        preset_text = check.text(preset, "run preset", max_len=80)
        config_json = check.json_object(config, "run config")
        if config_json is None:
            raise StoreError("run config None: expected a mapping (dict)")
        ids = list(video_id) if isinstance(video_id, (list, tuple)) else [video_id]
        if not ids:
            raise StoreError("a run needs at least one training video, got none")
        if len(ids) > 1 and anchor_revision is not None:
            raise StoreError("anchor_revision is for a run on one video; a run on several reads each video's current one")
        with self._write() as conn:
            videos = [self._video_by_id(conn, v) for v in ids]
            seen = [v.id for v in videos]
            if len(set(seen)) != len(seen):
                raise StoreError(f"training videos {seen}: each video may be listed once")
            revisions = [self._revision(conn, v.id) for v in videos]
            if anchor_revision is not None:
                revisions[0] = self._checked_revision(anchor_revision)
            cursor = conn.execute(
                "INSERT INTO runs (video_id, preset, config_json, status, created_at, anchor_revision) "
                "VALUES (?, ?, ?, 'queued', ?, ?)",
                (videos[0].id, preset_text, config_json, self._clock(), revisions[0]),
            )
            run_id = int(cursor.lastrowid)
            conn.executemany(
                "INSERT INTO run_videos (run_id, position, video_id, anchor_revision) VALUES (?, ?, ?, ?)",
                [(run_id, i, v.id, r) for i, (v, r) in enumerate(zip(videos, revisions))],
            )
            return self._run(conn, run_id)

    def run_videos(self, run_id: int) -> dict[int, int]:
        """``{video id: anchor revision}`` of every video ``run_id`` trains on, in the run's order."""
        with self._read() as conn:
            run = self._run(conn, run_id)
            rows = conn.execute(
                "SELECT video_id, anchor_revision FROM run_videos WHERE run_id = ? ORDER BY position", (run.id,)
            ).fetchall()
            return {int(v): int(r) for v, r in rows} or {run.video_id: run.anchor_revision}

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
        anchor_revisions: Mapping[int, int] | None = None,
    ) -> Run:
        """Change a run's status (queued -> running -> done|failed|cancelled) and results; None = unchanged.

        Entering 'running' stamps ``started_at``; entering a finished status stamps ``finished_at``.
        ``anchor_revision`` is the run's first video's, ``anchor_revisions`` ``{video id: revision}``
        of any of its training videos (the revisions it really read when it started).
        """
        revisions = {}
        for vid, rev in (anchor_revisions or {}).items():
            revisions[check.as_int(vid, "video id")] = self._checked_revision(rev)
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
            trained = set(self._training_videos(conn, run.id)) or {run.video_id}
            if revisions.keys() - trained:
                raise StoreError(f"run {run.id} does not train on video(s) {sorted(revisions.keys() - trained)}; "
                                 f"its videos are {sorted(trained)}")
            if "anchor_revision" in updates:
                revisions.setdefault(run.video_id, updates["anchor_revision"])
            elif run.video_id in revisions:
                updates["anchor_revision"] = revisions[run.video_id]
            if updates:
                assignments = ", ".join(f"{column} = ?" for column in updates)
                conn.execute(f"UPDATE runs SET {assignments} WHERE id = ?", (*updates.values(), run.id))
            conn.executemany("UPDATE run_videos SET anchor_revision = ? WHERE run_id = ? AND video_id = ?",
                             [(rev, run.id, vid) for vid, rev in revisions.items()])
            if status is not None:
                # Its training job (if any) follows in the same transaction: the two never disagree.
                self._sync_training_job(conn, run.id, status, updates.get("error"), now)
            return self._run(conn, run.id)

    def get_run(self, run_id: int) -> Run:
        """The run with this id."""
        with self._read() as conn:
            return self._run(conn, run_id)

    def list_runs(self, video_id: int | None = None, status: str | None = None) -> list[Run]:
        """Runs, newest first, optionally only those trained on ``video_id`` (alone or among
        others) and/or with ``status``."""
        where, params = [], []
        if status is not None:
            where.append("status = ?")
            params.append(check.one_of(status, RUN_STATUSES, "run status"))
        with self._read() as conn:
            if video_id is not None:
                where.append("(video_id = ? OR id IN (SELECT run_id FROM run_videos WHERE video_id = ?))")
                vid = self._video_by_id(conn, video_id).id
                params += [vid, vid]
            clause = f"WHERE {' AND '.join(where)}" if where else ""
            rows = self._rows(conn, f"SELECT * FROM runs {clause} ORDER BY id DESC", params)
            trained: dict[int, list[int]] = {}
            for run_id, vid in conn.execute("SELECT run_id, video_id FROM run_videos ORDER BY run_id, position"):
                trained.setdefault(int(run_id), []).append(int(vid))
            return [self._run_from_row(row, trained.get(int(row["id"]))) for row in rows]

    def _run(self, conn: sqlite3.Connection, run_id: Any) -> Run:
        identifier = check.as_int(run_id, "run id")
        row = self._row(conn, "SELECT * FROM runs WHERE id = ?", (identifier,))
        if row is None:
            ids = [r[0] for r in conn.execute("SELECT id FROM runs ORDER BY id DESC LIMIT 10")]
            raise StoreError(f"unknown run id {identifier}: expected one of the stored runs (latest: {ids})")
        return self._run_from_row(row, self._training_videos(conn, identifier))

    @staticmethod
    def _training_videos(conn: sqlite3.Connection, run_id: int) -> list[int]:
        return [int(v) for (v,) in conn.execute("SELECT video_id FROM run_videos WHERE run_id = ? ORDER BY position", (run_id,))]

    @staticmethod
    def _run_from_row(row: sqlite3.Row, training_videos: Sequence[int] | None) -> Run:
        values = dict(row)
        values["config"] = json.loads(values.pop("config_json"))
        metrics_json = values.pop("metrics_json")
        values["metrics"] = None if metrics_json is None else json.loads(metrics_json)
        return Run(**values, training_videos=tuple(training_videos or (values["video_id"],)))

    # ---------------------------------------------------------------- predictions

    def put_predictions(
        self,
        run_id: int,
        video_id: int,
        labels: Any,
        divergences: Any,
        codes: Sequence[str] | None = None,
        frames: Any = None,
        confidence: Any = None,
    ) -> int:
        """Replace run ``run_id``'s predictions for ``video_id``; returns the row count.

        ``labels``: per frame, a category code or an index into ``codes``. ``divergences``: shape
        (n, len(codes)), column j for ``codes[j]`` (default: the project categories in order).
        ``frames`` defaults to 0..n-1. ``confidence``: per frame, the probability that the label
        is right (0..1), or None when the run has none.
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
            sure = None if confidence is None else check.finite_floats(confidence, "prediction confidence", (count,))
            if sure is not None and ((sure < 0) | (sure > 1)).any():
                raise StoreError(f"prediction confidence: expected probabilities in [0, 1], got {float(sure[(sure < 0) | (sure > 1)][0])!r}")
            conn.execute("DELETE FROM prediction_sets WHERE run_id = ? AND video_id = ?", (run.id, video.id))
            conn.execute(
                "INSERT INTO prediction_sets (run_id, video_id, codes_json, created_at) VALUES (?, ?, ?, ?)",
                (run.id, video.id, json.dumps(code_list), self._clock()),
            )
            label_codes = np.asarray(code_list, dtype=object)[label_index].tolist()
            # One prepared statement over all rows: 1.5x faster than sqlite-utils' insert_all (which
            # re-checks every value and splits into 199-row statements), measured on 36,924 rows.
            conn.executemany(
                "INSERT INTO predictions (run_id, video_id, frame, label, divergences_json, confidence) VALUES (?, ?, ?, ?, ?, ?)",
                zip(repeat(run.id), repeat(video.id), frame_array.tolist(), label_codes, _json_rows(values),
                    repeat(None) if sure is None else sure.tolist()),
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
                "SELECT frame, label, divergences_json, confidence FROM predictions WHERE run_id = ? AND video_id = ? "
                "ORDER BY frame",
                (run.id, video.id),
            ).fetchall()
        frames = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
        labels = np.asarray([r[1] for r in rows], dtype=f"<U{max(map(len, codes))}")
        position = {code: i for i, code in enumerate(codes)}
        label_index = np.fromiter((position[r[1]] for r in rows), dtype=np.int64, count=len(rows))
        # One json.loads over the whole column is much faster than one per row.
        divergences = np.asarray(json.loads("[" + ",".join(r[2] for r in rows) + "]"), dtype=np.float64)
        # Stored all or nothing by put_predictions: one NULL means the run has no confidence.
        confidence = None if not rows or rows[0][3] is None else np.fromiter((r[3] for r in rows), dtype=np.float64, count=len(rows))
        return Predictions(run.id, video.id, codes, frames, labels, label_index, divergences.reshape(len(rows), len(codes)),
                           confidence)

    def prediction_stamp(self, run_id: int, video_id: int) -> str | None:
        """A value that changes whenever run ``run_id``'s predictions for ``video_id`` are (re)written
        (None when there are none): readers cache the predictions under it."""
        with self._read() as conn:
            row = conn.execute("SELECT rowid, created_at FROM prediction_sets WHERE run_id = ? AND video_id = ?",
                               (run_id, video_id)).fetchone()
        return None if row is None else f"{row[0]}:{row[1]}"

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
        """Judge the mismatch span [start_frame, end_frame] of a run: 'FN' (wrong) or 'AG' (arguable).

        It becomes ``author``'s verdict on the span (``reviewer_verdicts``: each reviewer keeps
        their own) and the span's verdict, the one Table I counts (the latest reviewer's)."""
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
            conn.execute(
                "INSERT INTO reviewer_verdicts (run_id, video_id, start_frame, end_frame, author, verdict, note, "
                "created_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (run_id, video_id, start_frame, end_frame, author) DO UPDATE SET "
                "verdict = excluded.verdict, note = excluded.note, updated_at = excluded.updated_at",
                (run.id, video.id, start, end, who, verdict_text, note_text, now, now),
            )
            row = self._row(
                conn,
                "SELECT * FROM verdicts WHERE run_id = ? AND video_id = ? AND start_frame = ? AND end_frame = ?",
                (run.id, video.id, start, end),
            )
            assert row is not None
            return Verdict(**dict(row))

    def clear_verdict(self, run_id: int, video_id: int, start_frame: int, end_frame: int, author: str | None = None) -> bool:
        """Remove the verdict on that span, every reviewer's; with ``author``, only theirs (the span's
        verdict then becomes the latest remaining reviewer's, or none). False when there was none."""
        who = None if author is None else check.author(author)
        with self._write() as conn:
            run = self._run(conn, run_id)
            video = self._video_by_id(conn, video_id)
            start, end = self._span(video, start_frame, end_frame)
            span = (run.id, video.id, start, end)
            where = "run_id = ? AND video_id = ? AND start_frame = ? AND end_frame = ?"
            if who is None:
                conn.execute(f"DELETE FROM reviewer_verdicts WHERE {where}", span)
                return conn.execute(f"DELETE FROM verdicts WHERE {where}", span).rowcount == 1
            if conn.execute(f"DELETE FROM reviewer_verdicts WHERE {where} AND author = ?", (*span, who)).rowcount == 0:
                return False
            conn.execute(f"DELETE FROM verdicts WHERE {where}", span)
            latest = conn.execute(f"SELECT verdict, note, author, created_at, updated_at FROM reviewer_verdicts WHERE {where} "
                                  "ORDER BY updated_at DESC, author LIMIT 1", span).fetchone()
            if latest is not None:
                conn.execute("INSERT INTO verdicts (run_id, video_id, start_frame, end_frame, verdict, note, author, "
                             "created_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", (*span, *latest))
            return True

    def reviewer_verdicts(self, run_id: int, video_id: int | None = None) -> list[Verdict]:
        """Every reviewer's own verdicts of a run (optionally on one video), by video, span and author."""
        return self._verdict_rows("reviewer_verdicts", run_id, video_id, ", author COLLATE NOCASE")

    def verdicts(self, run_id: int, video_id: int | None = None) -> list[Verdict]:
        """A run's verdicts (optionally on one video), by video and start frame."""
        return self._verdict_rows("verdicts", run_id, video_id, "")

    def _verdict_rows(self, table: str, run_id: int, video_id: int | None, then_by: str) -> list[Verdict]:
        with self._read() as conn:
            run = self._run(conn, run_id)
            sql, params = f"SELECT * FROM {table} WHERE run_id = ?", [run.id]
            if video_id is not None:
                sql += " AND video_id = ?"
                params.append(self._video_by_id(conn, video_id).id)
            rows = self._rows(conn, sql + f" ORDER BY video_id, start_frame, end_frame{then_by}", params)
            return [Verdict(**{k: row[k] for k in Verdict.__dataclass_fields__}) for row in rows]

    # ---------------------------------------------------------------- dismissed suggestions

    def dismiss_suggestion(self, run_id: int, video_id: int, frame: int, kind: str, author: str) -> bool:
        """Remember that ``author`` dismissed run ``run_id``'s suggested anchor at ``frame`` of a video
        (``kind`` 'add': an anchor to add; 'check': an anchor on no change); False when it already was."""
        kind_text = check.one_of(kind, SUGGESTION_KINDS, "suggestion kind")
        who = check.author(author)
        with self._write() as conn:
            run = self._run(conn, run_id)
            video = self._video_by_id(conn, video_id)
            at = check.frame_in_video(frame, video.frame_count, video.name)
            cursor = conn.execute(
                "INSERT INTO dismissed_suggestions (run_id, video_id, frame, kind, author, dismissed_at) "
                "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING", (run.id, video.id, at, kind_text, who, self._clock()))
            return cursor.rowcount == 1

    def dismissed_suggestions(self, run_id: int, video_id: int) -> set[tuple[int, str]]:
        """The (frame, kind) of every suggested anchor of run ``run_id`` on a video that was dismissed."""
        with self._read() as conn:
            run = self._run(conn, run_id)
            video = self._video_by_id(conn, video_id)
            rows = conn.execute("SELECT frame, kind FROM dismissed_suggestions WHERE run_id = ? AND video_id = ?",
                                (run.id, video.id))
            return {(int(f), str(k)) for f, k in rows}

    def restore_suggestions(self, run_id: int, video_id: int) -> int:
        """Forget the dismissals of run ``run_id``'s suggestions on a video; how many there were."""
        with self._write() as conn:
            run = self._run(conn, run_id)
            video = self._video_by_id(conn, video_id)
            return conn.execute("DELETE FROM dismissed_suggestions WHERE run_id = ? AND video_id = ?",
                                (run.id, video.id)).rowcount

    @staticmethod
    def _span(video: Video, start_frame: Any, end_frame: Any) -> tuple[int, int]:
        start = check.frame_in_video(start_frame, video.frame_count, video.name, "start_frame")
        end = check.frame_in_video(end_frame, video.frame_count, video.name, "end_frame")
        if end < start:
            raise StoreError(f"verdict span {start}..{end}: expected start_frame <= end_frame")
        return start, end
