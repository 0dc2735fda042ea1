"""Fleet labelling (server.runs.fleet): many drives with one run, in process and as Ray tasks on a
local cluster (``ray.init(num_cpus=2)``), with a worker killed mid-run and a drive that cannot
be read."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from annotator.core.anchors import Anchor
from server.runs import fleet, pipeline
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from store import open_store
from tests.test_video import write_barcode_video

ray = pytest.importorskip("ray", reason="the cluster extra is not installed: pip install -e '.[cluster]' (make test does)")


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A transfer run trained on one generated drive, and three drives to label (the first again)."""
    root = tmp_path_factory.mktemp("fleet")
    data = DataDir(root / "data" / "scenemark.db")
    store = open_store(data.db)
    train = write_barcode_video(root / "train.mp4", 45)
    drives = [train, write_barcode_video(root / "b.mp4", 30, first=200), write_barcode_video(root / "c.mp4", 24, first=500)]
    video = ingest(store, data, train).video
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(15, "TR"), Anchor(30, "AT")], None, "driver")
    config = pipeline.train_config_for("transfer", video.fps)
    run = pipeline.create_training_run(store, video, "transfer", config, pipeline.profile_config_for("transfer"))
    assert pipeline.execute_run(store, data, run.id).run.status == "done"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield store, data, run.id, drives, root
    finally:
        ray.shutdown()
        store.close()


def stored(store, run_id: int, names: list[str]) -> dict:
    by_name = {v.name: v.id for v in store.list_videos()}
    out = {}
    for name in names:
        p = store.predictions(run_id, by_name[name])
        out[name] = (p.label_index.copy(), p.divergences.copy(), None if p.confidence is None else p.confidence.copy())
    return out


def test_ray_tasks_label_three_drives_as_the_in_process_path_does(project) -> None:
    store, data, run_id, drives, _ = project
    names = [p.name for p in drives]
    local = fleet.label_drives(store, data, run_id, drives)
    assert [o.error for o in local] == [None] * 3 and [o.frames for o in local] == [45, 30, 24]
    expected = stored(store, run_id, names)
    for video_id in [o.video_id for o in local[1:]]:
        store.put_predictions(run_id, video_id, np.zeros(store.get_video(video_id).frame_count, int),
                              np.zeros((store.get_video(video_id).frame_count, 3)), codes=["SR", "TR", "AT"])
    seen = []
    on_ray = fleet.label_drives(store, data, run_id, drives, ray_address=None, on_outcome=seen.append)
    assert sorted(o.name for o in on_ray) == sorted(names) and [o.error for o in on_ray] == [None] * 3
    assert seen == on_ray
    assert sorted(o.video_id for o in on_ray) == sorted(o.video_id for o in local)  # the same videos, by fingerprint
    got = stored(store, run_id, names)
    for name in names:
        labels, divergences, confidence = got[name]
        assert labels.tolist() == expected[name][0].tolist(), name
        assert np.allclose(divergences, expected[name][1], atol=1e-5)
        assert (confidence is None) == (expected[name][2] is None)
        if confidence is not None:
            assert np.allclose(confidence, expected[name][2], atol=1e-4)


def test_a_killed_worker_is_retried_and_a_drive_that_cannot_be_read_is_reported(project) -> None:
    store, data, run_id, drives, root = project
    marker = root / "killed-once"
    broken = root / "broken.mp4"
    broken.write_bytes(b"not a video")

    def dies_once(model, path, fps, device):
        # The first task to run kills its own worker process, as a machine lost mid-run would.
        if not marker.exists():
            marker.write_text(path)
            os._exit(1)
        return fleet.label_drive_file(model, path, fps, device)

    before = {v.id for v in store.list_videos()}
    outcomes = fleet.label_drives(store, data, run_id, [drives[1], broken, drives[2]], ray_address=None, task=dies_once)
    assert marker.exists()  # a worker did die
    by_path = {Path(o.path).name: o for o in outcomes}
    assert by_path["b.mp4"].error is None and by_path["c.mp4"].error is None  # both landed, the killed one retried
    assert "broken.mp4" in by_path and by_path["broken.mp4"].error
    assert {v.id for v in store.list_videos()} == before  # the broken drive left no video and no predictions


def test_without_ray_the_in_process_path_runs_and_asking_for_ray_says_how_to_install_it(project, monkeypatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(fleet.FleetError, match=r'--ray needs Ray, an optional extra: pip install -e "\.\[cluster\]"'):
        fleet.ray_module()


def test_the_cli_labels_a_folder_of_drives_on_ray(project, capsys) -> None:
    from server.cli import main

    store, data, run_id, drives, root = project
    folder = root / "day"
    folder.mkdir()
    write_barcode_video(folder / "d.mp4", 20, first=900)
    assert main(["label", str(run_id), str(folder), "--ray", "--db", str(data.db)]) == 0
    out = capsys.readouterr().out
    assert "(d.mp4): 20 frames labelled: " in out
    video = next(v for v in store.list_videos() if v.name == "d.mp4")
    assert store.predictions(run_id, video.id).frames.tolist() == list(range(20))
    # The drive has labels but no frame cache here: ingesting it (to review it in the page) keeps its id.
    assert ingest(store, data, folder / "d.mp4").video.id == video.id
