"""How far two annotators' anchor sets of one video agree (issue 17, several annotators).

Two sets of anchors give two reference labellings (``core.anchors.reference_labels``); they are
compared as an inter-annotator study compares scene segmentations:

- per frame, Cohen's kappa over the frames both sets label: agreement beyond what two annotators
  drawing labels at their own rates would reach by chance;
- per boundary, precision, recall and F1 of one set's changes of label against the other's, a
  boundary counting as found when the other set has one within ``tolerance`` frames (each boundary
  matched at most once, nearest first): annotators who mean the same change mark it a few frames
  apart, so a strict frame match would call them in disagreement;
- the spans where the two disagree, in frame order: a review queue for whoever merges the sets.

``merge_anchor_sets`` makes one set from the two: set A's segments, with set B's over the spans
chosen. Pure functions over anchors and frame counts; the store and the CLI wire them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.anchors import Anchor, anchors_from_labels, reference_labels


@dataclass(frozen=True)
class DisagreementSpan:
    """Frames ``start``..``end`` inclusive where set A says ``label_a`` and set B ``label_b``
    ("" where a set has no label yet: before its first anchor)."""

    start: int
    end: int
    label_a: str
    label_b: str

    @property
    def frames(self) -> int:
        return self.end - self.start + 1


@dataclass(frozen=True)
class Agreement:
    """Per-frame and per-boundary agreement of two anchor sets of one video."""

    frames_compared: int  # frames both sets label
    observed: float | None  # share of those frames with the same label
    kappa: float | None  # Cohen's kappa on them (None without frames; 1.0 where both use one label throughout)
    boundaries_a: int
    boundaries_b: int
    boundaries_matched: int
    tolerance_frames: int
    spans: list[DisagreementSpan]

    @property
    def boundary_precision(self) -> float | None:
        """Share of B's boundaries that A has too (A is the reference)."""
        return None if self.boundaries_b == 0 else self.boundaries_matched / self.boundaries_b

    @property
    def boundary_recall(self) -> float | None:
        """Share of A's boundaries that B has too."""
        return None if self.boundaries_a == 0 else self.boundaries_matched / self.boundaries_a

    @property
    def boundary_f1(self) -> float | None:
        """Harmonic mean of the two; 1.0 when neither set has a boundary, None when only one has none."""
        if self.boundaries_a == 0 and self.boundaries_b == 0:
            return 1.0
        p, r = self.boundary_precision, self.boundary_recall
        if not p or not r:
            return 0.0 if (p is not None and r is not None) else None
        return 2 * p * r / (p + r)

    def as_dict(self) -> dict:
        """Plain data for JSON: the figures and the spans."""
        return {
            "frames_compared": self.frames_compared, "observed": self.observed, "kappa": self.kappa,
            "boundaries": {"a": self.boundaries_a, "b": self.boundaries_b, "matched": self.boundaries_matched,
                           "tolerance_frames": self.tolerance_frames, "precision": self.boundary_precision,
                           "recall": self.boundary_recall, "f1": self.boundary_f1},
            "disagreement_spans": [[s.start, s.end, s.label_a, s.label_b] for s in self.spans],
        }


