"""Scoring predicted scene labels: the paper's Table I (TP / AG / FN) and standard metrics.

Label arrays are per frame, int category indices; a reference (or ground-truth) label < 0
means "no label" (frames before the first anchor) and such frames are left out of every score.

* ``table_one``: TP = prediction equals the reference; each mismatch is AG (arguable) or FN
  (wrong) by a reviewer's verdict, or unreviewed; percentages over frames with a reference.
* ``simulated_reviewer``: on synthetic drives the ground truth plays the reviewer: a mismatch
  whose prediction equals the truth is AG (the prediction is right, the coarse anchor segment
  is not), otherwise FN. So the synthetic Table I reads like the paper's.
* ``boundary_f1``: predicted change points matched one-to-one to true boundaries within
  +-tolerance frames.
* ``evaluate``: everything in one JSON-ready dict.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Iterable, Sequence

import numpy as np

from ..core import verdicts as verdict_codes
from ..core.errors import ScenemarkError

VERDICT_NONE = 0  # not reviewed
VERDICT_AG = 1  # arguable: a reasonable reading of the single frame
VERDICT_FN = 2  # wrong
VERDICTS = (VERDICT_NONE, VERDICT_AG, VERDICT_FN)
# The stored verdict codes (annotator.core.verdicts: "AG", "FN") as the ints above.
VERDICT_FROM_CODE = {verdict_codes.VERDICT_AG: VERDICT_AG, verdict_codes.VERDICT_FN: VERDICT_FN}
DEFAULT_BOUNDARY_TOLERANCE = 15  # frames: half a second at 30 fps


class EvaluationError(ScenemarkError, ValueError):
    """Bad input to an evaluation function (shapes, label ranges, verdict codes)."""


def _labels(a: Sequence[int] | np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 1:
        raise EvaluationError(f"{name}: expected a 1-D per-frame label array, got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise EvaluationError(f"{name}: expected integer category indices, got dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)


def _same_length(**arrays: np.ndarray) -> int:
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise EvaluationError(f"per-frame arrays differ in length: {lengths}")
    return next(iter(lengths.values()))


def verdicts_from_spans(n_frames: int, spans: Iterable[tuple[int, int, int]]) -> np.ndarray:
    """Per-frame verdicts (int8) from (start, end_inclusive, verdict) spans; later spans win."""
    out = np.zeros(n_frames, dtype=np.int8)
    for start, end, verdict in spans:
        if verdict not in VERDICTS:
            raise EvaluationError(f"span ({start}, {end}): verdict {verdict!r}; expected one of {VERDICTS}")
        if not 0 <= start <= end < n_frames:
            raise EvaluationError(f"span ({start}, {end}) is outside the video (0..{n_frames - 1}) or reversed")
        out[start : end + 1] = verdict
    return out


@dataclass(frozen=True)
class TableOne:
    """The paper's Table I for one video: counts and percentages over frames with a reference."""

    n_reference: int
    tp: int
    ag: int
    fn: int
    unreviewed: int
    tp_pct: float
    ag_pct: float
    fn_pct: float
    unreviewed_pct: float

    @property
    def positive_pct(self) -> float:
        """TP + AG, the paper's "positive results"."""
        return self.tp_pct + self.ag_pct


def table_one(
    pred: np.ndarray,
    ref: np.ndarray,
    verdicts: np.ndarray | Iterable[tuple[int, int, int]] | None = None,
) -> TableOne:
    """TP / AG / FN / unreviewed over the frames with a reference label (ref >= 0).

    ``verdicts``: per-frame array (0 none, 1 AG, 2 FN), or (start, end_inclusive, verdict)
    spans, or None (every mismatch unreviewed). Verdicts on frames that match are ignored.
    """
    p, r = _labels(pred, "pred"), _labels(ref, "ref")
    n = _same_length(pred=p, ref=r)
    if verdicts is None:
        v = np.zeros(n, dtype=np.int8)
    elif isinstance(verdicts, np.ndarray) and verdicts.ndim == 1:
        v = verdicts
        _same_length(pred=p, verdicts=v)
        if not np.isin(v, VERDICTS).all():
            raise EvaluationError(f"verdicts: expected codes {VERDICTS} (none, AG, FN)")
    else:
        v = verdicts_from_spans(n, verdicts)
    has_ref = r >= 0
    match = has_ref & (p == r)
    miss = has_ref & (p != r)
    counts = {
        "tp": int(match.sum()),
        "ag": int((miss & (v == VERDICT_AG)).sum()),
        "fn": int((miss & (v == VERDICT_FN)).sum()),
        "unreviewed": int((miss & (v == VERDICT_NONE)).sum()),
    }
    total = int(has_ref.sum())
    pct = {f"{k}_pct": (100.0 * c / total if total else math.nan) for k, c in counts.items()}
    return TableOne(n_reference=total, **counts, **pct)


