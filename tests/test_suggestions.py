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
