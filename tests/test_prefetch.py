"""The transfer features computed ahead: one process computes, the others wait and read; the page
starts the pass for the video it shows and stops it when it closes."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from annotator.core.anchors import Anchor
from annotator.method.transfer import RawFeatures
from server.cli import main
from server.runs import pipeline
from server.runs.ingest import ingest
from server.runs.jobs import JobManager
from server.runs.paths import DataDir
from server.runs.prefetch import FeaturePrefetch, log_path_of
from server.web.app import AnnotatorApp
from store import open_store
from tests import waiting
from tests.test_video import write_barcode_video


@pytest.fixture
def env(tmp_path: Path):
    data = DataDir(tmp_path / "data" / "scenemark.db")
    store = open_store(data.db)
    video = ingest(store, data, write_barcode_video(tmp_path / "clip.mp4", 12, fps=10)).video
    yield store, data, video
    store.close()


def test_two_processes_asking_for_a_videos_features_compute_them_once(env, monkeypatch) -> None:
    store, data, video = env
    calls = {"frame": 0, "ahead": 0}
    inside = threading.Event()

    def fake_raw(frames, cache, fps, stride, **_) -> RawFeatures:
        calls["frame"] += 1
        inside.set()
        time.sleep(0.3)  # the second caller arrives while this one computes
        return RawFeatures(np.ones((len(frames), 4), np.float32), np.zeros((len(frames), 2), np.float32), stride)

    def fake_ahead(frames, stride, **_) -> np.ndarray:
        calls["ahead"] += 1
        return np.full((len(frames), 4), 2.0, np.float32)

    monkeypatch.setattr(pipeline, "raw_features", fake_raw)
    monkeypatch.setattr(pipeline, "ahead_appearance", fake_ahead)
    assert not pipeline.features_cached(data, video) and not pipeline.features_cached(data, video, ahead=True)
    results = []
    first = threading.Thread(target=lambda: results.append(pipeline.video_features(data, video, ahead=True)))
    first.start()
    assert inside.wait(10)
    waited = []
    second = pipeline.video_features(data, video, ahead=True, on_wait=lambda: waited.append(1))  # waits, then reads
    first.join()
    # it waited for the frame's features, and for the lane ahead's too if the first was still on them
    assert calls == {"frame": 1, "ahead": 1} and waited in ([1], [1, 1])
    before = list(waited)
    pipeline.video_features(data, video, ahead=True, on_wait=lambda: waited.append(2))
    assert waited == before  # the locks were free: no wait reported
    assert np.array_equal(results[0].appearance, second.appearance) and second.appearance.shape == (12, 8)
    assert pipeline.features_cached(data, video) and pipeline.features_cached(data, video, ahead=True)


def test_the_background_pass_caches_the_features_a_run_then_reads(env, capsys) -> None:
    store, data, video = env
    prefetch = FeaturePrefetch(data)
    assert prefetch.start(video) and prefetch.video_id == video.id
    assert not prefetch.start(video)  # already computing this video's
    assert prefetch.wait(300) == 0 and not prefetch.running()
    assert pipeline.features_cached(data, video, ahead=True)
    assert f"video {video.id}: features of 12 frames with the lane ahead cached in" in log_path_of(data, video).read_text()
    assert not prefetch.start(video)  # cached: nothing to do
    assert main(["features", str(video.id), "--db", str(data.db)]) == 0
    assert capsys.readouterr().out == f"video {video.id}: features already cached\n"
    before = pipeline.features_path(data, video, 1).stat().st_mtime_ns
    raw = pipeline.video_features(data, video, ahead=True)  # the first Train press reads them
    assert raw.n_frames == 12 and pipeline.features_path(data, video, 1).stat().st_mtime_ns == before


def test_a_run_without_the_lane_ahead_goes_on_while_the_pass_computes_the_lane_ahead(env, monkeypatch) -> None:
    store, data, video = env
    monkeypatch.setattr(pipeline, "raw_features", lambda frames, cache, fps, stride, **_: RawFeatures(
        np.ones((len(frames), 4), np.float32), np.zeros((len(frames), 2), np.float32), stride))
    monkeypatch.setattr(pipeline, "ahead_appearance", lambda frames, stride, **_: np.full((len(frames), 4), 2.0, np.float32))
    pipeline.video_features(data, video)  # the pass has saved the frame's features ...
    waited = []
    with pipeline.features_lock(data, video, part="ahead"):  # ... and is computing the lane ahead's
        raw = pipeline.video_features(data, video, on_wait=lambda: waited.append("frame alone"))
        assert raw.appearance.shape == (12, 4) and waited == []
        late = threading.Thread(target=lambda: pipeline.video_features(data, video, ahead=True,
                                                                       on_wait=lambda: waited.append("with the lane ahead")))
        late.start()
        waiting.wait_for(lambda: waited == ["with the lane ahead"], 10, what="the run with the lane ahead to wait")
    late.join(10)
    assert not late.is_alive() and pipeline.features_cached(data, video, ahead=True)
    with pytest.raises(ValueError, match="part: expected one of"):
        with pipeline.features_lock(data, video, part="frame"):
            pass


def test_a_process_waiting_for_the_features_shows_the_progress_of_the_one_computing_them(env, monkeypatch) -> None:
    store, data, video = env
    halfway, finish = threading.Event(), threading.Event()

    def slow_raw(frames, cache, fps, stride, progress=None, **_) -> RawFeatures:
        progress(6, 24)
        halfway.set()
        assert finish.wait(10)
        progress(24, 24)
        return RawFeatures(np.ones((len(frames), 4), np.float32), np.zeros((len(frames), 2), np.float32), stride)

    monkeypatch.setattr(pipeline, "raw_features", slow_raw)
    computing = threading.Thread(target=lambda: pipeline.video_features(data, video))
    computing.start()
    assert halfway.wait(10)
    assert pipeline.read_features_progress(pipeline.features_progress_path(data, video, "features")) == (6, 24)
    shown = []
    waiter = threading.Thread(target=lambda: pipeline.video_features(data, video, progress=lambda d, t: shown.append((d, t))))
    waiter.start()
    waiting.wait_for(lambda: (6, 24) in shown, 10, what="the waiter to show the other's progress")
    finish.set()
    computing.join(10)
    waiter.join(10)
    assert not waiter.is_alive() and set(shown) <= {(6, 24), (24, 24)}
    assert not pipeline.features_progress_path(data, video, "features").exists()  # gone once the features are saved
    bad = pipeline.features_progress_path(data, video, "ahead")
    for text in ("", "12", "a b", "30 24", "-1 24"):
        bad.write_text(text)
        assert pipeline.read_features_progress(bad) is None, text


def test_a_progress_file_left_by_a_killed_pass_is_never_shown_as_the_new_passs(env, monkeypatch) -> None:
    store, data, video = env
    stale = pipeline.features_progress_path(data, video, "features")
    stale.write_text("20 24")  # what a pass killed at 20 of 24 frames leaves behind
    seen_at_start = []

    def failing_raw(frames, cache, fps, stride, progress=None, **_) -> RawFeatures:
        seen_at_start.append(pipeline.read_features_progress(stale))  # what a waiter would read now
        progress(3, 12)
        raise RuntimeError("the backbone ran out of memory")

    monkeypatch.setattr(pipeline, "raw_features", failing_raw)
    with pytest.raises(RuntimeError, match="out of memory"):
        pipeline.video_features(data, video)
    assert seen_at_start == [None] and not stale.exists()  # gone before the pass, and after it failed


def test_features_of_a_cache_this_process_cannot_write_are_read_without_the_lock(env, monkeypatch) -> None:
    store, data, video = env
    real_open = open

    def refuse_the_lock(path, *args, **kwargs):
        if str(path).endswith(".lock"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr("builtins.open", refuse_the_lock)
    with pipeline.features_lock(data, video):  # no lock file: the block still runs
        ran = True
    assert ran


def test_a_run_started_while_the_pass_computes_waits_for_it_and_says_so(env) -> None:
    store, data, video = env
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(4, "TR"), Anchor(8, "SR")], None, "driver")
    manager = JobManager(data, store=store)
    try:
        with pipeline.features_lock(data, video):  # the page's pass, still computing
            run = manager.start(video.id, "transfer", components=4)
            job = waiting.wait_for(lambda: (p := manager.active_job(video.id)) and p.stage == pipeline.FEATURES_WAIT_STAGE
                                   and p, 120, what="the run waiting for the features")
            assert job.run_id == run.id and not pipeline.features_cached(data, video, ahead=True)
            pipeline.features_progress_path(data, video, "features").write_text("5 10")  # the pass is halfway
            waiting.wait_for(lambda: (p := manager.active_job(video.id)) and (p.frames_done, p.frames_total) == (5, 10),
                             30, what="the waiting job to show the pass's progress")
        waiting.wait_for(lambda: store.get_run(run.id).status in ("done", "failed"), 300, what="the run")
        assert store.get_run(run.id).status == "done", store.get_run(run.id).error
        assert pipeline.features_cached(data, video, ahead=True)  # the run computed them once the lock was free
    finally:
        manager.close()


def test_a_run_cancelled_while_it_waits_for_the_pass_stops_without_waiting_for_the_pass(env) -> None:
    store, data, video = env
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(4, "TR"), Anchor(8, "SR")], None, "driver")
    manager = JobManager(data, store=store)
    try:
        with pipeline.features_lock(data, video):  # the page's pass, still computing (and it never ends here)
            run = manager.start(video.id, "transfer", components=4)
            waiting.wait_for(lambda: (p := manager.active_job(video.id)) and p.stage == pipeline.FEATURES_WAIT_STAGE,
                             120, what="the run waiting for the features")
            manager.cancel(run.id)
            final = manager.wait(run.id, 60)
            assert final.status == "cancelled" and not pipeline.features_cached(data, video)
    finally:
        manager.close()


def test_the_page_starts_the_pass_for_its_video_and_stops_it_when_it_closes(env) -> None:
    store, data, video = env
    app = AnnotatorApp.start(store, data, video, pipeline.video_cache(data, video), port=0, per_client=False,
                             prefetch_features=True)
    try:
        assert app.prefetch is not None and app.prefetch.running() and app.prefetch.video_id == video.id
    finally:
        app.close()
    assert not app.prefetch.running()  # stopped: no process outlives the server
    off = AnnotatorApp.start(store, data, video, pipeline.video_cache(data, video), port=0, per_client=False,
                             prefetch_features=False)
    off.close()
    assert off.prefetch is None
