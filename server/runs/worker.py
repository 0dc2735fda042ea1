"""The worker process of one background job: ``python -m server.runs.worker --db PATH RUN_ID [--predict VIDEO_ID]``.

Started by :class:`server.runs.jobs.JobManager`. Trains run RUN_ID through ``pipeline.execute_run`` (or,
with ``--predict``, labels VIDEO_ID with the finished run), writing progress to the store at most
every ``PROGRESS_INTERVAL_S`` and a heartbeat every ``HEARTBEAT_INTERVAL_S`` from a thread of its
own (so a long stage without callbacks still looks alive). The same thread reads the
cancel-requested flag; training stops at the next step. Exit status 0 when the job finished
(done or cancelled), 1 when it failed (the error text is in the store and the log).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import socket
import sqlite3
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from annotator.core.errors import UserError
from store import ACTIVE_RUN_STATUSES, Job, Store, open_store

from . import pipeline
from .jobs import HEARTBEAT_INTERVAL_S, process_start_ticks
from .paths import DataDir

log = logging.getLogger("scenemark.worker")

PROGRESS_INTERVAL_S = 0.5  # at most two progress writes a second: the UI polls, the write lock stays free
LOSS_POINTS = 500  # the stored loss curve is decimated to this many points


class WorkerError(UserError):
    """The worker was asked for a job that does not exist or is not waiting for a worker."""


def decimate(points: Sequence[tuple[int, float]], max_points: int = LOSS_POINTS) -> list[tuple[int, float]]:
    """At most ``max_points`` (step, loss) points: equal consecutive buckets, each its last step and mean loss."""
    if max_points < 1:
        raise ValueError(f"max_points {max_points}: expected at least 1")
    if len(points) <= max_points:
        return [(int(s), float(l)) for s, l in points]
    pairs = np.asarray(points, dtype=np.float64)
    # Bucket sizes as np.array_split makes them: the first ``extra`` buckets hold one point more.
    base, extra = divmod(len(pairs), max_points)
    sizes = np.full(max_points, base, dtype=np.int64)
    sizes[:extra] += 1
    starts = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    means = np.add.reduceat(pairs[:, 1], starts) / sizes
    last_steps = pairs[starts + sizes - 1, 0].astype(np.int64)
    return list(zip(last_steps.tolist(), means.tolist()))


@dataclass
class ProgressWriter:
    """RunHooks that write a job's progress to the store, throttled; knows whether a cancel was asked."""

    store: Store
    job_id: int
    interval_s: float = PROGRESS_INTERVAL_S
    clock: Callable[[], float] = time.monotonic
    cancel: threading.Event = field(default_factory=threading.Event)
    losses: list[tuple[int, float]] = field(default_factory=list)
    _last_write: float = field(default=-math.inf)

    def _due(self, final: bool) -> bool:
        now = self.clock()
        if final or now - self._last_write >= self.interval_s:
            self._last_write = now
            return True
        return False

    def _write(self, **fields) -> None:
        try:
            if self.store.update_job_progress(self.job_id, **fields):
                self.cancel.set()
        except sqlite3.OperationalError as exc:
            # The write lock stayed busy past the timeout: a progress update is not worth the run.
            log.warning("progress of job %d not written: %s", self.job_id, exc)

    def train_progress(self, step: int, total: int, loss: float, eta_s: float) -> None:
        """After every training step; writes when due and always at the last step."""
        finite = math.isfinite(loss)
        if finite:  # a diverged (NaN) step is left out of the curve rather than failing the job
            self.losses.append((int(step), float(loss)))
        if self._due(step >= total):
            self._write(
                step=step, total=total, loss=loss if finite else None,
                eta_s=eta_s if math.isfinite(eta_s) else None, loss_history=decimate(self.losses),
            )

    def embed_progress(self, done: int, total: int) -> None:
        """Frames embedded so far in the current stage."""
        if self._due(done >= total):
            self._write(frames_done=done, frames_total=total)

    def stage(self, name: str) -> None:
        """A new stage ("training", "embedding", …): written at once."""
        self._last_write = self.clock()
        self._write(stage=name, frames_done=0, frames_total=0)

    def should_stop(self) -> bool:
        """Asked by the trainer before every step."""
        return self.cancel.is_set()

    def hooks(self) -> pipeline.RunHooks:
        """These callbacks as the pipeline's RunHooks."""
        return pipeline.RunHooks(self.train_progress, self.embed_progress, self.should_stop, self.stage)


