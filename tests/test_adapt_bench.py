"""bench/adapt_top.py: its split network is the frozen backbone until trained, its training
moves only what it should, and its summary counts the targets as the issue sets them."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from annotator.core.anchors import Anchor
from annotator.method.backbone import FEATURE_DIM, backbone_features, load_backbone
from annotator.method.transfer import RawFeatures

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_adapt_top", ROOT / "bench" / "adapt_top.py")
adapt_top = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = adapt_top  # its dataclasses look their module up there
_spec.loader.exec_module(adapt_top)


@pytest.fixture(scope="module")
def net():
    return load_backbone()


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (3, 224, 224, 3), dtype=np.uint8)


@pytest.mark.parametrize("split", [13, 15])
def test_the_split_network_untrained_gives_the_frozen_features(net, frames, split):
    acts = adapt_top.front_activations(net, frames, split)
    top = adapt_top.AdaptedTop(net, split).eval()
    with torch.inference_mode():
        got = top.features(torch.from_numpy(acts.astype(np.float32))).numpy()
    want = backbone_features(net, frames)
    assert got.shape == (3, FEATURE_DIM)
    # The activations are stored as float16: the features agree to that precision, not bit for bit.
    assert np.abs(got - want).max() <= 2e-2 * np.abs(want).max()


def _drive(name, acts, anchors, n):
    drive = adapt_top.G.Drive(name, Path(name), ["SR"] * n, anchors)
    raw = RawFeatures(np.zeros((n, FEATURE_DIM), np.float32), np.zeros((n, 2), np.float32), 1)
    return adapt_top.DriveData(drive, raw, np.arange(n), 10.0, n, acts)


def test_adapting_trains_the_top_and_leaves_the_backbone_alone(net):
    rng = np.random.default_rng(1)
    acts = rng.normal(0, 1, (40, 192, 7, 7)).astype(np.float16)
    d = _drive("a", acts, [Anchor(0, "SR"), Anchor(20, "AT")], 40)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    untouched = adapt_top.AdaptedTop(net, 15)
    top = adapt_top.adapt(net, 15, [d], epochs=1, lr=1e-3, seed=0, log=lambda _: None)
    assert not top.training
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())  # a copy was trained
    moved = [not torch.equal(a, b) for a, b in zip(top.blocks.parameters(), untouched.blocks.parameters())]
    assert any(moved)
    raw = adapt_top.adapted_features(top, d)
    assert raw.appearance.shape == (40, FEATURE_DIM) and raw.appearance.dtype == np.float32
    np.testing.assert_array_equal(raw.motion, d.raw.motion)


def test_summary_means_and_targets():
    def s(strict, balanced, majority, recall):
        return {"strict": strict, "balanced": balanced, "majority_baseline": majority, "recall": recall}
    scores = {"x": s(0.92, 0.85, 0.5, {"SR": 0.9, "AT": 0.8}),
              "y": s(0.95, 0.70, 0.6, {"SR": 1.0, "TR": 0.4}),
              "z": s(0.80, 0.81, 0.7, {"SR": 0.8, "TR": 0.8, "AT": 0.6})}
    got = adapt_top.summary(scores)
    assert got["strict"] == 89.0 and got["balanced"] == 78.7 and got["majority"] == 60.0
    assert got["recall"] == {"SR": 90.0, "TR": 60.0, "AT": 70.0}
    assert got["balanced_80"] == ["x", "z"] and got["both_targets"] == ["x"]
