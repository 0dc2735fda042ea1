"""Training loop: presets, loss goes down, cancel, exact resume, atomic checkpoints, load_model."""

from __future__ import annotations

import math
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

from annotator.core.anchors import Anchor
from annotator.method.embed import embed_frames, load_model
from annotator.method.sampling import SamplingError
from annotator.method.train import (
    CHECKPOINT_NAME,
    CheckpointError,
    TrainConfig,
    learning_rate,
    read_checkpoint,
    ConcatenatedFrames,
    save_checkpoint,
    train,
    train_on_videos,
)

ANCHORS = [0, 12, 24, 36]


def toy_frames(n: int = 48, size: int = 64, segment: int = 12, seed: int = 0) -> np.ndarray:
    """Segments alternate horizontal and vertical stripes, with pixel noise."""
    rng = np.random.default_rng(seed)
    stripes = np.where((np.arange(size)[:, None] // 4) % 2 == 0, 200.0, 40.0) * np.ones((1, size))
    out = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        base = stripes if (i // segment) % 2 == 0 else stripes.T
        out[i] = np.clip(base[..., None] + rng.normal(0, 20, (size, size, 3)), 0, 255).astype(np.uint8)
    return out


FRAMES = toy_frames()
# 4 anchors x 4-frame windows / 4 queries a step: an epoch is 4 steps.
TINY = TrainConfig(input_size=64, width=0.25, head_hidden=32, embed_dim=16, batch_queries=4, n_negatives=8,
                   delta=3, steps=8, lr=1e-3, precision="fp32")


def test_presets():
    paper, fast = TrainConfig.paper(fps=30), TrainConfig.fast(fps=10)
    assert (paper.input_size, paper.embed_dim, paper.n_negatives, paper.head_hidden, paper.width, paper.delta) \
        == (224, 128, 16, 4096, 1.0, 15)
    assert (fast.input_size, fast.embed_dim, fast.n_negatives, fast.delta) == (112, 128, 16, 100)
    # The paper's sampling stays the paper preset's; the fast preset pairs by category, whole segments.
    assert (paper.pairing, paper.guard, paper.flip) == ("window", 0, 0.0)
    assert (fast.pairing, fast.guard, fast.flip) == ("category", 6, 0.5)
    assert fast.steps == 800 and fast.steps < paper.steps
    # The fast preset is an ensemble of three half-width encoders; the paper's is one AlexNet.
    assert (fast.members, fast.width, paper.members, paper.width) == (3, 0.5, 1, 1.0)
    assert fast.encoder_config().output_dim == 384 and paper.encoder_config().output_dim == 128
    assert TrainConfig.fast(steps=7).steps == 7


@pytest.mark.parametrize(
    "kwargs, message",
    [({"steps": 0}, "steps must be an integer >= 1"), ({"tau": 0}, "tau must be > 0"),
     ({"precision": "fp16"}, "precision must be one of"), ({"crop_scale_min": 0}, "crop_scale_min"),
     ({"input_size": 32}, "input_size")],
)
def test_config_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        replace(TINY, **kwargs)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_training_on_two_looks_lowers_the_loss(tmp_path, precision):
    result = train(FRAMES, ANCHORS, replace(TINY, steps=10, precision=precision), out_dir=tmp_path, device="cpu")
    assert result.steps == 10 and len(result.losses) == 10 and not result.cancelled
    assert abs(result.losses[0] - math.log(1 + 8)) < 0.1  # random init: all 9 logits about equal
    assert np.mean(result.losses[-3:]) < 0.5 * result.losses[0]


def test_progress_reports_every_step_and_an_epoch_checkpoint_is_written(tmp_path):
    seen = []

    def progress(step, total, loss, eta_s):
        on_disk = (tmp_path / CHECKPOINT_NAME).exists() and read_checkpoint(tmp_path / CHECKPOINT_NAME)["step"]
        seen.append((step, total, eta_s >= 0, on_disk))

    train(FRAMES, ANCHORS, replace(TINY, steps=6), out_dir=tmp_path, progress=progress, device="cpu")
    assert [s[:3] for s in seen] == [(i, 6, True) for i in range(1, 7)]
    assert [s[3] for s in seen] == [False] * 4 + [4, 4]  # the end of epoch 1 (step 4) is on disk


def test_cancel_stops_and_writes_a_checkpoint(tmp_path):
    asked = []

    def should_stop():
        asked.append(1)
        return len(asked) > 3

    result = train(FRAMES, ANCHORS, replace(TINY, steps=50), out_dir=tmp_path, should_stop=should_stop, device="cpu")
    assert result.cancelled and result.steps == 3 and len(result.losses) == 3
    ckpt = read_checkpoint(result.checkpoint_path)
    assert ckpt["step"] == 3 and ckpt["losses"] == result.losses and ckpt["anchors"] == ANCHORS
    assert sorted(p.name for p in tmp_path.iterdir()) == [CHECKPOINT_NAME]  # no temp file left


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tmp_path):
    full = train(FRAMES, ANCHORS, replace(TINY, steps=6), out_dir=tmp_path / "full", device="cpu")
    stop_after = iter([False, False, False, True])
    part = train(FRAMES, ANCHORS, replace(TINY, steps=6), out_dir=tmp_path / "part",
                 should_stop=lambda: next(stop_after), device="cpu")
    assert part.cancelled and part.steps == 3
    rest = train(FRAMES, ANCHORS, replace(TINY, steps=6), out_dir=tmp_path / "rest",
                 resume_from=part.checkpoint_path, device="cpu")
    assert rest.steps == 6 and rest.losses == full.losses
    a, b = read_checkpoint(full.checkpoint_path), read_checkpoint(rest.checkpoint_path)
    assert a["model"].keys() == b["model"].keys()
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])


