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
  colour from a fixed palette) for the store to create with the anchors, like interchange.py.
- Records that are not scene ranges (Label Studio rectangles or choices, CVAT shapes and tracks,
  VIA spatial regions and time markers) are skipped and counted in ``notes``; malformed scene
  ranges are errors. Every error names the file, where (JSON path or line) and what was expected;
  all are collected into one AnchorFileError and nothing is returned.

Pure: text in, text out; the only file access is ``read_format_file``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import posixpath
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence
from xml.sax.saxutils import quoteattr

import numpy as np

from .anchors import Anchor, Segment, segments_from_anchors
from .categories import Category, validate_category
from .interchange import (
    AnchorFileError,
    AnchorImport,
    AnchorSet,
    FileProblem,
    VideoInfo,
    check_frame,
    decode_text,
    describe_value,
    parse_anchor_csv,
    parse_anchor_json,
    read_annotation_file,
    read_csv_rows,
)

ANCHOR_FORMATS = ("labelstudio", "cvat", "via")
PREDICTION_FORMATS = ("csv", "labelstudio", "cvat", "via")
# What detect_format can answer: the three above plus interchange.py's own two.
DETECTABLE_FORMATS = ("scenemark-json", "scenemark-csv", *ANCHOR_FORMATS)
FILE_SUFFIX = {"labelstudio": ".labelstudio.json", "cvat": ".cvat.json", "via": ".via.csv", "csv": ".csv"}

LS_FROM_NAME = "scene"  # the TimelineLabels control's name in the exported labeling config
LS_TO_NAME = "video"  # the Video object's name
VIA_ATTRIBUTE_ID = "1"
VIA_ATTRIBUTE_NAME = "scene"
VIA_SEGMENT_ANCHOR = "FILE1_Z2_XY0"  # VIA 3's anchor id for an attribute of a temporal segment
VIA_CSV_HEADER = ("metadata_id", "file_list", "flags", "temporal_coordinates", "spatial_coordinates", "metadata")
VIA_TIME_DECIMALS = 6  # 1 µs: far below half a frame at any real frame rate
MAX_FORMAT_FILE_BYTES = 64 * 1024 * 1024  # a CVAT file has a tag per frame: 87 bytes a frame

# Colours for categories an import creates (names are the codes; the driver can edit both later).
NEW_CATEGORY_PALETTE = ("#10b981", "#8b5cf6", "#ec4899", "#14b8a6", "#f97316", "#6366f1", "#84cc16", "#06b6d4")


class FormatError(ValueError):
    """A caller passed an unknown format name or inconsistent arrays (not a file problem)."""


@dataclass(frozen=True)
class FrameRange:
    """A labelled range read from a file: frames ``start``..``end`` (0-based, inclusive)."""

    start: int
    end: int
    label: str  # as written in the file; resolved to a category code later
    location: str  # where in the file, e.g. "line 9" or "[0].annotations[0].result[2]"
    span: str  # the range in the file's own units, for messages ("frames 42..51 (1-based)")


@dataclass
class FormatImport:
    """A validated file of any format: ``imported`` is ready for ``server.ingest.import_anchors``.

    ``notes`` says what was skipped (records that are not scene ranges), one line each.
    """

    format: str
    imported: AnchorImport
    notes: list[str] = field(default_factory=list)


# =============================================================================================
# Export
# =============================================================================================


def _check_format(fmt: str, allowed: Sequence[str]) -> None:
    if fmt not in allowed:
        raise FormatError(f"format {fmt!r}: expected one of {', '.join(allowed)}")


def _codes_in_order(categories: Sequence[Category], segments: Sequence[Segment]) -> list[str]:
    """Category codes in the store's order, then any segment label the list lacks."""
    codes = [c.code for c in categories]
    return codes + sorted({s.label for s in segments} - set(codes))


def labelstudio_config(categories: Sequence[Category], *, from_name: str = LS_FROM_NAME, to_name: str = LS_TO_NAME) -> str:
    """The Label Studio labeling config (XML) that the exported tasks fit: Video + TimelineLabels.

    The frame rate comes from each task's ``data.fps``, so Label Studio's frame numbers match ours.
    """
    labels = "\n".join(f"    <Label value={quoteattr(c.code)} background={quoteattr(c.color)}/>" for c in categories)
    return (
        "<View>\n"
        f"  <Video name={quoteattr(to_name)} value=\"$video\" frameRate=\"$fps\"/>\n"
        f"  <TimelineLabels name={quoteattr(from_name)} toName={quoteattr(to_name)}>\n"
        f"{labels}\n"
        "  </TimelineLabels>\n"
        "</View>\n"
    )


def labelstudio_tasks(
    segments: Sequence[Segment],
    video: VideoInfo,
    *,
    predictions: bool = False,
    model_version: str | None = None,
    from_name: str = LS_FROM_NAME,
    to_name: str = LS_TO_NAME,
) -> list[dict]:
    """One Label Studio task for ``video`` whose result has a TimelineLabels region per segment.

    Frames are written 1-based with an inclusive end (Label Studio's video timeline starts at
    frame 1). ``predictions`` puts the result under "predictions" (with ``model_version``)
    instead of "annotations", so Label Studio shows it as a pre-annotation to review.
    """
    result = [
        {
            "id": f"sm{i}",
            "type": "timelinelabels",
            "from_name": from_name,
            "to_name": to_name,
            "origin": "prediction" if predictions else "manual",
            "value": {"ranges": [{"start": s.start + 1, "end": s.end + 1}], "timelinelabels": [s.label]},
        }
        for i, s in enumerate(segments)
    ]
    task: dict = {"data": {"video": video.name, "fps": video.fps}}
    if predictions:
        task["predictions"] = [{"model_version": model_version or "scenemark", "result": result}]
    else:
        task["annotations"] = [{"result": result}]
    return [task]


