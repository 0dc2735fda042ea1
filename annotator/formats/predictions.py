"""Per-frame predictions as a CSV with every category's score, and as labelled ranges."""

from __future__ import annotations

import csv
import io
from typing import Sequence

import numpy as np

from ..core.anchors import Segment
from ..core.categories import Category
from .common import PREDICTION_FORMATS, FormatError, check_format
from .detection import export_segments
from .scenemark import VideoInfo


def ranges_from_frame_labels(frames: Sequence[int] | np.ndarray, labels: Sequence[str]) -> list[Segment]:
    """Runs of equal labels over consecutive frames, as segments (a frame gap ends a run too).

    ``frames`` must be strictly increasing (as Store.predictions returns them).
    """
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    if len(labels) != frames.size:
        raise FormatError(f"labels: expected {frames.size} (one per frame), got {len(labels)}")
    if frames.size and np.any(np.diff(frames) <= 0):
        raise FormatError("frames: expected strictly increasing frame numbers")
    out: list[Segment] = []
    for i, (f, label) in enumerate(zip(frames.tolist(), labels)):
        if out and out[-1].label == label and out[-1].end == f - 1:
            out[-1] = Segment(out[-1].start, f, label)
        else:
            out.append(Segment(f, f, str(label)))
    return out


def predictions_to_csv(
    frames: Sequence[int] | np.ndarray,
    labels: Sequence[str],
    codes: Sequence[str],
    divergences: np.ndarray,
    confidence: np.ndarray | None = None,
) -> str:
    """Per-frame CSV ``frame,label,divergence_<code>...[,confidence]``: 0-based frames, JS divergences
    as written by repr (shortest text that reads back to the same float; smaller = closer match),
    then, when the run has one, the calibrated probability that the label is right."""
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    div = np.asarray(divergences, dtype=np.float64)
    if div.shape != (frames.size, len(codes)):
        raise FormatError(f"divergences: expected shape ({frames.size}, {len(codes)}), got {div.shape}")
    if len(labels) != frames.size:
        raise FormatError(f"labels: expected {frames.size} (one per frame), got {len(labels)}")
    sure = None if confidence is None else np.asarray(confidence, dtype=np.float64).reshape(-1)
    if sure is not None and sure.size != frames.size:
        raise FormatError(f"confidence: expected {frames.size} values (one per frame), got {sure.size}")
    unknown = sorted(set(labels) - set(codes))
    if unknown:
        raise FormatError(f"labels {unknown}: expected codes from {list(codes)}")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "label", *(f"divergence_{c}" for c in codes), *(["confidence"] if sure is not None else [])])
    tail = [[]] * frames.size if sure is None else [[round(x, 6)] for x in sure.tolist()]
    for f, label, row, extra in zip(frames.tolist(), labels, div.tolist(), tail):
        w.writerow([f, label, *(repr(x) for x in row), *extra])
    return buf.getvalue()


def export_predictions(
    fmt: str,
    *,
    frames: Sequence[int] | np.ndarray,
    labels: Sequence[str],
    codes: Sequence[str],
    divergences: np.ndarray,
    video: VideoInfo,
    categories: Sequence[Category],
    run_id: int | None = None,
    confidence: np.ndarray | None = None,
) -> str:
    """A run's per-frame labels as ``fmt``: csv (with divergences and confidence) or ranges of equal labels
    (for Label Studio each range scored by its frames' mean confidence, the task by all frames')."""
    check_format(fmt, PREDICTION_FORMATS)
    if fmt == "csv":
        return predictions_to_csv(frames, labels, codes, divergences, confidence)
    segments = ranges_from_frame_labels(frames, labels)
    version = f"scenemark run {run_id}" if run_id is not None else "scenemark"
    scores, overall = segment_confidence(frames, segments, confidence)
    return export_segments(segments, fmt, video=video, categories=categories, predictions=True, model_version=version,
                           scores=scores, prediction_score=overall)


def segment_confidence(
    frames: Sequence[int] | np.ndarray, segments: Sequence[Segment], confidence: np.ndarray | None
) -> tuple[list[float] | None, float | None]:
    """Each segment's mean per-frame confidence and the mean over every frame; (None, None) when the
    run stored none (runs before schema 7) or any frame lacks one."""
    if confidence is None:
        return None, None
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    sure = np.asarray(confidence, dtype=np.float64).reshape(-1)
    if sure.size != frames.size:
        raise FormatError(f"confidence: expected {frames.size} values (one per frame), got {sure.size}")
    if sure.size == 0 or np.isnan(sure).any():
        return None, None
    starts = np.searchsorted(frames, [s.start for s in segments])
    stops = np.searchsorted(frames, [s.end for s in segments], side="right")
    return [float(sure[a:b].mean()) for a, b in zip(starts, stops)], float(sure.mean())


# =============================================================================================
# Import: shared checks
# =============================================================================================


