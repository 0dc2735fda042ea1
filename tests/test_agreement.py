"""Agreement between two annotators' anchor sets: kappa, boundary F1, disagreement spans, merge
(exact numbers on tiny videos)."""

from __future__ import annotations

import pytest

from annotator.core.anchors import Anchor, reference_labels
from annotator.method.agreement import (
    DisagreementSpan,
    anchor_agreement,
    cohens_kappa,
    label_boundaries,
    matched_boundaries,
    merge_anchor_sets,
)

CODES = ["SR", "TR", "AT"]


def test_kappa_is_one_for_equal_labels_zero_at_chance_and_corrects_for_chance() -> None:
    assert cohens_kappa([0, 1, 1, 2], [0, 1, 1, 2]) == 1.0
    # 8 of 10 equal; A: 5 zeros 5 ones, B: 5 and 5: chance 0.5, kappa (0.8 - 0.5) / 0.5 = 0.6.
    a = [0, 0, 0, 0, 0, 1, 1, 1, 1, 1]
    b = [0, 0, 0, 0, 1, 0, 1, 1, 1, 1]
    assert cohens_kappa(a, b) == pytest.approx(0.6)
    assert cohens_kappa([0, 0, 1, 1], [0, 1, 0, 1]) == pytest.approx(0.0)
    assert cohens_kappa([2, 2, 2], [2, 2, 2]) == 1.0 and cohens_kappa([], []) is None
    with pytest.raises(ValueError, match="same frames"):
        cohens_kappa([0, 1], [0])


def test_boundaries_are_changes_of_label_matched_one_to_one_nearest_first() -> None:
    assert label_boundaries([Anchor(0, "SR"), Anchor(10, "SR"), Anchor(20, "TR"), Anchor(30, "SR")]) == [20, 30]
    assert matched_boundaries([20, 30], [22, 29], tolerance=3) == 2
    assert matched_boundaries([20, 30], [24], tolerance=3) == 0
    assert matched_boundaries([20, 22], [21], tolerance=3) == 1  # one of B's boundaries matches one of A's, once


def test_two_annotators_who_mark_the_same_changes_a_few_frames_apart() -> None:
    a = [Anchor(0, "SR"), Anchor(10, "TR"), Anchor(20, "SR")]
    b = [Anchor(2, "SR"), Anchor(12, "TR"), Anchor(19, "AT")]
    agreement = anchor_agreement(a, b, 30, CODES, tolerance_frames=3)
    # Both label frames 2..29: they differ on 10-11 (TR / SR) and 19-29 (A: TR at 19, SR from 20; B: AT).
    assert agreement.frames_compared == 28
    assert agreement.spans == [DisagreementSpan(0, 1, "SR", ""), DisagreementSpan(10, 11, "TR", "SR"),
                               DisagreementSpan(19, 19, "TR", "AT"), DisagreementSpan(20, 29, "SR", "AT")]
    assert agreement.observed == pytest.approx(15 / 28)
    ref_a = reference_labels(a, 30, CODES)[2:]
    ref_b = reference_labels(b, 30, CODES)[2:]
    assert agreement.kappa == pytest.approx(cohens_kappa(ref_a, ref_b))
    assert (agreement.boundaries_a, agreement.boundaries_b, agreement.boundaries_matched) == (2, 2, 2)
    assert agreement.boundary_f1 == 1.0  # 10~12 and 20~19: the same changes, marked late or early
    strict = anchor_agreement(a, b, 30, CODES, tolerance_frames=1)
    assert (strict.boundaries_matched, strict.boundary_precision, strict.boundary_recall) == (1, 0.5, 0.5)
    assert strict.boundary_f1 == pytest.approx(0.5)
    assert anchor_agreement(a, a, 30, CODES, 0).as_dict()["disagreement_spans"] == []
    with pytest.raises(ValueError, match=r"labels \['XX'\] are not among"):
        anchor_agreement(a, [Anchor(0, "XX")], 30, CODES, 3)


def test_a_merge_takes_b_over_the_chosen_spans_and_a_elsewhere() -> None:
    a = [Anchor(0, "SR"), Anchor(10, "TR"), Anchor(20, "SR")]
    b = [Anchor(2, "SR"), Anchor(12, "TR"), Anchor(19, "AT")]
    assert merge_anchor_sets(a, b, 30, CODES, []) == a
    assert merge_anchor_sets(a, b, 30, CODES, [(19, 29)]) == [Anchor(0, "SR"), Anchor(10, "TR"), Anchor(19, "AT")]
    # B has no label on frames 0-1: A's stays there.
    assert merge_anchor_sets(a, b, 30, CODES, [(0, 11)]) == [Anchor(0, "SR"), Anchor(12, "TR"), Anchor(20, "SR")]
    with pytest.raises(ValueError, match="span 5..30"):
        merge_anchor_sets(a, b, 30, CODES, [(5, 30)])


def test_two_reviewers_verdicts_agree_on_the_spans_both_judged() -> None:
    from annotator.method.agreement import verdict_agreement

    ana = {(0, 4): "FN", (10, 12): "AG", (20, 25): "FN", (30, 31): "AG"}
    bo = {(0, 4): "FN", (10, 12): "FN", (20, 25): "FN", (40, 41): "AG"}
    v = verdict_agreement(ana, bo)
    assert (v.both, v.same, v.only_a, v.only_b) == (3, 2, 1, 1)
    assert v.differing == [(10, 12, "AG", "FN")]
    # A: FN, AG, FN; B: FN, FN, FN: chance = 2/3 * 1 + 1/3 * 0 = 2/3, observed 2/3: kappa 0.
    assert v.kappa == pytest.approx(0.0)
    assert verdict_agreement(ana, ana).kappa == 1.0 and verdict_agreement({}, bo).kappa is None


def test_anchors_from_labels_merges_segments_shorter_than_the_minimum() -> None:
    from annotator.core.anchors import anchors_from_labels

    labels = [0, 0, 0, 0, 1, 0, 0, 0, 2, 2, 2, 2, 1, 1, 1, 1]
    assert anchors_from_labels(labels, CODES) == [Anchor(0, "SR"), Anchor(4, "TR"), Anchor(5, "SR"), Anchor(8, "AT"),
                                                  Anchor(12, "TR")]
    # The one-frame TR joins the SR before it; SR goes on to frame 7.
    assert anchors_from_labels(labels, CODES, min_frames=2) == [Anchor(0, "SR"), Anchor(8, "AT"), Anchor(12, "TR")]
    # A short first segment joins the next one.
    assert anchors_from_labels([1, 0, 0, 0, 2, 2, 2], CODES, min_frames=2) == [Anchor(0, "SR"), Anchor(4, "AT")]
    assert anchors_from_labels([-1, -1, 0, 0, 0], CODES, min_frames=2) == [Anchor(2, "SR")]
