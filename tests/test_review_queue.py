"""The doubt-ranked review queue (exact on tiny arrays)."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.method.review_queue import QueuedSpan, frame_order, review_queue, wrong_frames_found


def test_mismatch_and_unsure_spans_are_queued_the_likeliest_wrong_first() -> None:
    pred = np.array([0, 0, 1, 1, 0, 0, 0, 0, 2, 2, 2, 0])
    ref = np.array([0, 0, 0, 0, 0, 0, 0, 0, 2, 2, 2, -1])
    conf = np.array([.9, .9, .8, .6, .9, .2, .3, .4, .9, .9, .9, .1])
    queue = review_queue(pred, ref, conf)
    # Mismatch 2-3 (mean confidence 0.7: doubt 0.3) first, then the unsure agreeing run 5-7 (0.3:
    # doubt 0.7); frame 11 (no reference, 0.1) is one frame: under the 3 an unsure span needs.
    assert queue == [QueuedSpan(2, 3, "mismatch", pytest.approx(0.3)), QueuedSpan(5, 7, "unsure", pytest.approx(0.7))]
    assert [q.start for q in frame_order(queue)] == [2, 5]
    # Among the unsure spans, the more doubtful first.
    assert [q.start for q in review_queue(pred, ref, conf, min_unsure_frames=1)] == [2, 11, 5]
    # Without a confidence only the mismatches, in frame order.
    assert review_queue(pred, ref, None) == [QueuedSpan(2, 3, "mismatch", 0.5)]
    with pytest.raises(ValueError, match="one value per frame"):
        review_queue(pred, ref, conf[:3])


def test_a_walk_counts_the_wrong_frames_seen_within_a_share_of_the_frames() -> None:
    wrong = np.zeros(20, bool)
    wrong[[5, 6, 7, 15]] = True
    queue = [QueuedSpan(5, 7, "unsure", 0.7), QueuedSpan(14, 17, "mismatch", 0.4), QueuedSpan(0, 1, "mismatch", 0.1)]
    found = wrong_frames_found(queue, wrong, shares=(0.1, 0.2, 0.5))
    # 10 % = 2 frames: 5-6 (2 wrong of 4); 20 % = 4 frames: 5-7 and 14 (3); 50 %: all queued spans (4).
    assert found == {"0.1": 0.5, "0.2": 0.75, "0.5": 1.0}
    assert wrong_frames_found(queue, np.zeros(20, bool)) == {"0.1": None, "0.2": None, "0.5": None}
