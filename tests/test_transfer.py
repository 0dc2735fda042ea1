"""The transfer preset: the pretrained backbone, the fitted space, and a run end to end on a
generated drive (ingest -> features -> fit -> labels -> predict a new drive)."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from annotator.core.anchors import Anchor
from annotator.method.backbone import (
    AHEAD_CROP,
    FEATURE_DIM,
    INPUT_SIZE,
    backbone_features,
    lane_ahead_view,
    load_backbone,
    to_input,
    weights_path,
)
from annotator.method.features import feature_stride
from annotator.method.labelling import labels_from_scores, smoothing_window
from annotator.method.transfer import (
    FEATURES_VERSION,
    CHECKPOINT_FORMAT,
    MotionGate,
    RawFeatures,
    TransferConfig,
    TransferError,
    anchors_moved_earlier,
    fit_motion_gate,
    fit_motion_gate_on,
    fit_transfer,
    fit_transfer_on,
    gated_labels,
    gated_scores,
    is_transfer_checkpoint,
    load_raw_features,
    load_transfer_checkpoint,
    save_ahead_features,
    save_raw_features,
    save_transfer_checkpoint,
    saved_feature_rows,
    with_ahead,
)
from annotator.method.transfer_stream import VideoStatistics
from server.runs import pipeline
from tests.demo_runs import demo_run, demo_truth



@pytest.fixture(scope="module")
def backbone():
    return load_backbone()


def test_every_pretrained_weight_finds_its_place() -> None:
    state = torch.load(weights_path(), map_location="cpu", weights_only=True)
    assert set(load_backbone(fuse=False).state_dict()) == set(state)  # load_backbone loads strictly; this names the count
    assert len(state) == 296


def test_folding_the_batch_norms_leaves_the_features_unchanged(backbone) -> None:
    frames = np.random.default_rng(1).integers(0, 256, (4, INPUT_SIZE, INPUT_SIZE, 3), dtype=np.uint8)
    unfused = load_backbone(fuse=False)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in backbone.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in unfused.modules()) == 49
    a, b = backbone_features(backbone, frames), backbone_features(unfused, frames)
    assert np.abs(a - b).max() <= 1e-4 * np.abs(b).max()
    with pytest.raises(RuntimeError, match="eval mode"):
        load_backbone(fuse=False).train().fuse_batch_norms()


def test_features_have_the_documented_shape_and_are_deterministic(backbone) -> None:
    frames = np.random.default_rng(0).integers(0, 256, (3, INPUT_SIZE, INPUT_SIZE, 3), dtype=np.uint8)
    a = backbone_features(backbone, frames, batch_size=2)
    b = backbone_features(backbone, frames[::-1].copy())[::-1]
    assert a.shape == (3, FEATURE_DIM) and a.dtype == np.float32
    assert np.allclose(a, b, atol=1e-4)  # batch composition does not change a frame's features (eval mode)
    assert (a[:, :1280] >= 0).all()  # ReLU6 head, averaged


def test_inputs_are_scaled_to_minus_one_one() -> None:
    x = to_input(np.array([[[[0, 255, 127]]]], dtype=np.uint8))
    assert x.shape == (1, 3, 1, 1)
    assert np.allclose(x.flatten().numpy(), [-1.0, 1.0, -0.5 / 127.5])


def _raw(n: int = 30, seed: int = 0) -> RawFeatures:
    rng = np.random.default_rng(seed)
    motion = np.stack([np.where(np.arange(n) % 10 < 5, 20.0, 0.0), np.full(n, 3.0)], 1).astype(np.float32)
    return RawFeatures(rng.normal(size=(n, 12)).astype(np.float32), motion, 1)


def test_a_fitted_run_round_trips_through_its_checkpoint(tmp_path) -> None:
    raw = _raw()
    anchors = [Anchor(0, "TR"), Anchor(5, "SR"), Anchor(10, "TR")]
    model = fit_transfer(raw, anchors, TransferConfig(components=4, motion_weight=2.0, motion_gate=0.75, ahead_weight=0.0),
                         fps=1.0)
    z = model.embed(raw)
    assert z.shape == (30, 6) and np.allclose(np.linalg.norm(z, axis=1), 1.0, atol=1e-6)
    path = save_transfer_checkpoint(tmp_path / "checkpoint.pt", model, anchors, raw.n_frames)
    assert is_transfer_checkpoint(path) and not is_transfer_checkpoint(tmp_path / "missing.pt")
    again = load_transfer_checkpoint(path)
    assert again.config == model.config
    assert np.allclose(again.embed(raw), z, atol=1e-6)
    # Rate 20 on frames 0-4, 10-14, 20-24, else 0; TR anchored on 0-4 and 10-29, SR on 5-9: a
    # threshold finds 15 of the 25 TR frames and none of SR, balanced 0.8: a gate at 0.75, not at 0.9.
    assert model.gate is not None and model.gate.label == "TR" and model.gate.balanced_accuracy == 0.8
    assert again.gate == model.gate
    assert fit_transfer(raw, anchors, TransferConfig(components=4), fps=1.0).gate is None
    (tmp_path / "other.pt").write_bytes(b"not a checkpoint")
    assert not is_transfer_checkpoint(tmp_path / "other.pt")
    with pytest.raises(TransferError, match="does not exist"):
        load_transfer_checkpoint(tmp_path / "missing.pt")


def _motion(rates) -> np.ndarray:
    return np.stack([np.asarray(rates, dtype=np.float64), np.ones(len(rates))], 1)


def test_the_motion_gate_takes_the_category_a_turn_rate_threshold_separates() -> None:
    # Frames 0-9 SR at 1 deg/s, 10-14 TR at 15 (one a -15 turn to the right), 15-19 AT at 2.
    rates = [1.0] * 10 + [15.0, -15.0, 15.0, 15.0, 15.0] + [2.0] * 5
    anchors = [Anchor(0, "SR"), Anchor(10, "TR"), Anchor(15, "AT")]
    gate = fit_motion_gate(_motion(rates), anchors, min_balanced=0.75)
    assert gate is not None and gate.label == "TR" and gate.balanced_accuracy == 1.0
    assert 2.0 <= gate.min_rate < 15.0
    assert gate.applies(_motion([1.0, 14.9, -16.0, 2.0])).tolist() == [False, True, True, False]


def test_anchors_moved_earlier_stop_at_frame_zero_and_keep_the_later_of_two_on_one_frame() -> None:
    anchors = [Anchor(0, "SR"), Anchor(2, "TR"), Anchor(9, "AT")]
    assert anchors_moved_earlier(anchors, 0) == anchors
    assert anchors_moved_earlier(anchors, 3) == [Anchor(0, "TR"), Anchor(6, "AT")]
    assert anchors_moved_earlier([Anchor(9, "AT"), Anchor(4, "SR")], 1) == [Anchor(3, "SR"), Anchor(8, "AT")]


def test_the_gate_finds_how_late_the_anchors_are_and_fits_where_the_turns_are() -> None:
    # The car turns (12 deg/s) on frames 10-19 and 40-49, else drives straight at 1 deg/s, slowing
    # out of each turn (5 deg/s) on the 3 frames after it; the driver marks every change 3 frames late.
    rates = np.ones(60)
    for start in (10, 40):
        rates[start:start + 10] = 12.0
        rates[start + 10:start + 13] = 5.0
    late = [Anchor(0, "SR"), Anchor(13, "TR"), Anchor(23, "SR"), Anchor(43, "TR"), Anchor(53, "SR")]
    as_marked = fit_motion_gate(_motion(rates), late, min_balanced=0.5)
    assert as_marked.lag_frames == 0 and as_marked.balanced_accuracy < 1.0
    assert as_marked.min_rate < 5.0  # as marked, the threshold takes in the slow tails (and misses the turns' starts)
    gate = fit_motion_gate(_motion(rates), late, min_balanced=0.5, max_lag_frames=5)
    assert (gate.label, gate.lag_frames, gate.balanced_accuracy) == ("TR", 3, 1.0)
    assert 5.0 <= gate.min_rate < 12.0  # the slow tails a late anchor adds to each turn are left out
    assert gate.applies(_motion(rates)).nonzero()[0].tolist() == [*range(10, 20), *range(40, 50)]
    # Anchors already on the changes: no lag is found (ties go to the smaller lag).
    on_time = anchors_moved_earlier(late, 3)
    assert fit_motion_gate(_motion(rates), on_time, min_balanced=0.5, max_lag_frames=5).lag_frames == 0


def test_a_fit_on_two_videos_pools_their_frames_each_standardised_by_its_own_statistics() -> None:
    raw = _raw()
    anchors = [Anchor(0, "TR"), Anchor(5, "SR"), Anchor(10, "TR")]
    config = TransferConfig(components=4, motion_weight=2.0, motion_gate=0.75)
    one = fit_transfer(raw, anchors, config, fps=1.0)
    # The same drive filmed brighter and with more contrast: standardised, it is the same drive, so
    # the pooled axes are the single video's (up to each axis' sign) and so is the gate.
    brighter = RawFeatures(3.0 * raw.appearance + 5.0, raw.motion, 1)
    two = fit_transfer_on([(raw, anchors, 1.0), (brighter, anchors, 1.0)], config)
    signs = np.sign(np.sum(one.space.axes * two.space.axes, axis=0))
    assert np.allclose(two.space.axes * signs, one.space.axes, atol=1e-6)
    assert two.gate == one.gate
    assert np.allclose(np.abs(two.embed(brighter) @ one.embed(raw).T), np.abs(one.embed(raw) @ one.embed(raw).T), atol=1e-5)
    with pytest.raises(TransferError, match=r"outside the video's 30 frames \(training video 2 of 2\)"):
        fit_transfer_on([(raw, anchors, 1.0), (raw, [Anchor(30, "SR")], 1.0)], config)
    with pytest.raises(TransferError, match="at least two labels"):
        fit_transfer_on([(raw, [Anchor(0, "SR")], 1.0), (raw, [Anchor(3, "SR")], 1.0)], config)
    with pytest.raises(TransferError, match="at least one training video"):
        fit_transfer_on([], config)


def test_a_gate_over_two_videos_finds_one_lag_in_time_whatever_their_frame_rates() -> None:
    # Turns at 12 deg/s with a 5 deg/s tail after each, as above; video B is video A at twice the
    # frame rate. The driver marks 3 frames late in A, so 6 frames late in B: the same 0.3 s.
    def drive(scale: int) -> tuple[np.ndarray, list[Anchor]]:
        rates = np.ones(60 * scale)
        for start in (10, 40):
            rates[start * scale:(start + 10) * scale] = 12.0
            rates[(start + 10) * scale:(start + 13) * scale] = 5.0
        late = [Anchor(f * scale, label) for f, label in ((0, "SR"), (13, "TR"), (23, "SR"), (43, "TR"), (53, "SR"))]
        return _motion(rates), late

    (a, late_a), (b, late_b) = drive(1), drive(2)
    gate = fit_motion_gate_on([(a, late_a, 10.0), (b, late_b, 20.0)], 0.5, max_lag_frames=5)
    assert (gate.label, gate.lag_frames, gate.balanced_accuracy) == ("TR", 3, 1.0)
    assert 5.0 <= gate.min_rate < 12.0
    assert fit_motion_gate_on([(a, late_a, 10.0)], 0.5, 5) == fit_motion_gate(a, late_a, 0.5, 5)


def test_no_gate_when_no_threshold_reaches_the_balanced_accuracy() -> None:
    rates = [5.0] * 20  # the rate says nothing about the category
    anchors = [Anchor(0, "SR"), Anchor(10, "TR")]
    assert fit_motion_gate(_motion(rates), anchors, min_balanced=0.75) is None
    separable = [1.0] * 10 + [15.0] * 10
    assert fit_motion_gate(_motion(separable), anchors, min_balanced=1.01) is None  # "> 1: never"
    assert fit_motion_gate(_motion(separable), anchors, min_balanced=0.75).label == "TR"  # the fast one, not SR


def test_gated_scores_let_the_gate_decide_its_category_and_the_rest_decide_the_others() -> None:
    codes = ["SR", "TR", "AT"]
    smoothed = np.array([[0.1, 0.0, 0.3], [0.4, 0.9, 0.2], [0.2, 0.05, 0.1]])
    gate = MotionGate("TR", 8.0, 0.9)
    out = gated_scores(smoothed, codes, _motion([10.0, -9.0, 3.0]), gate)
    assert out.tolist() == [[0.1, 0.0, 0.3], [0.4, 0.0, 0.2], [0.2, 1.0, 0.1]]
    assert smoothed[1, 1] == 0.9  # the caller's array is left alone
    assert gated_scores(smoothed, codes, _motion([10.0] * 3), None) is smoothed
    assert gated_scores(smoothed, ["SR", "AT", "XX"], _motion([10.0] * 3), gate) is smoothed  # a code the run lacks
    labels, scores = gated_labels(smoothed, 1, codes, _motion([10.0, -9.0, 3.0]), gate)
    assert labels.tolist() == [1, 1, 2] and scores.tolist() == out.tolist()
    plain, plain_scores = gated_labels(smoothed, 3, codes, None, None)
    expected, expected_scores = labels_from_scores(smoothed, 3)
    assert plain.tolist() == expected.tolist() and np.array_equal(plain_scores, expected_scores)


def test_a_version_1_checkpoint_reads_as_a_run_without_a_gate(tmp_path) -> None:
    raw = _raw()
    model = fit_transfer(raw, [Anchor(0, "TR"), Anchor(5, "SR")], TransferConfig(components=4), fps=1.0)
    payload = {"format": CHECKPOINT_FORMAT, "version": 1,
               "config": {"components": 4, "motion_weight": 3.0, "precision": "auto"},
               "axes": torch.from_numpy(np.ascontiguousarray(model.space.axes)), "motion_weight": 3.0,
               "anchors": [[0, "TR"], [5, "SR"]], "n_frames": 30}
    torch.save(payload, tmp_path / "v1.pt")
    old = load_transfer_checkpoint(tmp_path / "v1.pt")
    assert old.gate is None and old.config.motion_gate == float("inf") and old.config.ahead_weight == 0.0
    assert np.allclose(old.embed(raw), model.embed(raw), atol=1e-6)
    # A version-2 checkpoint predates the lane-ahead look: whatever the default, it reads without it.
    torch.save({**payload, "version": 2, "config": {**payload["config"], "motion_gate": 2.0}}, tmp_path / "v2.pt")
    v2 = load_transfer_checkpoint(tmp_path / "v2.pt").config
    assert (v2.motion_gate, v2.ahead_weight) == (2.0, 0.0)
    torch.save({**payload, "version": 7}, tmp_path / "v7.pt")
    with pytest.raises(TransferError, match="transfer checkpoint version 7, expected 1, 2 or 3"):
        load_transfer_checkpoint(tmp_path / "v7.pt")


def test_transfer_settings_out_of_range_are_refused_with_the_field() -> None:
    with pytest.raises(TransferError, match="components must be an integer >= 1, got 0"):
        TransferConfig(components=0)
    with pytest.raises(TransferError, match="motion_weight must be >= 0"):
        TransferConfig(motion_weight=-1.0)
    with pytest.raises(TransferError, match=r"precision must be one of \('auto', 'bf16', 'fp32'\), got 'fp16'"):
        TransferConfig(precision="fp16")
    with pytest.raises(TransferError, match="motion_gate must be a balanced accuracy >= 0"):
        TransferConfig(motion_gate=-0.5)
    with pytest.raises(TransferError, match="gate_max_lag_s must be 0..10 seconds, got -1"):
        TransferConfig(gate_max_lag_s=-1)


def test_fitting_needs_two_labels_and_anchors_inside_the_video() -> None:
    with pytest.raises(TransferError, match="at least two labels"):
        fit_transfer(_raw(), [Anchor(0, "SR"), Anchor(9, "SR")], TransferConfig(), fps=1.0)
    with pytest.raises(TransferError, match="outside the video's 30 frames"):
        fit_transfer(_raw(), [Anchor(0, "SR"), Anchor(30, "TR")], TransferConfig(), fps=1.0)


def test_raw_features_round_trip_and_a_stale_file_is_recomputed(tmp_path) -> None:
    raw = _raw()
    path = save_raw_features(tmp_path / "f.npz", raw)
    again = load_raw_features(path)
    assert np.array_equal(again.appearance, raw.appearance) and np.array_equal(again.motion, raw.motion)
    np.savez(tmp_path / "old.npz", version=0, appearance=raw.appearance, motion=raw.motion, stride=1)
    assert load_raw_features(tmp_path / "old.npz") is None
    assert load_raw_features(tmp_path / "absent.npz") is None


def test_saved_feature_rows_reads_the_row_count_a_load_would_give_from_the_headers(tmp_path) -> None:
    raw = _raw()
    path = save_raw_features(tmp_path / "f.npz", raw)
    assert saved_feature_rows(path, "appearance") == raw.n_frames == 30
    assert saved_feature_rows(save_ahead_features(tmp_path / "a.npz", raw.appearance[:7]), "ahead") == 7
    assert saved_feature_rows(path, "ahead") is None  # a frame's file has no lane ahead
    np.savez(tmp_path / "old.npz", version=0, appearance=raw.appearance, motion=raw.motion, stride=1)
    np.savez(tmp_path / "no_motion.npz", version=FEATURES_VERSION, appearance=raw.appearance, stride=1)
    (tmp_path / "torn.npz").write_bytes(path.read_bytes()[:200])  # a copy cut short
    (tmp_path / "text.npz").write_text("not a zip")
    for bad in ("old", "no_motion", "torn", "text", "absent"):
        assert saved_feature_rows(tmp_path / f"{bad}.npz", "appearance") is None, bad
        assert load_raw_features(tmp_path / f"{bad}.npz") is None, bad  # the loader agrees
    with pytest.raises(ValueError, match="key: expected one of"):
        saved_feature_rows(path, "motion")


@pytest.fixture(scope="module")
def transfer_run(tmp_path_factory):
    with demo_run(tmp_path_factory.mktemp("transfer"), "transfer", minutes=0.5, seed=4) as run:
        yield run


@pytest.mark.slow
def test_a_transfer_run_labels_its_drive_and_a_new_one_better_than_the_majority(transfer_run) -> None:
    store, data, part1, part2, outcome = transfer_run
    run = outcome.run
    assert run.status == "done" and is_transfer_checkpoint(run.checkpoint_path)
    codes = run.metrics["codes"]
    for part, labels in ((part1, outcome.labels), (part2, pipeline.predict_video(store, data, run.id, part2.video.id))):
        truth = demo_truth(data, "part1" if part is part1 else "part2", codes)
        majority = np.bincount(truth).max() / len(truth)
        accuracy = float((labels == truth).mean())
        assert accuracy > majority + 0.05, (part.video.name, accuracy, majority)
    z = np.load(run.embeddings_path)
    assert z.shape[0] == part1.video.frame_count and np.allclose(np.linalg.norm(z, axis=1), 1.0, atol=1e-5)


@pytest.mark.slow
def test_features_are_computed_once_per_video_and_reused_by_the_next_run(transfer_run) -> None:
    store, data, part1, _, _ = transfer_run
    path = pipeline.features_path(data, part1.video, feature_stride(part1.video.fps))
    assert path.exists()
    before = path.stat().st_mtime_ns
    ahead = pipeline.ahead_features_path(data, part1.video, feature_stride(part1.video.fps))
    assert ahead.exists()  # the default run looks at the lane ahead too
    before = (before, ahead.stat().st_mtime_ns)
    for weight, width in ((1.0, 2 * 8 + 2), (0.0, 8 + 2)):  # both views, and the frame alone
        config = pipeline.train_config_for("transfer", part1.video.fps, components=8, ahead_weight=weight)
        run = pipeline.create_training_run(store, part1.video, "transfer", config, pipeline.profile_config_for("transfer"))
        outcome = pipeline.execute_run(store, data, run.id)
        assert outcome.run.status == "done" and (path.stat().st_mtime_ns, ahead.stat().st_mtime_ns) == before
        assert outcome.run.metrics["train_seconds"] < 5  # a fit, no network: seconds even on a slow box
        assert np.load(outcome.run.embeddings_path).shape[1] == width


@pytest.mark.slow
def test_a_gated_run_labels_its_category_by_the_turn_rate_on_its_drive_and_a_new_one(transfer_run) -> None:
    store, data, part1, part2, _ = transfer_run
    # The demo's gate reaches about 0.85, below the default 0.9: ask for one at 0.5 (cached features).
    config = pipeline.train_config_for("transfer", part1.video.fps, motion_gate=0.5)
    run = pipeline.create_training_run(store, part1.video, "transfer", config, pipeline.profile_config_for("transfer"))
    outcome = pipeline.execute_run(store, data, run.id)
    gate = outcome.run.metrics["motion_gate"]
    assert gate is not None and gate["label"] == "TR" and gate["balanced_accuracy"] >= 0.5
    codes = outcome.run.metrics["codes"]
    assert load_transfer_checkpoint(outcome.run.checkpoint_path).gate == MotionGate(**gate)
    for part, labels in ((part1, outcome.labels), (part2, pipeline.predict_video(store, data, run.id, part2.video.id))):
        turning = np.abs(pipeline.video_features(data, part.video).motion[:, 0]) > gate["min_rate"]
        assert turning.any() and (~turning).any()
        assert np.array_equal(labels == codes.index("TR"), turning)  # the gate alone decides TR, both ways
        assert np.array_equal(store.predictions(run.id, part.video.id).label_index, labels)


def _stream_labels(stream, cache) -> tuple[list[int], np.ndarray]:
    """Frames and labels of a cached video pushed through a transfer stream, with the display
    frames the offline odometry reads."""
    got = []
    for k in range(cache.n_frames):
        got += stream.push(np.asarray(cache.model_frames[k]), cache.display_frame(k))
    got += stream.finish()
    return [f for f, _ in got], np.array([int(np.argmin(s)) for _, s in got])


@pytest.mark.slow
def test_a_transfer_stream_given_the_videos_statistics_labels_as_predict_does(transfer_run) -> None:
    store, data, _, part2, outcome = transfer_run
    labeler, codes, smooth_seconds = pipeline.online_labeler(store, data, outcome.run.id)
    assert labeler.needs_motion and list(labeler.codes) == list(codes)
    offline = pipeline.predict_video(store, data, outcome.run.id, part2.video.id)
    raw = pipeline.video_features(data, part2.video, ahead=True)  # the run looks at the lane ahead (the default)
    cache = pipeline.video_cache(data, part2.video)
    window = smoothing_window(smooth_seconds, cache.fps)
    # Given the video's own statistics and a lookahead long enough for every odometry step, the
    # stream's vectors are the offline ones; the default lookahead is checked beside it.
    stream = labeler.stream(cache.fps, window, statistics=VideoStatistics.of(raw), lookahead=int(10 * cache.fps))
    frames, labels = _stream_labels(stream, cache)
    assert frames == list(range(cache.n_frames))
    assert stream.latency_frames == stream.lookahead + window // 2
    assert np.array_equal(labels, offline)
    quick = labeler.stream(cache.fps, window, statistics=VideoStatistics.of(raw))
    assert quick.latency_frames < stream.latency_frames
    assert float((_stream_labels(quick, cache)[1] == offline).mean()) >= 0.97


@pytest.mark.slow
def test_a_transfer_stream_on_its_own_statistics_mostly_agrees_with_predict(transfer_run) -> None:
    store, data, _, part2, outcome = transfer_run
    labeler, _, smooth_seconds = pipeline.online_labeler(store, data, outcome.run.id)
    offline = store.predictions(outcome.run.id, part2.video.id)
    offline = pipeline.predict_video(store, data, outcome.run.id, part2.video.id) if offline is None else offline.label_index
    cache = pipeline.video_cache(data, part2.video)
    _, labels = _stream_labels(labeler.stream(cache.fps, smoothing_window(smooth_seconds, cache.fps)), cache)
    agree = float((labels == np.asarray(offline)).mean())
    assert agree >= 0.8, agree  # the first seconds' statistics are rough (docs/method.md 5d measures it)


def test_the_cli_offers_every_preset() -> None:
    from server.cli import PRESET_CHOICES

    assert PRESET_CHOICES == (pipeline.AUTO_PRESET, *pipeline.PRESETS)


@pytest.mark.slow
def test_a_cancelled_transfer_run_stops_before_its_fit_and_points_at_no_checkpoint(transfer_run) -> None:
    store, data, part1, _, _ = transfer_run
    config = pipeline.train_config_for("transfer", part1.video.fps)
    run = pipeline.create_training_run(store, part1.video, "transfer", config, pipeline.profile_config_for("transfer"))
    outcome = pipeline.execute_run(store, data, run.id, pipeline.RunHooks(should_stop=lambda: True))
    assert outcome.run.status == "cancelled" and outcome.labels is None
    assert outcome.run.checkpoint_path is None and not (data.run_dir(run.id) / "checkpoint.pt").exists()


@pytest.mark.slow
def test_a_run_on_two_videos_labels_both_and_predict_gives_the_labels_it_stored(transfer_run) -> None:
    store, data, part1, part2, _ = transfer_run
    codes = [c.code for c in store.categories()]
    truth2 = demo_truth(data, "part2", codes)
    changes = [0, *np.flatnonzero(np.diff(truth2)) + 1]  # part II's anchors: its true changes, 4 frames late
    store.replace_anchors(part2.video.id, [Anchor(min(int(f) + 4 * (f > 0), len(truth2) - 1), codes[truth2[f]])
                                           for f in changes], None, "test")
    config = pipeline.train_config_for("transfer", part1.video.fps)
    run = pipeline.create_training_run(store, [part1.video, part2.video], "transfer", config,
                                       pipeline.profile_config_for("transfer"))
    outcome = pipeline.execute_run(store, data, run.id)
    run = outcome.run
    assert run.status == "done" and run.training_videos == (part1.video.id, part2.video.id)
    assert store.run_videos(run.id) == {v: store.anchor_revision(v) for v in run.training_videos}
    assert sorted(store.predicted_videos(run.id)) == sorted(run.training_videos)
    assert set(run.metrics["training_videos"]) == {str(part1.video.id), str(part2.video.id)}
    assert outcome.labels.shape == (part1.video.frame_count + part2.video.frame_count,)
    for part, name in ((part1, "part1"), (part2, "part2")):
        stored = store.predictions(run.id, part.video.id)
        truth = demo_truth(data, name, codes)
        assert np.mean(stored.label_index == truth) > np.bincount(truth).max() / len(truth) + 0.05
        # Labelling a training video again (its stored embeddings, the stored centroids and gate)
        # gives exactly the labels the run stored.
        again = pipeline.predict_video(store, data, run.id, part.video.id)
        assert again.tolist() == stored.label_index.tolist()
    assert pipeline.training_embeddings(data, run).shape[0] == part1.video.frame_count + part2.video.frame_count
    # The reference of either video is the one the run trained on; an edit on either makes it stale.
    assert pipeline.report(store, data, run.id, part2.video.id)["training_video"] is True
    store.set_anchor(part2.video.id, 3, codes[0], "test")
    from server.runs.jobs import JobManager
    assert JobManager(data, store=store).staleness(run.id) == 1


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["calibrated", "ds_scp"])
def test_a_run_of_another_rule_labels_a_stream_as_predict_does(transfer_run, rule) -> None:
    store, data, part1, part2, outcome = transfer_run
    config = pipeline.train_config_for("transfer", part1.video.fps)
    run = pipeline.create_training_run(store, part1.video, "transfer", config,
                                       pipeline.profile_config_for("transfer", rule=rule))
    done = pipeline.execute_run(store, data, run.id)
    assert done.run.status == "done"
    stored = pipeline.load_profiles(pipeline.profiles_path(data, run.id))
    kept = pipeline.load_profiles(pipeline.profiles_path(data, outcome.run.id))
    assert stored.rule == rule and kept.rule == "centroid"
    if rule == "calibrated":
        assert stored.calibration.shape == (len(stored.codes) + 1,)
        assert kept.calibration is None  # the other rules store none
    np.testing.assert_allclose(stored.centroids, kept.centroids)  # the same centroids, scored otherwise
    offline = pipeline.predict_video(store, data, run.id, part2.video.id)
    labeler, _, smooth_seconds = pipeline.online_labeler(store, data, run.id)
    assert labeler.rule == rule
    raw = pipeline.video_features(data, part2.video, ahead=True)
    cache = pipeline.video_cache(data, part2.video)
    stream = labeler.stream(cache.fps, smoothing_window(smooth_seconds, cache.fps), statistics=VideoStatistics.of(raw),
                            lookahead=int(10 * cache.fps))
    assert np.array_equal(_stream_labels(stream, cache)[1], offline)


# ----------------------------------------------------------------------------- the lane ahead


def test_the_lane_ahead_view_is_the_lower_middle_of_the_frame_scaled_back() -> None:
    frames = np.zeros((2, 10, 10, 3), np.uint8)
    frames[:, 4:, 2:8] = 200  # exactly AHEAD_CROP of a 10 x 10 frame: columns 2..7, rows 4..9
    frames[1, 4:, 2:8, 0] = 50
    view = lane_ahead_view(frames)
    assert view.shape == frames.shape and view.dtype == np.uint8
    assert (view[0] == 200).all() and (view[1, ..., 0] == 50).all() and (view[1, ..., 1:] == 200).all()
    assert AHEAD_CROP == (0.2, 0.8, 0.4, 1.0)
    with pytest.raises(ValueError, match=r"expected uint8 \(N, H, W, 3\) RGB frames"):
        lane_ahead_view(frames[0])


def test_a_run_that_looks_ahead_projects_each_view_on_its_own_axes_with_the_weight() -> None:
    raw, ahead = _raw(seed=0), _raw(seed=1).appearance
    anchors = [Anchor(0, "TR"), Anchor(5, "SR"), Anchor(10, "TR")]
    alone = TransferConfig(components=4, ahead_weight=0.0)
    frame_only = fit_transfer(raw, anchors, alone, fps=1.0)
    lane_only = fit_transfer(RawFeatures(ahead, raw.motion, 1), anchors, alone, fps=1.0)
    both = fit_transfer(with_ahead(raw, ahead), anchors, TransferConfig(components=4, ahead_weight=2.0), fps=1.0)
    assert both.space.axes.shape == (24, 8) and both.space.dim == 10
    assert np.allclose(both.space.axes[:12, :4], frame_only.space.axes) and not both.space.axes[:12, 4:].any()
    assert np.allclose(both.space.axes[12:, 4:], 2.0 * lane_only.space.axes) and not both.space.axes[12:, :4].any()
    v = both.space.vectors(with_ahead(raw, ahead).appearance, raw.motion)
    expected = np.concatenate([frame_only.space.vectors(raw.appearance, raw.motion)[:, :4],
                               2.0 * lane_only.space.vectors(ahead, raw.motion)[:, :4],
                               frame_only.space.vectors(raw.appearance, raw.motion)[:, 4:]], axis=1)
    assert np.allclose(v, expected, atol=1e-5)
    assert both.gate == frame_only.gate  # the motion decides the gate either way


def test_a_run_that_looks_ahead_needs_both_views_and_says_so() -> None:
    raw = _raw()
    anchors = [Anchor(0, "TR"), Anchor(5, "SR")]
    with pytest.raises(TransferError, match="ahead_weight must be >= 0"):
        TransferConfig(ahead_weight=-1.0)
    with pytest.raises(TransferError, match=r"expected \(30, 12\) like the appearance, got \(29, 12\)"):
        with_ahead(raw, raw.appearance[:29])
    odd = RawFeatures(raw.appearance[:, :11], raw.motion, 1)
    with pytest.raises(TransferError, match="needs the frame's and the lane ahead's appearance side by side"):
        fit_transfer(odd, anchors, TransferConfig(components=4, ahead_weight=1.0), fps=1.0)
    model = fit_transfer(with_ahead(raw, raw.appearance), anchors, TransferConfig(components=4, ahead_weight=1.0), fps=1.0)
    with pytest.raises(TransferError, match=r"embeds 24 columns of appearance, the features have 12 \(it looks at the lane"):
        model.embed(raw)


def test_a_run_that_looks_ahead_round_trips_through_its_checkpoint(tmp_path) -> None:
    raw = with_ahead(_raw(), _raw(seed=3).appearance)
    anchors = [Anchor(0, "TR"), Anchor(5, "SR"), Anchor(10, "TR")]
    model = fit_transfer(raw, anchors, TransferConfig(components=4, ahead_weight=1.5), fps=1.0)
    path = save_transfer_checkpoint(tmp_path / "checkpoint.pt", model, anchors, raw.n_frames)
    loaded = load_transfer_checkpoint(path)
    assert loaded.config.ahead_weight == 1.5 and np.array_equal(loaded.embed(raw), model.embed(raw))


@pytest.mark.slow
def test_a_run_that_looks_ahead_caches_both_views_and_its_stream_labels_as_predict_does(transfer_run) -> None:
    # The module's run looks at the lane ahead: it is the default (ahead_weight = 1).
    store, data, part1, part2, outcome = transfer_run
    run = outcome.run
    assert run.status == "done" and load_transfer_checkpoint(run.checkpoint_path).config.ahead_weight == 1.0
    stride = feature_stride(part1.video.fps)
    plain = pipeline.features_path(data, part1.video, stride)
    assert plain.exists() and pipeline.ahead_features_path(data, part1.video, stride).exists()
    assert load_raw_features(plain).appearance.shape[1] == FEATURE_DIM  # runs without the view keep their cache
    offline = pipeline.predict_video(store, data, run.id, part2.video.id)
    raw = pipeline.video_features(data, part2.video, ahead=True)
    assert raw.appearance.shape[1] == 2 * FEATURE_DIM
    labeler, _, smooth_seconds = pipeline.online_labeler(store, data, run.id)
    cache = pipeline.video_cache(data, part2.video)
    stream = labeler.stream(cache.fps, smoothing_window(smooth_seconds, cache.fps), statistics=VideoStatistics.of(raw),
                            lookahead=int(10 * cache.fps))
    _, labels = _stream_labels(stream, cache)
    assert np.array_equal(labels, offline)