def cvat_document(
    segments: Sequence[Segment],
    codes: Sequence[str],
    *,
    label_ids: Mapping[str, int] | None = None,
    source: str = "manual",
) -> dict:
    """CVAT's task annotations JSON (``PUT /api/tasks/{id}/annotations``) with one tag per frame.

    CVAT has no interval tag; a range is a run of frame tags (0-based frames, so the run
    [start, stop] is inclusive like CVAT's own start_frame/stop_frame). Each segment's tags share
    ``group`` = segment index + 1, so two adjacent segments with one label stay apart.
    ``label_ids`` maps codes to the CVAT task's label ids (default: 1, 2, ... in ``codes``
    order); the "labels" list records that map so the file reads back on its own.
    """
    ids = dict(label_ids) if label_ids is not None else {code: i + 1 for i, code in enumerate(codes)}
    missing = sorted({s.label for s in segments} - set(ids))
    if missing:
        raise FormatError(f"label_ids: no CVAT label id for {', '.join(missing)}; expected an id for every label used")
    tags = [
        {"frame": f, "label_id": ids[s.label], "group": i + 1, "source": source, "attributes": []}
        for i, s in enumerate(segments)
        for f in range(s.start, s.end + 1)
    ]
    labels = [{"id": ids[c], "name": c} for c in ids]
    return {"version": 0, "labels": labels, "tags": tags, "shapes": [], "tracks": []}


def cvat_json(doc: dict) -> str:
    """A CVAT document as text: one tag per line (files get long: a line per frame)."""
    head = {k: v for k, v in doc.items() if k != "tags"}
    tags = doc.get("tags", [])
    lines = [json.dumps(head)[:-1] + ', "tags": [']
    lines += [f"  {json.dumps(t)}{',' if i + 1 < len(tags) else ''}" for i, t in enumerate(tags)]
    lines.append("]}")
    return "\n".join(lines) + "\n"


def _seconds(frame: int, fps: float) -> str:
    """frame / fps with VIA_TIME_DECIMALS decimals, trailing zeros dropped ("2.5", "0")."""
    return f"{frame / fps:.{VIA_TIME_DECIMALS}f}".rstrip("0").rstrip(".")


def _via_cell(value: object) -> str:
    """VIA's _via_util_obj2csv: compact JSON in double quotes, inner quotes doubled."""
    return '"' + json.dumps(value, separators=(",", ":"), ensure_ascii=False).replace('"', '""') + '"'


def via_csv(segments: Sequence[Segment], video: VideoInfo, *, attribute_name: str = VIA_ATTRIBUTE_NAME) -> str:
    """VIA 3 temporal-segment CSV: one row per segment, times in seconds.

    Segment [a, b] becomes temporal_coordinates [a / fps, (b + 1) / fps]: from the start of its
    first frame to the end of its last, so consecutive segments share a boundary. Times have 6
    decimals. The label is a text attribute (id "1") of the segment: metadata {"1": "SR"}.
    """
    if not (math.isfinite(video.fps) and video.fps > 0):
        raise FormatError(f"video fps {video.fps!r}: expected a positive frame rate to convert frames to seconds")
    attribute = {
        VIA_ATTRIBUTE_ID: {
            "aname": attribute_name,
            "anchor_id": VIA_SEGMENT_ANCHOR,
            "type": 1,
            "desc": "scene category code (scenemark)",
            "options": {},
            "default_option_id": "",
        }
    }
    lines = [
        "# Exported using scenemark in the CSV format of VGG Image Annotator 3 "
        "(http://www.robots.ox.ac.uk/~vgg/software/via)",
        "# Notes:",
        f"# - temporal coordinate of [t0,t1] is a temporal segment from t0 sec. to t1 sec.: frames floor(t0*fps+0.5) "
        f"to floor(t1*fps+0.5)-1 at fps {video.fps!r}",
        f"# - metadata of {{\"\"{VIA_ATTRIBUTE_ID}\"\":\"\"SR\"\"}} sets attribute {VIA_ATTRIBUTE_ID} "
        f"({attribute_name}) to the category code SR",
        '# SHAPE_ID = {"POINT":1,"RECTANGLE":2,"CIRCLE":3,"ELLIPSE":4,"LINE":5,"POLYLINE":6,"POLYGON":7,'
        '"EXTREME_RECTANGLE":8,"EXTREME_CIRCLE":9}',
        '# FLAG_ID = {"RESERVED_FOR_FUTURE":1}',
        f"# ATTRIBUTE = {json.dumps(attribute, separators=(',', ':'))}",
        f"# CSV_HEADER = {','.join(VIA_CSV_HEADER)}",
    ]
    files = _via_cell([video.name])
    for i, s in enumerate(segments):
        times = f'"[{_seconds(s.start, video.fps)},{_seconds(s.end + 1, video.fps)}]"'
        lines.append(f'"1_sm{i:06d}",{files},0,{times},"[]",{_via_cell({VIA_ATTRIBUTE_ID: s.label})}')
    return "\n".join(lines) + "\n"