def test_resume_refuses_another_config_or_other_anchors(tmp_path):
    done = train(FRAMES, ANCHORS, replace(TINY, steps=1), out_dir=tmp_path, device="cpu")
    with pytest.raises(CheckpointError, match=r"config differs .* \['lr'\]"):
        train(FRAMES, ANCHORS, replace(TINY, lr=0.1), out_dir=tmp_path, resume_from=done.checkpoint_path)
    with pytest.raises(CheckpointError, match="other anchors"):
        train(FRAMES, [0, 12, 30], TINY, out_dir=tmp_path, resume_from=done.checkpoint_path)
    with pytest.raises(CheckpointError, match="does not exist"):
        train(FRAMES, ANCHORS, TINY, out_dir=tmp_path, resume_from=tmp_path / "nope.pt")


def test_save_checkpoint_failure_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"format": "x", "step": 1})
    with pytest.raises(Exception):
        save_checkpoint(path, {"unpicklable": lambda: None})
    assert torch.load(path, weights_only=True) == {"format": "x", "step": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]
    with pytest.raises(CheckpointError, match="not a scenemark encoder checkpoint"):
        read_checkpoint(path)


def test_labels_are_not_needed_and_anchor_objects_work(tmp_path):
    result = train(FRAMES, [Anchor(f, "SR") for f in ANCHORS], replace(TINY, steps=1), out_dir=tmp_path, device="cpu")
    assert read_checkpoint(result.checkpoint_path)["anchors"] == ANCHORS


def test_train_reports_clipped_windows_and_rejects_bad_input(tmp_path):
    result = train(FRAMES, [0, 2, 24, 46], replace(TINY, steps=1), out_dir=tmp_path, device="cpu")
    assert result.notes == [
        "anchor 0 (frame 0): window clipped to 0..1 (2 of 4 frames) by the next anchor at frame 2",
        "anchor 3 (frame 46): window clipped to 46..47 (2 of 4 frames) by the video end (last frame 47)",
    ]
    with pytest.raises(ValueError, match="at least 3 anchors"):
        train(FRAMES, [0, 20], TINY, out_dir=tmp_path)
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\) uint8"):
        train(FRAMES.astype(np.float32), ANCHORS, TINY, out_dir=tmp_path)


