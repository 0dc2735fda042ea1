"""Two browsers editing at once, and the UI and a training worker writing the same file at once.

The outcome rules (docs in README, "Several browsers"): SQLite serialises every action (each one
``BEGIN IMMEDIATE`` transaction), so for two actions on the same anchor the one committed last
wins; a relabel or delete aimed at an anchor the other browser removed fails with a message and
changes nothing; undo reverts the video's most recent committed edit, whoever made it. Never two
anchors on one frame, and every page shows the store's state once the actions are done.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from annotator.core.anchors import Anchor
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from server.web.app import AnnotatorApp
from store import open_store
from tests.test_video import write_barcode_video

N = 60


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    return write_barcode_video(tmp_path_factory.mktemp("clip") / "clip.mp4", N)


@pytest.fixture
def two(clip, tmp_path):
    data = DataDir(tmp_path / "scenemark.db")
    store = open_store(data.db)
    result = ingest(store, data, clip)
    app = AnnotatorApp.start(store, data, result.video, result.cache, port=0, per_client=False, poll_interval_s=0.1)
    a = app.open_session(app.server.gui, None)
    b = app.open_session(app.server.gui, None)
    yield app, a, b
    app.close()
    store.close()


def at_once(*actions) -> list[BaseException | None]:
    """Run the actions in threads released together; the exception each raised (or None)."""
    barrier = threading.Barrier(len(actions))
    errors: list[BaseException | None] = [None] * len(actions)

    def run(i: int) -> None:
        barrier.wait()
        try:
            actions[i]()
        except BaseException as exc:  # noqa: BLE001 - reported to the test
            errors[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(actions))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    return errors


def converged(app, *sessions) -> bool:
    want = tuple(app.store.anchors(app.video.id))
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        if all(tuple(s.snapshot.anchors) == want for s in sessions):
            return True
        time.sleep(0.02)
    return False


def test_same_frame_different_labels_last_commit_wins(two) -> None:
    app, a, b = two
    for round_ in range(20):
        frame = 10 + round_
        a.seek(frame)
        b.seek(frame)
        assert at_once(lambda: a.panels["anchors"].drop_anchor("SR"), lambda: b.panels["anchors"].drop_anchor("TR")) == [None, None]
        anchors = [x for x in app.store.anchors(app.video.id) if x.frame == frame]
        assert len(anchors) == 1  # never two anchors on a frame
        history = [h for h in app.store.history(app.video.id) if h.action in ("add", "relabel")][-2:]
        assert [h.action for h in history] == ["add", "relabel"]
        # The label is the one of the later commit: the relabel's, which set the other browser's label.
        assert {history[0].label_after, history[1].label_after} == {"SR", "TR"}
        assert anchors[0].label == history[1].label_after
    assert converged(app, a, b)


def test_delete_versus_relabel(two) -> None:
    app, a, b = two
    video = app.video.id
    app.store.set_anchor(video, 5, "SR", "x")
    app.store.set_anchor(video, 30, "SR", "x")
    app.publish()
    # Delete first, then a stale relabel from the other browser: refused, the anchor stays deleted.
    a.seek(5)
    b.seek(5)
    a.panels["anchors"].delete_at_or_before()
    with pytest.raises(ValueError, match="no anchor at frame 5"):
        app.store.relabel_anchor(video, 5, "AT", "b")
    assert [x.frame for x in app.store.anchors(video)] == [30]
    # At once on frame 30: either order leaves at most one anchor and both pages agree.
    a.seek(30)
    b.seek(30)
    errors = at_once(a.panels["anchors"].delete_at_or_before, lambda: app.store.relabel_anchor(video, 30, "AT", "b"))
    # Delete first: the relabel fails ("no anchor at frame 30"). Relabel first: the delete removes
    # the relabelled anchor. Either way the delete succeeds and no anchor is left.
    assert errors[0] is None
    assert errors[1] is None or "no anchor at frame 30" in str(errors[1])
    assert app.store.anchors(video) == []
    assert converged(app, a, b)


def test_undo_in_one_while_the_other_adds(two) -> None:
    app, a, b = two
    video = app.video.id
    a.seek(3)
    a.panels["anchors"].drop_anchor("SR")
    b.seek(40)
    assert at_once(a.panels["anchors"].undo, lambda: b.panels["anchors"].drop_anchor("AT")) == [None, None]
    anchors = app.store.anchors(video)
    # Undo reverts the most recent edit committed before it: either A's add (B's anchor stays) or,
    # when B committed first, B's add (A's anchor stays). Never both gone, never a duplicate.
    assert anchors in ([Anchor(40, "AT")], [Anchor(3, "SR")])
    assert converged(app, a, b)


WORKER = """
import sys, time
from store import open_store
db, job = sys.argv[1], int(sys.argv[2])
with open_store(db) as s:
    for i in range(300):
        s.update_job_progress(job, stage="training", step=i, total=300, loss=1.0 / (i + 1), eta_s=1.0, now=time.time())
        s.job_heartbeat(job, now=time.time())
print("worker done")
"""


def test_ui_and_training_worker_write_at_once_without_locking_errors(two, tmp_path) -> None:
    app, a, _ = two
    job = app.store.create_training_job(app.video.id, "fast", {"steps": 300})
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    worker = subprocess.Popen([sys.executable, str(script), str(app.store.path), str(job.id)],
                              cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env={"PYTHONPATH": str(Path(__file__).resolve().parents[1]), "PATH": "/usr/bin:/bin"})
    written = 0
    while worker.poll() is None and written < 2000:
        frame = written % N
        a.seek(frame)
        a.panels["anchors"].drop_anchor("SR" if written % 2 else "TR")  # raises on any store error, "database is locked" included
        written += 1
    out, err = worker.communicate(timeout=120)
    assert worker.returncode == 0, err
    assert "worker done" in out and "locked" not in err
    assert app.store.get_job(job.id).step == 299
    assert written > 0
