"""End to end on a short synthetic drive: ingest → train (fast, short) → label → predict → report."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from annotator.method.labelling import labels_from_scores
from server.runs import pipeline
from server.runs.paths import DataDir
from store import open_store
from tests.demo_runs import demo_run, demo_truth

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    with demo_run(tmp_path_factory.mktemp("pipeline"), "fast", minutes=0.75, seed=3, steps=150) as run:
        yield run


def test_training_lowers_the_loss(trained) -> None:
    run = trained[4].run
    assert run.status == "done"
    losses = run.metrics["losses"]
    assert np.mean(losses[-20:]) < 0.7 * np.mean(losses[:20])


def test_labels_beat_the_majority_class(trained) -> None:
    store, data, part1, _, outcome = trained
    run = outcome.run
    assert run.status == "done"
    losses = run.metrics["losses"]
    assert np.mean(losses[-20:]) < 0.7 * np.mean(losses[:20])
    codes = run.metrics["codes"]
    truth = demo_truth(data, "part1", codes)
    majority = np.bincount(truth).max() / len(truth)
    accuracy = float((outcome.labels == truth).mean())
    assert accuracy > majority + 0.1, (accuracy, majority)
    stored = store.predictions(run.id, part1.video.id)
    assert np.array_equal(stored.label_index, outcome.labels)
    assert Path(run.checkpoint_path).exists() and Path(run.embeddings_path).exists()


def test_the_fast_preset_labels_by_smoothed_centroids_and_keeps_the_papers_rule(trained) -> None:
    from annotator.core.anchors import reference_labels
    from annotator.method.ds import ds_histograms
    from annotator.method.labelling import (
        centroid_distances,
        class_centroids,
        label_frames,
        smooth_over_time,
        smoothing_window,
    )

    store, data, part1, _, outcome = trained
    run = outcome.run
    codes = run.metrics["codes"]
    stored = pipeline.load_profiles(data.run_dir(run.id) / "profiles.npz")
    assert (stored.rule, stored.smooth_seconds) == ("centroid", pipeline.FAST_SMOOTH_SECONDS)
    assert stored.mirror_average  # predict and online labelling read it from here
    z = np.load(run.embeddings_path)
    ref = reference_labels(store.anchors(part1.video.id), part1.video.frame_count, codes)
    np.testing.assert_allclose(stored.centroids, class_centroids(z, ref, len(codes)))
    window = smoothing_window(pipeline.FAST_SMOOTH_SECONDS, part1.video.fps)
    assert window == 31  # 2 s at 15 fps
    expected = np.argmin(smooth_over_time(centroid_distances(z, stored.centroids), window), axis=1)
    np.testing.assert_array_equal(outcome.labels, expected)
    # The paper's rule stays available on the same run: its SCPs are stored with the centroids.
    paper, _ = label_frames(ds_histograms(z, z, bins=stored.bins), stored.profiles)
    as_paper = pipeline.StoredProfiles(stored.profiles, codes, stored.bins, stored.centroids, "ds_scp")
    np.testing.assert_array_equal(paper, labels_from_scores(as_paper.scores(z, z), 1)[0])
    truth = demo_truth(data, "part1", codes)
    assert (paper == truth).mean() > np.bincount(truth).max() / len(truth)


def test_a_run_stores_a_confidence_calibrated_on_held_out_anchor_segments(trained) -> None:
    from annotator.core.anchors import reference_labels
    from annotator.method.confidence import Calibration, doubt_features, error_auroc
    from annotator.method.labelling import centroid_distances

    store, data, part1, part2, outcome = trained
    run = outcome.run
    cal = Calibration.from_dict(run.metrics["calibration"])
    codes = run.metrics["codes"]
    ref = reference_labels(store.anchors(part1.video.id), part1.video.frame_count, codes)
    # Every anchor segment of a label marked more than once is held out once.
    assert cal.folds == 5 and 0 < cal.held_out_frames <= int((ref >= 0).sum())
    stored = store.predictions(run.id, part1.video.id)
    z = np.load(run.embeddings_path)
    centroids = pipeline.load_profiles(data.run_dir(run.id) / "profiles.npz").centroids
    expected = cal.confidence(doubt_features(centroid_distances(z, centroids), outcome.labels, part1.video.fps))
    np.testing.assert_allclose(stored.confidence, expected, rtol=0, atol=1e-12)
    # A new drive gets the run's calibration too, and its wrong frames are the less sure ones (barely,
    # for this 150-step encoder: it was trained on every anchor segment the folds hold out, so its
    # held-out frames look easy and the curve is steep; docs/method.md 5e).
    labels = pipeline.predict_video(store, data, run.id, part2.video.id)
    new = store.predictions(run.id, part2.video.id)
    assert new.confidence.shape == labels.shape and ((new.confidence >= 0) & (new.confidence <= 1)).all()
    wrong = labels != demo_truth(data, "part2", codes)
    assert wrong.any() and error_auroc(new.confidence, wrong) > 0.55
    found = pipeline.report(store, data, run.id, part2.video.id)["confidence"]
    assert Calibration.from_dict(found["calibration"]) == cal and set(found["mismatches_found"]) == {"0.1", "0.2", "0.5"}


def test_profile_config_for_presets_and_bad_rules() -> None:
    assert pipeline.profile_config_for("paper") == pipeline.ProfileConfig()
    fast = pipeline.profile_config_for("fast")
    assert (fast.rule, fast.smooth_seconds) == ("centroid", 2.0)
    assert pipeline.profile_config_for("fast", rule="ds_scp", smooth_seconds=None).rule == "ds_scp"
    with pytest.raises(pipeline.PipelineError, match="labelling rule 'knn'"):
        pipeline.ProfileConfig(rule="knn")
    with pytest.raises(pipeline.PipelineError, match="smooth_seconds"):
        pipeline.ProfileConfig(smooth_seconds=-1)


def test_auto_picks_fast_where_it_trains_in_minutes_and_transfer_elsewhere(monkeypatch) -> None:
    monkeypatch.setattr(pipeline, "amx_is_usable", lambda device: device.type == "cpu")
    assert pipeline.choose_preset("cpu", environ={}).preset == "fast"
    monkeypatch.setattr(pipeline, "amx_is_usable", lambda device: False)
    choice = pipeline.choose_preset("cpu", environ={})
    assert choice.preset == "transfer" and "no AMX" in choice.reason and "20 minutes" in choice.reason
    assert pipeline.choose_preset("cuda", environ={}).preset == "fast"  # no GPU needed to decide
    assert pipeline.choose_preset("cpu", environ={"SCENEMARK_PRESET": "paper"}) == pipeline.PresetChoice("paper", "SCENEMARK_PRESET=paper")
    with pytest.raises(pipeline.PipelineError, match="SCENEMARK_PRESET='slow': expected one of fast, paper, transfer"):
        pipeline.choose_preset("cpu", environ={"SCENEMARK_PRESET": "slow"})
    assert pipeline.resolve_preset("paper").preset == "paper"
    assert pipeline.resolve_preset("auto").preset == "fast"  # tests/conftest.py pins SCENEMARK_PRESET
    with pytest.raises(pipeline.PipelineError, match="expected auto or one of"):
        pipeline.resolve_preset("quick")


def test_profiles_saved_before_the_centroid_rule_load_as_the_papers(tmp_path) -> None:
    np.savez(tmp_path / "profiles.npz", profiles=np.full((2, 4), 0.25), codes=np.asarray(["SR", "AT"]), bins=4, sigma=0.05)
    stored = pipeline.load_profiles(tmp_path / "profiles.npz")
    assert (stored.rule, stored.smooth_seconds, stored.centroids) == ("ds_scp", 0.0, None)


def test_predict_new_video_and_report_from_stored_verdicts(trained) -> None:
    store, data, _, part2, outcome = trained
    labels = pipeline.predict_video(store, data, outcome.run.id, part2.video.id)
    assert labels.shape == (part2.video.frame_count,)
    before = pipeline.report(store, data, outcome.run.id, part2.video.id)
    assert before["table_one"]["unreviewed"] == before["table_one"]["n_reference"] - before["table_one"]["tp"]
    # Tag the first mismatch span FN and the last AG: the table moves exactly by their lengths.
    pred = store.predictions(outcome.run.id, part2.video.id).label_index
    from annotator.core.anchors import reference_labels
    from annotator.method.evaluation import mismatch_spans

    codes = before["categories"]
    ref = reference_labels(store.anchors(part2.video.id), part2.video.frame_count, codes)
    spans = mismatch_spans(np.asarray(pred), ref)
    assert len(spans) >= 2
    (a0, a1), (b0, b1) = spans[0], spans[-1]
    store.set_verdict(outcome.run.id, part2.video.id, a0, a1, "FN", "", "test")
    store.set_verdict(outcome.run.id, part2.video.id, b0, b1, "AG", "", "test")
    after = pipeline.report(store, data, outcome.run.id, part2.video.id)["table_one"]
    assert after["fn"] == a1 - a0 + 1 and after["ag"] == b1 - b0 + 1
    assert after["unreviewed"] == before["table_one"]["unreviewed"] - after["fn"] - after["ag"]
    s = np.asarray(pipeline.report(store, data, outcome.run.id)["s_tilde"], dtype=float)
    assert s.shape == (3, 3) and np.allclose(s, s.T)


def test_run_with_too_few_anchors_is_marked_failed(trained) -> None:
    store, data, part1, _, _ = trained
    vid = store.add_video("/x/short.mp4", "short.mp4", "fp-short", 15.0, part1.video.frame_count, 640, 360).id
    store.set_anchor(vid, 0, "SR", "t")
    store.set_anchor(vid, 50, "TR", "t")
    video = store.get_video(vid)
    run = pipeline.create_training_run(store, video, "fast", pipeline.train_config_for("fast", 15.0, steps=5), pipeline.ProfileConfig())
    with pytest.raises(ValueError, match="at least 3"):
        pipeline.execute_run(store, data, run.id)
    failed = store.get_run(run.id)
    assert failed.status == "failed" and "at least 3" in failed.error


def test_a_cancel_after_training_stops_the_run_before_it_is_labelled(tmp_path) -> None:
    from annotator.core.anchors import Anchor
    from server.runs.ingest import ingest
    from tests.test_cli import make_video

    data = DataDir(tmp_path / "scenemark.db")
    with open_store(data.db) as store:
        video = ingest(store, data, make_video(tmp_path / "clip.mp4")).video
        store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(12, "TR"), Anchor(25, "AT")], None, "test")
        config = pipeline.train_config_for("fast", video.fps, steps=2)
        run = pipeline.create_training_run(store, video, "fast", config, pipeline.ProfileConfig())
        finished = []
        hooks = pipeline.RunHooks(
            train_progress=lambda step, total, loss, eta: finished.append(step == total),
            should_stop=lambda: bool(finished) and finished[-1],  # pressed Cancel as training ended
        )
        outcome = pipeline.execute_run(store, data, run.id, hooks)
        assert outcome.run.status == "cancelled" and outcome.labels is None
        assert store.predictions(run.id, video.id) is None
