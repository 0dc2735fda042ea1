"""Learn-nothing baselines on tiny hand-made frames: exact features, windows and labels."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.core.anchors import Anchor
from annotator.method.baselines import (
    BaselineInputError,
    anchor_windows,
    frame_features,
    nearest_rows,
    nearest_window_baseline,
)

CODES = ("A", "B")


def flat(*values: int) -> np.ndarray:
    """Frames of 2x2 pixels, each one uniform grey ``value``."""
    return np.stack([np.full((2, 2, 3), v, dtype=np.uint8) for v in values])


def test_anchor_windows_cut_at_next_anchor_and_video_end():
    anchors = [Anchor(3, "B"), Anchor(0, "A"), Anchor(9, "A")]
    assert anchor_windows(anchors, 11, 4) == [(0, 2, "A"), (3, 7, "B"), (9, 10, "A")]
    assert anchor_windows(anchors, 11, 0) == [(0, 0, "A"), (3, 3, "B"), (9, 9, "A")]


def test_pixel_features_are_the_scaled_pixels():
    frame = np.array([[[0, 0, 0], [255, 255, 255]], [[255, 0, 0], [0, 0, 255]]], dtype=np.uint8)
    feats = frame_features(frame[None], "pixels", pixel_size=(2, 2))
    assert feats.tolist() == [[0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 0, 1]]
    # Shrinking a uniform frame keeps its value.
    assert frame_features(flat(51), "pixels", pixel_size=(1, 1)).tolist() == [[0.2, 0.2, 0.2]]


def test_hist_features_count_joint_colour_bins():
    frame = np.array([[[0, 0, 0], [255, 255, 255]], [[255, 0, 0], [0, 0, 255]]], dtype=np.uint8)
    hist = frame_features(frame[None], "hist", hist_bins=2)
    # bin = (r * 2 + g) * 2 + b with each channel split at 128: black 0, blue 1, red 4, white 7
    assert hist.tolist() == [[0.25, 0.25, 0, 0, 0.25, 0, 0, 0.25]]


def test_nearest_rows_ties_go_to_the_lowest_index():
    refs = np.array([[0.0], [2.0], [5.0]])
    assert nearest_rows(np.array([[1.0], [4.0], [9.0], [-3.0]]), refs).tolist() == [0, 2, 2, 0]


def test_pixel_baseline_labels_by_nearest_window_frame():
    # Windows with delta 1: frames 0-1 are "A" (grey 0 and 10), frames 3-4 are "B" (250, 240);
    # frames 2 (200) and 5 (100) lie outside every window and must not be used.
    train = flat(0, 10, 200, 250, 240, 100)
    anchors = [Anchor(0, "A"), Anchor(3, "B")]
    queries = flat(20, 230, 110, 205, 100)
    labels = nearest_window_baseline(train, anchors, CODES, queries, delta=1, feature="pixels", pixel_size=(2, 2))
    assert labels.tolist() == [0, 1, 0, 1, 0]
    assert labels.dtype == np.int64
    # delta 2 takes frame 2 (200) into "A" and frame 5 (100) into "B": three queries change.
    wide = nearest_window_baseline(train, anchors, CODES, queries, delta=2, feature="pixels", pixel_size=(2, 2))
    assert wide.tolist() == [0, 1, 1, 0, 1]


def test_hist_baseline_uses_colour_not_layout():
    black, white = np.zeros((2, 2, 3), np.uint8), np.full((2, 2, 3), 255, np.uint8)
    train = np.stack([black, black, white, white])
    mostly_black = black.copy()
    mostly_black[0, 0] = 255
    mostly_white = white.copy()
    mostly_white[1, 1] = 0
    queries = np.stack([mostly_black, mostly_white, mostly_black[::-1, ::-1]])
    labels = nearest_window_baseline(train, [Anchor(0, "A"), Anchor(2, "B")], CODES, queries, delta=1,
                                     feature="hist", hist_bins=2)
    assert labels.tolist() == [0, 1, 0]


@pytest.mark.parametrize(
    "train, anchors, delta, feature, message",
    [
        (flat(0, 1).astype(np.float32), [Anchor(0, "A")], 1, "pixels", "train_frames: expected a \\(N, H, W, 3\\) uint8"),
        (flat(0, 1)[:, :, :, 0], [Anchor(0, "A")], 1, "pixels", "train_frames: expected"),
        (flat(0, 1), [Anchor(2, "A")], 1, "pixels", "anchor at frame 2 is outside"),
        (flat(0, 1), [Anchor(0, "C")], 1, "pixels", "unknown label 'C'"),
        (flat(0, 1), [], 1, "pixels", "at least one anchor"),
        (flat(0, 1), [Anchor(0, "A")], -1, "pixels", "delta -1"),
        (flat(0, 1), [Anchor(0, "A")], 1, "edges", "feature 'edges'"),
    ],
)
def test_bad_inputs_are_named(train, anchors, delta, feature, message):
    with pytest.raises(BaselineInputError, match=message):
        nearest_window_baseline(train, anchors, CODES, flat(0), delta, feature)
