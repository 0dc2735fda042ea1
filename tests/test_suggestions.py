"""Suggested anchors from a run's labels (exact on tiny arrays)."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.core.anchors import Anchor
from annotator.method.suggestions import Suggestion, matches_within, suggest_anchors

CODES = ["SR", "TR", "AT"]


def test_changes_without_an_anchor_are_suggested_and_anchors_on_no_change_are_flagged() -> None:
    # Predicted: SR 0-9, TR 10-19, one AT frame at 20, TR 21-29, AT 30-39.
    pred = np.array([0] * 10 + [1] * 10 + [2] + [1] * 9 + [2] * 10)
    anchors = [Anchor(0, "SR"), Anchor(11, "TR"), Anchor(25, "AT")]
    got = suggest_anchors(pred, anchors, CODES, window=2, min_frames=2)
    # 10 has the anchor at 11 near it; the flicker at 20 is merged away; 30 (AT) has none near:
    # suggested. The anchor at 25 has no predicted change within 2 frames: flagged.
    assert got == [Suggestion(25, "AT", "check"), Suggestion(30, "AT", "add")]
    # Frame by frame, the flicker is two changes (into AT and back).
    assert [s.frame for s in suggest_anchors(pred, anchors, CODES, window=2) if s.kind == "add"] == [20, 21, 30]
    assert suggest_anchors(pred, [], CODES, window=2, min_frames=2) == [Suggestion(10, "TR", "add"),
                                                                        Suggestion(30, "AT", "add")]
    with pytest.raises(ValueError, match="window -1"):
        suggest_anchors(pred, anchors, CODES, window=-1)


def test_matches_within_a_window() -> None:
    assert matches_within([10, 20, 31], [12, 30], window=2) == [True, False, True]
    assert matches_within([5], [], window=2) == [False]


def test_the_nearest_change_and_the_drivers_lag() -> None:
    from annotator.method.suggestions import driver_lag, nearest_change

    pred = np.array([0] * 10 + [1] * 10 + [2] * 10)  # changes at 10 and 20
    assert nearest_change(pred, 13, window=5) == 10 and nearest_change(pred, 15, window=5) == 10  # ties: earlier
    assert nearest_change(pred, 13, window=2) is None and nearest_change(pred, 13, window=5, low=11) is None
    anchors = [Anchor(0, "SR"), Anchor(13, "TR"), Anchor(22, "AT")]  # 3 and 2 frames late
    assert driver_lag(pred, anchors, window=5) == (2.5, 2)
    assert driver_lag(pred, anchors[:1], window=5) == (None, 0)


def test_embedding_jumps_and_their_peaks_are_exact() -> None:
    from annotator.method.suggestions import embedding_jumps, jump_peaks

    z = np.array([[1.0, 0.0]] * 6 + [[0.0, 1.0]] * 6)
    # Frame t compares the mean of the 3 frames before it with the 3 from it: 1 - cos = 1 at 6.
    # At 4: (3, 0) against (2, 1), cos 2/sqrt(5); at 5: (3, 0) against (1, 2), cos 1/sqrt(5).
    expected = [0, 0, 0, 0, 1 - 2 / 5 ** 0.5, 1 - 1 / 5 ** 0.5, 1, 1 - 1 / 5 ** 0.5, 1 - 2 / 5 ** 0.5, 0, 0, 0]
    assert embedding_jumps(z, 3) == pytest.approx(expected)
    assert embedding_jumps(z, 7).tolist() == [0.0] * 12  # no room for two windows
    from annotator.method.suggestions import anchored_floor, robust_floor

    score = np.array([0, .1, .1, .1, .9, .1, .1, .1, .5, .1, .1, .1, 0])
    assert robust_floor(score, 3) == pytest.approx(0.1)  # the median and MAD of the non-zero scores: .1 and 0
    assert jump_peaks(score, 2, floor=0.2) == [4, 8]
    assert jump_peaks(score, 3, floor=0.2) == [4, 8] and jump_peaks(score, 4, floor=0.2) == [4]  # 8 is within 4 of 4
    assert jump_peaks(score, 2, floor=0.6) == [4] and jump_peaks(np.zeros(5), 2, floor=0.0) == []
    # The largest score from 2 windows before each anchor (the first left out) to one after: .9, .5, .1.
    anchors = [Anchor(0, "SR"), Anchor(5, "TR"), Anchor(9, "AT"), Anchor(12, "SR")]
    assert anchored_floor(score, anchors, 1, 0.5) == pytest.approx(0.5)
    assert anchored_floor(score, anchors, 1, 0.0) == pytest.approx(0.1)
    assert anchored_floor(score, anchors[:3], 1, 0.5) is None  # under three anchors after the first


def test_a_jump_in_the_embeddings_is_suggested_where_the_labels_show_no_change() -> None:
    pred = np.array([0] * 60)  # the run labels the whole video SR ...
    rng = np.random.default_rng(0)
    z = np.concatenate([np.tile([1.0, 0.0, 0.0], (30, 1)), np.tile([0.0, 1.0, 0.0], (30, 1))])
    z += rng.normal(scale=0.05, size=z.shape)  # ... but its embeddings jump at 30
    divergences = np.tile([0.1, 0.3, 0.2], (60, 1))  # SR best everywhere, AT second
    got = suggest_anchors(pred, [Anchor(0, "SR")], CODES, window=5, z=z, divergences=divergences)
    assert got == [Suggestion(30, "AT", "add", "embeddings")]  # the best category but the one before
    # An anchor near the jump covers it (and is flagged, the labels showing no change at it).
    assert suggest_anchors(pred, [Anchor(0, "SR"), Anchor(33, "TR")], CODES, window=5, z=z) == [Suggestion(33, "TR", "check")]
    assert suggest_anchors(pred, [Anchor(0, "SR")], CODES, window=5, z=z)[0].label == "SR"  # no divergences: the labels'


def test_score_jumps_and_the_change_score_are_exact() -> None:
    from annotator.method.suggestions import change_score, embedding_jumps, score_jumps

    d = np.array([[1.0, 0.0]] * 4 + [[0.0, 1.0]] * 4)
    # At 3: the mean of (1, 0), (1, 0) against that of (1, 0), (0, 1); at 4: (1, 0) against (0, 1).
    assert score_jumps(d, 2) == pytest.approx([0, 0, 0, 0.5 ** 0.5, 2 ** 0.5, 0.5 ** 0.5, 0, 0])
    z = d.copy()
    jumps = embedding_jumps(z, 2)
    assert change_score(z, None, 2) == pytest.approx(jumps / np.median(jumps[jumps > 0]))
    both = change_score(z, d, 2)
    assert both == pytest.approx(jumps / np.median(jumps[jumps > 0]) + score_jumps(d, 2) / 0.5 ** 0.5)
    assert change_score(z, np.ones((8, 2)), 2) == pytest.approx(change_score(z, None, 2))  # flat scores add nothing