def export_segments(
    segments: Sequence[Segment],
    fmt: str,
    *,
    video: VideoInfo,
    categories: Sequence[Category],
    predictions: bool = False,
    model_version: str | None = None,
) -> str:
    """``segments`` as the text of ``fmt`` (labelstudio, cvat or via)."""
    _check_format(fmt, ANCHOR_FORMATS)
    if fmt == "labelstudio":
        tasks = labelstudio_tasks(segments, video, predictions=predictions, model_version=model_version)
        return json.dumps(tasks, indent=2) + "\n"
    if fmt == "cvat":
        codes = _codes_in_order(categories, segments)
        return cvat_json(cvat_document(segments, codes, source="auto" if predictions else "manual"))
    return via_csv(segments, video)


def export_anchors(anchor_set: AnchorSet, fmt: str) -> str:
    """An anchor set as ``fmt`` (labelstudio, cvat or via): one range per segment [k_i, k_{i+1} - 1].

    Frames before the first anchor get no range. Typical frames are not part of these formats.
    """
    _check_format(fmt, ANCHOR_FORMATS)
    segments = segments_from_anchors(anchor_set.anchors, anchor_set.video.frames)
    return export_segments(segments, fmt, video=anchor_set.video, categories=anchor_set.categories)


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
) -> str:
    """Per-frame CSV ``frame,label,divergence_<code>...``: 0-based frames, JS divergences as written
    by repr (shortest text that reads back to the same float; smaller = closer match)."""
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    div = np.asarray(divergences, dtype=np.float64)
    if div.shape != (frames.size, len(codes)):
        raise FormatError(f"divergences: expected shape ({frames.size}, {len(codes)}), got {div.shape}")
    if len(labels) != frames.size:
        raise FormatError(f"labels: expected {frames.size} (one per frame), got {len(labels)}")
    unknown = sorted(set(labels) - set(codes))
    if unknown:
        raise FormatError(f"labels {unknown}: expected codes from {list(codes)}")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "label", *(f"divergence_{c}" for c in codes)])
    for f, label, row in zip(frames.tolist(), labels, div.tolist()):
        w.writerow([f, label, *(repr(x) for x in row)])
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
) -> str:
    """A run's per-frame labels as ``fmt``: csv (with divergences) or ranges of equal labels."""
    _check_format(fmt, PREDICTION_FORMATS)
    if fmt == "csv":
        return predictions_to_csv(frames, labels, codes, divergences)
    segments = ranges_from_frame_labels(frames, labels)
    version = f"scenemark run {run_id}" if run_id is not None else "scenemark"
    return export_segments(segments, fmt, video=video, categories=categories, predictions=True, model_version=version)


# =============================================================================================
# Import: shared checks
# =============================================================================================


class _Problems:
    """Collects problems of one file."""

    def __init__(self, source: str):
        self.source = source
        self.items: list[FileProblem] = []

    def add(self, location: str, message: str) -> None:
        self.items.append(FileProblem(self.source, location, message))


def _whole_number(value: object) -> int | None:
    """An int from an int or integral finite float; None for anything else (bools included)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return int(value)
    return None


def _new_category(code: str, color: str) -> Category | None:
    """A category named after its code, or None when ``code`` is not a valid code."""
    try:
        return validate_category(code, code, color)
    except ValueError:
        return None


def _resolve_labels(
    ranges: Sequence[FrameRange], known: Sequence[Category], problems: _Problems
) -> tuple[list[str | None], list[Category]]:
    """Each range's category code (None where it is not one) and the new categories to create."""
    by_code = {c.code: c for c in known}
    by_name: dict[str, str] = {}
    for c in known:
        by_name.setdefault(c.name.strip().casefold(), c.code)
    used_colors = {c.color for c in known}
    palette = [c for c in NEW_CATEGORY_PALETTE if c not in used_colors] or list(NEW_CATEGORY_PALETTE)
    new: dict[str, Category] = {}
    out: list[str | None] = []
    for r in ranges:
        text = r.label.strip()
        if text in by_code or text in new:
            code: str | None = text
        else:
            code = by_name.get(text.casefold())
        if code is None:
            # A case variant of a known code is a typo, not a new category (codes are case-sensitive).
            hint = [c for c in by_code if c.lower() == text.lower()]
            category = None if hint else _new_category(text, palette[len(new) % len(palette)])
            if category is None:
                did_you_mean = f" (codes are case-sensitive: did you mean {hint[0]!r}?)" if hint else ""
                known_text = ", ".join(f"{c.code} ({c.name})" for c in known[:20]) or "none yet"
                problems.add(
                    r.location,
                    f"label {describe_value(r.label)}{did_you_mean}: expected a category code or name (known: "
                    f"{known_text}) or a new code of 1-16 letters, digits or '_' starting with a letter",
                )
                out.append(None)
                continue
            new[text] = category
            code = text
        out.append(code)
    return out, list(new.values())


def _anchors_from_ranges(
    ranges: Sequence[FrameRange],
    n_frames: int,
    known: Sequence[Category],
    problems: _Problems,
    span: Callable[[int, int], str],
) -> tuple[list[Anchor], list[Category]]:
    """Anchors at each range's first frame, after the overlap/gap checks of the module docstring.

    ``span(a, b)`` describes 0-based frames a..b in the file's own units for the messages.
    """
    codes, new = _resolve_labels(ranges, known, problems)
    order = sorted(range(len(ranges)), key=lambda i: (ranges[i].start, ranges[i].end))
    anchors: list[Anchor] = []
    reach = -1  # last frame covered so far
    reach_at = ""  # location of the range that reaches it
    for i in order:
        r = ranges[i]
        if reach >= 0:
            if r.start <= reach:
                problems.add(
                    r.location,
                    f"{r.span} overlaps the range at {reach_at} on {span(r.start, min(r.end, reach))}; "
                    "expected ranges that share no frame (one scene label per frame)",
                )
            elif r.start > reach + 1:
                problems.add(
                    r.location,
                    f"no range covers {span(reach + 1, r.start - 1)}, between the range at {reach_at} and this one "
                    f"({r.span}); expected every frame from the first range on to be in a range (scenemark labels "
                    "every frame after the first anchor)",
                )
        if r.end > reach:
            reach, reach_at = r.end, r.location
        if codes[i] is not None and (not anchors or anchors[-1].frame != r.start):
            anchors.append(Anchor(r.start, codes[i]))
    if ranges and reach < n_frames - 1:
        problems.add(
            reach_at,
            f"no range covers {span(reach + 1, n_frames - 1)}, after the last range; expected the last range to end "
            f"at the video's last frame, {span(n_frames - 1, n_frames - 1)} (scenemark's last segment runs to the end)",
        )
    return anchors, new


