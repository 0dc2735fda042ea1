"""Background jobs: worker processes, progress in the store, cancel, kill → reconcile, restart, conflicts."""

from __future__ import annotations

import os
import re
import signal
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

from annotator.core.anchors import Anchor
from annotator.media.videowrite import write_h264
from server.runs.ingest import ingest
from server.runs.jobs import JobError, JobManager, process_start_ticks, remove_partial_files, worker_alive
from server.runs.paths import DataDir
from server.runs.pipeline import PipelineError
from server.runs.worker import ProgressWriter, decimate
from store import JobConflictError, Store, open_store
from tests import waiting

WAIT_S = 60.0  # a worker imports torch (seconds) and trains a few steps; generous for a shared 2-core machine


def make_clip(path: Path, n: int = 60, fps: float = 10.0) -> Path:
    frames = (np.full((64, 96, 3), (i * 4) % 256, np.uint8) for i in range(n))
    write_h264(path, frames, fps, gop=250)
    return path


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("jobs")
    data = DataDir(root / "data" / "scenemark.db")
    store = open_store(data.db)
    video = ingest(store, data, make_clip(root / "clip.mp4")).video
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(20, "TR"), Anchor(40, "AT")], None, "driver")
    manager = JobManager(data, store=store)
    yield store, data, video, manager
    for job in store.list_jobs(active_only=True):  # never leave a worker behind
        if job.pid and worker_alive(job.pid, job.process_start):
            os.kill(job.pid, signal.SIGKILL)
    manager.close()
    store.close()


def wait_for(predicate, timeout_s: float = WAIT_S, what: str = "condition"):
    return waiting.wait_for(predicate, timeout_s, what)


# ------------------------------------------------------------------------------ helpers without processes


def test_decimate_keeps_short_curves_and_buckets_long_ones() -> None:
    points = [(1, 1.0), (2, 3.0), (3, 5.0), (4, 7.0), (5, 9.0)]
    assert decimate(points, 5) == points
    assert decimate(points, 2) == [(3, 3.0), (5, 8.0)]  # buckets [1,2,3] and [4,5]: last step, mean loss
    assert len(decimate([(i, 0.5) for i in range(2000)], 500)) == 500
    with pytest.raises(ValueError, match="max_points 0: expected at least 1"):
        decimate(points, 0)


def test_progress_writer_throttles_and_always_writes_the_last_step(tmp_path: Path) -> None:
    with open_store(tmp_path / "s.db") as store:
        video = store.add_video("/v.mp4", "v.mp4", "fp", 10.0, 50, 64, 64).id
        job = store.create_training_job(video, "fast", {"train": {}})
        ticks = iter([0.0, 0.1, 0.2, 0.6, 0.7, 1.5, 2.0])
        writer = ProgressWriter(store, job.id, interval_s=0.5, clock=lambda: next(ticks))
        for step in range(1, 6):
            writer.train_progress(step, 5, 1.0 / step, 10.0 - step)
            stored = store.get_job(job.id)
            written = {1: 1, 2: 1, 3: 1, 4: 4, 5: 5}[step]  # t=0 writes; t=0.6 writes; the last step always
            assert stored.step == written
        assert stored.loss_history == ((1, 1.0), (2, 0.5), (3, 1 / 3), (4, 0.25), (5, 0.2))
        assert (stored.total, stored.loss, stored.eta_s) == (5, 0.2, 5.0)
        writer.train_progress(6, 7, float("nan"), 1.0)  # a NaN loss is left out (the last finite one stays), not an error
        assert (store.get_job(job.id).step, store.get_job(job.id).loss, len(writer.losses)) == (6, 0.2, 5)
        store.request_job_cancel(job.id)
        writer.stage("embedding")  # every write reads the cancel flag back
        assert writer.should_stop() and store.get_job(job.id).stage == "embedding"


def test_a_progress_write_blocked_by_a_busy_database_does_not_fail_the_job(tmp_path: Path) -> None:
    with open_store(tmp_path / "s.db") as store:
        video = store.add_video("/v.mp4", "v.mp4", "fp", 10.0, 50, 64, 64).id
        job = store.create_training_job(video, "fast", {"train": {}})
    with open_store(tmp_path / "s.db", busy_timeout_s=0.05) as impatient, open_store(tmp_path / "s.db") as other:
        other.db.conn.execute("BEGIN IMMEDIATE")  # someone holds the write lock past our timeout
        writer = ProgressWriter(impatient, job.id)
        writer.train_progress(1, 5, 0.5, 2.0)  # logged and skipped, not raised
        other.db.conn.execute("COMMIT")
        assert impatient.get_job(job.id).step == 0 and writer.losses == [(1, 0.5)]
        writer.train_progress(5, 5, 0.25, 0.0)
        assert impatient.get_job(job.id).loss_history == ((1, 0.5), (5, 0.25))


