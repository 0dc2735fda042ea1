"""Background jobs for the UI: train a run (or label a video) in a worker process, poll its progress.

Each job runs in its own OS process (``python -m server.runs.worker``), so the UI thread never waits on
torch. All job state lives in the store (the ``jobs`` table), which is the only channel between the
UI and the worker: a restarted server reads the truth from there. :class:`JobManager` is safe to
call from several threads (viser runs callbacks on a pool) and every call is a few small SQLite
reads or writes, so a UI can poll ``progress`` a few times a second.

A worker is *dead* when (same host) its pid is gone, a zombie, or belongs to another process (start
time differs: a reused pid), or (any host) its heartbeat is older than ``heartbeat_stale_s``.
:meth:`JobManager.reconcile` marks such jobs failed with "worker process died ..."; the runs that
finished before stay, so the last good model stays active.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

from annotator.core.atomic import pid_alive
from annotator.core.errors import UserError
from store import ACTIVE_JOB_STATUSES, Job, Run, Store, StoreError, open_store

from .paths import DataDir
from .pipeline import (
    PipelineError,
    ProfileConfig,
    check_training_anchors,
    profile_config_for,
    train_config_for,
    video_cache,
)

log = logging.getLogger(__name__)

HEARTBEAT_INTERVAL_S = 2.0  # the worker beats this often, whatever its main thread is doing
# Dead after this long without a heartbeat. Generous: a heartbeat can wait up to the store's busy
# timeout (10 s) behind a long write such as 37k prediction rows, on a loaded 2-core machine.
HEARTBEAT_STALE_S = 60.0
WORKER_NICE = 5  # the worker yields the CPU to the UI process when both want it
PROJECT_ROOT = Path(__file__).resolve().parents[2]  # the checkout: server/runs/jobs.py -> .


def start_in_project(command: list[str], log_path: Path) -> subprocess.Popen:
    """Start ``command`` (``python -m server...``) in PROJECT_ROOT with the checkout on its
    PYTHONPATH, its output appended to ``log_path``, in a session of its own, so Ctrl-C in the
    server's terminal does not kill it. OSError when it cannot start."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(PROJECT_ROOT), env.get("PYTHONPATH", "")) if p)
    with open(log_path, "ab") as log_file:
        return subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                                cwd=PROJECT_ROOT, env=env, start_new_session=True)


class JobError(UserError):
    """A job request that cannot be done as asked (nothing to cancel, a run without a job …)."""


@dataclass(frozen=True)
class JobProgress:
    """What the UI shows for one job; plain values, safe to hand to any thread.

    ``step``/``total``/``loss``/``eta_s`` are training progress, ``frames_done``/``frames_total``
    the embedding pass of the current stage; ``loss_history`` is (step, loss), at most a few
    hundred points (decimated). ``job_id`` is None for a run started outside the job system (CLI).
    """

    job_id: int | None
    kind: str
    run_id: int
    video_id: int
    status: str
    error: str | None
    stage: str | None
    step: int
    total: int
    loss: float | None
    eta_s: float | None
    frames_done: int
    frames_total: int
    loss_history: tuple[tuple[int, float], ...]
    cancel_requested: bool
    pid: int | None
    heartbeat_age_s: float | None

    @property
    def active(self) -> bool:
        """Queued or running."""
        return self.status in ACTIVE_JOB_STATUSES

    @property
    def fraction(self) -> float:
        """Training progress in [0, 1] (1 once done)."""
        if self.status == "done":
            return 1.0
        return min(1.0, self.step / self.total) if self.total else 0.0


def job_progress(job: Job, now: float) -> JobProgress:
    """The UI's view of a stored job at time ``now`` (unix seconds)."""
    return JobProgress(
        job.id, job.kind, job.run_id, job.video_id, job.status, job.error, job.stage, job.step, job.total, job.loss,
        job.eta_s, job.frames_done, job.frames_total, job.loss_history, job.cancel_requested, job.pid,
        max(0.0, now - job.heartbeat_at),
    )


def run_progress(run: Run) -> JobProgress:
    """A JobProgress for a run that has no job row (trained from the CLI): its status only."""
    return JobProgress(None, "train", run.id, run.video_id, run.status, run.error, None, 0, 0, None, None, 0, 0, (), False, None, None)


# ----------------------------------------------------------------------------- process identity


