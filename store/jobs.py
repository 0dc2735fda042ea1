"""The jobs table (schema version 2): background training and prediction jobs, mixed into Store.

A job row names the worker process that runs it (pid, host, process start time), carries a
heartbeat and live progress, and a cancel-requested flag the worker polls. A training job's status
is its run's: ``Store.update_run`` changes both in one transaction, so a reader never sees them
disagree. A prediction job (label another video with a finished run) has only its own status.

One job per video at a time: ``create_*_job`` checks inside its IMMEDIATE transaction (a clear
message), and a partial unique index refuses a second active job even from another process.
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
from typing import Any, Mapping, Sequence

import numpy as np

from . import validate as check
from .errors import JobConflictError, StoreError
from .records import ACTIVE_JOB_STATUSES, FINISHED_RUN_STATUSES, JOB_KINDS, RUN_STATUSES, RUN_TRANSITIONS, Job

MAX_LOSS_POINTS = 2000  # a bigger loss history is a caller bug: decimate before writing
_ACTIVE_SQL = "(" + ", ".join(f"'{s}'" for s in ACTIVE_JOB_STATUSES) + ")"


def _optional_finite(value: Any, what: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise StoreError(f"{what} {value!r}: expected a finite number or None")
    number = float(value)
    if not math.isfinite(number):
        raise StoreError(f"{what} {value!r}: expected a finite number or None")
    return number


def _count(value: Any, what: str) -> int:
    number = check.as_int(value, what)
    if number < 0:
        raise StoreError(f"{what} {number}: expected an integer >= 0")
    return number


def _loss_history_json(points: Sequence[Sequence[Any]]) -> str:
    if len(points) > MAX_LOSS_POINTS:
        raise StoreError(f"loss history of {len(points)} points: expected at most {MAX_LOSS_POINTS} (decimate it)")
    pairs = []
    for i, point in enumerate(points):
        if len(point) != 2:
            raise StoreError(f"loss history point {i} {point!r}: expected a (step, loss) pair")
        pairs.append([_count(point[0], f"loss history step {i}"), _optional_finite(point[1], f"loss history loss {i}")])
    if any(loss is None for _, loss in pairs):
        raise StoreError("loss history: expected a finite loss at every point, found None")
    return json.dumps(pairs, separators=(",", ":"), allow_nan=False)


def _describe_active(job: Job) -> str:
    if job.kind == "train":
        return f"run {job.run_id} is already training video {job.video_id} ({job.status}); cancel it or wait for it to finish"
    return (
        f"job {job.id} is already labelling video {job.video_id} with run {job.run_id} ({job.status}); "
        "wait for it to finish"
    )


class JobTable:
    """Job methods of :class:`store.Store` (which provides ``_read``, ``_write``, ``_run``, ``_clock``)."""

    # ---------------------------------------------------------------- creating jobs

    def create_training_job(
        self,
        video_id: int | Sequence[int],
        preset: str,
        config: Mapping[str, Any],
        anchor_revision: int | None = None,
        *,
        now: float | None = None,
    ) -> Job:
        """Queue a training run on ``video_id`` and its job, in one transaction. Several video ids:
        a run on all of them (``create_run``), its job on the first.

        Raises JobConflictError when a job is queued or running on the video ("run 7 is already
        training video 3 ..."); then no run is created.
        """
        ids = list(video_id) if isinstance(video_id, (list, tuple)) else [video_id]
        with self._write() as conn:
            video = self._video_by_id(conn, ids[0] if ids else None)
            self._refuse_busy_video(conn, video.id)
            run = self.create_run(ids if len(ids) > 1 else video.id, preset, config, anchor_revision)  # joins this transaction
            return self._insert_job(conn, "train", run.id, video.id, now)

    def create_prediction_job(self, run_id: int, video_id: int, *, now: float | None = None) -> Job:
        """Queue a job labelling ``video_id`` with finished run ``run_id`` (JobConflictError if the video is busy)."""
        with self._write() as conn:
            run = self._run(conn, run_id)
            if run.status != "done":
                raise StoreError(f"run {run.id} is {run.status!r}: labelling a video needs a finished ('done') run")
            video = self._video_by_id(conn, video_id)
            self._refuse_busy_video(conn, video.id)
            return self._insert_job(conn, "predict", run.id, video.id, now)

    def _refuse_busy_video(self, conn: sqlite3.Connection, video_id: int) -> None:
        row = self._row(
            conn, f"SELECT * FROM jobs WHERE video_id = ? AND status IN {_ACTIVE_SQL} ORDER BY id DESC LIMIT 1", (video_id,)
        )
        if row is not None:
            raise JobConflictError(_describe_active(self._job_from_row(row)))

    def _insert_job(self, conn: sqlite3.Connection, kind: str, run_id: int, video_id: int, now: float | None) -> Job:
        cursor = conn.execute(
            "INSERT INTO jobs (kind, run_id, video_id, status, created_at, heartbeat_at) VALUES (?, ?, ?, 'queued', ?, ?)",
            (kind, run_id, video_id, self._clock(), time.time() if now is None else float(now)),
        )
        return self._job(conn, int(cursor.lastrowid))

    # ---------------------------------------------------------------- the worker's writes

    def attach_job_worker(
        self, job_id: int, pid: int, host: str, process_start: int | None, *, now: float | None = None
    ) -> Job:
        """Record the worker process of a job (and beat the heartbeat); returns the job as it is now."""
        pid_value = check.as_int(pid, "worker pid")
        if pid_value < 1:
            raise StoreError(f"worker pid {pid_value}: expected a process id >= 1")
        host_text = check.text(host, "worker host", max_len=255)
        start = None if process_start is None else _count(process_start, "worker process_start")
        with self._write() as conn:
            job = self._job(conn, job_id)
            conn.execute(
                "UPDATE jobs SET pid = ?, host = ?, process_start = ?, heartbeat_at = ? WHERE id = ?",
                (pid_value, host_text, start, time.time() if now is None else float(now), job.id),
            )
            return self._job(conn, job.id)

    def job_heartbeat(self, job_id: int, *, now: float | None = None) -> bool:
        """Stamp the job's heartbeat; returns whether a cancel was requested (the worker polls this)."""
        with self._write() as conn:
            job = self._job(conn, job_id)
            conn.execute("UPDATE jobs SET heartbeat_at = ? WHERE id = ?", (time.time() if now is None else float(now), job.id))
            return job.cancel_requested

    def update_job_progress(
        self,
        job_id: int,
        *,
        stage: str | None = None,
        step: int | None = None,
        total: int | None = None,
        loss: float | None = None,
        eta_s: float | None = None,
        frames_done: int | None = None,
        frames_total: int | None = None,
        loss_history: Sequence[Sequence[float]] | None = None,
        now: float | None = None,
    ) -> bool:
        """Write a job's progress (None = unchanged) and beat its heartbeat; returns cancel-requested.

        One small UPDATE: callers should still write at most a few times a second.
        """
        updates: dict[str, Any] = {}
        if stage is not None:
            updates["stage"] = check.text(stage, "job stage", max_len=40)
        if step is not None:
            updates["step"] = _count(step, "job step")
        if total is not None:
            updates["total"] = _count(total, "job total")
        if loss is not None:
            updates["loss"] = _optional_finite(loss, "job loss")
        if eta_s is not None:
            updates["eta_s"] = _optional_finite(eta_s, "job eta_s")
        if frames_done is not None:
            updates["frames_done"] = _count(frames_done, "job frames_done")
        if frames_total is not None:
            updates["frames_total"] = _count(frames_total, "job frames_total")
        if loss_history is not None:
            updates["loss_history_json"] = _loss_history_json(loss_history)
        updates["heartbeat_at"] = time.time() if now is None else float(now)
        with self._write() as conn:
            job = self._job(conn, job_id)
            assignments = ", ".join(f"{column} = ?" for column in updates)
            conn.execute(f"UPDATE jobs SET {assignments} WHERE id = ?", (*updates.values(), job.id))
            return job.cancel_requested

    def request_job_cancel(self, job_id: int) -> Job:
        """Ask the job's worker to stop (it polls the flag); refused for a job that already finished."""
        with self._write() as conn:
            job = self._job(conn, job_id)
            if not job.active:
                raise StoreError(f"job {job.id} (run {job.run_id}) is {job.status!r}: expected a queued or running job to cancel")
            conn.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?", (job.id,))
            return self._job(conn, job.id)

    def update_job_status(self, job_id: int, status: str, error: str | None = None) -> Job:
        """Move a job to ``status`` (same transitions as a run); a training job moves its run with it."""
        check.one_of(status, RUN_STATUSES, "job status")
        with self._write() as conn:
            job = self._job(conn, job_id)
            if job.kind == "train":
                self.update_run(job.run_id, status=status, error=error)  # joins; syncs this job
                return self._job(conn, job.id)
            allowed = RUN_TRANSITIONS[job.status]
            if status not in allowed:
                raise StoreError(f"job {job.id} is {job.status!r}: cannot become {status!r}; expected one of {list(allowed)}")
            error_text = None if error is None else check.text(error, "job error", max_len=20000)
            self._set_job_status(conn, job.id, status, error_text, self._clock())
            return self._job(conn, job.id)

    def _sync_training_job(self, conn: sqlite3.Connection, run_id: int, status: str, error: str | None, now: str) -> None:
        row = conn.execute("SELECT id FROM jobs WHERE kind = 'train' AND run_id = ?", (run_id,)).fetchone()
        if row is not None:
            self._set_job_status(conn, int(row[0]), status, error, now)

    @staticmethod
    def _set_job_status(conn: sqlite3.Connection, job_id: int, status: str, error: str | None, now: str) -> None:
        updates: dict[str, Any] = {"status": status}
        if error is not None:
            updates["error"] = error
        if status == "running":
            updates["started_at"] = now
        if status in FINISHED_RUN_STATUSES:
            updates["finished_at"] = now
        assignments = ", ".join(f"{column} = ?" for column in updates)
        conn.execute(f"UPDATE jobs SET {assignments} WHERE id = ?", (*updates.values(), job_id))

    # ---------------------------------------------------------------- reading jobs

    def get_job(self, job_id: int) -> Job:
        """The job with this id."""
        with self._read() as conn:
            return self._job(conn, job_id)

    def training_job(self, run_id: int) -> Job | None:
        """The job that trains run ``run_id``, or None (a run started from the CLI has none)."""
        with self._read() as conn:
            run = self._run(conn, run_id)
            row = self._row(conn, "SELECT * FROM jobs WHERE kind = 'train' AND run_id = ?", (run.id,))
            return None if row is None else self._job_from_row(row)

    def active_job(self, video_id: int) -> Job | None:
        """The queued or running job on ``video_id``, or None."""
        with self._read() as conn:
            video = self._video_by_id(conn, video_id)
            row = self._row(conn, f"SELECT * FROM jobs WHERE video_id = ? AND status IN {_ACTIVE_SQL} ORDER BY id DESC LIMIT 1", (video.id,))
            return None if row is None else self._job_from_row(row)

    def list_jobs(self, video_id: int | None = None, *, kind: str | None = None, active_only: bool = False) -> list[Job]:
        """Jobs, newest first; optionally only on ``video_id``, of ``kind``, or queued/running ones."""
        where, params = [], []
        if kind is not None:
            where.append("kind = ?")
            params.append(check.one_of(kind, JOB_KINDS, "job kind"))
        if active_only:
            where.append(f"status IN {_ACTIVE_SQL}")
        with self._read() as conn:
            if video_id is not None:
                where.append("video_id = ?")
                params.append(self._video_by_id(conn, video_id).id)
            clause = f"WHERE {' AND '.join(where)}" if where else ""
            return [self._job_from_row(row) for row in self._rows(conn, f"SELECT * FROM jobs {clause} ORDER BY id DESC", params)]

    def _job(self, conn: sqlite3.Connection, job_id: Any) -> Job:
        identifier = check.as_int(job_id, "job id")
        row = self._row(conn, "SELECT * FROM jobs WHERE id = ?", (identifier,))
        if row is None:
            ids = [r[0] for r in conn.execute("SELECT id FROM jobs ORDER BY id DESC LIMIT 10")]
            raise StoreError(f"unknown job id {identifier}: expected one of the stored jobs (latest: {ids})")
        return self._job_from_row(row)

    @staticmethod
    def _job_from_row(row: sqlite3.Row) -> Job:
        values = dict(row)
        values["cancel_requested"] = bool(values["cancel_requested"])
        values["loss_history"] = tuple((int(s), float(l)) for s, l in json.loads(values.pop("loss_history_json")))
        return Job(**values)