def _finish(
    fmt: str,
    source: str,
    ranges: list[FrameRange],
    problems: _Problems,
    notes: list[str],
    n_frames: int,
    known: Sequence[Category],
    span: Callable[[int, int], str],
) -> FormatImport:
    anchors, new = _anchors_from_ranges(ranges, n_frames, known, problems, span) if not problems.items else ([], [])
    if problems.items:
        raise AnchorFileError(problems.items)
    used = {a.label for a in anchors}
    categories = [c for c in known if c.code in used] + new
    imported = AnchorImport(source, None, categories, anchors, None, new)
    return FormatImport(fmt, imported, notes)


def _load_json(text: str, problems: _Problems, what: str) -> object:
    if not text.strip():
        problems.add("", f"the file is empty; expected {what}")
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        problems.add(f"line {e.lineno} column {e.colno}", f"malformed JSON: {e.msg}; expected {what}")
    except RecursionError:
        problems.add("", f"malformed JSON: nested too deeply; expected {what}")
    except ValueError as e:  # e.g. an integer literal over 4300 digits
        problems.add("", f"malformed JSON: {e}; expected {what}")
    return None


# =============================================================================================
# Import: Label Studio
# =============================================================================================

_LS_WHAT = 'a Label Studio export: a list of tasks [{"data": ..., "annotations": [{"result": [...]}]}]'


def _ls_span(a: int, b: int) -> str:
    return f"frame {a + 1} (1-based)" if a == b else f"frames {a + 1}..{b + 1} (1-based)"


def _basename(value: str) -> str:
    return posixpath.basename(value.split("?")[0].replace("\\", "/"))


def _pick_task(doc: object, problems: _Problems, video_name: str | None) -> tuple[dict, str] | None:
    if isinstance(doc, dict):
        return doc, ""
    if not isinstance(doc, list):
        problems.add("(top level)", f"found {describe_value(doc)}; expected {_LS_WHAT}")
        return None
    if not doc:
        problems.add("(top level)", f"found an empty list of tasks; expected {_LS_WHAT}")
        return None
    for i, task in enumerate(doc):
        if not isinstance(task, dict):
            problems.add(f"[{i}]", f"found {describe_value(task)}; expected a task object")
    if problems.items:
        return None
    if len(doc) == 1:
        return doc[0], "[0]"
    if video_name is not None:
        hits = [
            i
            for i, t in enumerate(doc)
            if isinstance(t.get("data"), dict)
            and any(isinstance(v, str) and _basename(v) == video_name for v in t["data"].values())
        ]
        if len(hits) == 1:
            return doc[hits[0]], f"[{hits[0]}]"
        found = f"{len(hits)} of them name it in \"data\"" if hits else "none names it in \"data\""
        message = f"found {len(doc)} tasks and {found}; expected exactly one task for video {video_name!r}"
        problems.add("(top level)", message)
    else:
        problems.add("(top level)", f"found {len(doc)} tasks; expected one (or say which video, to pick its task)")
    return None


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _pick_annotation(task: dict, where: str, problems: _Problems, annotation_id: int | None) -> tuple[list, str] | None:
    for key in ("annotations", "predictions"):
        path = _join(where, key)
        items = task.get(key, [])
        if not isinstance(items, list):
            problems.add(path, f"found {describe_value(items)}; expected a list of {{\"result\": [...]}} objects")
            return None
        for i, a in enumerate(items):
            if not isinstance(a, dict):
                problems.add(f"{path}[{i}]", f"found {describe_value(a)}; expected an object {{\"result\": [...]}}")
        if problems.items:
            return None
        live = [
            (i, a)
            for i, a in enumerate(items)
            if a.get("was_cancelled") is not True and (annotation_id is None or a.get("id") == annotation_id)
        ]
        if len(live) > 1:
            ids = ", ".join(describe_value(a.get("id")) for _, a in live)
            problems.add(path, f"found {len(live)} {key} (ids {ids}); expected one: say which by its id")
            return None
        if live:
            i, chosen = live[0]
            result = chosen.get("result")
            if not isinstance(result, list):
                problems.add(f"{path}[{i}].result", f"found {describe_value(result)}; expected a list of regions")
                return None
            return result, f"{path}[{i}].result"
    which = f" with id {annotation_id}" if annotation_id is not None else ""
    problems.add(where or "(top level)", f"the task has no annotation or prediction{which}; expected one with a result")
    return None


