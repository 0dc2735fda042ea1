"""Suggested anchors (issue 16): where a run's labels change and no anchor stands, and anchors on no change.

After a run, a driver wants to know which changes they missed and which anchors may be misplaced.
``suggest_anchors`` compares a video's predicted labels with its anchors:

- **add**: a frame where the predicted label changes (after segments shorter than ``min_frames``
  are merged, as pre-annotation does: a one-frame flicker is no scene change) and no anchor stands
  within ``window`` frames; the suggestion is an anchor there with the new predicted label;
- **check**: an anchor (not the first) with no predicted change within ``window`` frames: the run
  sees no change where the driver marked one, so the anchor may be misplaced or its label the same
  as the segment before.

Pure: integer labels and anchors in, suggestions out; accepting one is an ordinary anchor edit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.anchors import Anchor, anchors_from_labels


@dataclass(frozen=True)
class Suggestion:
    """``kind`` "add": an anchor at ``frame`` with ``label``; "check": the anchor at ``frame``."""

    frame: int
    label: str
    kind: str


def predicted_changes(pred: np.ndarray, codes: Sequence[str], min_frames: int) -> list[Anchor]:
    """The starts of the predicted segments of at least ``min_frames`` (the first segment included)."""
    return anchors_from_labels(np.asarray(pred), codes, min_frames=max(1, int(min_frames)))


def suggest_anchors(pred: np.ndarray, anchors: Sequence[Anchor], codes: Sequence[str], *, window: int,
                    min_frames: int = 1) -> list[Suggestion]:
    """The suggestions of one labelled video, in frame order (see the module)."""
    if int(window) < 0:
        raise ValueError(f"window {window}: expected frames >= 0")
    changes = predicted_changes(pred, codes, min_frames)[1:]  # the first segment's start is no change
    marked = sorted(int(a.frame) for a in anchors)
    marked_arr = np.asarray(marked, dtype=np.int64)
    change_arr = np.asarray([c.frame for c in changes], dtype=np.int64)

    def near(frame: int, frames: np.ndarray) -> bool:
        return bool(frames.size) and bool(np.min(np.abs(frames - frame)) <= window)

    out = [Suggestion(c.frame, c.label, "add") for c in changes if not near(c.frame, marked_arr)]
    by_frame = {int(a.frame): a.label for a in anchors}
    out += [Suggestion(f, by_frame[f], "check") for f in marked[1:] if not near(f, change_arr)]
    return sorted(out, key=lambda s: (s.frame, s.kind))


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
