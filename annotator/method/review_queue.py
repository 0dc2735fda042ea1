"""The review queue: every span a reviewer could look at, the likeliest wrong first (issue 16).

A run labels every frame with a calibrated confidence (``confidence.Calibration``: P(label right)).
The spans worth a look are the mismatch spans (prediction ≠ the anchors' reference) and the spans
where the prediction agrees with the reference, or where there is no reference, but the run is
unsure (confidence below ``UNSURE``). Each span's doubt is the expected share of its frames that
are wrong by the run's own account, 1 − mean confidence. Mismatch spans come first: there a
driver's reference already says the label is wrong, and a driver's anchors are right far more
often than a model on a new drive (bench/review.py measures it), so within them the doubt decides,
and the mismatches the run is sure of (often a late anchor: arguable) come last among them; then
the unsure spans, by doubt, ties in frame order. ``frame_order`` gives the same spans as a
reviewer walking the drive would meet them. ``wrong_frames_found`` scores a walk against the truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

UNSURE = 0.5  # an agreeing span is queued where the run's confidence falls below this
MIN_UNSURE_FRAMES = 3  # shorter unsure runs are left out: a blink of doubt is not a span to review


@dataclass(frozen=True)
class QueuedSpan:
    """Frames ``start``..``end`` inclusive, why they are queued and how likely they are wrong."""

    start: int
    end: int
    kind: str  # "mismatch" (prediction ≠ reference) or "unsure" (agrees, or no reference, but unsure)
    doubt: float  # 1 - mean confidence over the span

    @property
    def frames(self) -> int:
        return self.end - self.start + 1


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return [(int(s), int(e) - 1) for s, e in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1))]


def review_queue(pred: np.ndarray, ref: np.ndarray, confidence: np.ndarray | None, *, unsure: float = UNSURE,
                 min_unsure_frames: int = MIN_UNSURE_FRAMES) -> list[QueuedSpan]:
    """The spans of one labelled video in doubt order (see the module). Without a confidence (a
    run made before calibration) only the mismatch spans are queued, each with doubt 0.5, so the
    order is the frame order."""
    p, r = np.asarray(pred), np.asarray(ref)
    if p.shape != r.shape:
        raise ValueError(f"pred and ref must label the same frames, got {p.shape} and {r.shape}")
    c = np.full(p.shape, 0.5) if confidence is None else np.asarray(confidence, dtype=np.float64)
    if c.shape != p.shape:
        raise ValueError(f"confidence must have one value per frame ({p.shape[0]}), got {c.shape}")
    mismatch = (r >= 0) & (p != r)
    spans = [QueuedSpan(s, e, "mismatch", float(1.0 - c[s:e + 1].mean())) for s, e in _runs(mismatch)]
    if confidence is not None:
        spans += [QueuedSpan(s, e, "unsure", float(1.0 - c[s:e + 1].mean()))
                  for s, e in _runs(~mismatch & (c < unsure)) if e - s + 1 >= min_unsure_frames]
    return sorted(spans, key=lambda q: (q.kind != "mismatch", -q.doubt, q.start))


def frame_order(queue: Sequence[QueuedSpan]) -> list[QueuedSpan]:
    """The same spans by first frame."""
    return sorted(queue, key=lambda q: q.start)


def wrong_frames_found(queue: Sequence[QueuedSpan], wrong: np.ndarray, shares: Sequence[float] = (0.1, 0.2, 0.5)) -> dict:
    """For a reviewer who walks ``queue`` in its order, looking at whole spans, the share of the
    truly ``wrong`` frames they have seen once they have looked at ``share`` of all frames (the
    last span cut to fit); None when no frame is wrong."""
    bad = np.asarray(wrong, dtype=bool)
    total = int(bad.sum())
    out = {}
    for share in shares:
        budget = int(round(share * bad.size))
        found = 0
        for span in queue:
            if budget <= 0:
                break
            take = min(span.frames, budget)
            found += int(bad[span.start:span.start + take].sum())
            budget -= take
        out[str(share)] = None if total == 0 else found / total
    return out