def _proc_stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name (state first), or None when there is no such process."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    except OSError:
        return None
    return text[text.rindex(")") + 2 :].split()  # the name may contain spaces and parentheses


def process_start_ticks(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks after boot (Linux), or None if unknown."""
    fields = _proc_stat(pid)
    return int(fields[19]) if fields is not None and len(fields) > 19 else None


def worker_alive(pid: int, process_start: int | None) -> bool:
    """Whether ``pid`` still is the worker that started at ``process_start`` (not gone, zombie or reused)."""
    if not Path("/proc/self/stat").exists():  # no procfs: only "does some process have this pid"
        return pid_alive(pid)
    fields = _proc_stat(pid)
    if fields is None or fields[0] in ("Z", "X"):
        return False
    return process_start is None or int(fields[19]) == process_start


def remove_partial_files(folder: Path, pid: int) -> list[Path]:
    """Delete the temp files a killed worker ``pid`` left in ``folder`` (annotator.core.atomic's names)."""
    removed = []
    if folder.is_dir():
        for path in folder.glob(f".*.tmp-{pid}"):
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


# ----------------------------------------------------------------------------- the manager


class JobManager:
    """Start, watch, cancel and reconcile background jobs of one data folder (thread-safe).

    ``db`` is the database path or its DataDir; ``store`` may be the UI's own Store (else one is
    opened). ``clock`` gives unix seconds (tests inject one). Construction runs :meth:`reconcile`;
    ``reconcile_every_s`` starts a daemon thread that repeats it until :meth:`close`.
    """

    def __init__(
        self,
        db: str | os.PathLike[str] | DataDir,
        *,
        store: Store | None = None,
        heartbeat_stale_s: float = HEARTBEAT_STALE_S,
        worker_nice: int = WORKER_NICE,
        python: str = sys.executable,
        clock: Callable[[], float] = time.time,
        reconcile_every_s: float | None = None,
    ) -> None:
        self.data = db if isinstance(db, DataDir) else DataDir(Path(db))
        self._owns_store = store is None
        self.store = store if store is not None else open_store(self.data.db)
        self.heartbeat_stale_s = float(heartbeat_stale_s)
        self.worker_nice = int(worker_nice)
        self.python = python
        self._clock = clock
        self._host = socket.gethostname()
        self._lock = threading.RLock()
        self._children: dict[int, subprocess.Popen] = {}  # job id -> worker this manager started
        self._stop = threading.Event()
        self._reconciler: threading.Thread | None = None
        self.reconcile()
        if reconcile_every_s is not None:
            self._reconciler = threading.Thread(
                target=self._reconcile_loop, args=(float(reconcile_every_s),), name="job-reconciler", daemon=True
            )
            self._reconciler.start()

    # ------------------------------------------------------------------ starting jobs

    def start(self, video_id: int, preset: str = "fast", *, profile: ProfileConfig | None = None,
              more_videos: Sequence[int] = (), **overrides) -> Run:
        """Queue a training run of ``video_id`` with ``preset`` (TrainConfig ``overrides``) and start its worker.
        ``more_videos``: further training videos (one run on all of them; the job is ``video_id``'s).

        Refused (JobConflictError, a ValueError) while a job is queued or running on the video:
        "run 7 is already training video 3 (running); …". PipelineError for an unknown preset, too
        few anchors or a missing frame cache.
        """
        with self._lock:
            self._reconcile_jobs(self.store.list_jobs(video_id, active_only=True))  # a dead job must not block
            video = self.store.get_video(video_id)
            videos = [video, *(self.store.get_video(v) for v in more_videos)]
            config = train_config_for(preset, video.fps, **overrides)  # PipelineError for an option it lacks
            # execute_run checks these too; refused now
            check_training_anchors(videos, [self.store.anchors(v.id) for v in videos])
            for v in videos:
                video_cache(self.data, v)  # PipelineError naming the ingest command when it is missing
            profile = profile or profile_config_for(preset)
            settings = {"train": asdict(config), "profile": asdict(profile)}  # as create_training_run
            ids = video.id if len(videos) == 1 else [v.id for v in videos]
            job = self.store.create_training_job(ids, preset, settings, now=self._clock())
            self._launch(job, [str(job.run_id)])
            return self.store.get_run(job.run_id)

    def predict(self, run_id: int, video_id: int) -> JobProgress:
        """Label ``video_id`` with finished run ``run_id`` in a worker (the UI's "run the model on another video")."""
        with self._lock:
            self._reconcile_jobs(self.store.list_jobs(video_id, active_only=True))
            video = self.store.get_video(video_id)
            video_cache(self.data, video)
            job = self.store.create_prediction_job(run_id, video.id, now=self._clock())
            self._launch(job, [str(job.run_id), "--predict", str(video.id)])
            return job_progress(self.store.get_job(job.id), self._clock())

    def _launch(self, job: Job, args: list[str]) -> None:
        log_dir = self.data.run_dir(job.run_id)
        log_dir.mkdir(parents=True, exist_ok=True)
        # Absolute: the worker runs in PROJECT_ROOT, and a --db relative to the server's own working
        # directory (the default scenemark-data/scenemark.db) would name another database there.
        db = os.path.abspath(self.data.db)
        command = [self.python, "-m", "server.runs.worker", "--db", db, *args, "--nice", str(self.worker_nice)]
        try:
            child = start_in_project(command, log_dir / f"worker-job{job.id:04d}.log")
        except OSError as exc:
            self.store.update_job_status(job.id, "failed", f"could not start the worker process: {exc}")
            raise JobError(f"job {job.id} (run {job.run_id}): could not start the worker process: {exc}") from exc
        self._children[job.id] = child
        # Recorded here as well as by the worker: reconcile can judge the job before the worker's imports finish.
        self.store.attach_job_worker(job.id, child.pid, self._host, process_start_ticks(child.pid), now=self._clock())

    # ------------------------------------------------------------------ cancelling

    def cancel(self, run_id: int) -> JobProgress:
        """Ask run ``run_id``'s worker to stop; it finishes the step, checkpoints and marks the run 'cancelled'.

        A worker that is already gone cannot answer: the run is marked 'cancelled' here. The flag is
        read during training only; a cancel that arrives while embedding/labelling lets the run finish.
        """
        with self._lock:
            job = self.store.training_job(run_id)
            if job is None:
                run = self.store.get_run(run_id)
                raise JobError(f"run {run.id} ({run.status}) was not started as a background job: nothing to cancel here")
            return self._cancel(job)

    def cancel_job(self, job_id: int) -> JobProgress:
        """:meth:`cancel` for any job, by job id (prediction jobs included)."""
        with self._lock:
            return self._cancel(self.store.get_job(job_id))

    def _cancel(self, job: Job) -> JobProgress:
        if not job.active:
            raise JobError(f"run {job.run_id} is {job.status}: nothing to cancel")
        job = self.store.request_job_cancel(job.id)
        reason = self._death_reason(job, self._clock(), check_heartbeat=False)
        if reason is not None:
            self._mark(job, "cancelled", f"cancelled; the worker process was already gone ({reason})")
        return self.job_progress(job.id)

    # ------------------------------------------------------------------ reading

    def progress(self, run_id: int) -> JobProgress:
        """Progress of run ``run_id``'s training job (a run from the CLI: its status only)."""
        job = self.store.training_job(run_id)
        if job is None:
            return run_progress(self.store.get_run(run_id))
        return self.job_progress(job.id)

    def job_progress(self, job_id: int) -> JobProgress:
        """Progress of any job; a worker this manager started that has exited is reconciled at once."""
        job = self.store.get_job(job_id)
        child = self._children.get(job.id)
        if job.active and child is not None and child.poll() is not None:
            with self._lock:
                self._reconcile_jobs([self.store.get_job(job.id)])
            job = self.store.get_job(job.id)
        return job_progress(job, self._clock())

    def active_run(self, video_id: int) -> Run | None:
        """The newest 'done' run trained on ``video_id``: the model in use (None before the first)."""
        done = self.store.list_runs(video_id=video_id, status="done")
        return done[0] if done else None

    def running_run(self, video_id: int) -> Run | None:
        """The run a queued or running job is training on ``video_id``, or None."""
        job = self.store.active_job(video_id)
        return self.store.get_run(job.run_id) if job is not None and job.kind == "train" else None

    def active_job(self, video_id: int) -> JobProgress | None:
        """The queued or running job (training or labelling) on ``video_id``, or None."""
        job = self.store.active_job(video_id)
        return None if job is None else self.job_progress(job.id)

    def staleness(self, run_id: int) -> int:
        """Anchor edits (user actions) on the run's training videos since the anchors it trained on."""
        return sum(self.store.edits_since(video, revision) for video, revision in self.store.run_videos(run_id).items())

    def wait(self, run_id: int, timeout_s: float, poll_s: float = 0.2) -> JobProgress:
        """Poll until run ``run_id``'s job is finished; TimeoutError after ``timeout_s`` seconds."""
        return self._wait(lambda: self.progress(run_id), f"run {run_id}", timeout_s, poll_s)

    def wait_job(self, job_id: int, timeout_s: float, poll_s: float = 0.2) -> JobProgress:
        """:meth:`wait` for any job, by job id."""
        return self._wait(lambda: self.job_progress(job_id), f"job {job_id}", timeout_s, poll_s)

    @staticmethod
    def _wait(read: Callable[[], JobProgress], what: str, timeout_s: float, poll_s: float) -> JobProgress:
        deadline = time.monotonic() + timeout_s
        while True:
            progress = read()
            if not progress.active:
                return progress
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} still {progress.status} after {timeout_s:g} s (stage {progress.stage})")
            time.sleep(poll_s)

    # ------------------------------------------------------------------ reconciling

    def reconcile(self) -> list[JobProgress]:
        """Mark every queued/running job whose worker is dead as failed; returns those jobs."""
        with self._lock:
            return self._reconcile_jobs(self.store.list_jobs(active_only=True))

    def _reconcile_jobs(self, jobs: list[Job]) -> list[JobProgress]:
        now = self._clock()
        marked = []
        for job in jobs:
            if not job.active:
                continue
            reason = self._death_reason(job, now)
            if reason is None:
                continue
            if self._mark(job, "failed", f"worker process died ({reason}); the last good model stays active"):
                marked.append(self.job_progress(job.id))
        return marked

    def _death_reason(self, job: Job, now: float, check_heartbeat: bool = True) -> str | None:
        """Why the job's worker is dead, or None while it may be alive."""
        if job.pid is not None and job.host == self._host:
            child = self._children.get(job.id)
            code = child.poll() if child is not None else None
            if code is not None:
                return f"pid {job.pid} exited with code {code}"
            if not worker_alive(job.pid, job.process_start):
                return f"pid {job.pid} is gone"
        age = now - job.heartbeat_at
        if check_heartbeat and age > self.heartbeat_stale_s:
            if job.pid is None:
                return f"no worker started within {self.heartbeat_stale_s:g} s"
            return f"no heartbeat for {age:.0f} s (limit {self.heartbeat_stale_s:g} s)"
        return None

    def _mark(self, job: Job, status: str, error: str) -> bool:
        """Finish a dead job's row (and run); False when its worker finished it meanwhile."""
        try:
            self.store.update_job_status(job.id, status, error)
        except StoreError as exc:
            log.info("job %d: not marked %s: %s", job.id, status, exc)
            return False
        if job.pid is not None and job.host == self._host:
            if worker_alive(job.pid, job.process_start):  # hung (stale heartbeat): make "dead" true
                os.kill(job.pid, signal.SIGKILL)
            remove_partial_files(self.data.run_dir(job.run_id), job.pid)
        child = self._children.pop(job.id, None)
        if child is not None:
            try:
                child.wait(timeout=5)
            except subprocess.TimeoutExpired:
                log.warning("job %d: worker pid %d did not exit after SIGKILL", job.id, job.pid)
        return True

    def _reconcile_loop(self, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            try:
                self.reconcile()
                self._reap()
            except Exception:  # a reconcile error must not kill the thread; the next round retries
                log.exception("reconciling jobs failed")

    def _reap(self) -> None:
        """Forget children that have exited and whose jobs are finished (no zombies linger)."""
        with self._lock:
            for job_id, child in list(self._children.items()):
                if child.poll() is not None and not self.store.get_job(job_id).active:
                    del self._children[job_id]

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Stop the reconciler thread and close the store if this manager opened it; workers keep running."""
        self._stop.set()
        if self._reconciler is not None:
            self._reconciler.join(timeout=5)
        with self._lock:
            self._reap()
            if self._owns_store:
                self.store.close()

    def __enter__(self) -> "JobManager":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
