"""Anchor sets and predictions as Label Studio, CVAT and VIA 3 files (and predictions as CSV).

Every format here stores *labelled frame ranges*; scenemark stores anchors. Export turns each
segment [k_i, k_{i+1} - 1] (``segments_from_anchors``) into one range; import turns each range's
first frame into an anchor. The formats differ only in how they number frames:

=============== =========================================== ====================================
format          file                                        frame k (0-based) is written as
=============== =========================================== ====================================
``labelstudio`` TimelineLabels task JSON, ``value.ranges``  ``k + 1`` (1-based, end inclusive)
``cvat``        CVAT task annotations JSON, one tag a frame ``k`` (0-based; a run of tags = range)
``via``         VIA 3 temporal-segment CSV, seconds         ``[k / fps, (end + 1) / fps]``
=============== =========================================== ====================================

Import decisions (the tests pin each one; docs/formats.md has examples):

- Ranges are sorted by first frame. Two ranges sharing a frame are an error. Frames before the
  first range are fine (no reference label, as before a first anchor); any other frame without a
  range, including frames after the last range, is an error: scenemark labels every frame from
  the first anchor to the end of the video, so such a file cannot be represented.
- Adjacent ranges with the same label stay two anchors (the driver marked two segments).
- A label is a category code (case-sensitive), or a known category's name (case-insensitive,
  trimmed), or else a new valid code: new codes come back as ``new_categories`` (name = code,
  colour from a fixed palette) for the store to create with the anchors, like scenemark.py.
- Records that are not scene ranges (Label Studio rectangles or choices, CVAT shapes and tracks,
  VIA spatial regions and time markers) are skipped and counted in ``notes``; malformed scene
  ranges are errors. Every error names the file, where (JSON path or line) and what was expected;
  all are collected into one AnchorFileError and nothing is returned.

Pure: text in, text out; the only file access is ``read_format_file``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from ..core.anchors import Segment, segments_from_anchors
from ..core.categories import Category
from .common import ANCHOR_FORMATS, DETECTABLE_FORMATS, FormatImport, check_format, codes_in_order
from .cvat import cvat_document, cvat_json, parse_cvat
from .labelstudio import labelstudio_tasks, parse_labelstudio
from .pairs import parse_anchor_pairs
from .problems import AnchorFileError, FileProblem, decode_text, read_annotation_file
from .scenemark import AnchorSet, VideoInfo, parse_anchor_csv, parse_anchor_json
from .via import parse_via_csv, via_csv


def export_segments(
    segments: Sequence[Segment],
    fmt: str,
    *,
    video: VideoInfo,
    categories: Sequence[Category],
    predictions: bool = False,
    model_version: str | None = None,
    scores: Sequence[float] | None = None,
    prediction_score: float | None = None,
) -> str:
    """``segments`` as the text of ``fmt`` (labelstudio, cvat or via); ``scores`` (one per segment)
    and ``prediction_score`` reach Label Studio's predictions, the one format here with a score."""
    check_format(fmt, ANCHOR_FORMATS)
    if fmt == "labelstudio":
        tasks = labelstudio_tasks(segments, video, predictions=predictions, model_version=model_version,
                                  scores=scores, prediction_score=prediction_score)
        return json.dumps(tasks, indent=2) + "\n"
    if fmt == "cvat":
        codes = codes_in_order(categories, segments)
        return cvat_json(cvat_document(segments, codes, source="auto" if predictions else "manual"))
    return via_csv(segments, video)

MAX_FORMAT_FILE_BYTES = 64 * 1024 * 1024  # a CVAT file has a tag per frame: 87 bytes a frame


def export_anchors(anchor_set: AnchorSet, fmt: str) -> str:
    """An anchor set as ``fmt`` (labelstudio, cvat or via): one range per segment [k_i, k_{i+1} - 1].

    Frames before the first anchor get no range. Typical frames are not part of these formats.
    """
    check_format(fmt, ANCHOR_FORMATS)
    segments = segments_from_anchors(anchor_set.anchors, anchor_set.video.frames)
    return export_segments(segments, fmt, video=anchor_set.video, categories=anchor_set.categories)


