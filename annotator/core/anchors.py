"""Anchors and the reference labels they imply.

An anchor is (frame, label): the driver says the scene's meaning changes at ``frame`` and the
segment starting there has ``label``. The segment of anchor i covers frames [k_i, k_{i+1} - 1];
the last runs to the end of the video. Frames before the first anchor have no reference label.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .errors import UserError

NO_LABEL = -1  # reference label of frames before the first anchor


class AnchorError(UserError):
    """Anchors that do not fit a video: two at one frame, one outside it, or a label it does not know."""


@dataclass(frozen=True, order=True)
class Anchor:
    """A driver's mark: the scene from ``frame`` on has category ``label`` (a category code)."""

    frame: int
    label: str


@dataclass(frozen=True)
class Segment:
    """Frames ``start``..``end`` inclusive share the reference ``label``."""

    start: int
    end: int
    label: str

    @property
    def length(self) -> int:
        return self.end - self.start + 1


def sorted_anchors(anchors: Iterable[Anchor]) -> list[Anchor]:
    """Anchors by frame; raises AnchorError on two anchors at one frame."""
    out = sorted(anchors, key=lambda a: a.frame)
    for a, b in zip(out, out[1:]):
        if a.frame == b.frame:
            raise AnchorError(f"two anchors at frame {a.frame} ({a.label!r} and {b.label!r})")
    return out


def segments_from_anchors(anchors: Iterable[Anchor], n_frames: int) -> list[Segment]:
    """Segments [k_i, k_{i+1}-1] of a video of ``n_frames`` frames; anchors past the end are an error."""
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    ordered = sorted_anchors(anchors)
    for a in ordered:
        if not 0 <= a.frame < n_frames:
            raise AnchorError(f"anchor at frame {a.frame} is outside the video (0..{n_frames - 1})")
    ends = [a.frame - 1 for a in ordered[1:]] + [n_frames - 1]
    return [Segment(a.frame, end, a.label) for a, end in zip(ordered, ends)]


def reference_labels(
    anchors: Iterable[Anchor], n_frames: int, codes: Sequence[str]
) -> np.ndarray:
    """Per-frame reference label as an index into ``codes`` (int64), NO_LABEL before the first anchor."""
    index = {c: i for i, c in enumerate(codes)}
    out = np.full(n_frames, NO_LABEL, dtype=np.int64)
    for seg in segments_from_anchors(anchors, n_frames):
        if seg.label not in index:
            raise AnchorError(f"anchor at frame {seg.start}: unknown label {seg.label!r}; expected one of {list(codes)}")
        out[seg.start : seg.end + 1] = index[seg.label]
    return out


def anchors_from_labels(labels: Sequence[int] | np.ndarray, codes: Sequence[str], min_frames: int = 1) -> list[Anchor]:
    """The anchors that reproduce a per-frame label sequence (one at each change).

    ``min_frames`` > 1 (pre-annotating a drive from a run's labels) leaves out segments shorter
    than that: a short segment joins the one before it (the first one, the one after it), and
    neighbours left with one label become one segment; 1 reproduces the labels exactly."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return []
    if int(min_frames) < 1:
        raise AnchorError(f"min_frames {min_frames}: expected an integer >= 1")
    starts = np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]])
    segments = [(int(s), int(e), int(labels[s])) for s, e in zip(starts, [*starts[1:], labels.size])]
    kept: list[list[int]] = []  # [start, end, label]
    for start, end, label in segments:
        if kept and (end - start < min_frames or kept[-1][2] == label):
            kept[-1][1] = end  # too short, or the label goes on: the previous segment takes it
        else:
            kept.append([start, end, label])
    if len(kept) > 1 and kept[0][1] - kept[0][0] < min_frames:
        kept[1][0] = kept[0][0]  # a short first segment joins the next one
        kept.pop(0)
    return [Anchor(start, codes[label]) for start, _, label in kept if label != NO_LABEL]


def repeated_labels(anchors: Iterable[Anchor]) -> list[int]:
    """Frames of anchors whose label equals the previous anchor's (allowed, but worth flagging)."""
    ordered = sorted_anchors(anchors)
    return [b.frame for a, b in zip(ordered, ordered[1:]) if a.label == b.label]


def window_bounds(anchor_frames: Sequence[int], n_frames: int, delta: int) -> list[tuple[int, int]]:
    """The window [k_i, k_i + delta] of every anchor, cut before the next anchor and at the video end.

    ``anchor_frames`` must be sorted and distinct, inside 0..n_frames-1; returns (start, end)
    inclusive pairs in the same order. The one definition of an anchor window, shared by training
    (paper §III-C.1), the k-NN window labeller and the learn-nothing baselines.
    """
    if delta < 0:
        raise ValueError(f"delta {delta}: expected an integer >= 0 (frames after the anchor)")
    ks = [int(k) for k in anchor_frames]
    out = []
    for i, k in enumerate(ks):
        stop = ks[i + 1] - 1 if i + 1 < len(ks) else n_frames - 1
        out.append((k, min(k + int(delta), stop, n_frames - 1)))
    return out