def _ls_ranges(
    result: list, where: str, problems: _Problems, n_frames: int, from_name: str | None
) -> tuple[list[FrameRange], list[str]]:
    skipped: Counter = Counter()
    names: dict[str, str] = {}  # from_name -> first location
    ranges: list[FrameRange] = []
    for ri, item in enumerate(result):
        path = f"{where}[{ri}]"
        if not isinstance(item, dict):
            problems.add(path, f"found {describe_value(item)}; expected a region object")
            continue
        kind = item.get("type")
        if kind != "timelinelabels":
            skipped[str(kind)] += 1
            continue
        name = item.get("from_name")
        if from_name is not None and name != from_name:
            skipped[f"timelinelabels from {name}"] += 1
            continue
        if isinstance(name, str):
            names.setdefault(name, path)
        value = item.get("value")
        if not isinstance(value, dict):
            expected = '{"ranges": [...], "timelinelabels": [...]}'
            problems.add(f"{path}.value", f"found {describe_value(value)}; expected {expected}")
            continue
        labels = value.get("timelinelabels")
        if not (isinstance(labels, list) and len(labels) == 1 and isinstance(labels[0], str)):
            problems.add(
                f"{path}.value.timelinelabels",
                f"found {describe_value(labels)}; expected a list of exactly one label (one scene per frame)",
            )
            continue
        spans = value.get("ranges")
        if not isinstance(spans, list) or not spans:
            expected = 'a list of {"start", "end"} frames'
            problems.add(f"{path}.value.ranges", f"found {describe_value(spans)}; expected {expected}")
            continue
        for k, rng in enumerate(spans):
            rpath = f"{path}.value.ranges[{k}]"
            expected = f"1-based frames 1 <= start <= end <= {n_frames} (the video has {n_frames} frames)"
            if not isinstance(rng, dict):
                problems.add(rpath, f'found {describe_value(rng)}; expected {{"start": <frame>, "end": <frame>}}')
                continue
            start, end = _whole_number(rng.get("start")), _whole_number(rng.get("end"))
            if start is None or end is None:
                found = f"start {describe_value(rng.get('start'))}, end {describe_value(rng.get('end'))}"
                problems.add(rpath, f"found {found}; expected whole {expected}")
                continue
            if not 1 <= start <= end <= n_frames:
                problems.add(rpath, f"found start {start}, end {end}; expected {expected}")
                continue
            ranges.append(FrameRange(start - 1, end - 1, labels[0], rpath, _ls_span(start - 1, end - 1)))
    if len(names) > 1:
        listed = ", ".join(f"{n!r} (first at {p})" for n, p in names.items())
        problems.add(where, f"found TimelineLabels from {len(names)} controls: {listed}; expected one (say which)")
    notes = [f"skipped {n} Label Studio regions of type {kind!r}" for kind, n in sorted(skipped.items())]
    return ranges, notes


def parse_labelstudio(
    data: bytes | str,
    *,
    source: str,
    n_frames: int,
    known_categories: Sequence[Category],
    video_name: str | None = None,
    from_name: str | None = None,
    annotation_id: int | None = None,
) -> FormatImport:
    """Validate a Label Studio JSON export (TimelineLabels, 1-based inclusive frame ranges).

    Takes a list of tasks or one task. With several tasks, ``video_name`` picks the one whose
    "data" names that file. In the task, the one annotation that is not cancelled (or the one
    whose id is ``annotation_id``) is used; a task with no annotation falls back to its one
    prediction. Regions of other types are skipped (see ``notes``); TimelineLabels from more
    than one control need ``from_name``.
    """
    problems = _Problems(source)
    text, decode_problems = decode_text(data, source=source)
    problems.items += decode_problems
    doc = _load_json(text, problems, _LS_WHAT) if not problems.items else None
    ranges: list[FrameRange] = []
    notes: list[str] = []
    if not problems.items:
        picked = _pick_task(doc, problems, video_name)
        annotation = _pick_annotation(picked[0], picked[1], problems, annotation_id) if picked else None
        if annotation:
            ranges, notes = _ls_ranges(annotation[0], annotation[1], problems, n_frames, from_name)
    return _finish("labelstudio", source, ranges, problems, notes, n_frames, known_categories, _ls_span)


# =============================================================================================
# Import: CVAT
# =============================================================================================

_CVAT_WHAT = 'CVAT task annotations JSON {"version": ..., "tags": [{"frame": ..., "label_id": ...}], ...}'


def _cvat_span(a: int, b: int) -> str:
    return f"frame {a}" if a == b else f"frames {a}..{b}"


def _cvat_label_names(doc: dict, problems: _Problems, given: Mapping[int, str] | None) -> dict[int, str]:
    names: dict[int, str] = {}
    labels = doc.get("labels", [])
    if not isinstance(labels, list):
        problems.add("labels", f'found {describe_value(labels)}; expected a list of {{"id": <int>, "name": <label>}}')
        labels = []
    for i, item in enumerate(labels):
        ident = _whole_number(item.get("id")) if isinstance(item, dict) else None
        name = item.get("name") if isinstance(item, dict) else None
        if ident is None or not isinstance(name, str):
            problems.add(f"labels[{i}]", f'found {describe_value(item)}; expected {{"id": <integer>, "name": <label>}}')
        elif ident in names and names[ident] != name:
            problems.add(f"labels[{i}]", f"label id {ident} is also {names[ident]!r}; expected each id once")
        else:
            names[ident] = name
    names.update(given or {})
    return names


