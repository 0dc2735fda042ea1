"""What the other tools' formats share: the import result, label resolution, ranges to anchors.

Label Studio, CVAT and VIA 3 (``labelstudio.py``, ``cvat.py``, ``via.py``) all store *labelled
frame ranges*; scenemark stores anchors. Export turns each segment [k_i, k_{i+1} - 1]
(``segments_from_anchors``) into one range; import turns each range's first frame into an anchor.
The rules every reader follows are in ``detection.py``'s docstring.
"""

from __future__ import annotations

import json
import math
import posixpath
from dataclasses import dataclass, field
from typing import Callable, Sequence

from ..core.anchors import Anchor, Segment
from ..core.categories import Category, CategoryError, validate_category
from ..core.errors import ScenemarkError
from .problems import AnchorFileError, FileProblem, describe_value
from .scenemark import AnchorImport

ANCHOR_FORMATS = ("labelstudio", "cvat", "via")
PREDICTION_FORMATS = ("csv", "labelstudio", "cvat", "via")
# What detect_format can answer: the three above, scenemark.py's own two, and pairs.py's
# [frame, label] pairs (the MetaDrive recorder's anchors).
DETECTABLE_FORMATS = ("scenemark-json", "scenemark-csv", *ANCHOR_FORMATS, "pairs")
FILE_SUFFIX = {"labelstudio": ".labelstudio.json", "cvat": ".cvat.json", "via": ".via.csv", "csv": ".csv"}

LS_FROM_NAME = "scene"  # the TimelineLabels control's name in the exported labeling config
LS_TO_NAME = "video"  # the Video object's name
VIA_ATTRIBUTE_ID = "1"
VIA_ATTRIBUTE_NAME = "scene"
VIA_SEGMENT_ANCHOR = "FILE1_Z2_XY0"  # VIA 3's anchor id for an attribute of a temporal segment
VIA_CSV_HEADER = ("metadata_id", "file_list", "flags", "temporal_coordinates", "spatial_coordinates", "metadata")
VIA_TIME_DECIMALS = 6  # 1 µs: far below half a frame at any real frame rate

# Colours for categories an import creates (names are the codes; the driver can edit both later).
NEW_CATEGORY_PALETTE = ("#10b981", "#8b5cf6", "#ec4899", "#14b8a6", "#f97316", "#6366f1", "#84cc16", "#06b6d4")


class FormatError(ScenemarkError, ValueError):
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
    """A validated file of any format: ``imported`` is ready for ``server.runs.ingest.import_anchors``.

    ``notes`` says what was skipped (records that are not scene ranges), one line each.
    """

    format: str
    imported: AnchorImport
    notes: list[str] = field(default_factory=list)


# =============================================================================================
# Export
# =============================================================================================


def check_format(fmt: str, allowed: Sequence[str]) -> None:
    if fmt not in allowed:
        raise FormatError(f"format {fmt!r}: expected one of {', '.join(allowed)}")


def codes_in_order(categories: Sequence[Category], segments: Sequence[Segment]) -> list[str]:
    """Category codes in the store's order, then any segment label the list lacks."""
    codes = [c.code for c in categories]
    return codes + sorted({s.label for s in segments} - set(codes))


class Problems:
    """Collects problems of one file."""

    def __init__(self, source: str):
        self.source = source
        self.items: list[FileProblem] = []

    def add(self, location: str, message: str) -> None:
        self.items.append(FileProblem(self.source, location, message))


def whole_number(value: object) -> int | None:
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
    except CategoryError:
        return None


def resolve_labels(
    labels: Sequence[tuple[str, str]], known: Sequence[Category], problems: Problems
) -> tuple[list[str | None], list[Category]]:
    """Each ``(label as written, location)``'s category code (None where it is not one) and the new
    categories to create (module docstring of detection.py: codes, names, new codes)."""
    by_code = {c.code: c for c in known}
    by_name: dict[str, str] = {}
    for c in known:
        by_name.setdefault(c.name.strip().casefold(), c.code)
    used_colors = {c.color for c in known}
    palette = [c for c in NEW_CATEGORY_PALETTE if c not in used_colors] or list(NEW_CATEGORY_PALETTE)
    new: dict[str, Category] = {}
    out: list[str | None] = []
    for label, location in labels:
        text = label.strip()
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
                    location,
                    f"label {describe_value(label)}{did_you_mean}: expected a category code or name (known: "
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
    problems: Problems,
    span: Callable[[int, int], str],
) -> tuple[list[Anchor], list[Category]]:
    """Anchors at each range's first frame, after the overlap/gap checks of the module docstring.

    ``span(a, b)`` describes 0-based frames a..b in the file's own units for the messages.
    """
    codes, new = resolve_labels([(r.label, r.location) for r in ranges], known, problems)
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


def finish(
    fmt: str,
    source: str,
    ranges: list[FrameRange],
    problems: Problems,
    notes: list[str],
    n_frames: int,
    known: Sequence[Category],
    span: Callable[[int, int], str],
) -> FormatImport:
    anchors, new = _anchors_from_ranges(ranges, n_frames, known, problems, span) if not problems.items else ([], [])
    if problems.items:
        raise AnchorFileError(problems.items)
    return format_import(fmt, source, anchors, new, known, notes)


def format_import(fmt: str, source: str, anchors: list[Anchor], new: list[Category], known: Sequence[Category],
                  notes: list[str]) -> FormatImport:
    """The FormatImport of validated ``anchors`` (sorted): the known categories they use, then ``new``."""
    used = {a.label for a in anchors}
    categories = [c for c in known if c.code in used] + new
    return FormatImport(fmt, AnchorImport(source, None, categories, anchors, None, new), notes)


def load_json(text: str, problems: Problems, what: str) -> object:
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


def basename(value: str) -> str:
    """The file name at the end of a path or URL (query dropped; / or \\ separators)."""
    return posixpath.basename(value.split("?")[0].replace("\\", "/"))
