"""A stored video played "as a camera": the live label of each shown frame, from its pixels, equals
the offline prediction of that frame."""

from __future__ import annotations

import numpy as np

from annotator.core.anchors import Anchor
from server.runs import pipeline
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from server.web.app import AnnotatorApp
from store import open_store
from tests.test_cli import make_video


def test_live_labels_follow_playback_and_equal_the_offline_ones(tmp_path) -> None:
    data = DataDir(tmp_path / "scenemark.db")
    store = open_store(data.db)
    result = ingest(store, data, make_video(tmp_path / "clip.mp4"))
    video = result.video
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(12, "TR"), Anchor(25, "AT")], None, "test")
    run = pipeline.create_training_run(store, video, "fast", pipeline.train_config_for("fast", video.fps, steps=2),
                                       pipeline.ProfileConfig())
    pipeline.execute_run(store, data, run.id)
    offline = np.asarray(store.predictions(run.id, video.id).labels)
    app = AnnotatorApp.start(store, data, video, result.cache, port=0, per_client=False)
    try:
        session = app.open_session(app.server.gui, None)
        live = session.panels["live"]
        assert live.run_id == run.id
        live.on_frame(3)  # off: nothing happens
        assert live.last_ms is None
        live.handles.toggle.value = True
        for frame in (3, 20, 33):
            session.seek(frame)
            assert session.wait_shown() and session.wait_listeners()
            assert f"Live label of frame {frame}: **{offline[frame]}**" in live.handles.status.content
        assert live.last_ms is not None and live.last_ms > 0
        session.set_review_run(None)
        live.on_frame(5)
        assert "No model yet" in live.handles.status.content
    finally:
        app.close()
        store.close()


def test_a_transfer_run_labels_playback_as_a_stream_a_little_behind(tmp_path) -> None:
    from annotator.method.labelling import smoothing_window

    data = DataDir(tmp_path / "scenemark.db")
    store = open_store(data.db)
    result = ingest(store, data, make_video(tmp_path / "clip.mp4"))
    video, cache = result.video, result.cache
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(12, "TR"), Anchor(25, "AT")], None, "test")
    run = pipeline.create_training_run(store, video, "transfer", pipeline.train_config_for("transfer", video.fps),
                                       pipeline.profile_config_for("transfer"))
    pipeline.execute_run(store, data, run.id)
    labeler, codes, smooth_seconds = pipeline.online_labeler(store, data, run.id)
    reference = labeler.stream(cache.fps, smoothing_window(smooth_seconds, cache.fps))
    expected = {}
    for k in range(video.frame_count):
        expected.update(reference.push(np.asarray(cache.model_frames[k]), cache.display_frame(k)))
    app = AnnotatorApp.start(store, data, video, cache, port=0, per_client=False)
    try:
        session = app.open_session(app.server.gui, None)
        live = session.panels["live"]
        live.handles.toggle.value = True
        live.on_frame(0)
        assert "Gathering motion from frame 0" in live.handles.status.content
        latency = live.stream.latency_frames
        for frame in range(1, latency + 3):
            live.on_frame(frame)
        labelled = latency + 2 - latency
        content = live.handles.status.content
        assert f"Live label of frame {labelled}: **{codes[int(np.argmin(expected[labelled]))]}**" in content
        assert f"{latency} frames behind" in content
        live.on_frame(latency + 6)  # frames the listener skipped are pushed from the cache
        assert f"Live label of frame 6: **{codes[int(np.argmin(expected[6]))]}**" in live.handles.status.content
        live.on_frame(2)  # a seek back starts a new stream there
        assert "Gathering motion from frame 2" in live.handles.status.content
    finally:
        app.close()
        store.close()


def test_every_labelling_rule_has_a_score_name_and_a_transfer_labeler_says_its_rule() -> None:
    from annotator.method.labelling import RULES
    from annotator.method.transfer_stream import TransferLabeler
    from server.web.live_view import SCORE_NAMES

    assert set(SCORE_NAMES) == set(RULES)
    centroids = np.eye(3)
    assert TransferLabeler(None, centroids, ("SR", "TR", "AT")).rule == "centroid"
    assert TransferLabeler(None, centroids, ("SR", "TR", "AT"), calibration=np.zeros(4)).rule == "calibrated"