def test_a_database_named_relative_to_the_servers_directory_reaches_the_worker(tmp_path: Path, monkeypatch) -> None:
    # The default --db (scenemark-data/scenemark.db) is relative; the worker runs elsewhere.
    monkeypatch.chdir(tmp_path)
    data = DataDir(Path("scenemark-data") / "scenemark.db")
    with open_store(data.db) as store:
        video = ingest(store, data, make_clip(tmp_path / "clip.mp4", n=30)).video
        store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(10, "TR"), Anchor(20, "AT")], None, "driver")
        manager = JobManager(data, store=store)
        try:
            run = manager.start(video.id, "fast", steps=2)
            wait_for(lambda: store.get_run(run.id).status in ("done", "failed"), what="the run")
            assert store.get_run(run.id).status == "done", store.get_run(run.id).error
        finally:
            manager.close()


def test_reconcile_fails_a_job_that_never_started_or_whose_pid_was_reused(tmp_path: Path) -> None:
    data = DataDir(tmp_path / "scenemark.db")
    with open_store(data.db) as store:
        video = store.add_video("/v.mp4", "v.mp4", "fp", 10.0, 50, 64, 64).id
        other = store.add_video("/w.mp4", "w.mp4", "fp2", 10.0, 50, 64, 64).id
        never = store.create_training_job(video, "fast", {"train": {}}, now=1000.0)
        reused = store.create_training_job(other, "fast", {"train": {}}, now=1000.0)
        # This test process stands in for a worker whose pid was reused: right pid, wrong start time.
        me = process_start_ticks(os.getpid())
        assert me is not None and worker_alive(os.getpid(), me) and not worker_alive(os.getpid(), me + 1)
        store.attach_job_worker(reused.id, os.getpid(), socket.gethostname(), me + 1, now=1000.0)
        clock = [1030.0]
        manager = JobManager(data, store=store, heartbeat_stale_s=60, clock=lambda: clock[0])
        assert store.get_job(never.id).status == "queued"  # 30 s without a worker: still within the bound
        assert store.get_run(reused.run_id).status == "failed"
        assert store.get_run(reused.run_id).error == (
            f"worker process died (pid {os.getpid()} is gone); the last good model stays active"
        )
        clock[0] = 1061.0
        marked = manager.reconcile()
        assert [(p.run_id, p.status) for p in marked] == [(never.run_id, "failed")]
        assert store.get_job(never.id).error == (
            "worker process died (no worker started within 60 s); the last good model stays active"
        )
        assert manager.reconcile() == []
        manager.close()


def test_remove_partial_files_only_takes_the_dead_workers_temp_files(tmp_path: Path) -> None:
    for name in (".checkpoint.pt.tmp-41", ".embeddings-v0001.npy.tmp-41", ".checkpoint.pt.tmp-42", "checkpoint.pt"):
        (tmp_path / name).write_bytes(b"x")
    removed = remove_partial_files(tmp_path, 41)
    assert sorted(p.name for p in removed) == [".checkpoint.pt.tmp-41", ".embeddings-v0001.npy.tmp-41"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".checkpoint.pt.tmp-42", "checkpoint.pt"]


def test_start_refuses_bad_requests_without_creating_a_run(env) -> None:
    store, _, video, manager = env
    before = len(store.list_runs())
    with pytest.raises(PipelineError, match="preset 'huge': expected one of fast, paper"):
        manager.start(video.id, "huge")
    with pytest.raises(PipelineError, match="the fast preset has no option 'epochs'; it has batch_queries, blur"):
        manager.start(video.id, "fast", epochs=3)
    with pytest.raises(PipelineError, match="the transfer preset has no option 'steps'; it has ahead_weight, components, gate_max_lag_s, motion_gate, motion_weight"):
        manager.start(video.id, "transfer", steps=2)
    lone = store.add_video("/lone.mp4", "lone.mp4", "fp-lone", 10.0, 50, 64, 64)
    with pytest.raises(PipelineError, match="has 0 anchors; training needs at least 3"):
        manager.start(lone.id)
    assert len(store.list_runs()) == before


# ------------------------------------------------------------------------------ real worker processes


