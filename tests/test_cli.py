"""The scenemark CLI end to end on small generated videos (ingest, list, anchors export/import)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from annotator.core.anchors import Anchor
from annotator.media.videowrite import write_h264
from server.cli import build_parser, main
from store import open_store


def make_video(path: Path, n: int = 40, fps: float = 10.0) -> Path:
    frames = (np.full((64, 96, 3), (i * 6) % 256, np.uint8) for i in range(n))
    write_h264(path, frames, fps, gop=250)
    return path


@pytest.fixture
def env(tmp_path: Path):
    video = make_video(tmp_path / "clip.mp4")
    db = tmp_path / "data" / "scenemark.db"
    return video, db, tmp_path


def run(*argv: str) -> int:
    return main(list(argv))


def test_ingest_lists_and_is_idempotent(env, capsys) -> None:
    video, db, _ = env
    assert run("ingest", str(video), "--db", str(db)) == 0
    out = capsys.readouterr().out
    assert "40 frames at 10 fps" in out and "cache built" in out
    assert run("ingest", str(video), "--db", str(db)) == 0
    assert "cache reused" in capsys.readouterr().out
    assert run("videos", "--json", "--db", str(db)) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [(v["name"], v["frames"], v["fps"]) for v in listed] == [("clip.mp4", 40, 10.0)]


def test_anchor_csv_import_then_json_export_round_trip(env, capsys) -> None:
    video, db, tmp = env
    run("ingest", str(video), "--db", str(db))
    csv_file = tmp / "a.csv"
    csv_file.write_text("frame,label\n0,SR\n12,TR\n30,AT\n")
    assert run("anchors", "import", "clip.mp4", str(csv_file), "--db", str(db)) == 0
    capsys.readouterr()
    assert run("anchors", "export", "clip.mp4", "--db", str(db)) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "scenemark.anchors" and doc["video"]["frames"] == 40
    assert doc["anchors"] == [{"frame": 0, "label": "SR"}, {"frame": 12, "label": "TR"}, {"frame": 30, "label": "AT"}]
    out_json = tmp / "out.json"
    assert run("anchors", "export", "1", "-o", str(out_json), "--db", str(db)) == 0
    # Re-importing the exported file (fingerprint checked) changes nothing.
    assert run("anchors", "import", "1", str(out_json), "--db", str(db)) == 0
    assert run("anchors", "export", "1", "--format", "csv", "--db", str(db)) == 0
    assert capsys.readouterr().out.endswith("frame,label\n0,SR\n12,TR\n30,AT\n")


def test_a_recorders_pairs_file_ingests_as_it_is_and_names_what_it_skipped(env, capsys) -> None:
    video, db, tmp = env
    pairs = tmp / "clip_anchors.json"
    pairs.write_text(json.dumps({"video": "clip.mp4", "frames": 40, "fps": 10, "seed": 101,
                                 "anchors": [[0, "SR"], [30, "AT"], [12, "TR"]]}))
    assert run("ingest", str(video), "--anchors", str(pairs), "--db", str(db)) == 0
    assert "skipped the writer's own keys: fps, seed, video" in capsys.readouterr().out
    with open_store(db) as store:
        assert store.anchors(1) == [Anchor(0, "SR"), Anchor(12, "TR"), Anchor(30, "AT")]
    pairs.write_text(json.dumps({"frames": 41, "anchors": [[0, "TR"]]}))
    assert run("anchors", "import", "1", str(pairs), "--format", "pairs", "--db", str(db)) == 1
    assert "frames: found 41; expected 40" in capsys.readouterr().err
    with open_store(db) as store:  # the refused file changed nothing
        assert store.anchors(1) == [Anchor(0, "SR"), Anchor(12, "TR"), Anchor(30, "AT")]


def test_bad_anchor_file_is_one_line_error_and_writes_nothing(env, capsys) -> None:
    video, db, tmp = env
    run("ingest", str(video), "--db", str(db))
    good = tmp / "good.csv"
    good.write_text("frame,label\n0,SR\n20,TR\n")
    run("anchors", "import", "1", str(good), "--db", str(db))
    bad = tmp / "bad.csv"
    bad.write_text("frame,label\n0,SR\n45,TR\n5,XX\n")
    capsys.readouterr()
    assert run("anchors", "import", "1", str(bad), "--db", str(db)) == 1
    err = capsys.readouterr().err
    assert err.startswith("scenemark: error:") and "bad.csv" in err and "line 3" in err and "line 4" in err
    with open_store(db) as s:
        assert s.anchors(1) == [Anchor(0, "SR"), Anchor(20, "TR")]


def test_ingest_with_bad_trajectory_stores_nothing(env, capsys) -> None:
    video, db, tmp = env
    traj = tmp / "t.csv"
    traj.write_text("frame,x,y\n0,0,0\n1,nan,2\n")
    assert run("ingest", str(video), "--trajectory", str(traj), "--db", str(db)) == 1
    assert "t.csv" in capsys.readouterr().err
    with open_store(db) as s:
        assert s.list_videos() == []


def test_ingest_with_trajectory_and_anchors(env, capsys) -> None:
    video, db, tmp = env
    traj = tmp / "t.csv"
    traj.write_text("frame,x,y\n" + "".join(f"{i},{i * 0.5},0\n" for i in range(40)))
    anchors = tmp / "a.csv"
    anchors.write_text("frame,label\n0,SR\n25,AT\n")
    assert run("ingest", str(video), "--trajectory", str(traj), "--anchors", str(anchors), "--db", str(db)) == 0
    out = capsys.readouterr().out
    assert "trajectory: 40 points" in out and "anchors: 2" in out
    with open_store(db) as s:
        t = s.trajectory(1)
        assert t is not None and len(t.frames) == 40 and float(t.x[-1]) == 19.5


def test_missing_and_non_video_inputs_fail_clearly(env, capsys) -> None:
    _, db, tmp = env
    assert run("ingest", str(tmp / "nope.mp4"), "--db", str(db)) == 1
    assert "nope.mp4" in capsys.readouterr().err
    fake = tmp / "notes.mp4"
    fake.write_text("this is not a video")
    assert run("ingest", str(fake), "--db", str(db)) == 1
    assert "notes.mp4" in capsys.readouterr().err
    assert run("anchors", "export", "7", "--db", str(db)) == 1
    assert "ingest it first" in capsys.readouterr().err


@pytest.fixture
def served(monkeypatch):
    """Replace the blocking serve loop: record each app the CLI started (and its page state), then close it."""
    import server.web.app

    apps: list[dict] = []

    def serve_once(app, stop=None) -> None:
        session = app.open_session(app.server.gui, None)  # what a browser would get
        apps.append({"url": app.url, "video": app.video.name, "anchors": [(a.frame, a.label) for a in session.snapshot.anchors],
                     "frames": app.cache.n_frames, "status": session.status})
        app.close()

    monkeypatch.setattr(server.web.app, "serve_forever", serve_once)
    return apps


def test_serve_ingests_a_new_video_then_serves_it_by_id(env, served, capsys) -> None:
    video, db, _ = env
    assert run("serve", str(video), "--db", str(db), "--port", "0") == 0
    out = capsys.readouterr().out
    assert "video 1: clip.mp4, 40 frames; annotator at http://localhost:" in out
    assert served[0]["url"].startswith("http://localhost:") and served[0]["frames"] == 40
    assert served[0]["status"] == "scenemark ready: clip.mp4, 40 frames at 10 fps"
    assert run("serve", "1", "--db", str(db), "--port", "0") == 0  # stored: no second ingest
    with open_store(db) as store:
        assert len(store.list_videos()) == 1
    assert run("serve", "no-such-video", "--db", str(db)) == 1
    assert "no-such-video: expected a stored video id, name or path" in capsys.readouterr().err


def test_serve_refuses_a_remote_host_without_allow_remote(env, served, capsys) -> None:
    video, db, _ = env
    assert run("serve", str(video), "--db", str(db), "--host", "0.0.0.0") == 1
    err = capsys.readouterr().err
    assert "--host 0.0.0.0: expected a loopback address" in err and "--allow-remote" in err
    assert served == [] and not db.exists()  # refused before anything was opened


def test_demo_opens_part_one_with_its_anchors(tmp_path, served, capsys) -> None:
    db = tmp_path / "data" / "scenemark.db"
    assert run("demo", "--db", str(db), "--minutes", "0.1", "--port", "0") == 0
    assert "demo ready:" in capsys.readouterr().out
    assert served[0]["video"] == "part1.mp4" and served[0]["anchors"]
    assert run("demo", "--db", str(db), "--minutes", "0.1", "--no-serve") == 0
    assert len(served) == 1


@pytest.mark.parametrize("fmt", ["labelstudio", "cvat", "via"])
def test_other_tools_formats_round_trip_through_the_cli(env, capsys, fmt) -> None:
    video, db, tmp = env
    run("ingest", str(video), "--db", str(db))
    (tmp / "a.csv").write_text("frame,label\n0,SR\n7,TR\n8,AT\n39,SR\n")
    run("anchors", "import", "1", str(tmp / "a.csv"), "--db", str(db))
    exported = tmp / f"a.{fmt}"
    assert run("anchors", "export", "1", "--format", fmt, "-o", str(exported), "--db", str(db)) == 0
    (tmp / "b.csv").write_text("frame,label\n0,AT\n")
    run("anchors", "import", "1", str(tmp / "b.csv"), "--db", str(db))
    capsys.readouterr()
    assert run("anchors", "import", "1", str(exported), "--db", str(db)) == 0  # format detected
    assert f"({fmt})" in capsys.readouterr().out
    with open_store(db) as store:
        assert store.anchors(1) == [Anchor(0, "SR"), Anchor(7, "TR"), Anchor(8, "AT"), Anchor(39, "SR")]


def test_labelstudio_export_writes_its_labeling_config(env, capsys) -> None:
    video, db, tmp = env
    run("ingest", str(video), "--db", str(db))
    config = tmp / "config.xml"
    assert run("anchors", "export", "1", "--format", "labelstudio", "--labelstudio-config", str(config), "--db", str(db)) == 0
    assert "<TimelineLabels" in config.read_text() and 'value="SR"' in config.read_text()


def test_predictions_export_needs_predictions_then_writes_csv(env, capsys) -> None:
    video, db, tmp = env
    run("ingest", str(video), "--db", str(db))
    with open_store(db) as store:
        r = store.create_run(1, "fast", {"steps": 1})
        store.update_run(r.id, status="running")
        store.update_run(r.id, status="done")
    assert run("predictions", "export", str(r.id), "1", "--db", str(db)) == 1
    assert "has no predictions" in capsys.readouterr().err
    with open_store(db) as store:
        labels = np.r_[np.zeros(20, int), np.ones(20, int)]
        store.put_predictions(r.id, 1, labels, np.tile([0.25, 0.5], (40, 1)), codes=["SR", "TR"])
    assert run("predictions", "export", str(r.id), "1", "--db", str(db)) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "frame,label,divergence_SR,divergence_TR"
    assert lines[1].startswith("0,SR,0.25") and lines[-1].startswith("39,TR,") and len(lines) == 41
    assert run("predictions", "export", str(r.id), "1", "--format", "labelstudio", "--db", str(db)) == 0
    doc = json.loads(capsys.readouterr().out)
    ranges = [(x["value"]["ranges"][0]["start"], x["value"]["ranges"][0]["end"]) for x in doc[0]["predictions"][0]["result"]]
    assert ranges == [(1, 20), (21, 40)]  # Label Studio frames are 1-based, inclusive


def ingest_with_three_anchors(env) -> None:
    video, db, tmp = env
    run("ingest", str(video), "--db", str(db))
    (tmp / "a.csv").write_text("frame,label\n0,SR\n12,TR\n25,AT\n")
    run("anchors", "import", "1", str(tmp / "a.csv"), "--db", str(db))


def test_online_prediction_prints_each_frame_with_its_latency(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)
    assert run("train", "1", "--steps", "2", "--db", str(db)) == 0
    run_id = int(capsys.readouterr().out.split()[-1])
    assert run("predict", str(run_id), "1", "--db", str(db)) == 0
    capsys.readouterr()
    assert run("predict", str(run_id), str(video), "--online", "--json", "--db", str(db)) == 0
    captured = capsys.readouterr()
    rows = [json.loads(line) for line in captured.out.splitlines()]
    assert [r["frame"] for r in rows] == list(range(40))
    assert all(r["label"] in ("SR", "TR", "AT") and r["latency_ms"] > 0 for r in rows)
    assert "40 frames online at" in captured.err
    # Online labels are the offline ones (same decode path, same model, same rule and smoothing).
    with open_store(db) as store:
        offline = list(store.predictions(run_id, 1).labels)
    assert [r["label"] for r in rows] == offline
    assert run("predict", str(run_id), str(video), "--online", "--json", "--max-frames", "6", "--db", str(db)) == 0
    assert len(capsys.readouterr().out.splitlines()) == 6
    assert run("predict", str(run_id), str(tmp / "missing.mp4"), "--online", "--db", str(db)) == 1
    assert "missing.mp4" in capsys.readouterr().err


def test_online_prediction_of_a_transfer_run_labels_every_frame_as_a_stream(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)
    assert run("train", "1", "--preset", "transfer", "--db", str(db)) == 0
    run_id = int(capsys.readouterr().out.split()[-1])
    assert run("predict", str(run_id), str(video), "--online", "--json", "--db", str(db)) == 0
    captured = capsys.readouterr()
    rows = [json.loads(line) for line in captured.out.splitlines()]
    assert [r["frame"] for r in rows] == list(range(40))
    assert all(r["label"] in ("SR", "TR", "AT") for r in rows)
    assert "40 frames online at" in captured.err
    with open_store(db) as store:
        offline = list(store.predictions(run_id, 1).labels)
    # Running statistics instead of the whole video's: most labels agree (docs/method.md 5d).
    assert np.mean([r["label"] == o for r, o in zip(rows, offline)]) >= 0.5


def test_train_takes_the_labelling_rule_and_smoothing(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)
    assert run("train", "1", "--steps", "2", "--db", str(db)) == 0
    assert run("train", "1", "--steps", "2", "--rule", "ds_scp", "--smooth", "0", "--db", str(db)) == 0
    err = capsys.readouterr().err
    assert "labelling by centroid smoothed over 2 s" in err and "labelling by ds_scp," not in err
    assert "preset auto: fast (SCENEMARK_PRESET=fast)" in err  # the default says what it chose (tests/conftest.py)
    with open_store(db) as store:
        fast, paper_rule = (store.get_run(i).config["profile"] for i in (1, 2))
    assert (fast["rule"], fast["smooth_seconds"], fast["mirror_average"]) == ("centroid", 2.0, True)
    assert (paper_rule["rule"], paper_rule["smooth_seconds"]) == ("ds_scp", 0.0)
    with pytest.raises(SystemExit):  # argparse refuses it, naming the choices
        run("train", "1", "--rule", "knn", "--db", str(db))
    assert "invalid choice: 'knn'" in capsys.readouterr().err


def test_train_sets_any_config_field_and_names_the_fields_of_a_wrong_one(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)
    assert run("train", "1", "--steps", "2", "--set", "lr=0.0005", "--set", "n_negatives=4", "--db", str(db)) == 0
    with open_store(db) as store:
        train = store.get_run(1).config["train"]
        runs_before = len(store.list_runs(1))
    assert (train["lr"], train["n_negatives"], train["steps"]) == (0.0005, 4, 2)
    capsys.readouterr()
    assert run("train", "1", "--preset", "transfer", "--set", "steps=5", "--db", str(db)) == 1
    err = capsys.readouterr().err
    assert "--set 'steps=5': the transfer preset has no option 'steps'; it has ahead_weight, components, gate_max_lag_s, motion_gate" in err
    assert run("train", "1", "--set", "lr=fast", "--db", str(db)) == 1
    assert "--set 'lr=fast': lr expects a number" in capsys.readouterr().err
    assert run("train", "1", "--set", "lr", "--db", str(db)) == 1
    assert "--set 'lr': expected FIELD=VALUE" in capsys.readouterr().err
    with open_store(db) as store:
        assert len(store.list_runs(1)) == runs_before  # a refused setting creates no run


def test_trajectory_estimate_by_visual_odometry_keeps_an_imported_track(env, capsys) -> None:
    video, db, tmp = env
    assert run("ingest", str(video), "--estimate-trajectory", "--db", str(db)) == 0
    assert "40 points estimated by visual odometry" in capsys.readouterr().out
    with open_store(db) as store:
        track = store.trajectory(1)
        assert track.source == "vo" and len(track.frames) == 40 and np.isfinite(track.x).all()
    assert run("trajectory", "estimate", "1", "--step", "2", "--db", str(db)) == 0  # an estimate is replaced
    (tmp / "t.csv").write_text("frame,x,y\n" + "".join(f"{k},{k},0\n" for k in range(40)))
    assert run("ingest", str(video), "--trajectory", str(tmp / "t.csv"), "--db", str(db)) == 0
    capsys.readouterr()
    assert run("trajectory", "estimate", "1", "--db", str(db)) == 1
    assert "already has a xy trajectory" in capsys.readouterr().err
    assert run("trajectory", "estimate", "1", "--replace", "--db", str(db)) == 0


@pytest.mark.parametrize("error", [ValueError("a shape bug"), RuntimeError("a torch bug"), OSError(28, "No space left on device")])
def test_an_error_that_is_not_the_users_shows_its_traceback(env, monkeypatch, capsys, error) -> None:
    """Only a UserError is reported as "scenemark: error: ..."; a bug (even a ValueError or an OSError
    from inside the work) propagates, so it is never shown as if the input were wrong."""
    import server.cli

    video, db, _ = env

    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr(server.cli, "ingest", broken)
    with pytest.raises(type(error), match=str(error.args[-1])):
        run("ingest", str(video), "--db", str(db))
    assert "scenemark: error" not in capsys.readouterr().err


def test_paths_named_on_the_command_line_fail_as_one_line_with_the_os_message(env, capsys) -> None:
    video, db, tmp = env
    missing = tmp / "no-such-folder" / "out.json"
    assert run("ingest", str(video), "--trajectory", str(tmp / "gone.csv"), "--db", str(db)) == 1
    assert capsys.readouterr().err.endswith(f"scenemark: error: [Errno 2] No such file or directory: '{tmp / 'gone.csv'}'\n")
    run("ingest", str(video), "--db", str(db))
    capsys.readouterr()
    assert run("anchors", "export", "1", "-o", str(missing), "--db", str(db)) == 1
    assert capsys.readouterr().err == f"scenemark: error: [Errno 2] No such file or directory: '{missing}'\n"
    (tmp / "a-file").write_text("")
    assert run("videos", "--db", str(tmp / "a-file" / "scenemark.db")) == 1
    assert capsys.readouterr().err == f"scenemark: error: [Errno 17] File exists: '{tmp / 'a-file'}'\n"


def test_the_report_says_how_sure_the_run_is_and_how_much_of_the_mismatch_the_least_sure_frames_hold() -> None:
    from server.cli import confidence_lines

    found = {"mean": 0.8123, "reference_frames": 100, "mismatch_auroc": 0.7312, "calibration_error": 0.05,
             "calibration": {"weights": [2.0, 1.0], "bias": 0.1, "held_out_frames": 640, "held_out_accuracy": 0.861, "folds": 5},
             "mismatches_found": {"0.1": {"doubt": 0.2, "frame_order": 0.1}, "0.2": {"doubt": 0.35, "frame_order": 0.2},
                                  "0.5": {"doubt": 0.8, "frame_order": 0.5}}}
    assert confidence_lines(found) == [
        "  confidence: mean 81% (calibrated on 640 frames of the training video, each labelled with its anchor segment "
        "left out: 86% right)",
        "  the 20 % least sure frames hold 35% of the mismatches with the reference (the first 20 % in frame order: 20%); "
        "AUROC 0.73",
    ]
    assert confidence_lines(None)[0].startswith("  confidence: none stored")


def test_train_on_several_videos_pools_their_anchors_and_labels_each_one(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)
    second = make_video(tmp / "second.mp4", n=30)
    third = make_video(tmp / "third.mp4", n=20)
    for path in (second, third):
        assert run("ingest", str(path), "--db", str(db)) == 0
    (tmp / "b.csv").write_text("frame,label\n0,TR\n15,SR\n")
    assert run("anchors", "import", "2", str(tmp / "b.csv"), "--db", str(db)) == 0
    capsys.readouterr()
    # Video 3 has no anchors: it trains nothing, and is labelled by the run.
    assert run("train", "1", "2", "3", "--preset", "transfer", "--db", str(db)) == 0
    captured = capsys.readouterr()
    run_id = int(captured.out.split()[-1])
    assert "training transfer preset on 2 videos (1 clip.mp4, 2 second.mp4)" in captured.err
    assert "video 3 (third.mp4) has no anchors: not trained on" in captured.err
    with open_store(db) as store:
        trained = store.get_run(run_id)
        assert trained.training_videos == (1, 2) and store.predicted_videos(run_id) == [1, 2, 3]
        assert set(trained.metrics["training_videos"]) == {"1", "2"}
        assert len(store.predictions(run_id, 3).labels) == 20
    assert run("train", "--all-anchored", "--preset", "transfer", "--db", str(db)) == 0
    with open_store(db) as store:
        assert store.get_run(int(capsys.readouterr().out.split()[-1])).training_videos == (1, 2)
    # An encoder trains on both too: windows from each video, negatives from its own.
    assert run("train", "1", "2", "--preset", "fast", "--steps", "2", "--db", str(db)) == 0
    with open_store(db) as store:
        fast = store.get_run(int(capsys.readouterr().out.split()[-1]))
        assert (fast.preset, fast.training_videos, store.predicted_videos(fast.id)) == ("fast", (1, 2), [1, 2])
    assert run("train", "1", "1", "--db", str(db)) == 1
    assert "video 1 (clip.mp4) is named twice" in capsys.readouterr().err
    assert run("train", "1", "--all-anchored", "--db", str(db)) == 1
    assert "give videos or --all-anchored, not both" in capsys.readouterr().err
    assert run("train", "--db", str(db)) == 1
    assert "name a video" in capsys.readouterr().err
    with open_store(db) as store:
        assert len(store.list_runs()) == 3  # the refused calls queued nothing


def test_label_labels_every_drive_of_a_folder_and_skips_one_that_cannot_be_decoded(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)
    assert run("train", "1", "--preset", "transfer", "--db", str(db)) == 0
    run_id = int(capsys.readouterr().out.split()[-1])
    fleet = tmp / "fleet"
    (fleet / "day2" / "cam").mkdir(parents=True)
    make_video(fleet / "a.mp4", n=25)
    (fleet / "b.mp4").write_bytes(b"not a video")
    (fleet / "notes.csv").write_text("not a drive\n")  # neither a video nor an image: not listed
    for i in range(12):  # an image folder is one drive
        cv2.imwrite(str(fleet / "day2" / "cam" / f"{i:03d}.png"), np.full((48, 64, 3), 20 * i, np.uint8))
    assert run("label", str(run_id), str(fleet), str(video), "--db", str(db)) == 1
    captured = capsys.readouterr()
    assert "video 2 (a.mp4): 25 frames labelled: " in captured.out
    assert "video 3 (cam): 12 frames labelled: " in captured.out
    assert "video 1 (clip.mp4): 40 frames labelled: " in captured.out  # already stored: labelled, not ingested again
    assert "1 of 4 drives not labelled" in captured.err and "b.mp4" in captured.err
    with open_store(db) as store:
        assert sorted(store.predicted_videos(run_id)) == [1, 2, 3]
        assert [v.name for v in store.list_videos()] == ["clip.mp4", "a.mp4", "cam"]  # the broken file left nothing
    assert run("label", "99", str(video), "--db", str(db)) == 1
    assert "unknown run id 99" in capsys.readouterr().err
    assert run("label", str(run_id), str(tmp / "fleet" / "day2" / "nothing"), "--db", str(db)) == 1


def test_agreement_compares_two_anchor_sets_and_stores_a_merge_as_one_undo_step(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)  # stored: 0 SR, 12 TR, 25 AT (40 frames at 10 fps)
    (tmp / "bo.csv").write_text("frame,label\n0,SR\n14,TR\n30,SR\n")
    capsys.readouterr()
    assert run("agreement", "1", "stored", str(tmp / "bo.csv"), "--json", "--db", str(db)) == 0
    doc = json.loads(capsys.readouterr().out)
    # Frames 12-13: TR / SR; 25-29: AT / TR; 30-39: AT / SR. Boundaries 12~14 and 25~30 match within 5 frames.
    assert doc["disagreement_spans"] == [[12, 13, "TR", "SR"], [25, 29, "AT", "TR"], [30, 39, "AT", "SR"]]
    assert doc["frames_compared"] == 40 and doc["observed"] == pytest.approx(23 / 40)
    assert doc["boundaries"]["matched"] == 2 and doc["boundaries"]["tolerance_frames"] == 5
    assert run("agreement", "1", "stored", str(tmp / "bo.csv"), "--take-b", "25:39", "--write", "--author", "ana",
               "--db", str(db)) == 0
    out = capsys.readouterr().out
    assert "Cohen's kappa" in out and "merged: 3 anchors, stored as the video's anchors" in out
    with open_store(db) as store:
        assert [(a.frame, a.label) for a in store.anchors(1)] == [(0, "SR"), (12, "TR"), (30, "SR")]
        store.undo(1, "ana")
        assert [(a.frame, a.label) for a in store.anchors(1)] == [(0, "SR"), (12, "TR"), (25, "AT")]
    assert run("agreement", "1", "stored", str(tmp / "bo.csv"), "--take-b", "5:99", "--db", str(db)) == 1
    assert "expected START:END with 0 <= START <= END < 40" in capsys.readouterr().err
    assert run("agreement", "1", "stored", str(tmp / "missing.csv"), "--db", str(db)) == 1
    capsys.readouterr()
    # Each annotator's own set, kept beside the stored anchors, compared by name and made the reference.
    assert run("anchors", "save-set", "1", "--author", "ana", "--db", str(db)) == 0
    assert run("anchors", "save-set", "1", "--author", "bo", "--file", str(tmp / "bo.csv"), "--db", str(db)) == 0
    assert run("anchors", "sets", "1", "--db", str(db)) == 0
    assert [line.split("\t")[:2] for line in capsys.readouterr().out.splitlines()[-2:]] == [["ana", "3 anchors"],
                                                                                           ["bo", "3 anchors"]]
    assert run("agreement", "1", "set:ana", "set:bo", "--json", "--db", str(db)) == 0
    assert json.loads(capsys.readouterr().out)["disagreement_spans"] == doc["disagreement_spans"]
    assert run("agreement", "1", "set:ana", "set:cy", "--db", str(db)) == 1
    assert "video 1 has no anchor set by 'cy'; its sets: ana, bo" in capsys.readouterr().err
    assert run("anchors", "use-set", "1", "bo", "--db", str(db)) == 0
    with open_store(db) as store:
        assert [(a.frame, a.label) for a in store.anchors(1)] == [(0, "SR"), (14, "TR"), (30, "SR")]


def test_verdicts_lists_each_reviewers_verdicts_and_their_agreement(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)
    with open_store(db) as store:
        run_id = store.create_run(1, "fast", {}).id
        store.set_verdict(run_id, 1, 2, 4, "FN", "", "ana")
        store.set_verdict(run_id, 1, 2, 4, "AG", "", "bo")
        store.set_verdict(run_id, 1, 8, 9, "FN", "", "bo")
    capsys.readouterr()
    assert run("verdicts", str(run_id), "1", "--db", str(db)) == 0
    out = capsys.readouterr().out
    assert "ana: 1 spans judged, FN 1, AG 0" in out and "bo: 2 spans judged, FN 1, AG 1" in out
    assert "ana / bo: 1 spans judged by both, 0 alike" in out and "2..4: FN / AG" in out
    assert run("verdicts", str(run_id), "1", "--json", "--db", str(db)) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["reviewers"]["bo"] == [[2, 4, "AG"], [8, 9, "FN"]] and doc["agreement"]["ana / bo"]["only_b"] == 1


def test_a_new_drive_is_pre_annotated_from_a_runs_labels_in_one_undo_step(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)
    second = make_video(tmp / "second.mp4", n=30)
    assert run("ingest", str(second), "--db", str(db)) == 0
    with open_store(db) as store:
        run_id = store.create_run(1, "fast", {}).id
        # A run's labels of video 2: SR 0-9, one stray TR frame, SR to 19, AT 20-29 (10 fps: 1 s is 10 frames).
        labels = [0] * 10 + [1] + [0] * 9 + [2] * 10
        store.put_predictions(run_id, 2, labels, [[0.0, 0.0, 0.0]] * 30, codes=["SR", "TR", "AT"])
    capsys.readouterr()
    assert run("anchors", "from-run", "2", str(run_id), "--db", str(db)) == 0
    assert "video 2: 2 anchors from run" in capsys.readouterr().out
    with open_store(db) as store:
        assert [(a.frame, a.label) for a in store.anchors(2)] == [(0, "SR"), (20, "AT")]
    assert run("anchors", "from-run", "2", str(run_id), "--db", str(db)) == 1
    assert "already has 2 anchors; pre-annotating would replace them (ask for it: --replace)" in capsys.readouterr().err
    assert run("anchors", "from-run", "2", str(run_id), "--min-seconds", "0", "--replace", "--db", str(db)) == 0
    with open_store(db) as store:
        assert [(a.frame, a.label) for a in store.anchors(2)] == [(0, "SR"), (10, "TR"), (11, "SR"), (20, "AT")]
        store.undo(2)
        assert len(store.anchors(2)) == 2  # each pre-annotation is one undo step
    assert run("anchors", "from-run", "1", str(run_id), "--replace", "--db", str(db)) == 1
    assert f"run {run_id} has no labels for video 1" in capsys.readouterr().err


def test_suggest_lists_changes_without_an_anchor_and_accepts_them_in_one_undo_step(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)  # 0 SR, 12 TR, 25 AT at 10 fps
    with open_store(db) as store:
        run_id = store.create_run(1, "fast", {}).id
        labels = [0] * 12 + [1] * 21 + [2] * 7  # no change at 25: TR goes on to 33, then AT
        store.put_predictions(run_id, 1, labels, [[0.0, 0.0, 0.0]] * 40, codes=["SR", "TR", "AT"])
    capsys.readouterr()
    short = ("--min-seconds", "0.5")  # the clip is 4 s long: its segments are under the default 3 s
    assert run("suggest", str(run_id), "1", "--json", *short, "--db", str(db)) == 0
    assert json.loads(capsys.readouterr().out) == [{"frame": 25, "label": "AT", "kind": "check"},
                                                   {"frame": 33, "label": "AT", "kind": "add"}]
    assert run("suggest", str(run_id), "1", "--accept", *short, "--db", str(db)) == 0
    with open_store(db) as store:
        assert [(a.frame, a.label) for a in store.anchors(1)] == [(0, "SR"), (12, "TR"), (25, "AT"), (33, "AT")]
        store.undo(1)
        assert len(store.anchors(1)) == 3


def test_suggest_dismisses_a_suggestion_for_the_run_and_restores_them(env, capsys) -> None:
    video, db, tmp = env
    ingest_with_three_anchors(env)  # 0 SR, 12 TR, 25 AT at 10 fps
    with open_store(db) as store:
        run_id = store.create_run(1, "fast", {}).id
        store.put_predictions(run_id, 1, [0] * 12 + [1] * 21 + [2] * 7, [[0.0, 0.0, 0.0]] * 40, codes=["SR", "TR", "AT"])
    capsys.readouterr()
    short = ("--min-seconds", "0.5")  # the clip is 4 s long: its segments are under the default 3 s
    assert run("suggest", str(run_id), "1", "--dismiss", "25", "--author", "ana", "--json", *short, "--db", str(db)) == 0
    assert json.loads(capsys.readouterr().out) == [{"frame": 33, "label": "AT", "kind": "add"}]
    with open_store(db) as store:
        assert store.dismissed_suggestions(run_id, 1) == {(25, "check")}
    assert run("suggest", str(run_id), "1", "--dismiss", "7", *short, "--db", str(db)) == 1
    assert "--dismiss 7: run 1 suggests no anchor at frame 7 of video 1 (expected one of: 25, 33)" in capsys.readouterr().err
    assert run("suggest", str(run_id), "1", "--restore", "--json", *short, "--db", str(db)) == 0
    assert len(json.loads(capsys.readouterr().out)) == 2


def test_the_train_commands_rules_are_the_labelling_rules() -> None:
    from annotator.method.labelling import RULES

    train = next(a for a in build_parser()._subparsers._group_actions[0].choices["train"]._actions if a.dest == "rule")
    assert tuple(train.choices) == RULES