def _cvat_tag_frames(
    tags: list, names: Mapping[int, str], n_frames: int, problems: _Problems
) -> dict[int, tuple[str, int, int]]:
    """frame -> (label name, group, tag index) of every valid tag; one problem per unnamed label id."""
    by_frame: dict[int, tuple[str, int, int]] = {}
    unnamed: dict[int, list[int]] = {}  # label id -> indices of its tags
    for i, tag in enumerate(tags):
        path = f"tags[{i}]"
        if not isinstance(tag, dict):
            problems.add(path, f'found {describe_value(tag)}; expected {{"frame": <int>, "label_id": <int>, ...}}')
            continue
        try:
            frame = check_frame(tag.get("frame"), n_frames)
        except ValueError as e:
            problems.add(f"{path}.frame", str(e))
            continue
        label_id = _whole_number(tag.get("label_id"))
        group = 0 if tag.get("group") is None else _whole_number(tag.get("group"))
        if label_id is None:
            found = describe_value(tag.get("label_id"))
            problems.add(f"{path}.label_id", f"found {found}; expected a CVAT label id (an integer)")
        elif group is None:
            problems.add(f"{path}.group", f"found {describe_value(tag.get('group'))}; expected an integer group or null")
        elif label_id not in names:
            unnamed.setdefault(label_id, []).append(i)
        elif frame in by_frame:
            first = by_frame[frame][2]
            problems.add(path, f"frame {frame} already has a tag at tags[{first}]; expected one scene tag per frame")
        else:
            by_frame[frame] = (names[label_id], group, i)
    listed = ", ".join(f"{k}={v}" for k, v in sorted(names.items())) or "none"
    for label_id, indices in unnamed.items():
        others = f" (and {len(indices) - 1} more tags with it)" if len(indices) > 1 else ""
        problems.add(
            f"tags[{indices[0]}].label_id",
            f"label id {label_id} has no name{others}; the file's \"labels\" and the given names list: {listed}; "
            "expected an id with a name: pass the CVAT task's labels",
        )
    return by_frame


def _cvat_ranges(by_frame: Mapping[int, tuple[str, int, int]]) -> list[FrameRange]:
    """Runs of consecutive frames with the same label and group, located at their first tag."""
    runs: list[list] = []  # [start, end, label, group, first tag index]
    for frame in sorted(by_frame):
        label, group, index = by_frame[frame]
        run = runs[-1] if runs else None
        if run and frame == run[1] + 1 and label == run[2] and group == run[3]:
            run[1] = frame
        else:
            runs.append([frame, frame, label, group, index])
    return [FrameRange(a, b, label, f"tags[{index}]", _cvat_span(a, b)) for a, b, label, _, index in runs]


def parse_cvat(
    data: bytes | str,
    *,
    source: str,
    n_frames: int,
    known_categories: Sequence[Category],
    label_names: Mapping[int, str] | None = None,
) -> FormatImport:
    """Validate CVAT task annotations JSON whose frame tags (0-based) carry the scene label.

    Consecutive frames whose tags have the same label and group form one range. Label names come
    from the file's "labels" list ([{"id", "name"}], as scenemark writes it and as CVAT's
    ``GET /api/labels?task_id=N`` lists them) and ``label_names`` (which wins). Shapes and
    tracks are skipped (see ``notes``). Assumes the CVAT task holds the whole video from frame 0
    with frame step 1, CVAT's defaults.
    """
    problems = _Problems(source)
    text, decode_problems = decode_text(data, source=source)
    problems.items += decode_problems
    doc = _load_json(text, problems, _CVAT_WHAT) if not problems.items else None
    if not problems.items and not isinstance(doc, dict):
        problems.add("(top level)", f"found {describe_value(doc)}; expected {_CVAT_WHAT}")
    elif not problems.items and not isinstance(doc.get("tags"), list):
        problems.add("tags", f'found {describe_value(doc.get("tags"))} under "tags"; expected {_CVAT_WHAT}')
    if problems.items:
        raise AnchorFileError(problems.items)
    assert isinstance(doc, dict)
    notes: list[str] = []
    for key in ("shapes", "tracks"):
        items = doc.get(key, [])
        if not isinstance(items, list):
            problems.add(key, f"found {describe_value(items)}; expected a list")
        elif items:
            notes.append(f"skipped {len(items)} CVAT {key} (only frame tags hold scene labels)")
    names = _cvat_label_names(doc, problems, label_names)
    ranges = _cvat_ranges(_cvat_tag_frames(doc["tags"], names, n_frames, problems))
    return _finish("cvat", source, ranges, problems, notes, n_frames, known_categories, _cvat_span)


# =============================================================================================
# Import: VIA 3 CSV
# =============================================================================================


def frame_at_time(seconds: float, fps: float) -> int:
    """The frame boundary nearest ``seconds``: floor(seconds * fps + 0.5) (halves round up)."""
    return math.floor(seconds * fps + 0.5)


def _via_json_cell(cell: str, where: str, column: str, problems: _Problems) -> object:
    try:
        return json.loads(cell)
    except (ValueError, RecursionError):
        shown = cell if len(cell) <= 40 else cell[:37] + "..."
        problems.add(where, f"{column}: found {shown!r}, not JSON; expected VIA's JSON cell (e.g. [1.5,2.25])")
        return None


def _via_header(text: str, problems: _Problems) -> tuple[str, dict, tuple[str, ...] | None]:
    """The text with comment lines blanked (line numbers kept), the ATTRIBUTE map, CSV_HEADER."""
    attributes: dict = {}
    header: tuple[str, ...] | None = None
    kept: list[str] = []
    for number, line in enumerate(text.split("\n"), start=1):
        stripped = line.strip()
        if not stripped.startswith("#"):
            kept.append(line)
            continue
        kept.append("")
        key, sep, rest = stripped.lstrip("#").partition("=")
        key = key.strip()
        if sep and key == "ATTRIBUTE":
            try:
                value = json.loads(rest)
            except (ValueError, RecursionError):
                value = None
            if isinstance(value, dict):
                attributes = value
            else:
                problems.add(f"line {number}", "# ATTRIBUTE: expected a JSON object {\"<id>\": {\"aname\": ...}}")
        elif sep and key == "CSV_HEADER":
            header = tuple(c.strip() for c in rest.split(",") if c.strip())
    return "\n".join(kept), attributes, header


