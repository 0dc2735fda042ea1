"""Anchor windows and contrastive batches (annotator.method.sampling)."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.method.sampling import (
    video_windows,
    SamplingError,
    Window,
    anchor_windows,
    default_delta,
    sample_batch,
    sample_by_category,
    sample_from_plan,
    sample_pairs_by_category,
)


def test_default_delta_is_half_a_second_rounded_half_up():
    assert [default_delta(f) for f in (30, 10, 25, 29.97, 1, 0.5)] == [15, 5, 13, 15, 1, 1]
    assert default_delta(30, window_seconds=1.0) == 30


@pytest.mark.parametrize("fps", [0, -5, float("nan")])
def test_default_delta_rejects_bad_fps(fps):
    with pytest.raises(ValueError, match="fps must be a positive number"):
        default_delta(fps)


def test_windows_unclipped_sorted_from_unsorted_input():
    plan = anchor_windows([30, 0, 10], n_frames=40, delta=3)
    assert plan.windows == [Window(0, 0, 3), Window(1, 10, 13), Window(2, 30, 33)]
    assert plan.notes == []
    assert plan.total_frames == 12


def test_window_clipped_at_next_anchor_is_reported():
    plan = anchor_windows([0, 2, 10], n_frames=20, delta=5)
    assert plan.windows == [Window(0, 0, 1), Window(1, 2, 7), Window(2, 10, 15)]
    assert plan.notes == ["anchor 0 (frame 0): window clipped to 0..1 (2 of 6 frames) by the next anchor at frame 2"]


def test_window_past_the_video_end_is_clipped_and_reported():
    plan = anchor_windows([0, 10, 18], n_frames=20, delta=5)
    assert plan.windows[-1] == Window(2, 18, 19)
    assert plan.notes == ["anchor 2 (frame 18): window clipped to 18..19 (2 of 6 frames) by the video end (last frame 19)"]


def test_fewer_than_three_anchors_is_a_clear_error():
    with pytest.raises(SamplingError, match=r"at least 3 anchors .* got 2"):
        anchor_windows([0, 10], n_frames=20, delta=2)
    with pytest.raises(ValueError, match="got 0"):
        sample_batch([], 20, 2, 4, 4, np.random.default_rng(0))


@pytest.mark.parametrize(
    "anchors, n_frames, delta, message",
    [
        ([0, 5, 5], 20, 2, "two anchors at frame 5"),
        ([0, 5, 20], 20, 2, r"anchor at frame 20 is outside the video \(0..19\)"),
        ([-1, 5, 9], 20, 2, "anchor at frame -1 is outside"),
        ([0, 5, 9], 20, -1, "delta must be an integer >= 0"),
        ([0, 5, 9], 0, 2, "n_frames must be a positive integer"),
        ([0.5, 5, 9], 20, 2, "integer frame numbers"),
    ],
)
def test_bad_inputs_name_the_problem(anchors, n_frames, delta, message):
    with pytest.raises(SamplingError, match=message):
        anchor_windows(anchors, n_frames, delta)


def test_one_frame_windows_give_exact_batches():
    # delta = 0: the query is the anchor frame, the positive is the query itself, and the
    # negatives can only be the neighbouring anchors' frames.
    idx = sample_batch([0, 5, 9], n_frames=12, delta=0, batch_queries=3, n_negatives=4, rng=np.random.default_rng(0))
    rows = {int(r[0]): r.tolist() for r in idx}
    assert rows[0] == [0, 0, 5, 5, 5, 5]  # first anchor: only the next one
    assert rows[9] == [9, 9, 5, 5, 5, 5]  # last anchor: only the previous one
    assert rows[5][:2] == [5, 5] and set(rows[5][2:]) <= {0, 9}


def _window_of(plan, frame):
    (w,) = [w for w in plan.windows if w.start <= frame <= w.end]
    return w


def test_batch_columns_follow_the_sampling_rule():
    anchors, n_frames, delta = [0, 20, 40, 60], 70, 6
    plan = anchor_windows(anchors, n_frames, delta)
    idx = sample_batch(anchors, n_frames, delta, batch_queries=50, n_negatives=6, rng=np.random.default_rng(1))
    assert idx.shape == (50, 8) and idx.dtype == np.int64
    for q, p, *negs in idx.tolist():
        w = _window_of(plan, q)
        assert w.start <= p <= w.end and p != q
        neighbours = [v for v in plan.windows if abs(v.anchor_index - w.anchor_index) == 1]
        assert all(any(v.start <= n <= v.end for v in neighbours) for n in negs)
        assert len(set(negs)) == len(negs)  # every neighbourhood holds >= 7 frames: no replacement
    assert {_window_of(plan, q).anchor_index for q in idx[:, 0]} == {0, 1, 2, 3}


def test_negatives_drawn_with_replacement_when_the_windows_are_small():
    # Windows of 2 frames: the middle anchor's neighbours hold 4 frames, the ends' only 2.
    idx = sample_batch([0, 10, 20], n_frames=30, delta=1, batch_queries=3, n_negatives=16, rng=np.random.default_rng(2))
    for q, p, *negs in idx.tolist():
        allowed = {0: {10, 11}, 10: {0, 1, 20, 21}, 20: {10, 11}}[q - q % 10]
        assert set(negs) == allowed  # 16 draws from <= 4 frames hit each of them
        assert p == q + 1 - 2 * (q % 10)  # the window's other frame


def test_batch_of_more_queries_than_anchors_reuses_anchors():
    idx = sample_batch([0, 10, 20], n_frames=30, delta=2, batch_queries=7, n_negatives=2, rng=np.random.default_rng(3))
    assert idx.shape == (7, 4)


def test_same_seed_same_batch_and_plan_path_matches():
    args = ([3, 17, 40, 41, 90], 100, 5, 6, 16)
    a = sample_batch(*args, np.random.default_rng(7))
    b = sample_batch(*args, np.random.default_rng(7))
    c = sample_from_plan(anchor_windows(*args[:3]), 6, 16, np.random.default_rng(7))
    assert np.array_equal(a, b) and np.array_equal(a, c)
    assert not np.array_equal(a, sample_batch(*args, np.random.default_rng(8)))


@pytest.mark.parametrize("batch_queries, n_negatives, message", [(0, 4, "batch_queries"), (4, 0, "n_negatives")])
def test_batch_sizes_must_be_positive(batch_queries, n_negatives, message):
    with pytest.raises(SamplingError, match=message):
        sample_batch([0, 5, 9], 12, 1, batch_queries, n_negatives, np.random.default_rng(0))


def test_window_bounds_is_the_one_window_definition() -> None:
    from annotator.core.anchors import window_bounds

    # cut before the next anchor (frame 12 -> 11), at delta (0 + 5), and at the video end (19)
    assert window_bounds([0, 12, 14, 18], 20, 5) == [(0, 5), (12, 13), (14, 17), (18, 19)]
    assert window_bounds([3], 4, 0) == [(3, 3)]
    with pytest.raises(ValueError, match="delta"):
        window_bounds([0, 5], 10, -1)


def test_guard_leaves_out_the_frames_before_the_next_anchor_and_says_so():
    plan = anchor_windows([0, 10, 20], n_frames=30, delta=100, guard=3)
    # Windows end 3 frames before the next anchor; the last one only at the video end.
    assert plan.windows == [Window(0, 0, 6), Window(1, 10, 16), Window(2, 20, 29)]
    assert plan.notes[0] == ("anchor 0 (frame 0): window clipped to 0..6 (7 of 101 frames) by the next anchor at "
                             "frame 10 less a guard of 3")
    assert plan.notes[2] == "anchor 2 (frame 20): window clipped to 20..29 (10 of 101 frames) by the video end (last frame 29)"


def test_guard_keeps_at_least_the_anchor_frame_and_leaves_short_windows_alone():
    plan = anchor_windows([0, 2, 10], n_frames=20, delta=3, guard=5)
    assert plan.windows == [Window(0, 0, 0), Window(1, 2, 4), Window(2, 10, 13)]
    with pytest.raises(SamplingError, match="guard must be an integer >= 0"):
        anchor_windows([0, 2, 10], n_frames=20, delta=3, guard=-1)


def test_category_pairing_takes_the_positive_from_another_anchor_of_the_label():
    # Anchors 0, 10, 20, 30 labelled A, B, A, B; one-frame windows make every draw exact.
    plan = anchor_windows([0, 10, 20, 30], n_frames=40, delta=0)
    batch = sample_by_category(plan, [0, 1, 0, 1], batch_queries=4, n_negatives=3, rng=np.random.default_rng(0))
    assert sorted(batch[:, 0].tolist()) == [0, 10, 20, 30]  # 4 queries, 4 anchors: each once
    partner = {0: 20, 20: 0, 10: 30, 30: 10}
    other = {0: {10, 30}, 20: {10, 30}, 10: {0, 20}, 30: {0, 20}}
    for q, p, *neg in batch.tolist():
        assert p == partner[q] and set(neg) <= other[q]


def test_pairs_for_in_batch_negatives_carry_their_labels():
    plan = anchor_windows([0, 10, 20, 30], n_frames=40, delta=0)
    pairs, labels = sample_pairs_by_category(plan, [0, 1, 0, 1], batch_pairs=4, rng=np.random.default_rng(0))
    assert pairs.shape == (4, 2) and sorted(pairs[:, 0].tolist()) == [0, 10, 20, 30]
    partner = {0: 20, 20: 0, 10: 30, 30: 10}
    label_of = {0: 0, 20: 0, 10: 1, 30: 1}
    for (q, p), label in zip(pairs.tolist(), labels.tolist()):
        assert p == partner[q] and label == label_of[q]
    with pytest.raises(SamplingError, match="at least two labels"):
        sample_pairs_by_category(plan, [1, 1, 1, 1], 4, np.random.default_rng(0))
    with pytest.raises(SamplingError, match="batch_pairs must be an integer >= 2"):
        sample_pairs_by_category(plan, [0, 1, 0, 1], 1, np.random.default_rng(0))


def test_category_pairing_falls_back_to_the_own_window_and_needs_two_labels():
    plan = anchor_windows([0, 10, 20], n_frames=30, delta=0)
    batch = sample_by_category(plan, [0, 1, 0], batch_queries=3, n_negatives=2, rng=np.random.default_rng(1))
    row = batch[batch[:, 0] == 10][0]
    assert row.tolist() == [10, 10, row[2], row[3]] and set(row[2:].tolist()) <= {0, 20}
    with pytest.raises(SamplingError, match="at least two labels"):
        sample_by_category(plan, [1, 1, 1], 2, 2, np.random.default_rng(0))
    with pytest.raises(SamplingError, match="one label per window"):
        sample_by_category(plan, [0, 1], 2, 2, np.random.default_rng(0))


def test_windows_of_several_videos_stay_in_their_video_and_number_frames_end_to_end():
    # Video 1: 10 frames, anchors 0, 6; video 2: 8 frames, anchors 0, 3, 7 (frames 10, 13, 17 end to end).
    plan = video_windows([[0, 6], [3, 0, 7]], [10, 8], delta=4)
    assert [(w.anchor_index, w.start, w.end, w.video) for w in plan.windows] == [
        (0, 0, 4, 0), (1, 6, 9, 0), (2, 10, 12, 1), (3, 13, 16, 1), (4, 17, 17, 1)]
    assert plan.notes == ["video 1: anchor 1 (frame 6): window clipped to 6..9 (4 of 5 frames) by the video end (last frame 9)",
                          "video 2: anchor 0 (frame 0): window clipped to 0..2 (3 of 5 frames) by the next anchor at frame 3",
                          "video 2: anchor 1 (frame 3): window clipped to 3..6 (4 of 5 frames) by the next anchor at frame 7",
                          "video 2: anchor 2 (frame 7): window clipped to 7..7 (1 of 5 frames) by the video end (last frame 7)"]
    # Anchor 1 ends video 1 and anchor 2 starts video 2: neither is the other's neighbour.
    assert [w.anchor_index for w in plan.neighbours(1)] == [0]
    assert [w.anchor_index for w in plan.neighbours(2)] == [3]
    batch = sample_from_plan(plan, 50, 16, np.random.default_rng(0))
    video_of = np.array([0] * 10 + [1] * 8)
    assert (video_of[batch[:, 2:]] == video_of[batch[:, :1]]).all()  # every negative from the query's own video


def test_a_video_without_anchors_or_alone_with_one_is_named():
    with pytest.raises(SamplingError, match="training video 2 has no anchors"):
        video_windows([[0, 5, 9], []], [10, 10], delta=2)
    with pytest.raises(SamplingError, match="training needs at least 3 anchors .* got 2 in 2 videos"):
        video_windows([[0], [4]], [10, 10], delta=2)
    with pytest.raises(SamplingError, match=r"training video 2: anchor at frame 12 is outside the video \(0..9\)"):
        video_windows([[0, 5], [12]], [10, 10], delta=2)
    lonely = video_windows([[0, 5], [4]], [10, 10], delta=2)
    with pytest.raises(SamplingError, match=r"training video 2 has one anchor: its window has no neighbouring"):
        lonely.check_neighbours()
    with pytest.raises(SamplingError, match="training video 2 has one anchor"):
        sample_from_plan(lonely, 20, 4, np.random.default_rng(1))
