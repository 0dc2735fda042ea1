"""Suggested anchors (issue 16): where a run's labels change and no anchor stands, and anchors on no change.

After a run, a driver wants to know which changes they missed and which anchors may be misplaced.
``suggest_anchors`` compares a video's predicted labels with its anchors:

- **add**: a frame where the predicted label changes (after segments shorter than ``min_frames``
  are merged, as pre-annotation does: a one-frame flicker is no scene change) and no anchor stands
  within ``window`` frames; the suggestion is an anchor there with the new predicted label;
- **check**: an anchor (not the first) with no predicted change within ``window`` frames: the run
  sees no change where the driver marked one, so the anchor may be misplaced or its label the same
  as the segment before;
- **add**, from the embeddings (with ``z``): a jump in the run's frame embeddings, where the mean
  embedding of the ``window`` frames before a frame and of the ``window`` frames from it differ
  most (a local maximum of ``1 - cos``, at least ``jump_k`` robust deviations above the video's
  median), with no anchor and no label-change suggestion within ``window``. A run fitted to anchors
  that leave a change out labels the missed segment as the one before it, so its labels show no
  change there; its embeddings often still do. The label suggested is the run's best category over
  the frames after the jump other than the one before it (from ``divergences``, lower = better),
  else the predicted label after it.

Pure: integer labels and anchors in, suggestions out; accepting one is an ordinary anchor edit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.anchors import Anchor, anchors_from_labels

JUMP_K = 4.0  # an embedding jump: this many robust deviations above the median (bench/review.py)


@dataclass(frozen=True)
class Suggestion:
    """``kind`` "add": an anchor at ``frame`` with ``label``; "check": the anchor at ``frame``.
    ``source``: "labels" (the run's labels change) or "embeddings" (its embeddings jump)."""

    frame: int
    label: str
    kind: str
    source: str = "labels"


def embedding_jumps(z: np.ndarray, window: int) -> np.ndarray:
    """Per frame ``t``, ``1 - cos`` between the mean of ``z[t - window : t]`` and of
    ``z[t : t + window]`` (float64 (N,); 0 where either side has fewer than ``window`` frames)."""
    z = np.asarray(z, np.float64)
    n, w = len(z), int(window)
    out = np.zeros(n)
    if w < 1 or n < 2 * w:
        return out
    c = np.concatenate([np.zeros((1, z.shape[1])), np.cumsum(z, axis=0)])
    t = np.arange(w, n - w + 1)
    before, after = c[t] - c[t - w], c[t + w] - c[t]
    norms = np.linalg.norm(before, axis=1) * np.linalg.norm(after, axis=1)
    cos = np.einsum("ij,ij->i", before, after) / np.maximum(norms, 1e-12)
    out[t] = 1.0 - cos
    return out


def jump_peaks(score: np.ndarray, window: int, k: float) -> list[int]:
    """Frames where ``score`` is the largest within ``window`` frames either side (the first of a
    tie) and above ``median + k * 1.4826 * MAD`` of the non-zero scores."""
    score = np.asarray(score, np.float64)
    valid = score[score > 0]
    if valid.size == 0:
        return []
    median = float(np.median(valid))
    floor = median + float(k) * 1.4826 * float(np.median(np.abs(valid - median)))
    w = max(int(window), 1)
    peaks = []
    for t in np.flatnonzero(score > max(floor, 1e-12)):
        lo, hi = max(0, t - w), min(len(score), t + w + 1)
        local = score[lo:hi]
        if score[t] == local.max() and t == lo + int(np.argmax(local)):
            peaks.append(int(t))
    return peaks


def predicted_changes(pred: np.ndarray, codes: Sequence[str], min_frames: int) -> list[Anchor]:
    """The starts of the predicted segments of at least ``min_frames`` (the first segment included)."""
    return anchors_from_labels(np.asarray(pred), codes, min_frames=max(1, int(min_frames)))


def suggest_anchors(pred: np.ndarray, anchors: Sequence[Anchor], codes: Sequence[str], *, window: int,
                    min_frames: int = 1, z: np.ndarray | None = None, jump_k: float = JUMP_K,
                    divergences: np.ndarray | None = None) -> list[Suggestion]:
    """The suggestions of one labelled video, in frame order (see the module); with ``z`` (N, D),
    also the jumps in the embeddings."""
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
        for t in jump_peaks(embedding_jumps(z, window), window, jump_k):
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
