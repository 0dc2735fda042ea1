"""annotator.method.confidence: margins, change distances, folds, the calibration fit, the doubt metrics."""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest

from annotator.method.confidence import (
    Calibration,
    ConfidenceError,
    anchor_segments,
    calibration_error,
    change_distance,
    clip_folds,
    doubt_features,
    error_auroc,
    errors_found,
    fit_calibration,
    held_out_calibration,
    ranked_by_doubt,
    score_margin,
    segment_folds,
)


def test_score_margin_is_second_best_minus_best() -> None:
    scores = np.array([[0.1, 0.4, 0.2], [0.5, 0.5, 0.9], [0.0, 1.0, 0.25]])
    assert score_margin(scores).tolist() == pytest.approx([0.1, 0.0, 0.25])
    assert score_margin(np.array([[0.3], [0.7]])).tolist() == [0.0, 0.0]  # one category: nothing to choose
    with pytest.raises(ConfidenceError, match=r"scores: expected shape \(frames, categories\), got \(3,\)"):
        score_margin(np.zeros(3))


def test_change_distance_counts_to_the_nearest_change_between_frames() -> None:
    assert change_distance(np.array([0, 0, 0, 1, 1, 2])).tolist() == [2.5, 1.5, 0.5, 0.5, 0.5, 0.5]
    assert change_distance(np.array([2, 2, 2])).tolist() == [math.inf] * 3
    assert change_distance(np.array([], dtype=int)).tolist() == []


def test_doubt_features_are_margin_and_log_seconds_to_a_change_capped_at_a_minute() -> None:
    scores = np.array([[0.1, 0.3], [0.2, 0.25], [0.4, 0.1], [0.4, 0.1]])
    f = doubt_features(scores, np.array([0, 0, 1, 1]), fps=2.0)
    assert f[:, 0].tolist() == pytest.approx([0.2, 0.05, 0.3, 0.3])
    assert f[:, 1].tolist() == pytest.approx(np.log1p([0.75, 0.25, 0.25, 0.75]).tolist())
    constant = doubt_features(scores, np.zeros(4, int), fps=2.0)
    assert constant[:, 1].tolist() == pytest.approx([math.log1p(60.0)] * 4)
    with pytest.raises(ConfidenceError, match="scores cover 4 frames, labels 3"):
        doubt_features(scores, np.zeros(3, int), fps=2.0)
    with pytest.raises(ConfidenceError, match="fps: expected > 0, got 0"):
        doubt_features(scores, np.zeros(4, int), fps=0)


def test_anchor_segments_and_round_robin_folds_skip_a_label_seen_once() -> None:
    ref = np.array([-1, 0, 0, 1, 1, 0, 2, 2, 0, 1])
    assert anchor_segments(ref) == [(1, 3, 0), (3, 5, 1), (5, 6, 0), (6, 8, 2), (8, 9, 0), (9, 10, 1)]
    folds = segment_folds(ref, 2)
    # Label 2 has one segment: never held out. The others alternate: (1,3,0) (3,5,1) (5,6,0) (8,9,0) (9,10,1).
    assert [np.flatnonzero(m).tolist() for m in folds] == [[1, 2, 5, 9], [3, 4, 8]]
    assert segment_folds(np.array([0, 0, 1, 1]), 3) == []  # every label seen once: nothing to hold out
    with pytest.raises(ConfidenceError, match="n_folds: expected >= 2, got 1"):
        segment_folds(ref, 1)


def test_fit_calibration_recovers_a_known_logistic_curve() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, size=(20000, 1))
    p = 1 / (1 + np.exp(-(2.0 * x[:, 0] - 0.5)))
    y = rng.uniform(size=p.size) < p
    cal = fit_calibration(x, y, folds=4)
    assert cal.weights[0] == pytest.approx(2.0, abs=0.1) and cal.bias == pytest.approx(-0.5, abs=0.06)
    assert (cal.held_out_frames, cal.folds) == (20000, 4) and cal.held_out_accuracy == pytest.approx(y.mean())
    assert cal.confidence(np.array([[0.25]])) == pytest.approx([1 / (1 + np.exp(-(cal.weights[0] * 0.25 + cal.bias)))])


def test_fit_calibration_drops_a_feature_that_would_make_a_wider_margin_less_sure() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, size=(5000, 2))
    p = 1 / (1 + np.exp(-(3.0 * x[:, 0] - 2.0 * x[:, 1])))  # the second feature pulls the wrong way
    y = rng.uniform(size=p.size) < p
    cal = fit_calibration(x, y)
    assert cal.weights[1] == 0.0 and cal.weights[0] > 0
    alone = fit_calibration(x[:, :1], y)  # the same as fitting without it
    assert cal.weights[0] == pytest.approx(alone.weights[0]) and cal.bias == pytest.approx(alone.bias)


def test_fit_calibration_stays_finite_when_all_are_right() -> None:
    cal = fit_calibration(np.array([[0.1], [0.5], [0.9]]), np.ones(3, bool))
    assert all(math.isfinite(v) for v in (*cal.weights, cal.bias))
    assert (cal.confidence(np.array([[0.5]])) > 0.5).all()
    with pytest.raises(ConfidenceError, match="expected finite values"):
        fit_calibration(np.array([[np.inf]]), np.ones(1, bool))
    with pytest.raises(ConfidenceError, match=r"features \(2, 1\) and correct \(3,\)"):
        fit_calibration(np.zeros((2, 1)), np.ones(3, bool))


