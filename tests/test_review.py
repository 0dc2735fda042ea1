"""Training and review in the page without a browser: the pure helpers on tiny inputs (exact
strings and pixels), then a real app whose handlers are driven through their viser handles as in
tests/test_app.py. Most review tests use a run written straight into the store (labels, embeddings
and profiles chosen here, so every number is known); one test trains real tiny jobs in worker
processes (steps=2) to check Train, a refused second press, Cancel, the switch to the new run, a
restart, and labelling another video."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest

from annotator.core.anchors import Anchor
from annotator.core.categories import NO_LABEL_RGB
from annotator.method.ds import ds_histograms
from annotator.method.evaluation import TableOne, table_one
from server.runs.ingest import ingest
from server.runs.jobs import JobProgress, worker_alive
from server.runs.paths import DataDir
from server.runs import pipeline
from server.runs.pipeline import embeddings_path, report
from server.web import review as rv
from server.web import review_text
from server.web.app import AnnotatorApp
from server.web.gui import fire_command
from server.web.session import ClientSession
from server.web.timeline import DEFAULT_HEIGHT, SEPARATOR_RGB, SEPARATOR_ROWS, stack_strips
from store import Run, Store, open_store
from tests import waiting
from tests.test_video import write_barcode_video

N = 60  # frames in the clip (30 fps)
ANCHORS = [Anchor(0, "SR"), Anchor(20, "TR"), Anchor(40, "AT")]
# The fake run's labels: reference SR 0-19, TR 20-39, AT 40-59; mismatches at 5-7 (TR), 30-31 (AT), 50-59 (SR).
PRED = ["SR"] * 5 + ["TR"] * 3 + ["SR"] * 12 + ["TR"] * 10 + ["AT"] * 2 + ["TR"] * 8 + ["AT"] * 10 + ["SR"] * 10
SPANS = [(5, 7), (30, 31), (50, 59)]
CODES = ("SR", "TR", "AT")
BINS = 10
WAIT_S = 90.0  # a worker imports torch and trains; generous on a shared, loaded 2-core machine
SR_RGB, TR_RGB, AT_RGB = (59, 130, 246), (245, 158, 11), (239, 68, 68)


def progress(**changes) -> JobProgress:
    base = dict(job_id=3, kind="train", run_id=7, video_id=1, status="running", error=None, stage="training", step=120,
                total=400, loss=0.31416, eta_s=65.2, frames_done=0, frames_total=0, loss_history=((1, 2.0), (2, 1.5)),
                cancel_requested=False, pid=123, heartbeat_age_s=0.5)
    base.update(changes)
    return JobProgress(**base)


# ----------------------------------------------------------------------------- pure helpers


def test_progress_text_and_bar_for_each_job_state() -> None:
    assert review_text.progress_text(progress()) == "run 7 · training · step 120/400 · loss 0.3142 · ETA 1:05"
    assert review_text.progress_percent(progress()) == 30.0
    embedding = progress(stage="embedding", frames_done=150, frames_total=600)
    assert review_text.progress_text(embedding) == "run 7 · embedding · 150/600 frames"
    waiting = progress(stage="features: waiting for the page's pass", frames_done=352, frames_total=1351)
    assert review_text.progress_text(waiting) == "run 7 · features: waiting for the page's pass · 26 %"
    assert review_text.progress_text(progress(stage="features", frames_done=0, frames_total=1351)) == "run 7 · features · 0 %"
    assert review_text.progress_percent(waiting) == pytest.approx(100 * 352 / 1351)
    assert review_text.progress_percent(embedding) == 25.0
    assert review_text.progress_text(progress(status="queued", stage=None)) == "run 7: queued (its worker is starting)"
    assert review_text.progress_text(progress(status="done")) == "run 7: done" and review_text.progress_percent(progress(status="done")) == 100.0
    failed = progress(status="failed", error="worker process died (pid 9 is gone); the last good model stays active")
    assert review_text.progress_text(failed) == "run 7: failed: worker process died (pid 9 is gone); the last good model stays active"
    labelling = progress(kind="predict", video_id=2, stage="embedding", frames_done=1, frames_total=4)
    assert review_text.progress_text(labelling) == "labelling video 2 with run 7 · embedding · 1/4 frames"
    assert (review_text.format_eta(None), review_text.format_eta(float("nan")), review_text.format_eta(0.4), review_text.format_eta(600)) == ("?", "?", "0:00", "10:00")


def test_stale_text_and_run_and_span_options_round_trip() -> None:
    assert review_text.stale_text(0, 4) == ""
    assert review_text.stale_text(1, 4) == "**Model is stale:** 1 anchor edit since run 4"
    assert review_text.stale_text(3, 4) == "**Model is stale:** 3 anchor edits since run 4"
    run = Run(12, 1, "fast", {}, "done", None, "2026-12-15T03:40:00Z", None, "2026-12-15T03:44:59Z", None, None, 0, None)
    assert review_text.run_option(run, True, "drive.mp4") == "run 12 · fast · trained on drive.mp4 · 03:44"
    assert review_text.run_option(run, False, "drive.mp4") == "run 12 · fast · trained on drive.mp4 · 03:44 · not labelled here"
    assert review_text.option_run_id(review_text.run_option(run, False, "x")) == 12 and review_text.option_run_id(review_text.NO_RUN_OPTION) is None
    assert review_text.span_option(2, 41, (120, 140), "FN") == "3/41 · 120–140 · FN"
    assert review_text.span_option(0, 1, (5, 5), None) == "1/1 · 5–5 · unreviewed"
    assert review_text.option_span_index("3/41 · 120–140 · FN") == 2 and review_text.option_span_index(review_text.NO_SPAN_OPTION) is None


def test_mismatch_navigation_from_any_frame() -> None:
    spans = [(5, 7), (30, 31), (50, 59)]
    assert [review_text.next_span(spans, f) for f in (0, 5, 6, 31, 50)] == [0, 1, 1, 2, None]
    assert [review_text.previous_span(spans, f) for f in (0, 5, 6, 8, 30, 31, 59)] == [None, None, 0, 0, 0, 0, 1]
    assert [review_text.span_at(spans, f) for f in (4, 5, 7, 8, 31, 59)] == [None, 0, 0, None, 1, 2]
    assert review_text.span_at([], 3) is None and review_text.next_span([], 0) is None


def test_prediction_strip_has_the_timeline_geometry_and_marks_verdicts() -> None:
    colors = {"SR": "#3b82f6", "TR": "#f59e0b"}
    pred = np.asarray([0, 0, 1, 1, 1, 0, 0, 0, 2, 2])  # code 2 ("XX") has no colour: grey
    strip = review_text.prediction_strip(pred, ("SR", "TR", "XX"), colors, [(2, 4), (8, 9)], {(2, 4): "FN"}, width=10, height=8)
    assert strip.shape == (8, 10, 3) and strip.dtype == np.uint8
    top = [tuple(int(v) for v in strip[0, c]) for c in range(10)]
    assert top == [SR_RGB] * 2 + [TR_RGB] * 3 + [SR_RGB] * 3 + [NO_LABEL_RGB] * 2
    band = [tuple(int(v) for v in strip[7, c]) for c in range(10)]
    assert band == [SR_RGB] * 2 + [review_text.FN_RGB] * 3 + [SR_RGB] * 3 + [review_text.UNREVIEWED_RGB] * 2
    assert tuple(strip[8 - review_text.VERDICT_BAND_ROWS - 1, 3]) == TR_RGB and tuple(strip[8 - review_text.VERDICT_BAND_ROWS, 3]) == review_text.FN_RGB
    # 20 frames on 10 columns: column c shows frame c * 19 // 9, as the reference strip does.
    wide = review_text.prediction_strip(np.repeat([0, 1], 10), ("SR", "TR"), colors, [], {}, width=10, height=8)
    assert [tuple(int(v) for v in wide[0, c]) for c in range(10)] == [SR_RGB] * 5 + [TR_RGB] * 5
    stacked = stack_strips(np.zeros((4, 10, 3), np.uint8), wide)
    assert stacked.shape == (4 + SEPARATOR_ROWS + 8, 10, 3) and tuple(stacked[4, 0]) == SEPARATOR_RGB


def test_table_one_and_matrix_markdown_are_exact() -> None:
    t = table_one(np.asarray([0, 1, 1, 0]), np.asarray([0, 0, 0, -1]), [(1, 1, 2)])
    assert t == TableOne(3, 1, 0, 1, 1, 100 / 3, 0.0, 100 / 3, 100 / 3)
    assert review_text.table_one_markdown(t) == (
        "| Table I | frames | share |\n|---|---|---|\n"
        "| TP (prediction = reference) | 1 | 33.3 % |\n| AG (arguable) | 0 | 0.0 % |\n"
        "| FN (wrong) | 1 | 33.3 % |\n| unreviewed mismatch | 1 | 33.3 % |\n"
        "| **TP + AG** | 1 | 33.3 % |\n\nOver 3 frames with a reference label."
    )
    assert review_text.matrix_markdown("S̃", [[1.0, None], [float("nan"), 0.25]], ["SR", "TR"], digits=2) == (
        "| S̃ | SR | TR |\n|---|---|---|\n| **SR** | 1.00 | – |\n| **TR** | – | 0.25 |"
    )
    x, ds, scp_a, scp_b = review_text.ds_plot_data(np.asarray([0.5, 0.5]), np.asarray([[1.0, 0.0], [0.0, 1.0]]))
    assert x.tolist() == [-0.5, 0.5] and ds.tolist() == [0.5, 0.5] and scp_a.tolist() == [1.0, 0.0]


# ----------------------------------------------------------------------------- the app with a stored run


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    return write_barcode_video(tmp_path_factory.mktemp("clip") / "clip.mp4", N)


def start_app(store: Store, data: DataDir, video, **kwargs) -> AnnotatorApp:
    from server.runs.pipeline import video_cache

    return AnnotatorApp.start(store, data, video, video_cache(data, video), port=0, per_client=False,
                              poll_interval_s=0.1, **kwargs)


@pytest.fixture
def env(clip, tmp_path):
    data = DataDir(tmp_path / "data" / "scenemark.db")  # runs/ of its own: run ids restart per database
    store = open_store(data.db)
    video = ingest(store, data, clip).video
    store.replace_anchors(video.id, ANCHORS, None, "driver")
    yield store, data, video
    for job in store.list_jobs(active_only=True):  # never leave a worker behind
        if job.pid and worker_alive(job.pid, job.process_start):
            os.kill(job.pid, signal.SIGKILL)
    store.close()


def fake_run(store: Store, data: DataDir, video, labels=PRED, seed: int = 0) -> tuple[Run, np.ndarray]:
    """A finished run with known labels, embeddings (z) and profiles, as a worker would leave it."""
    run = store.create_run(video.id, "fast", {"train": {}, "profile": {}}, anchor_revision=store.anchor_revision(video.id))
    data.run_dir(run.id).mkdir(parents=True, exist_ok=True)
    z = np.random.default_rng(seed).normal(size=(N, 8)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    np.save(embeddings_path(data, run.id, video.id), z)
    profiles = np.eye(len(CODES), BINS) * 0.5 + 0.05
    np.savez(data.run_dir(run.id) / "profiles.npz", profiles=profiles, codes=np.asarray(CODES), bins=BINS, sigma=1.0,
             typical_frames=np.asarray([0, 20, 40]), auto_chosen=np.asarray([True] * 3))
    divergences = np.tile(np.asarray([0.1, 0.2, 0.3]), (N, 1))
    store.put_predictions(run.id, video.id, list(labels), divergences, codes=list(CODES))
    run = store.update_run(run.id, status="running")
    run = store.update_run(run.id, status="done", metrics={"losses": [2.0, 1.0]})
    return run, z


def open_page(app: AnnotatorApp) -> ClientSession:
    session = app.open_session(app.server.gui, None)
    assert session.wait_listeners()
    return session


def press(session: ClientSession, command: str) -> None:
    fire_command(session.commands[command])
    assert session.wait_listeners()


def group(session: ClientSession, name: str, option: str) -> None:
    getattr(session.panels["review"].handles, name).value = option
    assert session.wait_listeners()


def panel_text(session: ClientSession, name: str) -> str:
    return getattr(session.panels["review"].handles, name).content


def test_before_the_first_run_every_panel_says_there_is_no_model(env) -> None:
    store, data, video = env
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        assert page.review_run is None
        assert panel_text(page, "review_text") == review_text.NO_MODEL_TEXT == panel_text(page, "frame_text")
        assert panel_text(page, "progress_text") == "No training job yet."
        review = page.panels["review"].handles
        assert review.run.options == (review_text.NO_RUN_OPTION,) and review.span.options == (review_text.NO_SPAN_OPTION,)
        assert page.player.timeline.image.shape[0] == DEFAULT_HEIGHT  # no prediction strip
        press(page, "Next mismatch")
        assert page.status.startswith("no predictions on this video to review: train a model")
        press(page, "Tag mismatch FN")
        assert page.status.startswith("no predictions on this video to review")
        page.buttons["Cancel training"].value = True
        assert page.status == "no job is running on this video: nothing to cancel"
    finally:
        app.close()


def test_a_video_ingested_and_a_run_made_elsewhere_appear_in_an_open_page_within_a_poll(env, tmp_path) -> None:
    store, data, video = env
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        handles = page.panels["review"].handles
        assert handles.video.options == (rv.ReviewPanel.video_option(video),)
        # Another process (the CLI) ingests a video and finishes a run: a connection of its own.
        with open_store(store.path) as cli:
            other = ingest(cli, data, write_barcode_video(tmp_path / "cli.mp4", 30, first=100)).video
            run, _ = fake_run(cli, data, video)
        waiting.wait_for(lambda: rv.ReviewPanel.video_option(other) in page.panels["review"].handles.video.options, 5.0,
                         "the CLI's video in the Video dropdown")
        label = review_text.run_option(run, True, video.name)
        waiting.wait_for(lambda: label in page.panels["review"].handles.run.options, 5.0, "the CLI's run in the Run dropdown")
        assert handles.video.value == rv.ReviewPanel.video_option(video)  # the page stays on its video
    finally:
        app.close()


def test_verdict_lifecycle_table_one_and_restart(env) -> None:
    store, data, video = env
    run, _ = fake_run(store, data, video)
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        assert page.review_run.id == run.id
        image = page.player.timeline.image
        assert image.shape[0] == 2 * DEFAULT_HEIGHT + SEPARATOR_ROWS  # prediction strip under the reference strip
        assert page.panels["review"].handles.span.options == tuple(
            review_text.span_option(i, 3, s, None) for i, s in enumerate(SPANS))
        assert "| unreviewed mismatch | 15 | 25.0 % |" in panel_text(page, "table_one")
        press(page, "Next mismatch")
        assert page.frame == 5 and page.shown_frame == 5
        page.panels["review"].handles.note.value = "lane change"
        press(page, "Tag mismatch FN")  # F
        assert [(v.start_frame, v.end_frame, v.verdict, v.note) for v in store.verdicts(run.id)] == [(5, 7, "FN", "lane change")]
        assert page.panels["review"].handles.note.value == ""
        table = panel_text(page, "table_one")
        assert "| FN (wrong) | 3 | 5.0 % |" in table and "| unreviewed mismatch | 12 | 20.0 % |" in table
        press(page, "Next mismatch")
        group(page, "verdict", "AG")  # the button
        press(page, "Next mismatch")
        press(page, "Tag mismatch AG")  # G
        table = panel_text(page, "table_one")
        assert "| TP (prediction = reference) | 45 | 75.0 % |" in table
        assert "| AG (arguable) | 12 | 20.0 % |" in table and "| **TP + AG** | 57 | 95.0 % |" in table
        # The page's Table I is the report's (stored verdicts through annotator.method.evaluation).
        stored = report(store, data, run.id, video.id)["table_one"]
        assert (stored["tp"], stored["ag"], stored["fn"], stored["unreviewed"]) == (45, 12, 3, 0)
        # Change a verdict, then clear it; clearing twice says so.
        press(page, "Previous mismatch")
        assert page.frame == 30
        press(page, "Tag mismatch FN")
        press(page, "Clear verdict")  # C
        assert [(v.start_frame, v.verdict) for v in store.verdicts(run.id)] == [(5, "FN"), (50, "AG")]
        press(page, "Clear verdict")
        assert page.status.startswith(f"mismatch 30–31 of run {run.id} has no verdict to clear")
        assert "| unreviewed mismatch | 2 | 3.3 % |" in panel_text(page, "table_one")
        assert "**Strict accuracy:** 75.0 %" in panel_text(page, "scores")
        assert "| **TR** | 0 | 18 | 2 |" in panel_text(page, "scores")  # confusion row: reference TR
    finally:
        app.close()
    # A restarted server shows the same verdicts; a second run has none of its own.
    second, _ = fake_run(store, data, video, labels=["SR"] * N, seed=1)
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        assert page.review_run.id == second.id  # the newest run
        assert "| unreviewed mismatch | 40 | 66.7 % |" in panel_text(page, "table_one")
        options = page.panels["review"].handles.run.options
        group(page, "run", next(o for o in options if review_text.option_run_id(o) == run.id))
        assert page.review_run.id == run.id
        table = panel_text(page, "table_one")
        assert "| FN (wrong) | 3 | 5.0 % |" in table and "| AG (arguable) | 10 | 16.7 % |" in table
        assert store.verdicts(second.id) == []
    finally:
        app.close()


def test_stale_message_counts_anchor_edits_since_the_run(env) -> None:
    store, data, video = env
    run, _ = fake_run(store, data, video)
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        assert panel_text(page, "stale") == ""
        page.player.slider.value = 10
        assert page.wait_listeners()
        page.panels["anchors"].handles.drop.value = "AT"
        assert page.wait_listeners()
        assert panel_text(page, "stale") == f"**Model is stale:** 1 anchor edit since run {run.id}"
        # The reference changed with the anchor: frames 10-19 are now AT, a new mismatch span.
        assert page.panels["review"].data.spans == ((5, 7), (10, 19), (30, 31), (50, 59))
        page.panels["anchors"].handles.history.value = "Undo"
        assert page.wait_listeners()
        assert panel_text(page, "stale") == f"**Model is stale:** 2 anchor edits since run {run.id}"
        assert page.panels["review"].data.spans == tuple(SPANS)
    finally:
        app.close()


def test_current_frame_shows_prediction_js_d_and_its_ds_with_each_scp(env) -> None:
    store, data, video = env
    run, z = fake_run(store, data, video)
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        page.player.slider.value = 31
        assert page.wait_listeners()
        text = panel_text(page, "frame_text")
        assert text.startswith("**Frame 31:** predicted **AT** alerting traffic · reference TR turn road\n")
        assert "| SR | 0.1000 |" in text and "| **AT** | 0.3000 |" in text
        plot = page.panels["review"].handles.ds_plot.data
        assert len(plot) == 2 + len(CODES)
        np.testing.assert_array_equal(plot[1], ds_histograms(z[31:32], z, bins=BINS)[0].astype(np.float64))
        assert plot[2].tolist() == (np.eye(3, BINS)[0] * 0.5 + 0.05).tolist()
        assert page.panels["review"].selected == 1  # inside mismatch 30-31: the one F/G/C act on
    finally:
        app.close()


def test_a_restart_shows_a_dead_workers_job_as_failed_and_keeps_the_last_model(env) -> None:
    store, data, video = env
    run, _ = fake_run(store, data, video)
    job = store.create_training_job(video.id, "fast", {"train": {}}, now=1000.0)  # no worker, no heartbeat since
    app = start_app(store, data, video)  # its JobManager reconciles first
    try:
        page = open_page(app)
        assert panel_text(page, "progress_text") == (
            f"run {job.run_id}: failed: worker process died (no worker started within 60 s); the last good model stays active"
        )
        assert page.review_run.id == run.id and store.get_run(job.run_id).status == "failed"
        page.buttons["Cancel training"].value = True
        assert page.status == "no job is running on this video: nothing to cancel"
    finally:
        app.close()


# ----------------------------------------------------------------------------- real worker processes


def wait_for(predicate, timeout_s: float = WAIT_S, what: str = "condition"):
    return waiting.wait_for(predicate, timeout_s, what)


def test_train_cancel_switch_restart_and_label_another_video(env, tmp_path) -> None:
    store, data, video = env
    app = start_app(store, data, video, train_overrides={"steps": 10_000})
    try:
        page = open_page(app)
        page.buttons["Train"].value = True
        run = store.list_runs()[0]
        assert page.status == f"run {run.id} started (fast); the page switches to it when it is done"
        page.buttons["Train"].value = True  # a second press while the job runs
        assert page.status.startswith(f"a job is already running on this video (run {run.id}")
        wait_for(lambda: "· training · step" in panel_text(page, "progress_text"), what="training progress on the page")
        page.buttons["Cancel training"].value = True
        wait_for(lambda: panel_text(page, "progress_text").startswith(f"run {run.id}: cancelled"), what="the cancel")
        assert store.get_run(run.id).status == "cancelled" and page.review_run is None
        app.review.train_overrides = {"steps": 2}
        page.buttons["Train"].value = True
        done = store.list_runs()[0]
        # The page's run is set before its listeners load the run's labels: wait for both.
        wait_for(lambda: page.review_run is not None and page.review_run.id == done.id
                 and page.panels["review"].data is not None, what="the switch to the new run and its labels")
        assert panel_text(page, "progress_text") == f"run {done.id}: done"
        assert store.get_run(done.id).status == "done"
    finally:
        app.close()
    # A restart shows the last job's outcome; another video is labelled with the run from the page.
    other = ingest(store, data, write_barcode_video(tmp_path / "other.mp4", 30, first=100)).video
    store.replace_anchors(other.id, [Anchor(0, "TR"), Anchor(15, "SR")], None, "driver")
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        assert panel_text(page, "progress_text") == f"run {done.id}: done" and page.review_run.id == done.id
        page.panels["review"].handles.video.value = rv.ReviewPanel.video_option(other)
        page = next(iter(app.sessions.values()))  # rebuilt on the other video
        assert page.wait_listeners() and app.video.id == other.id and page.n_frames == 30
        assert page.review_run.id == done.id  # the newest model, offered for this video
        assert page.panels["review"].handles.run.value == review_text.run_option(store.get_run(done.id), False, video.name)
        assert panel_text(page, "review_text").startswith(f"Run {done.id} has no labels for this video yet")
        page.buttons["Label this video with the run"].value = True
        wait_for(lambda: page.panels["review"].data is not None, what="labels of the other video")
        assert store.predictions(done.id, other.id).frames.tolist() == list(range(30))
        assert panel_text(page, "stale").startswith(f"Run {done.id} was trained on another video")
        assert "Over 30 frames with a reference label." in panel_text(page, "table_one")
        assert store.list_runs(video_id=other.id) == []  # its anchors never trained anything
    finally:
        app.close()


def test_the_page_trains_one_run_on_every_video_with_anchors(env, tmp_path) -> None:
    store, data, video = env
    other = ingest(store, data, write_barcode_video(tmp_path / "other.mp4", 30, first=100)).video
    store.replace_anchors(other.id, [Anchor(0, "TR"), Anchor(15, "SR")], None, "driver")
    ingest(store, data, write_barcode_video(tmp_path / "bare.mp4", 20, first=50))  # no anchors: left out
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        handles = page.panels["review"].handles
        handles.train_on.value = rv.TRAIN_ON[1]
        handles.preset.value = "fast"
        assert handles.lane_ahead.value and handles.lane_ahead.disabled  # only transfer looks at the lane ahead
        assert handles.loss.visible  # fast trains a network: its loss curve is shown
        handles.preset.value = "transfer"
        assert handles.lane_ahead.value and not handles.lane_ahead.disabled
        assert not handles.loss.visible  # transfer trains none: no empty curve
        handles.lane_ahead.value = False
        assert handles.rule.value == rv.PRESET_RULE and rv.RULE_OPTIONS[1:] == ("ds_scp", "centroid", "calibrated")
        handles.rule.value = "calibrated"
        page.buttons["Train"].value = True
        run = store.list_runs()[0]
        assert run.training_videos == (video.id, other.id)
        assert page.status == (f"run {run.id} started (transfer, rule calibrated, frame alone on 2 videos); "
                               "the page switches to it when it is done")
        assert run.config["profile"]["rule"] == "calibrated" and run.config["train"]["ahead_weight"] == 0.0
        assert run.config["profile"]["smooth_seconds"] == pipeline.profile_config_for("transfer").smooth_seconds
        wait_for(lambda: store.get_run(run.id).status == "done", what="the run on both videos")
        assert pipeline.load_profiles(pipeline.profiles_path(data, run.id)).rule == "calibrated"
        assert sorted(store.predicted_videos(run.id)) == sorted([video.id, other.id])
        wait_for(lambda: page.review_run is not None and page.review_run.id == run.id, what="the switch to the new run")
    finally:
        app.close()


def test_a_drive_without_anchors_is_pre_annotated_from_the_runs_labels(env) -> None:
    from annotator.core.anchors import anchors_from_labels

    store, data, video = env
    run, _ = fake_run(store, data, video)
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        page.buttons["Use the run's labels as anchors"].value = True
        assert page.status.startswith(f"video {video.id} ({video.name}) already has {len(ANCHORS)} anchors")
        store.replace_anchors(video.id, [], None, "driver")
        page.buttons["Use the run's labels as anchors"].value = True
        expected = anchors_from_labels([CODES.index(c) for c in PRED], CODES, min_frames=round(video.fps))
        assert store.anchors(video.id) == expected and expected
        assert page.status == f"{len(expected)} anchors from run {run.id}'s labels: correct them, then review against them"
        assert store.history(video.id)[-1].author == page.author
        store.undo(video.id)
        assert store.anchors(video.id) == []  # one undo step
    finally:
        app.close()


def test_suggested_anchors_show_as_ghost_ticks_and_are_accepted_undone_and_dismissed(env, monkeypatch) -> None:
    from annotator.method.suggestions import Suggestion
    from server.web import timeline

    monkeypatch.setattr("server.web.review_data.SUGGEST_MIN_SECONDS", 0.5)  # a 2 s clip: segments under 3 s
    store, data, video = env
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(20, "TR"), Anchor(58, "AT")], None, "driver")
    run, _ = fake_run(store, data, video, labels=["SR"] * 20 + ["TR"] * 20 + ["AT"] * 20)
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        panel = page.panels["review"]
        # The run's change to AT at 40 has no anchor within 0.5 s (15 frames); the anchor at 58 no change.
        assert panel.suggestions == [Suggestion(40, "AT", "add"), Suggestion(58, "AT", "check")]
        assert panel.handles.suggestion.options == ("1 · frame 40 · add AT", "2 · frame 58 · check the AT anchor")
        strip = page.player.timeline.image
        x = timeline.frame_column(40, N)
        assert tuple(strip[0, x]) == timeline.GHOST_RGB and tuple(strip[1, x]) == TR_RGB  # dotted: every other row
        assert tuple(strip[0, timeline.frame_column(58, N)]) == timeline.GHOST_RGB  # the cap over the anchor
        page.seek(10)
        press(page, "Accept suggested anchor")
        assert "no suggested anchor at frame 10" in page.status
        assert [a.frame for a in store.anchors(video.id)] == [0, 20, 58]  # a refusal changes nothing
        press(page, "Next suggested anchor")
        assert page.frame == 40 and panel.suggested == Suggestion(40, "AT", "add")
        press(page, "Accept suggested anchor")
        assert [(a.frame, a.label) for a in store.anchors(video.id)] == [(0, "SR"), (20, "TR"), (40, "AT"), (58, "AT")]
        assert store.history(video.id)[-1].author == page.author
        assert panel.handles.suggestion.options == ("1 · frame 58 · check the AT anchor",)
        press(page, "Undo")  # one edit: one undo step, and the suggestion is back
        assert [a.frame for a in store.anchors(video.id)] == [0, 20, 58] and len(panel.suggestions) == 2
        press(page, "Next suggested anchor")
        assert page.frame == 58
        press(page, "Dismiss suggested anchor")
        assert store.dismissed_suggestions(run.id, video.id) == {(58, "check")}
        assert panel.suggestions == [Suggestion(40, "AT", "add")]
        assert tuple(page.player.timeline.image[0, timeline.frame_column(58, N) - 2]) != timeline.GHOST_RGB
        second = open_page(app)  # remembered in the store: another page does not offer it either
        assert second.panels["review"].suggestions == [Suggestion(40, "AT", "add")]
        page.seek(40)  # at a suggestion's frame, the buttons act on it without choosing it first
        group(page, "suggestion_actions", "Dismiss")
        assert panel.handles.suggestion.options == (rv.NO_SUGGESTION_OPTION,)
        press(page, "Next suggested anchor")
        assert "no suggested anchors" in page.status
    finally:
        app.close()


def test_the_doubt_queue_lists_mismatches_then_unsure_spans_and_q_walks_it(env) -> None:
    store, data, video = env
    run, _ = fake_run(store, data, video)
    confidence = np.full(N, 0.9)
    confidence[5:8] = 0.2  # the first mismatch (TR on SR, frames 5-7): the run doubts its label
    confidence[22:28] = 0.3  # an agreeing stretch (TR, 20-29) the run is unsure of
    labels = [CODES.index(c) for c in PRED]
    store.put_predictions(run.id, video.id, labels, np.tile([0.1, 0.2, 0.3], (N, 1)), codes=list(CODES),
                          confidence=confidence)
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        panel = page.panels["review"]
        queue = panel.data.queue
        assert [(q.kind, q.start) for q in queue][:1] == [("mismatch", 5)]  # the least sure mismatch first
        assert [q.kind for q in queue][-1] == "unsure" and (queue[-1].start, queue[-1].end) == (22, 27)
        assert panel.handles.queue.options[0] == f"1 · 5-7 · mismatch · SR → TR · doubt {1 - 0.2:.2f}"
        press(page, "Next in the doubt queue")
        assert page.frame == 5 and panel.selected_span() == (5, 7)  # a mismatch: selected for its verdict
        for _ in range(len(queue) - 1):
            press(page, "Next in the doubt queue")
        assert page.frame == 22 and page.status.startswith(
            f"doubt queue {len(queue)} of {len(queue)} (likeliest wrong first): frames 22-27, unsure")
        # The toggle: in frame order V goes to the first queued span after the current frame, then on.
        group(page, "queue_order", rv.QUEUE_ORDERS[1])
        assert [o.split(" · ")[1] for o in panel.handles.queue.options] == sorted(
            (f"{q.start}-{q.end}" for q in queue), key=lambda t: int(t.split("-")[0]))
        page.seek(10)
        press(page, "Next in the doubt queue")
        assert page.frame == 22  # the unsure span 22-27 is the first after frame 10
        press(page, "Next in the doubt queue")
        assert page.frame == 30 and panel.selected_span() == (30, 31)
        # The driver's lag is in the review text: the anchors at 20 and 40 against the run's changes.
        assert "The driver's lag: anchors lie a median" in panel.handles.review_text.content
    finally:
        app.close()


def test_a_retrain_keeps_the_verdicts_of_spans_it_labels_alike_and_lists_what_flipped(env) -> None:
    from annotator.method.evaluation import mismatch_spans
    from server.runs.pipeline import carry_verdicts, flipped_spans

    store, data, video = env
    first, _ = fake_run(store, data, video)
    labels = np.array([CODES.index(c) for c in PRED])
    ref = np.array([CODES.index(a.label) for a in ANCHORS])[np.searchsorted([a.frame for a in ANCHORS], np.arange(N), "right") - 1]
    spans = mismatch_spans(labels, ref)  # (5, 7), (30, 31), (50, 59)
    store.set_verdict(first.id, video.id, *spans[0], "FN", "a turn it saw", "ana")
    store.set_verdict(first.id, video.id, *spans[0], "AG", "", "bo")
    store.set_verdict(first.id, video.id, *spans[-1], "FN", "", "ana")
    changed = list(PRED)
    changed[55] = "AT"  # the retrain labels the last span differently: its verdict does not carry
    second, _ = fake_run(store, data, video, labels=changed, seed=1)
    assert carry_verdicts(store, second.id, video.id) == (first.id, 1)
    kept = store.verdicts(second.id, video.id)
    assert [(v.start_frame, v.end_frame, v.verdict, v.author) for v in kept] == [(*spans[0], "AG", "bo")]
    assert [(v.author, v.verdict, v.note) for v in store.reviewer_verdicts(second.id, video.id)] == [
        ("ana", "FN", "a turn it saw"), ("bo", "AG", "")]
    assert flipped_spans(store, second.id, first.id, video.id) == [(55, 55)]
    assert carry_verdicts(store, second.id, video.id) == (first.id, 0)  # carried once
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        page.panels["review"].choose_run(review_text.run_option(second, True, video.name))
        assert page.wait_listeners() and page.review_run.id == second.id
        handle = page.panels["review"].handles.flipped
        assert handle.options == (f"1 · 55-55 · since run {first.id}",)
        page.panels["review"].choose_flipped(handle.options[0])  # what choosing it in the dropdown runs
        assert page.wait_listeners() and page.frame == 55
    finally:
        app.close()


def test_predictions_download_in_every_format(env) -> None:
    store, data, video = env
    run, _ = fake_run(store, data, video)
    app = start_app(store, data, video)
    try:
        page = open_page(app)
        panel = page.panels["review"]
        for option, fmt in review_text.PREDICTION_EXPORTS.items():
            panel.handles.predictions_format.value = option
            page.buttons["Download predictions"].value = True
            name, content = page.last_download
            assert name.endswith(f".run{run.id}.predictions" + {"csv": ".csv", "labelstudio": ".labelstudio.json",
                                                                  "cvat": ".cvat.json", "via": ".via.csv"}[fmt])
            text = content.decode("utf-8")
            if fmt == "csv":
                lines = text.splitlines()
                assert lines[0].startswith("frame,label,divergence_") and len(lines) == video.frame_count + 1
                assert [line.split(",")[1] for line in lines[1:]] == list(store.predictions(run.id, video.id).labels)
    finally:
        app.close()


def test_recent_keeps_the_newest_keys_and_makes_each_value_once() -> None:
    from server.web.review_data import Recent

    made: list[str] = []
    recent = Recent(2)

    def make(key: str):
        return lambda: made.append(key) or key.upper()

    assert [recent.get_or_make(k, make(k)) for k in ("a", "b", "a", "c", "b", "a")] == ["A", "B", "A", "C", "B", "A"]
    assert made == ["a", "b", "c", "a"]  # "a" made again only after "b" and "c" pushed it out
    recent.put("b", "bee")  # replaces, and is the newest: "a" goes first
    recent.put("d", "D")
    assert recent.get_or_make("b", make("b")) == "bee" and recent.get_or_make("a", make("a")) == "A"
    assert made == ["a", "b", "c", "a", "a"]


def test_the_jump_score_is_computed_once_per_labelling_across_anchor_revisions(monkeypatch) -> None:
    from server.web import review_data
    from store import Predictions

    n = 40
    rng = np.random.default_rng(0)
    z = rng.normal(size=(n, 4)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)  # a run's embeddings are unit vectors
    pred = np.r_[np.zeros(20, np.int64), np.ones(20, np.int64)]
    predictions = Predictions(12, 1, ("SR", "TR"), np.arange(n), np.array(["SR", "TR"])[pred], pred,
                              rng.random((n, 2)))
    run = Run(12, 1, "fast", {}, "done", None, "2026-12-15T03:40:00Z", None, "2026-12-15T03:44:59Z", None, None, 0, None)
    calls = []
    real = review_data.change_score
    monkeypatch.setattr(review_data, "change_score", lambda *a: calls.append(a[2]) or real(*a))
    inputs = review_data.ReviewInputs(predictions, z, None, None)
    first = review_data.build_review_data(predictions, run, [Anchor(0, "SR")], n, 1, z, None, None, inputs.labelling_cache)
    second = review_data.build_review_data(predictions, run, [Anchor(0, "SR"), Anchor(20, "TR")], n, 2, z, None, None,
                                           inputs.labelling_cache)
    assert first.jump_score(3) is second.jump_score(3)  # an anchor edit reuses the labelling's score
    first.suggestions(2, 1, 3), second.suggestions(2, 1, 3)
    assert calls == [3]
    second.jump_score(5)
    assert calls == [3, 5]  # another window is another score
    alone = review_data.build_review_data(predictions, run, [Anchor(0, "SR")], n, 1, z, None, None)
    assert alone.jump_score(3) is not first.jump_score(3)  # without the labelling's cache: its own
    np.testing.assert_array_equal(alone.jump_score(3), first.jump_score(3))