def mismatch_spans(pred: np.ndarray, ref: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs (start, end_inclusive) of frames with a reference where pred != ref."""
    p, r = _labels(pred, "pred"), _labels(ref, "ref")
    _same_length(pred=p, ref=r)
    miss = ((r >= 0) & (p != r)).astype(np.int8)
    edges = np.diff(np.r_[0, miss, 0])
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [(int(s), int(e)) for s, e in zip(starts, ends)]


def strict_accuracy(pred: np.ndarray, ref: np.ndarray) -> float:
    """Fraction of frames with a reference (or truth) label >= 0 whose prediction equals it."""
    p, r = _labels(pred, "pred"), _labels(ref, "ref")
    _same_length(pred=p, ref=r)
    has = r >= 0
    return float((p[has] == r[has]).mean()) if has.any() else math.nan


def confusion_matrix(pred: np.ndarray, ref: np.ndarray, n_categories: int) -> np.ndarray:
    """(C, C) int64 counts, rows = reference category, columns = predicted; ref < 0 skipped."""
    p, r = _labels(pred, "pred"), _labels(ref, "ref")
    _same_length(pred=p, ref=r)
    has = r >= 0
    for name, a in (("pred", p[has]), ("ref", r[has])):
        if a.size and (a.min() < 0 or a.max() >= n_categories):
            raise EvaluationError(f"{name}: labels must be in 0..{n_categories - 1} on frames with a reference")
    flat = r[has] * n_categories + p[has]
    return np.bincount(flat, minlength=n_categories * n_categories).reshape(n_categories, n_categories)


@dataclass(frozen=True)
class ClassScores:
    """Precision / recall / F1 of one category (NaN where the denominator is 0)."""

    precision: float
    recall: float
    f1: float
    support: int  # frames with this reference label


def per_class_scores(confusion: np.ndarray) -> list[ClassScores]:
    """Precision, recall, F1 and support per category from a confusion matrix (rows = reference)."""
    cm = np.asarray(confusion, dtype=np.float64)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1]:
        raise EvaluationError(f"confusion: expected a square (C, C) matrix, got shape {cm.shape}")
    out = []
    for c in range(cm.shape[0]):
        tp, predicted, support = cm[c, c], cm[:, c].sum(), cm[c, :].sum()
        precision = tp / predicted if predicted else math.nan
        recall = tp / support if support else math.nan
        if math.isnan(precision) or math.isnan(recall) or precision + recall == 0:
            f1 = 0.0 if (precision == 0 or recall == 0) else math.nan
        else:
            f1 = 2 * precision * recall / (precision + recall)
        out.append(ClassScores(precision, recall, f1, int(support)))
    return out


def change_points(labels: np.ndarray) -> np.ndarray:
    """Frames t >= 1 where labels[t] != labels[t-1] and both are labelled (>= 0)."""
    a = _labels(labels, "labels")
    if a.size < 2:
        return np.zeros(0, dtype=np.int64)
    t = np.flatnonzero(a[1:] != a[:-1]) + 1
    return t[(a[t] >= 0) & (a[t - 1] >= 0)].astype(np.int64)


@dataclass(frozen=True)
class BoundaryScores:
    """One-to-one boundary matching within +-tolerance frames."""

    precision: float
    recall: float
    f1: float
    matched: int
    n_predicted: int
    n_true: int
    tolerance: int


def boundary_f1(
    pred_boundaries: Sequence[int] | np.ndarray,
    true_boundaries: Sequence[int] | np.ndarray,
    tolerance: int = DEFAULT_BOUNDARY_TOLERANCE,
) -> BoundaryScores:
    """Match predicted to true boundary frames one-to-one when |pred - true| <= tolerance.

    Greedy in frame order: each true boundary takes the earliest unmatched prediction within
    its window; for points on a line with equal windows this yields a maximum matching.
    precision = matched / predicted, recall = matched / true (1.0 when there is nothing to
    predict / find), F1 their harmonic mean (0.0 when both are 0).
    """
    if tolerance < 0:
        raise EvaluationError(f"tolerance: expected >= 0 frames, got {tolerance}")
    pb = np.unique(np.asarray(pred_boundaries, dtype=np.int64))
    tb = np.unique(np.asarray(true_boundaries, dtype=np.int64))
    matched = 0
    i = 0
    for t in tb:
        while i < pb.size and pb[i] < t - tolerance:
            i += 1
        if i < pb.size and pb[i] <= t + tolerance:
            matched += 1
            i += 1
    precision = matched / pb.size if pb.size else 1.0
    recall = matched / tb.size if tb.size else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return BoundaryScores(precision, recall, f1, matched, int(pb.size), int(tb.size), int(tolerance))


def simulated_reviewer(
    pred: np.ndarray, ref: np.ndarray, truth: np.ndarray, per: str = "frame"
) -> np.ndarray:
    """Verdicts a reviewer who knows the ground truth would give: (N,) int8 codes.

    Only mismatches (ref >= 0, pred != ref) get a verdict. ``per="frame"``: AG where the
    prediction equals the truth, FN otherwise. ``per="span"``: each run of mismatches from
    ``mismatch_spans`` gets one verdict, AG when the prediction equals the truth on more than
    half of its frames. Frames without truth (< 0) stay unreviewed.
    """
    p, r, g = _labels(pred, "pred"), _labels(ref, "ref"), _labels(truth, "truth")
    n = _same_length(pred=p, ref=r, truth=g)
    miss = (r >= 0) & (p != r) & (g >= 0)
    right = p == g
    v = np.zeros(n, dtype=np.int8)
    if per == "frame":
        v[miss & right] = VERDICT_AG
        v[miss & ~right] = VERDICT_FN
    elif per == "span":
        for s, e in mismatch_spans(p, r):
            seg = slice(s, e + 1)
            judged = miss[seg]
            if not judged.any():
                continue
            ag = right[seg][judged].sum() * 2 > judged.sum()
            v[seg][judged] = VERDICT_AG if ag else VERDICT_FN
    else:
        raise EvaluationError(f"per: expected 'frame' or 'span', got {per!r}")
    return v


def _json_number(x: float) -> float | None:
    """JSON has no NaN: undefined scores become null."""
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(float(x), 6)


def _table_dict(t: TableOne) -> dict:
    d = {k: (_json_number(v) if isinstance(v, float) else v) for k, v in asdict(t).items()}
    d["positive_pct"] = _json_number(t.positive_pct)
    return d


def evaluate(
    pred: np.ndarray,
    ref: np.ndarray,
    n_categories: int,
    *,
    truth: np.ndarray | None = None,
    verdicts: np.ndarray | Iterable[tuple[int, int, int]] | None = None,
    anchor_frames: Sequence[int] | None = None,
    boundary_tolerance: int = DEFAULT_BOUNDARY_TOLERANCE,
    codes: Sequence[str] | None = None,
    reviewer_per: str = "frame",
) -> dict:
    """All scores of one labelling as a JSON-ready dict (NaN written as null).

    Boundaries: predicted change points (``change_points`` of pred, on frames with a reference)
    against ``anchor_frames`` when given (those after the first labelled frame), else the
    reference's change points; and against the truth's change points when ``truth`` is given.
    With ``truth`` and no ``verdicts``, Table I uses ``simulated_reviewer``.
    """
    p, r = _labels(pred, "pred"), _labels(ref, "ref")
    n = _same_length(pred=p, ref=r)
    names = list(codes) if codes is not None else [str(c) for c in range(n_categories)]
    if len(names) != n_categories:
        raise EvaluationError(f"codes: {len(names)} names for {n_categories} categories")
    cm = confusion_matrix(p, r, n_categories)
    has_ref = r >= 0
    pred_on_ref = np.where(has_ref, p, -1)
    pred_cp = change_points(pred_on_ref)
    if anchor_frames is not None:
        first = int(np.flatnonzero(has_ref)[0]) if has_ref.any() else n
        true_cp = np.asarray([a for a in anchor_frames if first < a < n], dtype=np.int64)
        boundary_source = "anchors"
    else:
        true_cp = change_points(r)
        boundary_source = "reference change points"
    b = boundary_f1(pred_cp, true_cp, boundary_tolerance)
    out: dict = {
        "n_frames": n,
        "n_reference": int(has_ref.sum()),
        "categories": names,
        "strict_accuracy": _json_number(strict_accuracy(p, r)),
        "confusion": {"rows": "reference", "cols": "predicted", "matrix": cm.tolist()},
        "per_class": {
            name: {k: (_json_number(v) if isinstance(v, float) else v) for k, v in asdict(s).items()}
            for name, s in zip(names, per_class_scores(cm))
        },
        "boundary": {"against": boundary_source, **asdict(b)},
        "mismatch_spans": len(mismatch_spans(p, r)),
    }
    out["boundary"] = {k: (_json_number(v) if isinstance(v, float) else v) for k, v in out["boundary"].items()}
    table_verdicts = verdicts
    reviewer = "given verdicts" if verdicts is not None else "none"
    if truth is not None:
        g = _labels(truth, "truth")
        _same_length(pred=p, truth=g)
        out["truth_accuracy"] = _json_number(strict_accuracy(p, g))
        out["reference_vs_truth_accuracy"] = _json_number(strict_accuracy(np.where(has_ref, r, -1), g))
        bt = boundary_f1(change_points(np.where(g >= 0, p, -1)), change_points(g), boundary_tolerance)
        out["boundary_vs_truth"] = {k: (_json_number(v) if isinstance(v, float) else v) for k, v in asdict(bt).items()}
        if verdicts is None:
            table_verdicts = simulated_reviewer(p, r, g, per=reviewer_per)
            reviewer = f"simulated from truth (per {reviewer_per})"
    out["table_one"] = {"reviewer": reviewer, **_table_dict(table_one(p, r, table_verdicts))}
    return out
