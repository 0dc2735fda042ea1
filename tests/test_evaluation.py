"""Table I arithmetic, mismatch spans, confusion / per-class scores, boundary F1, evaluate()."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from annotator.method.evaluation import (
    VERDICT_AG,
    VERDICT_FN,
    EvaluationError,
    boundary_f1,
    change_points,
    confusion_matrix,
    evaluate,
    mismatch_spans,
    per_class_scores,
    simulated_reviewer,
    strict_accuracy,
    table_one,
    verdicts_from_spans,
)

# 12 frames; frames 0-1 have no reference. Mismatches (ref >= 0, pred != ref): 4, 5, 8, 9, 10.
REF = np.array([-1, -1, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
PRED = np.array([1, 1, 0, 0, 1, 2, 1, 1, 0, 0, 0, 2])
TRUTH = np.array([0, 0, 0, 0, 1, 1, 1, 1, 0, 1, 0, 2])


def test_mismatch_spans_and_strict_accuracy() -> None:
    assert mismatch_spans(PRED, REF) == [(4, 5), (8, 10)]
    assert strict_accuracy(PRED, REF) == pytest.approx(5 / 10)
    assert mismatch_spans(REF, REF) == []
    assert math.isnan(strict_accuracy([0], [-1]))


def test_table_one_arithmetic() -> None:
    verdicts = np.zeros(12, np.int8)
    verdicts[[4, 8, 9]] = VERDICT_AG
    verdicts[5] = VERDICT_FN
    verdicts[2] = VERDICT_FN  # on a matching frame: ignored
    t = table_one(PRED, REF, verdicts)
    assert (t.n_reference, t.tp, t.ag, t.fn, t.unreviewed) == (10, 5, 3, 1, 1)
    assert (t.tp_pct, t.ag_pct, t.fn_pct, t.unreviewed_pct) == (50.0, 30.0, 10.0, 10.0)
    assert t.positive_pct == 80.0
    spans = table_one(PRED, REF, [(4, 4, VERDICT_AG), (5, 5, VERDICT_FN), (8, 9, VERDICT_AG)])
    assert spans == t
    assert table_one(PRED, REF).unreviewed == 5
    with pytest.raises(EvaluationError, match="verdicts"):
        table_one(PRED, REF, np.full(12, 3, np.int8))
    with pytest.raises(EvaluationError, match="outside the video"):
        verdicts_from_spans(12, [(10, 12, VERDICT_AG)])


def test_confusion_and_per_class_scores() -> None:
    cm = confusion_matrix(PRED, REF, 3)
    np.testing.assert_array_equal(cm, [[2, 1, 1], [2, 2, 0], [1, 0, 1]])
    s = per_class_scores(cm)
    assert s[0].precision == pytest.approx(2 / 5) and s[0].recall == pytest.approx(2 / 4)
    assert s[0].f1 == pytest.approx(2 * 0.4 * 0.5 / 0.9)
    assert (s[1].precision, s[1].recall, s[1].support) == (pytest.approx(2 / 3), 0.5, 4)
    assert (s[2].precision, s[2].recall) == (0.5, 0.5)
    never = per_class_scores(np.array([[3, 0], [1, 0]]))[1]  # class 1 never predicted
    assert math.isnan(never.precision) and never.recall == 0.0 and never.f1 == 0.0
    with pytest.raises(EvaluationError, match="0..1"):
        confusion_matrix(PRED, REF, 2)


def test_change_points_and_boundary_f1_hand_case() -> None:
    np.testing.assert_array_equal(change_points(REF), [6, 10])  # -1 -> 0 at frame 2 is not one
    b = boundary_f1([10, 30, 52, 90], [12, 50, 70], tolerance=3)
    assert (b.matched, b.n_predicted, b.n_true) == (2, 4, 3)
    assert (b.precision, b.recall) == (0.5, pytest.approx(2 / 3))
    assert b.f1 == pytest.approx(4 / 7)
    # one-to-one: two predictions near one boundary count once
    b = boundary_f1([10, 11], [10], tolerance=2)
    assert (b.matched, b.precision, b.recall) == (1, 0.5, 1.0)
    # greedy order matters: true 5 must not steal prediction 8 from true 11
    assert boundary_f1([3, 8], [5, 11], tolerance=3).matched == 2
    assert boundary_f1([], [], 3).f1 == 1.0
    assert boundary_f1([4], [], 3).f1 == 0.0


def test_simulated_reviewer_per_frame_and_span() -> None:
    v = simulated_reviewer(PRED, REF, TRUTH)
    # mismatches 4, 5, 8, 9, 10: the prediction equals the truth at 4, 8, 10; not at 5, 9
    np.testing.assert_array_equal(np.flatnonzero(v == VERDICT_AG), [4, 8, 10])
    np.testing.assert_array_equal(np.flatnonzero(v == VERDICT_FN), [5, 9])
    assert (v[[0, 1, 2, 3, 6, 7, 11]] == 0).all()
    s = simulated_reviewer(PRED, REF, TRUTH, per="span")
    # span 4-5: right on 1 of 2 (not more than half) -> FN; span 8-10: 2 of 3 -> AG
    np.testing.assert_array_equal(np.flatnonzero(s == VERDICT_AG), [8, 9, 10])
    np.testing.assert_array_equal(np.flatnonzero(s == VERDICT_FN), [4, 5])
    t = table_one(PRED, REF, v)
    assert (t.tp, t.ag, t.fn) == (5, 3, 2)
    with pytest.raises(EvaluationError, match="per"):
        simulated_reviewer(PRED, REF, TRUTH, per="segment")


def test_evaluate_is_json_ready() -> None:
    report = evaluate(PRED, REF, 3, truth=TRUTH, anchor_frames=[2, 6, 10], boundary_tolerance=1, codes=["SR", "TR", "AT"])
    json.dumps(report, allow_nan=False)
    assert report["strict_accuracy"] == 0.5
    assert (report["table_one"]["tp"], report["table_one"]["ag"], report["table_one"]["fn"]) == (5, 3, 2)
    assert report["table_one"]["reviewer"] == "simulated from truth (per frame)"
    assert report["confusion"]["matrix"] == [[2, 1, 1], [2, 2, 0], [1, 0, 1]]
    assert report["per_class"]["TR"]["support"] == 4
    # pred change points on referenced frames: 4, 5, 6, 8, 11; anchors after the first: 6, 10;
    # tolerance 1: 6 takes 5 (the earliest within reach), 10 takes 11
    assert report["boundary"]["n_predicted"] == 5 and report["boundary"]["n_true"] == 2
    assert report["boundary"]["matched"] == 2
    assert report["truth_accuracy"] == pytest.approx(8 / 12, abs=1e-6)
    no_truth = evaluate(PRED, REF, 3)
    assert no_truth["table_one"]["unreviewed"] == 5 and "truth_accuracy" not in no_truth
    with pytest.raises(EvaluationError, match="differ in length"):
        evaluate(PRED[:5], REF, 3)