def cohens_kappa(a: np.ndarray, b: np.ndarray) -> float | None:
    """Cohen's kappa of two equal-length integer label arrays (None when empty). When chance
    agreement is 1 (both use one and the same label throughout) the labels agree fully: 1.0."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"kappa needs two labellings of the same frames, got {a.shape} and {b.shape}")
    if a.size == 0:
        return None
    observed = float(np.mean(a == b))
    codes = np.union1d(a, b)
    chance = float(sum(np.mean(a == c) * np.mean(b == c) for c in codes))
    if chance >= 1.0 - 1e-12:
        return 1.0 if observed == 1.0 else 0.0
    return (observed - chance) / (1.0 - chance)


def label_boundaries(anchors: Sequence[Anchor]) -> list[int]:
    """Frames where a set's label changes: every anchor but the first whose label differs from the
    anchor before it (an anchor repeating its predecessor's label is no change)."""
    ordered = sorted(anchors, key=lambda a: a.frame)
    return [b.frame for a, b in zip(ordered, ordered[1:]) if b.label != a.label]


def matched_boundaries(a: Sequence[int], b: Sequence[int], tolerance: int) -> int:
    """How many boundaries of ``a`` and ``b`` pair up one to one within ``tolerance`` frames,
    the closest pairs first (ties: the earlier frames)."""
    pairs = sorted((abs(x - y), x, y) for x in a for y in b if abs(x - y) <= tolerance)
    used_a, used_b, matched = set(), set(), 0
    for _, x, y in pairs:
        if x not in used_a and y not in used_b:
            used_a.add(x)
            used_b.add(y)
            matched += 1
    return matched


def disagreement_spans(ref_a: np.ndarray, ref_b: np.ndarray, codes: Sequence[str]) -> list[DisagreementSpan]:
    """Runs of frames where the two labellings differ (a frame one set labels and the other does
    not counts), in frame order."""
    a, b = np.asarray(ref_a), np.asarray(ref_b)
    differ = a != b
    spans: list[DisagreementSpan] = []
    if not differ.any():
        return spans
    edges = np.flatnonzero(np.diff(np.concatenate([[0], differ.astype(np.int8), [0]])))
    name = lambda i: codes[i] if i >= 0 else ""  # noqa: E731
    for start, stop in zip(edges[::2], edges[1::2]):
        # A run may hold several label pairs (A changes inside it): split it where either changes.
        cut = np.flatnonzero((np.diff(a[start:stop]) != 0) | (np.diff(b[start:stop]) != 0)) + start + 1
        bounds = [int(start), *cut.tolist(), int(stop)]
        spans += [DisagreementSpan(s, e - 1, name(int(a[s])), name(int(b[s]))) for s, e in zip(bounds, bounds[1:])]
    return spans


def anchor_agreement(a: Sequence[Anchor], b: Sequence[Anchor], n_frames: int, codes: Sequence[str],
                     tolerance_frames: int) -> Agreement:
    """The ``Agreement`` of anchor sets ``a`` (the reference) and ``b`` over a video of ``n_frames``
    labelled with ``codes`` (every label either set uses must be one of them)."""
    unknown = sorted({x.label for x in [*a, *b]} - set(codes))
    if unknown:
        raise ValueError(f"labels {unknown} are not among the categories {list(codes)}")
    if int(tolerance_frames) < 0:
        raise ValueError(f"tolerance_frames {tolerance_frames}: expected an integer >= 0")
    ref_a = reference_labels(list(a), n_frames, list(codes))
    ref_b = reference_labels(list(b), n_frames, list(codes))
    both = (ref_a >= 0) & (ref_b >= 0)
    ba, bb = label_boundaries(a), label_boundaries(b)
    return Agreement(
        frames_compared=int(both.sum()),
        observed=float(np.mean(ref_a[both] == ref_b[both])) if both.any() else None,
        kappa=cohens_kappa(ref_a[both], ref_b[both]),
        boundaries_a=len(ba), boundaries_b=len(bb),
        boundaries_matched=matched_boundaries(ba, bb, int(tolerance_frames)),
        tolerance_frames=int(tolerance_frames),
        spans=disagreement_spans(ref_a, ref_b, codes),
    )


def merge_anchor_sets(a: Sequence[Anchor], b: Sequence[Anchor], n_frames: int, codes: Sequence[str],
                      take_b: Sequence[tuple[int, int]]) -> list[Anchor]:
    """One anchor set whose segments are ``a``'s, but ``b``'s over each chosen span (start, end
    inclusive) of ``take_b`` (frames before B's first anchor keep A's label): the merged labelling
    as the fewest anchors that give it (one at the first labelled frame, then one at each change
    of label)."""
    ref = reference_labels(list(a), n_frames, list(codes)).copy()
    ref_b = reference_labels(list(b), n_frames, list(codes))
    for start, end in take_b:
        if not 0 <= int(start) <= int(end) < n_frames:
            raise ValueError(f"span {start}..{end}: expected 0 <= start <= end < {n_frames}")
        span = slice(int(start), int(end) + 1)
        ref[span] = np.where(ref_b[span] >= 0, ref_b[span], ref[span])  # where B has no label yet, A's stays
    return anchors_from_labels(ref, codes)


@dataclass(frozen=True)
class VerdictAgreement:
    """How two reviewers' FN/AG verdicts on one run's spans agree."""

    both: int  # spans both judged
    same: int  # of those, judged alike
    kappa: float | None  # Cohen's kappa over FN/AG on the spans both judged
    only_a: int
    only_b: int
    differing: list[tuple[int, int, str, str]]  # (start, end, A's verdict, B's), in frame order

    def as_dict(self) -> dict:
        return {"both": self.both, "same": self.same, "kappa": self.kappa, "only_a": self.only_a, "only_b": self.only_b,
                "differing": [list(d) for d in self.differing]}


def verdict_agreement(a: dict[tuple[int, int], str], b: dict[tuple[int, int], str]) -> VerdictAgreement:
    """Compare two reviewers' verdicts, each ``{(start, end): "FN" | "AG"}``; a span counts when
    both judged exactly that span."""
    shared = sorted(set(a) & set(b))
    code = {"FN": 0, "AG": 1}
    va = [code[a[s]] for s in shared]
    vb = [code[b[s]] for s in shared]
    return VerdictAgreement(
        both=len(shared), same=sum(x == y for x, y in zip(va, vb)), kappa=cohens_kappa(np.array(va), np.array(vb)),
        only_a=len(set(a) - set(b)), only_b=len(set(b) - set(a)),
        differing=[(s[0], s[1], a[s], b[s]) for s in shared if a[s] != b[s]])
