"""Suggested anchors (issue 16): where a run's labels change and no anchor stands, and anchors on no change.

After a run, a driver wants to know which changes they missed and which anchors may be misplaced.
``suggest_anchors`` compares a video's predicted labels with its anchors:

- **add**: a frame where the predicted label changes (after segments shorter than ``min_frames``
  are merged, as pre-annotation does: a one-frame flicker is no scene change) and no anchor stands
  within ``window`` frames; the suggestion is an anchor there with the new predicted label;
- **check**: an anchor (not the first) with no predicted change within ``window`` frames: the run
  sees no change where the driver marked one, so the anchor may be misplaced or its label the same
  as the segment before;
- **add**, from a jump (with ``z``): where the run's frame embeddings and its category scores
  change most between the ``jump_window`` frames before a frame and those from it (``change_score``:
  ``1 - cos`` of the mean embeddings plus the distance between the mean score vectors, each over
  its median on the video; a local maximum) and by as much as at the driver's own changes (at
  least the ``jump_quantile`` quantile of the largest score near each anchor; with under three
  anchors, a robust ``JUMP_K`` deviations above the median), with no anchor and no label-change
  suggestion within ``window``. A run fitted to anchors that leave a change out labels the missed
  segment as the one before it, so its labels show no change there; its embeddings and the
  runner-up's score often still do. The label suggested is the run's best category over the frames
  after the jump other than the one before it (from ``divergences``, lower = better), else the
  predicted label after it.

Pure: integer labels and anchors in, suggestions out; accepting one is an ordinary anchor edit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.anchors import Anchor, anchors_from_labels

# Chosen by bench/review.py (docs/method.md §9): suggestions from label changes need segments of
# SUGGEST_MIN_SECONDS; an embedding jump compares JUMP_WINDOW_SECONDS either side and must reach the
# JUMP_QUANTILE quantile of the jumps at the driver's anchors (JUMP_K robust deviations without them).
NEAR_SECONDS = 0.5  # an anchor this close to a change covers it (the page and `scenemark suggest`)
SUGGEST_MIN_SECONDS = 3.0
JUMP_WINDOW_SECONDS = 0.5
JUMP_QUANTILE = 0.15
JUMP_K = 6.0


@dataclass(frozen=True)
class Suggestion:
    """``kind`` "add": an anchor at ``frame`` with ``label``; "check": the anchor at ``frame``.
    ``source``: "labels" (the run's labels change) or "embeddings" (its embeddings jump)."""

    frame: int
    label: str
    kind: str
    source: str = "labels"


def _window_sums(x: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """For every frame ``t`` with ``window`` frames on both sides: ``t``, the sum of the rows of
    ``x`` over the ``window`` frames before it and over the ``window`` from it (None: no such t)."""
    n, w = len(x), int(window)
    if w < 1 or n < 2 * w:
        return None
    c = np.empty((n + 1, x.shape[1]), np.float64)
    c[0] = 0.0
    np.cumsum(x, axis=0, dtype=np.float64, out=c[1:])
    # Slices, not index arrays: for t = w .. n - w, c[t] - c[t - w] and c[t + w] - c[t].
    middle = c[w : n - w + 1]
    return np.arange(w, n - w + 1), middle - c[: n - 2 * w + 1], c[2 * w :] - middle


def embedding_jumps(z: np.ndarray, window: int) -> np.ndarray:
    """Per frame ``t``, ``1 - cos`` between the mean of ``z[t - window : t]`` and of
    ``z[t : t + window]`` (float64 (N,); 0 where either side has fewer than ``window`` frames)."""
    z = np.asarray(z)
    out = np.zeros(len(z))
    sums = _window_sums(z, window)
    if sums is not None:
        t, before, after = sums
        norms = np.linalg.norm(before, axis=1) * np.linalg.norm(after, axis=1)
        out[t] = 1.0 - np.einsum("ij,ij->i", before, after) / np.maximum(norms, 1e-12)
    return out


def score_jumps(divergences: np.ndarray, window: int) -> np.ndarray:
    """Per frame ``t``, the distance between the mean category-score vector of the ``window`` frames
    before ``t`` and of the ``window`` frames from it (0 where either side is short)."""
    d = np.asarray(divergences)
    out = np.zeros(len(d))
    sums = _window_sums(d, window)
    if sums is not None:
        t, before, after = sums
        out[t] = np.linalg.norm(before - after, axis=1) / int(window)
    return out


def change_score(z: np.ndarray, divergences: np.ndarray | None, window: int) -> np.ndarray:
    """``embedding_jumps`` plus ``score_jumps`` (without divergences, the first alone), each divided
    by its median over the frames where it is above 0, so neither unit dominates."""
    def unit(x: np.ndarray) -> np.ndarray:
        positive = x[x > 0]
        return x / float(np.median(positive)) if positive.size else x
    total = unit(embedding_jumps(z, window))
    if divergences is not None and len(divergences) == len(total):
        total = total + unit(score_jumps(divergences, window))
    return total


def robust_floor(score: np.ndarray, k: float) -> float:
    """``median + k * 1.4826 * MAD`` of the non-zero scores (inf when there are none)."""
    valid = np.asarray(score, np.float64)
    valid = valid[valid > 0]
    if valid.size == 0:
        return float("inf")
    median = float(np.median(valid))
    return median + float(k) * 1.4826 * float(np.median(np.abs(valid - median)))


def anchored_floor(score: np.ndarray, anchors: Sequence[Anchor], window: int, quantile: float) -> float | None:
    """The ``quantile`` of the largest score near each anchor after the first (from ``2 * window``
    frames before it, a driver marks late, to ``window`` after); None with under three such anchors."""
    score = np.asarray(score, np.float64)
    frames = sorted(int(a.frame) for a in anchors)[1:]
    near = [float(score[max(0, f - 2 * window) : f + window + 1].max()) for f in frames if f < len(score)]
    return float(np.quantile(near, quantile)) if len(near) >= 3 else None


def jump_peaks(score: np.ndarray, window: int, floor: float) -> list[int]:
    """Frames where ``score`` is the largest within ``window`` frames either side (the first of a
    tie) and at least ``floor`` (and above 0)."""
    score = np.asarray(score, np.float64)
    w = max(int(window), 1)
    if score.size == 0:
        return []
    # Each frame's window, padded with -inf at the ends: a frame is a peak when the first maximum of
    # its window is itself (the middle, index w).
    padded = np.concatenate([np.full(w, -np.inf), score, np.full(w, -np.inf)])
    first_max = np.lib.stride_tricks.sliding_window_view(padded, 2 * w + 1).argmax(axis=1)
    return np.flatnonzero((first_max == w) & (score >= floor) & (score > 0)).tolist()


def predicted_changes(pred: np.ndarray, codes: Sequence[str], min_frames: int) -> list[Anchor]:
    """The starts of the predicted segments of at least ``min_frames`` (the first segment included)."""
    return anchors_from_labels(np.asarray(pred), codes, min_frames=max(1, int(min_frames)))


def suggest_anchors(pred: np.ndarray, anchors: Sequence[Anchor], codes: Sequence[str], *, window: int,
                    min_frames: int = 1, z: np.ndarray | None = None, jump_window: int | None = None,
                    jump_quantile: float = JUMP_QUANTILE, divergences: np.ndarray | None = None,
                    jump_scores: bool = True, change: np.ndarray | None = None) -> list[Suggestion]:
    """The suggestions of one labelled video, in frame order (see the module); with ``z`` (N, D),
    also the jumps (``jump_window`` frames either side, default ``window``; with ``jump_scores``
    False, of the embeddings alone). ``change``: ``change_score`` already computed for these
    arguments (it depends on the run's labelling only, not on the anchors)."""
    if int(window) < 0:
        raise ValueError(f"window {window}: expected frames >= 0")
    changes = predicted_changes(pred, codes, min_frames)[1:]  # the first segment's start is no change
    marked = sorted(int(a.frame) for a in anchors)
    marked_arr = np.asarray(marked, dtype=np.int64)
    change_arr = np.asarray([c.frame for c in changes], dtype=np.int64)

    def near(frame: int, frames: np.ndarray) -> bool:
        return bool(frames.size) and bool(np.min(np.abs(frames - frame)) <= window)

    out = [Suggestion(c.frame, c.label, "add") for c in changes if not near(c.frame, marked_arr)]
    if z is not None and len(z) == len(pred):
        taken = np.asarray(sorted([*marked, *(s.frame for s in out)]), dtype=np.int64)
        jw = max(1, int(window if jump_window is None else jump_window))
        score = change_score(z, divergences if jump_scores else None, jw) if change is None else change
        floor = anchored_floor(score, anchors, jw, jump_quantile)
        for t in jump_peaks(score, jw, robust_floor(score, JUMP_K) if floor is None else floor):
            if not near(t, taken):
                out.append(Suggestion(t, jump_label(pred, codes, t, window, divergences), "add", "embeddings"))
                taken = np.sort(np.append(taken, t))
    by_frame = {int(a.frame): a.label for a in anchors}
    out += [Suggestion(f, by_frame[f], "check") for f in marked[1:] if not near(f, change_arr)]
    return sorted(out, key=lambda s: (s.frame, s.kind))


def jump_label(pred: np.ndarray, codes: Sequence[str], frame: int, window: int,
               divergences: np.ndarray | None = None) -> str:
    """The label to suggest at an embedding jump: the best category (lowest mean divergence) over
    the ``window`` frames from ``frame`` other than the predicted label just before it; without
    divergences, the most common predicted label over those frames."""
    p = np.asarray(pred)
    after = p[frame : frame + max(window, 1)]
    if divergences is not None:
        d = np.asarray(divergences, np.float64)[frame : frame + max(window, 1)].mean(axis=0)
        if frame > 0 and d.size > 1:
            d[int(p[frame - 1])] = np.inf
        return codes[int(np.argmin(d))]
    return codes[int(np.bincount(after, minlength=len(codes)).argmax())]


def matches_within(frames: Sequence[int], targets: Sequence[int], window: int) -> list[bool]:
    """For each of ``frames``, whether one of ``targets`` lies within ``window`` frames of it."""
    t = np.asarray(list(targets), dtype=np.int64)
    return [bool(t.size) and bool(np.min(np.abs(t - int(f))) <= window) for f in frames]


def nearest_change(pred: np.ndarray, frame: int, window: int, low: int = 0, high: int | None = None) -> int | None:
    """The predicted change (a frame whose label differs from the one before) nearest ``frame``
    within ``window`` frames and inside ``low``..``high``; None when there is none."""
    p = np.asarray(pred)
    high = p.size - 1 if high is None else high
    changes = np.flatnonzero(p[1:] != p[:-1]) + 1
    changes = changes[(np.abs(changes - frame) <= window) & (changes >= low) & (changes <= high)]
    if changes.size == 0:
        return None
    return int(changes[np.argmin(np.abs(changes - frame) * 2 + (changes > frame))])  # ties: the earlier


def driver_lag(pred: np.ndarray, anchors: Sequence[Anchor], window: int) -> tuple[float | None, int]:
    """How late the driver marks changes, in frames: the median of (anchor - nearest predicted
    change within ``window``) over the anchors after the first that have one; and how many had one."""
    offsets = [a.frame - c for a in sorted(anchors, key=lambda a: a.frame)[1:]
               if (c := nearest_change(pred, a.frame, window)) is not None]
    return (float(np.median(offsets)) if offsets else None), len(offsets)
