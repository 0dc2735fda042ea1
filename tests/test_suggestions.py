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