def _via_pick_attribute(used: Counter, attributes: dict, attribute: str | None, problems: _Problems) -> str | None:
    def aname(aid: str) -> str:
        a = attributes.get(aid)
        return a.get("aname", "") if isinstance(a, dict) and isinstance(a.get("aname"), str) else ""

    if attribute is not None:
        hits = [aid for aid in attributes if aid == attribute or aname(aid) == attribute]
        if attribute in used and attribute not in hits:
            hits.append(attribute)
        if len(hits) == 1:
            return hits[0]
        problems.add("", f"found {len(hits)} attributes named {attribute!r}; expected exactly one (by id or name)")
        return None
    if len(used) == 1:
        return next(iter(used))
    named = [aid for aid in used if aname(aid) == VIA_ATTRIBUTE_NAME]
    if len(named) == 1:
        return named[0]
    listed = ", ".join(f"{aid} ({aname(aid) or 'unnamed'})" for aid in sorted(used))
    problems.add("", f"temporal segments use {len(used)} attributes: {listed}; expected one, or say which holds the scene")
    return None


@dataclass(frozen=True)
class _ViaSegment:
    """A VIA row with a temporal segment [t0, t1] and no spatial region."""

    where: str
    t0: float
    t1: float
    av: dict  # attribute id -> value
    files: str  # the file_list cell as written


def _via_segment_rows(
    rows: Sequence, columns: Sequence[str], problems: _Problems
) -> tuple[list[_ViaSegment], Counter]:
    """The temporal-segment rows, and a count of the rows skipped by kind."""
    index = {c: i for i, c in enumerate(columns)}
    skipped: Counter = Counter()
    segments: list[_ViaSegment] = []
    for row in rows:
        where = f"line {row.line}"
        cells = list(row.cells)
        while len(cells) > len(columns) and cells[-1] == "":  # spreadsheets pad rows with commas
            cells.pop()
        if len(cells) != len(columns):
            hint = " (the file must be comma-separated)" if len(cells) == 1 and "\t" in row.cells[0] else ""
            problems.add(where, f"found {len(cells)} columns; expected {len(columns)} ({','.join(columns)}){hint}")
            continue
        z = _via_json_cell(cells[index["temporal_coordinates"]], where, "temporal_coordinates", problems)
        xy = _via_json_cell(cells[index["spatial_coordinates"]], where, "spatial_coordinates", problems)
        av = _via_json_cell(cells[index["metadata"]], where, "metadata", problems)
        if z is None or xy is None or av is None:
            continue
        if not isinstance(z, list) or not all(_is_number(t) for t in z):
            problems.add(where, f"temporal_coordinates: found {describe_value(z)}; expected [t_start, t_end] in seconds")
        elif not isinstance(xy, list):
            problems.add(where, f"spatial_coordinates: found {describe_value(xy)}; expected a list ([] for a segment)")
        elif not isinstance(av, dict):
            problems.add(where, f'metadata: found {describe_value(av)}; expected an object {{"<attribute id>": <value>}}')
        elif xy:
            skipped["spatial regions"] += 1
        elif len(z) == 1:
            skipped["time markers ([t])"] += 1
        elif len(z) == 0:
            skipped["file attributes ([])"] += 1
        elif len(z) != 2:
            problems.add(where, f"temporal_coordinates: found {len(z)} numbers; expected [t_start, t_end] in seconds")
        else:
            segments.append(_ViaSegment(where, float(z[0]), float(z[1]), av, cells[index["file_list"]]))
    return segments, skipped


def _via_frame_ranges(
    segments: Sequence[_ViaSegment],
    aid: str,
    options: Mapping,
    fps: float,
    n_frames: int,
    known: Sequence[Category],
    problems: _Problems,
    span: Callable[[int, int], str],
) -> tuple[list[FrameRange], int]:
    """Frame ranges of the segments labelled by attribute ``aid``, and how many lack it."""
    codes = {c.code for c in known}
    names = {c.name.strip().casefold() for c in known}

    def is_known(label: str) -> bool:
        return label.strip() in codes or label.strip().casefold() in names

    ranges: list[FrameRange] = []
    without = 0
    for seg in segments:
        if aid not in seg.av:  # a segment on another attribute's timeline
            without += 1
            continue
        value = seg.av[aid]
        if not isinstance(value, str) or not value.strip():
            problems.add(seg.where, f"metadata: found {describe_value(value)} for attribute {aid}; expected the scene label")
            continue
        option = options.get(value)
        if isinstance(option, str) and not is_known(value) and is_known(option):
            value = option  # a select/radio attribute stores the option id; its text names the category
        t0, t1 = seg.t0, seg.t1
        if not (math.isfinite(t0 * fps) and math.isfinite(t1 * fps)) or t0 < 0 or t1 <= t0:
            problems.add(seg.where, f"temporal_coordinates: found [{t0!r},{t1!r}]; expected 0 <= t_start < t_end seconds")
            continue
        start, stop = frame_at_time(t0, fps), frame_at_time(t1, fps)
        if stop <= start:
            message = f"segment [{t0!r},{t1!r}] s is shorter than half a frame at {fps:g} fps; expected it to cover a frame"
            problems.add(seg.where, message)
        elif stop > n_frames:
            problems.add(
                seg.where,
                f"segment [{t0!r},{t1!r}] s ends at frame {stop - 1}, past the end; expected t_end <= "
                f"{n_frames / fps:.6g} s (the video has {n_frames} frames at {fps:g} fps)",
            )
        else:
            ranges.append(FrameRange(start, stop - 1, value, seg.where, span(start, stop - 1)))
    return ranges, without


