"""Real footage end to end: ingest, play in the annotator, take anchors, train, predict, estimate a
track, label online. Skipped with a message when ../shared/data (or $SCENEMARK_SHARED_DATA) is absent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from annotator.core.anchors import Anchor
from server.cli import main
from server.runs import pipeline
from server.runs.ingest import estimate_trajectory_for, ingest
from server.runs.paths import DataDir
from server.web.app import AnnotatorApp
from store import open_store
from tests.test_framecache import shared_data_dir

pytestmark = [pytest.mark.realdata, pytest.mark.slow]


@pytest.fixture(scope="module")
def shared() -> Path:
    data = shared_data_dir()
    if not (data / "metadrive" / "md_dev.mp4").exists() or not (data / "dad").is_dir():
        pytest.skip(f"shared real footage not found at {data} (set SCENEMARK_SHARED_DATA to its folder)")
    return data


def test_dashcam_and_image_folder_train_predict_and_review(shared: Path, tmp_path: Path) -> None:
    data = DataDir(tmp_path / "scenemark.db")
    with open_store(data.db) as store:
        md = ingest(store, data, shared / "metadrive" / "md_dev.mp4", anchors=shared / "metadrive" / "md_dev_anchors.json")
        assert (md.video.frame_count, md.anchors_imported) == (711, 13)
        dad = ingest(store, data, shared / "dad" / "dad_000493.mp4")
        boston = ingest(store, data, shared / "nuscenes" / "nuscenes_boston_a", fps=2)
        assert (dad.video.frame_count, boston.video.frame_count) == (100, 100)

        # Play and annotate the dashcam clip in the annotator (the page's own action methods).
        app = AnnotatorApp.start(store, data, dad.video, dad.cache, port=0, per_client=False)
        try:
            session = app.open_session(app.server.gui, None)
            for frame, code in ((0, "SR"), (40, "AT"), (75, "TR")):
                session.seek(frame)
                assert session.wait_shown() and session.shown_frame == frame
                session.panels["anchors"].drop_anchor(code)
        finally:
            app.close()
        assert store.anchors(dad.video.id) == [Anchor(0, "SR"), Anchor(40, "AT"), Anchor(75, "TR")]

        # Train briefly on the MetaDrive drive, then label the dashcam clip and the image folder.
        config = pipeline.train_config_for("fast", md.video.fps, steps=3)
        run = pipeline.create_training_run(store, md.video, "fast", config, pipeline.ProfileConfig())
        outcome = pipeline.execute_run(store, data, run.id)
        assert outcome.run.status == "done"
        for video in (dad.video, boston.video):
            labels = pipeline.predict_video(store, data, run.id, video.id)
            assert labels.shape == (video.frame_count,) and labels.min() >= 0
        report = pipeline.report(store, data, run.id, dad.video.id)
        assert report["table_one"]["tp_pct"] is not None

        # No GPS on the dashcam clip: a visual-odometry track, scale unknown.
        points, notes = estimate_trajectory_for(store, data, dad.video)
        assert points == 100 and "scale" in notes[0].lower()
        assert np.isfinite(store.trajectory(dad.video.id).x).all()


def test_real_clip_online_prediction_matches_offline(shared: Path, tmp_path: Path, capsys) -> None:
    db = tmp_path / "scenemark.db"
    md = shared / "metadrive"
    assert main(["ingest", str(md / "md_dev.mp4"), "--anchors", str(md / "md_dev_anchors.json"), "--db", str(db)]) == 0
    assert main(["train", "1", "--steps", "2", "--db", str(db)]) == 0
    run_id = int(capsys.readouterr().out.split()[-1])
    clip = shared / "udacity" / "test_video.mp4"
    assert main(["ingest", str(clip), "--db", str(db)]) == 0
    assert main(["predict", str(run_id), "2", "--db", str(db)]) == 0
    capsys.readouterr()
    assert main(["predict", str(run_id), str(clip), "--online", "--json", "--db", str(db)]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    with open_store(db) as store:
        offline = list(store.predictions(run_id, 2).labels)
    assert len(rows) == 38 and [r["label"] for r in rows] == offline