class Heartbeat:
    """A daemon thread stamping the job's heartbeat every ``interval_s`` and picking up cancel requests."""

    def __init__(self, store: Store, job_id: int, cancel: threading.Event, interval_s: float = HEARTBEAT_INTERVAL_S) -> None:
        self._store, self._job_id, self._cancel, self._interval_s = store, job_id, cancel, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"heartbeat-job{job_id}", daemon=True)

    def __enter__(self) -> "Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stop.set()
        self._thread.join(timeout=15)

    def _loop(self) -> None:
        while not self._stop.wait(self._interval_s):
            try:
                if self._store.job_heartbeat(self._job_id):
                    self._cancel.set()
            except Exception as exc:  # e.g. "database is locked" past the busy timeout: beat again later
                log.warning("heartbeat of job %d failed: %s", self._job_id, exc)


def find_job(store: Store, run_id: int, predict_video: int | None) -> Job:
    """The job this worker was started for: run ``run_id``'s training job, or its labelling of a video."""
    if predict_video is None:
        job = store.training_job(run_id)
        if job is None:
            raise WorkerError(f"run {run_id} has no training job: start it with JobManager.start (or scenemark train)")
        return job
    for job in store.list_jobs(predict_video, kind="predict", active_only=True):
        if job.run_id == run_id:
            return job
    raise WorkerError(f"no queued job labels video {predict_video} with run {run_id}")


def run_training(store: Store, data: DataDir, job: Job, writer: ProgressWriter) -> str:
    """Train the job's run; make sure its training video's predictions are stored; return the final status."""
    try:
        outcome = pipeline.execute_run(store, data, job.run_id, writer.hooks())
    except BaseException as exc:
        # execute_run marks the run failed for errors inside its work; not for those before it (a bad config row).
        run = store.get_run(job.run_id)
        if run.status in ACTIVE_RUN_STATUSES:
            store.update_run(run.id, status="failed", error=f"{type(exc).__name__}: {exc}")
        raise
    run = outcome.run
    for video_id in run.training_videos if run.status == "done" else ():
        if video_id not in store.predicted_videos(run.id):
            writer.stage("labelling")
            pipeline.predict_video(store, data, run.id, video_id, progress=writer.embed_progress)
    return run.status


def run_prediction(store: Store, data: DataDir, job: Job, writer: ProgressWriter) -> str:
    """Label the job's video with its (finished) run; return the final status."""
    store.update_job_status(job.id, "running")
    try:
        writer.stage("labelling")
        pipeline.predict_video(store, data, job.run_id, job.video_id, progress=writer.embed_progress)
    except BaseException as exc:
        store.update_job_status(job.id, "failed", f"{type(exc).__name__}: {exc}")
        raise
    return store.update_job_status(job.id, "done").status


def run_job(db: Path, run_id: int, predict_video: int | None = None) -> str:
    """Do the job in this process (what ``main`` does after parsing); returns its final status."""
    data = DataDir(db)
    with open_store(data.db) as store:
        job = find_job(store, run_id, predict_video)
        job = store.attach_job_worker(job.id, os.getpid(), socket.gethostname(), process_start_ticks(os.getpid()))
        if job.status != "queued":
            raise WorkerError(f"job {job.id} (run {job.run_id}) is {job.status}: expected a queued job")
        if job.cancel_requested:  # cancelled while this process was starting
            return store.update_job_status(job.id, "cancelled", "cancelled before the worker started").status
        writer = ProgressWriter(store, job.id)
        with Heartbeat(store, job.id, writer.cancel):
            if job.kind == "train":
                return run_training(store, data, job, writer)
            return run_prediction(store, data, job, writer)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m server.runs.worker", description=__doc__.splitlines()[0])
    parser.add_argument("--db", required=True, type=Path, help="the scenemark database file")
    parser.add_argument("run_id", type=int, help="the run to train (or, with --predict, to label with)")
    parser.add_argument("--predict", type=int, metavar="VIDEO_ID", help="label this video with the finished run")
    parser.add_argument("--nice", type=int, default=0, help="raise this process's niceness by N (yield to the UI)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; 0 when the job ended done or cancelled, 1 when it failed, 2 for a bad request."""
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.nice > 0:
        os.nice(args.nice)
    started = time.perf_counter()
    try:
        status = run_job(args.db, args.run_id, args.predict)
    except WorkerError as exc:
        log.error("%s", exc)
        return 2
    except Exception:
        traceback.print_exc()
        return 1
    log.info("run %d: %s after %.1f s", args.run_id, status, time.perf_counter() - started)
    return 0 if status in ("done", "cancelled") else 1


if __name__ == "__main__":
    sys.exit(main())