def test_load_model_restores_the_trained_encoder(tmp_path):
    result = train(FRAMES, ANCHORS, replace(TINY, steps=2), out_dir=tmp_path, device="cpu")
    model = load_model(result.checkpoint_path, device="cpu")
    assert not model.training and model.config.embed_dim == 16
    state = read_checkpoint(result.checkpoint_path)["model"]
    assert all(torch.equal(model.state_dict()[k], state[k]) for k in state)
    z = embed_frames(model, FRAMES, batch_size=16, device="cpu", precision="fp32")
    # The two looks now embed apart: same-look frames are more similar than cross-look ones.
    look = (np.arange(48) // 12) % 2
    sim = z @ z.T
    assert sim[look[:, None] == look[None, :]].mean() > sim[look[:, None] != look[None, :]].mean()


def test_category_pairing_learns_the_looks_and_needs_labels(tmp_path):
    labelled = [Anchor(f, "AB"[(f // 12) % 2]) for f in ANCHORS]  # frames 0, 24: look A; 12, 36: look B
    config = replace(TINY, steps=10, pairing="category")
    result = train(FRAMES, labelled, config, out_dir=tmp_path, device="cpu")
    assert np.mean(result.losses[-3:]) < 0.5 * result.losses[0]
    assert read_checkpoint(result.checkpoint_path)["anchor_labels"] == ["A", "B", "A", "B"]
    with pytest.raises(ValueError, match="needs the anchors' labels"):
        train(FRAMES, ANCHORS, config, out_dir=tmp_path / "ints", device="cpu")
    relabelled = [Anchor(a.frame, "B" if a.label == "A" else "A") for a in labelled]
    with pytest.raises(CheckpointError, match="other labels"):
        train(FRAMES, relabelled, replace(config, steps=12), out_dir=tmp_path, resume_from=result.checkpoint_path)
    with pytest.raises(ValueError, match="pairing must be one of"):
        replace(TINY, pairing="neighbours")


def test_in_batch_negatives_learn_the_looks_and_resume_exactly(tmp_path):
    labelled = [Anchor(f, "AB"[(f // 12) % 2]) for f in ANCHORS]
    config = replace(TINY, steps=10, pairing="category", negatives="batch", batch_queries=6)
    full = train(FRAMES, labelled, config, out_dir=tmp_path / "full", device="cpu")
    # Random init: each image's 1 partner and 6 other-label images score about equally.
    assert abs(full.losses[0] - math.log(1 + 6)) < 0.2
    assert np.mean(full.losses[-3:]) < 0.5 * full.losses[0]
    stop_after = iter([False] * 4 + [True])
    part = train(FRAMES, labelled, config, out_dir=tmp_path / "part", should_stop=lambda: next(stop_after), device="cpu")
    rest = train(FRAMES, labelled, config, out_dir=tmp_path / "rest", resume_from=part.checkpoint_path, device="cpu")
    assert part.steps == 4 and rest.losses == full.losses
    with pytest.raises(ValueError, match='negatives "batch" needs pairing "category"'):
        replace(TINY, negatives="batch")
    with pytest.raises(ValueError, match="negatives must be one of"):
        replace(TINY, negatives="shared")


def test_an_ensemble_trains_each_member_and_resumes_exactly(tmp_path):
    config = replace(TINY, steps=10, members=2)
    full = train(FRAMES, ANCHORS, config, out_dir=tmp_path / "full", device="cpu")
    assert abs(full.losses[0] - math.log(1 + 8)) < 0.1  # the members' mean loss, both at chance
    assert np.mean(full.losses[-3:]) < 0.5 * full.losses[0]
    stop_after = iter([False] * 5 + [True])
    part = train(FRAMES, ANCHORS, config, out_dir=tmp_path / "part", should_stop=lambda: next(stop_after), device="cpu")
    rest = train(FRAMES, ANCHORS, config, out_dir=tmp_path / "rest", resume_from=part.checkpoint_path, device="cpu")
    assert part.steps == 5 and rest.losses == full.losses
    model = load_model(full.checkpoint_path, device="cpu")
    assert len(model.members) == 2
    z = embed_frames(model, FRAMES, device="cpu", precision="fp32")
    assert z.shape == (48, 32) and np.allclose(np.linalg.norm(z, axis=1), 1, atol=1e-5)
    look = (np.arange(48) // 12) % 2
    for half in (z[:, :16], z[:, 16:]):  # each member separates the looks on its own
        sim = half @ half.T * 2  # a member's part of z has length 1 / sqrt(2)
        assert sim[look[:, None] == look[None, :]].mean() > sim[look[:, None] != look[None, :]].mean()


def test_augmented_training_resumes_bit_for_bit(tmp_path):
    config = replace(TINY, steps=4, hue=30, saturation=0.3, grayscale=0.3, blur=0.5, flip=0.5, guard=1)
    full = train(FRAMES, ANCHORS, config, out_dir=tmp_path / "full", device="cpu")
    stop_after = iter([False, False, True])
    part = train(FRAMES, ANCHORS, config, out_dir=tmp_path / "part", should_stop=lambda: next(stop_after), device="cpu")
    rest = train(FRAMES, ANCHORS, config, out_dir=tmp_path / "rest", resume_from=part.checkpoint_path, device="cpu")
    assert part.steps == 2 and rest.losses == full.losses
    with pytest.raises(ValueError, match="flip is a probability"):
        replace(TINY, flip=2.0)


def test_cpu_threads_follow_the_environment(monkeypatch):
    from annotator.method.train import CPU_THREADS_ENV, cpu_threads

    monkeypatch.setenv(CPU_THREADS_ENV, "1")
    assert cpu_threads() == 1
    monkeypatch.setenv(CPU_THREADS_ENV, "two")
    with pytest.raises(ValueError, match="SCENEMARK_CPU_THREADS='two': expected a positive integer"):
        cpu_threads()
    monkeypatch.delenv(CPU_THREADS_ENV)
    assert cpu_threads() == (os.cpu_count() or 1)


def test_cosine_learning_rate_falls_from_lr_to_zero_and_constant_stays():
    config = TrainConfig(lr=1e-3, steps=4, lr_schedule="cosine")
    assert [round(learning_rate(config, k), 12) for k in range(5)] == [1e-3, 8.53553391e-4, 5e-4, 1.46446609e-4, 0.0]
    assert learning_rate(TrainConfig(lr=1e-3, steps=4), 3) == 1e-3
    assert (TrainConfig.fast().lr_schedule, TrainConfig.paper().lr_schedule) == ("cosine", "constant")
    with pytest.raises(ValueError, match="lr_schedule must be one of"):
        TrainConfig(lr_schedule="step")


def test_concatenated_frames_read_several_videos_as_one_sequence():
    a, b = FRAMES[:5], FRAMES[5:12]
    joined = ConcatenatedFrames([a, b])
    assert joined.shape == (12, 64, 64, 3) and len(joined) == 12
    idx = np.array([11, 0, 5, 4, 6, 11])
    assert np.array_equal(joined[idx], FRAMES[:12][idx])
    with pytest.raises(IndexError, match="0..11"):
        joined[np.array([12])]
    with pytest.raises(ValueError, match="one size"):
        ConcatenatedFrames([a, toy_frames(n=2, size=32)])


def test_training_on_two_videos_draws_from_both_and_records_the_anchors_end_to_end(tmp_path):
    # The toy drive cut in two: 24 frames with anchors 0, 12 and 24 frames with anchors 0, 12.
    first, second = FRAMES[:24], FRAMES[24:]
    result = train_on_videos([(first, [0, 12]), (second, [0, 12])], replace(TINY, steps=10), out_dir=tmp_path, device="cpu")
    assert result.steps == 10 and np.mean(result.losses[-3:]) < 0.5 * result.losses[0]
    ckpt = read_checkpoint(result.checkpoint_path)
    assert ckpt["anchors"] == [0, 12, 24, 36] and ckpt["n_frames"] == 48
    # One video is exactly train's run.
    one = train_on_videos([(FRAMES, ANCHORS)], replace(TINY, steps=3), out_dir=tmp_path / "one", device="cpu")
    assert one.losses == train(FRAMES, ANCHORS, replace(TINY, steps=3), out_dir=tmp_path / "two", device="cpu").losses
    with pytest.raises(SamplingError, match="training video 2 has one anchor"):
        train_on_videos([(first, [0, 12]), (second, [5])], TINY, out_dir=tmp_path / "lonely", device="cpu")
