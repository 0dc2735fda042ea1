"""VIA 3 temporal-segment CSV: a range [k, end] is written in seconds as ``[k / fps, (end + 1) / fps]``."""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

from ..core.anchors import Segment
from ..core.categories import Category
from .common import (
    VIA_ATTRIBUTE_ID,
    VIA_ATTRIBUTE_NAME,
    VIA_CSV_HEADER,
    VIA_SEGMENT_ANCHOR,
    VIA_TIME_DECIMALS,
    FormatError,
    FormatImport,
    FrameRange,
    Problems,
    basename,
    finish,
)
from .problems import AnchorFileError, decode_text, describe_value, read_csv_rows
from .scenemark import VideoInfo


def frame_at_time(seconds: float, fps: float) -> int:
    """The frame boundary nearest ``seconds``: floor(seconds * fps + 0.5) (halves round up)."""
    return math.floor(seconds * fps + 0.5)


def _via_json_cell(cell: str, where: str, column: str, problems: Problems) -> object:
    try:
        return json.loads(cell)
    except (ValueError, RecursionError):
        shown = cell if len(cell) <= 40 else cell[:37] + "..."
        problems.add(where, f"{column}: found {shown!r}, not JSON; expected VIA's JSON cell (e.g. [1.5,2.25])")
        return None


def _via_header(text: str, problems: Problems) -> tuple[str, dict, tuple[str, ...] | None]:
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


def _via_pick_attribute(used: Counter, attributes: dict, attribute: str | None, problems: Problems) -> str | None:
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
    rows: Sequence, columns: Sequence[str], problems: Problems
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
    problems: Problems,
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

    problems = Problems(source)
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
    return finish("via", source, ranges, problems, notes, n_frames, known_categories, span)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _via_names_file(file_list_cell: str, video_name: str) -> bool:
    try:
        files = json.loads(file_list_cell)
    except (ValueError, RecursionError):
        files = [file_list_cell]
    files = files if isinstance(files, list) else [files]
    return any(isinstance(f, str) and basename(f) == video_name for f in files)


# =============================================================================================
# Detection and one entry point for every anchor file
# =============================================================================================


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