def test_calibration_round_trips_through_a_dict_and_checks_shapes() -> None:
    cal = Calibration((1.5, -0.25), 0.5, 100, 0.75, 5)
    from dataclasses import asdict

    assert Calibration.from_dict(asdict(cal)) == cal
    with pytest.raises(ConfidenceError, match="expected weights, bias"):
        Calibration.from_dict({"weights": [1.0]})
    with pytest.raises(ConfidenceError, match=r"features: expected shape \(frames, 2\), got \(3, 1\)"):
        cal.confidence(np.zeros((3, 1)))


def test_held_out_calibration_labels_each_fold_without_it() -> None:
    # Four segments of two labels, 10 frames each; the rule labels a held-out frame by the label of
    # the nearest frame it was fitted on.
    ref = np.repeat([0, 1, 0, 1], 10)
    seen: list[list[int]] = []

    def label_fold(fit_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        seen.append(np.flatnonzero(fit_ref < 0).tolist())
        known = np.flatnonzero(fit_ref >= 0)
        nearest = known[np.abs(np.arange(ref.size)[:, None] - known[None, :]).argmin(axis=1)]
        labels = fit_ref[nearest]
        scores = np.stack([labels == 1, labels == 0], axis=1).astype(float)  # lower = closer
        return scores, labels

    cal = held_out_calibration(ref, fps=10.0, label_fold=label_fold, n_folds=2)
    assert seen == [list(range(0, 10)) + list(range(20, 30)), list(range(10, 20)) + list(range(30, 40))]
    assert cal is not None and (cal.held_out_frames, cal.folds) == (40, 2)
    # Holding out both 0-segments labels them 1 everywhere: every held-out frame is wrong.
    assert cal.held_out_accuracy == 0.0
    assert held_out_calibration(np.repeat([0, 1], 10), 10.0, label_fold) is None  # nothing can be held out


def test_clip_folds_hold_out_each_clip_where_another_clip_has_its_labels() -> None:
    # Clips at 0, 6, 12: labels 0 0 1 1 -1 -1 | 0 0 0 2 2 2 | 1 1 0 0
    ref = np.array([0, 0, 1, 1, -1, -1, 0, 0, 0, 2, 2, 2, 1, 1, 0, 0])
    folds = clip_folds(ref, [0, 6, 12])
    assert [np.flatnonzero(m).tolist() for m in folds] == [[0, 1, 2, 3], [6, 7, 8], [12, 13, 14, 15]]  # label 2 is only in clip 2
    assert clip_folds(ref, [0]) == []  # one clip: no label is elsewhere
    assert [np.flatnonzero(m).tolist() for m in clip_folds(ref, [6, 99])] == [[0, 1, 2, 3], [6, 7, 8, 12, 13, 14, 15]]  # 99 ignored


def test_held_out_calibration_leaves_one_clip_out_of_a_joined_video() -> None:
    ref = np.repeat([0, 1, 0, 1], 10)  # two clips of 20 frames, each with a segment of each label
    seen: list[list[int]] = []

    def label_fold(fit_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        seen.append(np.flatnonzero(fit_ref < 0).tolist())
        labels = np.where(fit_ref >= 0, fit_ref, np.repeat([0, 1, 0, 1], 10))  # right everywhere
        return np.stack([labels == 1, labels == 0], axis=1).astype(float), labels

    cal = held_out_calibration(ref, 10.0, label_fold, n_folds=2, clip_starts=[0, 20])
    assert seen == [list(range(20)), list(range(20, 40))]
    assert (cal.held_out, cal.folds, cal.held_out_frames, cal.held_out_accuracy) == ("clips", 2, 40, 1.0)
    seen.clear()  # a clip list that gives one fold falls back to the segments
    assert held_out_calibration(ref, 10.0, label_fold, n_folds=2, clip_starts=[0]).held_out == "segments"
    assert len(seen) == 2 and seen[0] == list(range(0, 10)) + list(range(20, 30))
    assert Calibration.from_dict({k: v for k, v in asdict(cal).items() if k != "held_out"}).held_out == "segments"


def test_doubt_metrics_on_a_tiny_ranking() -> None:
    conf = np.array([0.9, 0.2, 0.8, 0.1, 0.95, 0.5, 0.7, 0.6, 0.85, 0.3])
    wrong = np.array([0, 1, 0, 1, 0, 0, 0, 1, 0, 0], bool)
    assert ranked_by_doubt(conf).tolist() == [3, 1, 9, 5, 7, 6, 2, 8, 0, 4]
    found = errors_found(conf, wrong, shares=(0.2, 0.5))
    assert found["0.2"] == {"doubt": pytest.approx(2 / 3), "frame_order": pytest.approx(1 / 3)}
    assert found["0.5"] == {"doubt": pytest.approx(1.0), "frame_order": pytest.approx(2 / 3)}
    # Wrong frames' confidences 0.2, 0.1, 0.6 against seven right ones: 7 + 7 + 5 pairs ranked right of 21.
    assert error_auroc(conf, wrong) == pytest.approx(19 / 21)
    assert error_auroc(np.array([0.5, 0.5]), np.array([True, False])) == 0.5  # a tie counts half
    assert error_auroc(conf, np.zeros(10, bool)) is None
    assert errors_found(conf, np.zeros(10, bool), shares=(0.2,)) == {"0.2": {"doubt": None, "frame_order": None}}
    # Two bins: [0, 0.5) holds 0.2, 0.1, 0.3 (mean 0.2, 1 of 3 right); [0.5, 1] the rest (mean 0.7857, 6 of 7 right).
    expected = 0.3 * abs(0.2 - 1 / 3) + 0.7 * abs(np.mean([0.9, 0.8, 0.95, 0.5, 0.7, 0.6, 0.85]) - 6 / 7)
    assert calibration_error(conf, ~wrong, bins=2) == pytest.approx(expected)
    assert calibration_error(np.zeros(0), np.zeros(0, bool)) is None