def test_a_job_trains_in_a_worker_and_stores_predictions(env) -> None:
    store, data, video, manager = env
    assert manager.active_run(video.id) is None
    run = manager.start(video.id, "fast", steps=3)
    assert run.status == "queued" and manager.running_run(video.id) == run
    progress = manager.wait(run.id, WAIT_S)
    assert (progress.status, progress.error) == ("done", None)
    assert (progress.step, progress.total, progress.fraction) == (3, 3, 1.0)
    assert [s for s, _ in progress.loss_history] == [1, 2, 3]
    done = store.get_run(run.id)
    assert np.allclose([l for _, l in progress.loss_history], done.metrics["losses"])
    assert manager.active_run(video.id) == done and manager.running_run(video.id) is None
    predictions = store.predictions(run.id, video.id)
    assert predictions is not None and predictions.frames.tolist() == list(range(video.frame_count))
    assert Path(done.checkpoint_path).is_file() and np.load(done.embeddings_path).shape == (video.frame_count, 3 * 128)  # fast: three members
    assert (data.run_dir(run.id) / f"worker-job{progress.job_id:04d}.log").read_text().count("done after") == 1
    assert manager.staleness(run.id) == 0
    store.set_anchor(video.id, 50, "SR", "driver")
    store.delete_anchor(video.id, 50, "driver")
    assert manager.staleness(run.id) == 2


def test_cancel_mid_training_after_a_restart_and_a_second_start_refused(env) -> None:
    store, data, video, manager = env
    previous = manager.active_run(video.id)
    run = manager.start(video.id, "fast", steps=10_000)
    with pytest.raises(JobConflictError, match=rf"^run {run.id} is already training video {video.id} \((queued|running)\)"):
        manager.start(video.id, "fast", steps=3)
    wait_for(lambda: manager.progress(run.id).step >= 1, what="the first training step")
    # A restarted server (a new manager, no child handle) sees the live worker as running, not dead.
    with JobManager(data) as restarted:
        assert restarted.reconcile() == []
        assert restarted.progress(run.id).status == "running"
        restarted.cancel(run.id)
        final = restarted.wait(run.id, WAIT_S)
    assert (final.status, final.cancel_requested) == ("cancelled", True)
    assert 1 <= final.step < 10_000
    cancelled = store.get_run(run.id)
    assert torch.load(cancelled.checkpoint_path, weights_only=False)["step"] >= final.step  # checkpointed on cancel
    assert manager.active_run(video.id) == previous
    with pytest.raises(JobError, match=rf"run {run.id} is cancelled: nothing to cancel"):
        manager.cancel(run.id)


def test_a_killed_worker_is_marked_failed_and_the_last_good_model_stays(env) -> None:
    store, data, video, manager = env
    previous = manager.active_run(video.id)
    assert previous is not None
    # delta=1: the three anchor windows hold 6 frames, one batch: an epoch checkpoint after every step,
    # so the kill is likely to land in or near a checkpoint write.
    run = manager.start(video.id, "fast", steps=10_000, delta=1)
    wait_for(lambda: manager.progress(run.id).step >= 2, what="two training steps")
    job = store.training_job(run.id)
    os.kill(job.pid, signal.SIGKILL)
    # Polling notices its own child's exit (a multi-threaded process shows as a zombie a moment before
    # it can be reaped, hence either wording).
    wait_for(lambda: manager.progress(run.id).status == "failed", timeout_s=10, what="the run to be marked failed")
    failed = store.get_run(run.id)
    assert re.fullmatch(
        rf"worker process died \(pid {job.pid} (exited with code -9|is gone)\); the last good model stays active", failed.error
    ), failed.error
    assert manager.active_run(video.id) == previous and manager.running_run(video.id) is None
    run_dir = data.run_dir(run.id)
    assert not list(run_dir.glob(f".*.tmp-{job.pid}"))  # partial files of the dead worker are gone
    checkpoint = run_dir / "checkpoint.pt"
    assert torch.load(checkpoint, weights_only=False)["step"] >= 1  # whatever is there is whole
    # A restarted server shows the same truth and marks nothing again.
    with JobManager(data) as restarted:
        assert restarted.reconcile() == []
        assert restarted.progress(run.id).status == "failed"
        assert restarted.active_run(video.id) == previous
        assert restarted.active_job(video.id) is None  # the video is free for the next start


def test_predict_another_video_as_a_job(env, tmp_path: Path) -> None:
    store, data, _, manager = env
    run = manager.active_run(store.list_videos()[0].id)
    other = ingest(store, data, make_clip(tmp_path / "other.mp4", n=30)).video
    progress = manager.predict(run.id, other.id)
    assert (progress.kind, progress.status) == ("predict", "queued")
    with pytest.raises(JobConflictError, match=rf"job {progress.job_id} is already labelling video {other.id} with run {run.id}"):
        manager.predict(run.id, other.id)
    final = manager.wait_job(progress.job_id, WAIT_S)
    assert (final.status, final.error) == ("done", None)
    assert store.predictions(run.id, other.id).frames.tolist() == list(range(30))
    assert store.get_run(run.id).status == "done"  # a prediction job never touches its run's status


def test_training_jobs_follow_their_runs_status(env) -> None:
    store: Store = env[0]
    for job in store.list_jobs(kind="train"):
        assert job.status == store.get_run(job.run_id).status  # one transaction moves both