def parse_via_csv(
    data: bytes | str,
    *,
    source: str,
    n_frames: int,
    fps: float,
    known_categories: Sequence[Category],
    video_name: str | None = None,
    attribute: str | None = None,
) -> FormatImport:
    """Validate a VIA 3 CSV export whose temporal segments [t0, t1] (seconds) carry the scene label.

    A segment covers frames floor(t0*fps+0.5) .. floor(t1*fps+0.5) - 1: each end snaps to the
    nearest frame boundary, so a frame is in the segment when its larger half is. Rows with a
    spatial region, time markers ([t]) and file attributes ([]) are skipped (see ``notes``). The
    label attribute is the one the segments use (if several: the one named "scene", or
    ``attribute`` by id or name); for a select/radio attribute whose value is an option id that
    is not a category, the option's text is tried. With several files, ``video_name`` picks one.
    """
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps {fps!r}: expected the video's positive frame rate to turn seconds into frames")

    def span(a: int, b: int) -> str:
        times = f"{a / fps:.3f}..{(b + 1) / fps:.3f} s"
        return f"{times} (frame {a} at {fps:g} fps)" if a == b else f"{times} (frames {a}..{b} at {fps:g} fps)"

    problems = _Problems(source)
    text, decode_problems = decode_text(data, source=source)
    problems.items += decode_problems
    if not problems.items and not text.strip():
        problems.add("", f"the file is empty; expected a VIA 3 CSV export (# CSV_HEADER = {','.join(VIA_CSV_HEADER)})")
    if problems.items:
        raise AnchorFileError(problems.items)
    body, attributes, header = _via_header(text, problems)
    columns = header or VIA_CSV_HEADER
    missing = [c for c in ("file_list", "temporal_coordinates", "spatial_coordinates", "metadata") if c not in columns]
    if missing:
        found = ",".join(columns)[:80]
        problems.add("", f"found # CSV_HEADER = {found}, without {', '.join(missing)}; expected {','.join(VIA_CSV_HEADER)}")
        raise AnchorFileError(problems.items)
    rows, csv_problems = read_csv_rows(body, source=source)
    segments, skipped = _via_segment_rows(rows, columns, problems)
    problems.items += csv_problems  # a malformed-CSV problem comes after the rows read before it
    notes = [f"skipped {n} VIA rows that are {kind}, not temporal segments" for kind, n in sorted(skipped.items())]
    if video_name is not None:
        chosen = [s for s in segments if _via_names_file(s.files, video_name)]
        if len(chosen) < len(segments):
            notes.append(f"skipped {len(segments) - len(chosen)} VIA segments of other files than {video_name!r}")
        segments = chosen
    file_lists = sorted({s.files for s in segments})
    if len(file_lists) > 1:
        listed = ", ".join(file_lists[:4])
        problems.add("", f"found segments of {len(file_lists)} files ({listed}); expected one (say which video)")
    ranges: list[FrameRange] = []
    used = Counter(a for s in segments for a in s.av)
    aid = _via_pick_attribute(used, attributes, attribute, problems) if segments else None
    if aid is not None:
        spec = attributes.get(aid)
        options = spec.get("options") if isinstance(spec, dict) and isinstance(spec.get("options"), dict) else {}
        ranges, without = _via_frame_ranges(segments, aid, options, fps, n_frames, known_categories, problems, span)
        if without:
            notes.append(f"skipped {without} VIA segments without attribute {aid} (other timelines)")
    return _finish("via", source, ranges, problems, notes, n_frames, known_categories, span)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _via_names_file(file_list_cell: str, video_name: str) -> bool:
    try:
        files = json.loads(file_list_cell)
    except (ValueError, RecursionError):
        files = [file_list_cell]
    files = files if isinstance(files, list) else [files]
    return any(isinstance(f, str) and _basename(f) == video_name for f in files)


# =============================================================================================
# Detection and one entry point for every anchor file
# =============================================================================================


def detect_format(data: bytes | str) -> str | None:
    """Which of DETECTABLE_FORMATS the content looks like, or None (undecodable or unrecognised).

    JSON: {"format": "scenemark.anchors"} is scenemark-json, an object with "tags" cvat, a list
    or an object with "annotations"/"predictions"/"data" labelstudio. Text: a "#" comment line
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
            if "format" in doc:  # interchange.py says what is wrong with a foreign "format"
                return "scenemark-json"
            if "tags" in doc:
                return "cvat"
            if any(k in doc for k in ("annotations", "predictions", "data")):
                return "labelstudio"
            return None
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

    scenemark JSON/CSV go to interchange.py's readers (``fingerprint`` is checked there);
    the others to ``parse_labelstudio`` / ``parse_cvat`` / ``parse_via_csv`` with their defaults.
    Raises AnchorFileError (every problem, nothing applied).
    """
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    if fmt is not None:
        _check_format(fmt, DETECTABLE_FORMATS)
    fmt = fmt or detect_format(data)
    codes = [c.code for c in known_categories]
    if fmt is None:
        text, problems = decode_text(data, source=source)
        if problems:
            raise AnchorFileError(problems)
        expected = "scenemark JSON/CSV, Label Studio JSON, CVAT JSON or VIA 3 CSV"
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