def detect_format(data: bytes | str) -> str | None:
    """Which of DETECTABLE_FORMATS the content looks like, or None (undecodable or unrecognised).

    JSON: {"format": "scenemark.anchors"} is scenemark-json, an object with "tags" cvat, a list
    or an object with "annotations"/"predictions"/"data" labelstudio, any other object with
    "anchors" pairs ([frame, label] pairs). Text: a "#" comment line
    mentioning CSV_HEADER or VGG Image Annotator is via; anything else scenemark-csv.
    """
    text, problems = decode_text(data, source="")
    if problems or not text.strip():
        return None
    head = text.lstrip()
    if head[:1] in ("{", "["):
        try:
            doc = json.loads(text)
        except (ValueError, RecursionError):
            # Guess from the text, so the matching reader reports the JSON syntax error.
            if '"timelinelabels"' in text:
                return "labelstudio"
            return "cvat" if '"tags"' in text and '"label_id"' in text else "scenemark-json"
        if isinstance(doc, dict):
            if "format" in doc:  # scenemark.py says what is wrong with a foreign "format"
                return "scenemark-json"
            if "tags" in doc:
                return "cvat"
            if any(k in doc for k in ("annotations", "predictions", "data")):
                return "labelstudio"
            return "pairs" if "anchors" in doc else None
        return "labelstudio" if isinstance(doc, list) else None
    for line in text.splitlines()[:64]:
        s = line.strip()
        if s.startswith("#") and ("CSV_HEADER" in s or "VGG Image Annotator" in s):
            return "via"
    return "scenemark-csv"


def parse_format(
    data: bytes | str,
    *,
    source: str,
    n_frames: int,
    fps: float,
    known_categories: Sequence[Category],
    fmt: str | None = None,
    fingerprint: str | None = None,
    video_name: str | None = None,
) -> FormatImport:
    """Validate an anchor file of any format (``fmt`` None: detect it) for one video.

    scenemark JSON/CSV go to scenemark.py's readers (``fingerprint`` is checked there);
    the others to ``parse_labelstudio`` / ``parse_cvat`` / ``parse_via_csv`` /
    ``parse_anchor_pairs`` with their defaults.
    Raises AnchorFileError (every problem, nothing applied).
    """
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    if fmt is not None:
        check_format(fmt, DETECTABLE_FORMATS)
    fmt = fmt or detect_format(data)
    codes = [c.code for c in known_categories]
    if fmt is None:
        text, problems = decode_text(data, source=source)
        if problems:
            raise AnchorFileError(problems)
        expected = "scenemark JSON/CSV, Label Studio JSON, CVAT JSON, VIA 3 CSV or [frame, label] pairs JSON"
        message = "the file is empty" if not text.strip() else "the content is not a known anchor format"
        raise AnchorFileError([FileProblem(source, "", f"{message}; expected {expected}")])
    if fmt == "scenemark-json":
        imported = parse_anchor_json(data, source=source, n_frames=n_frames, known_labels=codes, fingerprint=fingerprint)
        return FormatImport(fmt, imported)
    if fmt == "scenemark-csv":
        return FormatImport(fmt, parse_anchor_csv(data, source=source, n_frames=n_frames, known_labels=codes))
    if fmt == "labelstudio":
        return parse_labelstudio(
            data, source=source, n_frames=n_frames, known_categories=known_categories, video_name=video_name
        )
    if fmt == "cvat":
        return parse_cvat(data, source=source, n_frames=n_frames, known_categories=known_categories)
    if fmt == "pairs":
        return parse_anchor_pairs(data, source=source, n_frames=n_frames, known_categories=known_categories)
    return parse_via_csv(
        data, source=source, n_frames=n_frames, fps=fps, known_categories=known_categories, video_name=video_name
    )


def read_format_file(
    path: str | Path,
    *,
    n_frames: int,
    fps: float,
    known_categories: Sequence[Category],
    fmt: str | None = None,
    fingerprint: str | None = None,
    video_name: str | None = None,
) -> FormatImport:
    """Read ``path`` (at most 64 MiB) and ``parse_format`` it; unreadable files are AnchorFileError too."""
    path = Path(path)
    source = str(path)
    data = read_annotation_file(path, MAX_FORMAT_FILE_BYTES, "an annotation file")
    return parse_format(
        data,
        source=source,
        n_frames=n_frames,
        fps=fps,
        known_categories=known_categories,
        fmt=fmt,
        fingerprint=fingerprint,
        video_name=video_name,
    )
