"""Anchor-set files: scenemark JSON and CSV (``frame,label``).

Writers here; readers validate everything before anything is written (see ``parse_*``): they
return the whole result or raise AnchorFileError listing every problem, so the store can apply
an import all-or-nothing. The shared pieces (FileProblem, InterchangeFileError, decode_text,
read_csv_rows, check_frame, frame_from_cell, parse_number_cell) are also used by ``trajectory``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

from ..core.anchors import Anchor, sorted_anchors
from ..core.categories import Category, validate_category
from .problems import (
    AnchorFileError,
    FileProblem,
    check_frame,
    decode_text,
    describe_value,
    frame_from_cell,
    read_annotation_file,
    read_csv_rows,
)

FORMAT_NAME = "scenemark.anchors"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class VideoInfo:
    """What an anchor file says about the video it belongs to."""

    name: str
    frames: int
    fps: float
    fingerprint: str | None = None


@dataclass
class AnchorSet:
    """A complete anchor file: the video, its categories, anchors and typical frames."""

    video: VideoInfo
    categories: list[Category]
    anchors: list[Anchor]
    typical_frames: dict[str, int] = field(default_factory=dict)


def anchor_set_to_dict(s: AnchorSet) -> dict:
    """The scenemark JSON document (frames 0-based, anchors sorted by frame)."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "video": {
            "name": s.video.name,
            "frames": s.video.frames,
            "fps": s.video.fps,
            "fingerprint": s.video.fingerprint,
        },
        "categories": [{"code": c.code, "name": c.name, "color": c.color} for c in s.categories],
        "anchors": [{"frame": a.frame, "label": a.label} for a in sorted_anchors(s.anchors)],
        "typical_frames": dict(s.typical_frames),
    }


def anchor_set_to_json(s: AnchorSet) -> str:
    """The scenemark JSON document as text (2-space indent, trailing newline)."""
    return json.dumps(anchor_set_to_dict(s), indent=2) + "\n"


def anchors_to_csv(anchors: Iterable[Anchor]) -> str:
    """CSV with header ``frame,label``, sorted by frame."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "label"])
    for a in sorted_anchors(anchors):
        w.writerow([a.frame, a.label])
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# Readers.
#
# Decisions (the tests pin each one):
# - Encoding: UTF-8. A leading UTF-8 BOM is skipped (Excel's "CSV UTF-8" writes one). UTF-16/32
#   files, undecodable bytes and NUL bytes are errors naming the byte offset and line.
# - A frame is a 0-based integer in [0, n_frames-1]: an int, or a number with an integral value
#   (12.0, 1e3: pandas writes an integer column with gaps as floats). 12.5, "12" (JSON string),
#   true, null, NaN, inf and negative numbers are rejected; huge numbers are "out of range".
# - Labels: an anchor's label must be a code in ``known_labels`` or one the JSON file declares in
#   its "categories". Declared codes not yet known come back as ``new_categories`` for the caller
#   to create in the same transaction as the anchors; declared codes already known keep the
#   store's name and colour (the file's are ignored). A CSV file cannot declare categories.
# - Two anchors at one frame are an error. Anchors need not be sorted in the file; they come back
#   sorted. An empty anchor list (or a CSV with only its header) is a valid, empty result; an
#   empty or whitespace-only file is an error.
# - JSON: "format", "version" and "anchors" are required; "video", "categories" and
#   "typical_frames" are optional. Unknown keys and keys repeated within one object are errors
#   (a typo such as "typical_frame" must not be dropped silently, and json keeps only the last of
#   a repeated key). A wrong "format" or "version" is reported alone: the rest of such a file
#   follows another schema, so listing its every difference would only bury the real problem.
# - JSON "video": when present it needs "name", "frames" and "fps"; "frames" must equal
#   n_frames; "fingerprint" (optional, may be null) must equal the caller's fingerprint when both
#   are strings. The video name may differ (files get renamed).
# - typical_frames: {code: frame}; absent means "unchanged" (None), {} means "none". The code
#   must be known or declared, the frame in range; it need not lie inside a segment of that
#   category (the driver may pick any frame).
# - CSV: comma-separated, header ``frame,label`` (case and surrounding spaces ignored) on the
#   first non-blank line, cells stripped of surrounding spaces, blank lines skipped but counted:
#   line numbers are the file's physical lines, the header being line 1 in a normal file.
# ---------------------------------------------------------------------------------------------

MAX_ANCHOR_FILE_BYTES = 16 * 1024 * 1024  # parse_anchor_file refuses bigger (e.g. the video itself)

_TOP_KEYS = ("format", "version", "video", "categories", "anchors", "typical_frames")
_VIDEO_KEYS = ("name", "frames", "fps", "fingerprint")
_CATEGORY_KEYS = ("code", "name", "color")
_ANCHOR_KEYS = ("frame", "label")
_IDENTIFIER_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
@dataclass
class AnchorImport:
    """A validated anchor file, ready for the store to apply all-or-nothing.

    Field names match AnchorSet's. ``video`` is None for CSV files (and JSON files without a
    "video" block); ``categories`` are those the file declares; ``new_categories`` are the
    declared ones whose code is not among the caller's known labels: create them together with
    the anchors. ``typical_frames`` is None when the file says nothing about them (CSV, or JSON
    without the key: keep the current ones) and a dict, possibly empty, when it does (replace).
    """

    source: str
    video: VideoInfo | None
    categories: list[Category]
    anchors: list[Anchor]  # sorted by frame, one per frame
    typical_frames: dict[str, int] | None
    new_categories: list[Category]

    def to_anchor_set(self) -> AnchorSet:
        """The AnchorSet this file describes; ValueError when the file had no "video" block."""
        if self.video is None:
            raise ValueError(f"{self.source}: the file has no \"video\" block (CSV files never do); an AnchorSet needs one")
        return AnchorSet(self.video, list(self.categories), list(self.anchors), dict(self.typical_frames or {}))


def _expected_labels(known: Sequence[str], declared: Iterable[str] = (), *, can_declare: bool) -> str:
    codes = list(dict.fromkeys([*known, *declared]))
    shown = ", ".join(codes[:20]) + (f", ... ({len(codes)} in all)" if len(codes) > 20 else "")
    text = f"one of {shown}" if codes else "a category code, but none exist yet"
    if can_declare:
        text += ", or a code declared in the file's \"categories\""
    return text


def _check_label(value: object, allowed: set[str], expected: str) -> str:
    """``value`` as a category code in ``allowed``, or ValueError saying what was found and expected."""
    if not isinstance(value, str):
        raise ValueError(f"found {describe_value(value)}; expected a category code: {expected}")
    if value not in allowed:
        hint = [c for c in sorted(allowed) if c.lower() == value.lower()]
        did_you_mean = f" (codes are case-sensitive: did you mean {hint[0]!r}?)" if hint else ""
        raise ValueError(f"unknown label {describe_value(value)}{did_you_mean}; expected {expected}")
    return value


class _JsonObject(dict):
    """A JSON object that remembers keys the file repeated (json.loads keeps only the last)."""

    duplicate_keys: list[str]

    @classmethod
    def from_pairs(cls, pairs: list[tuple[str, object]]) -> "_JsonObject":
        obj = cls(pairs)
        seen: set[str] = set()
        obj.duplicate_keys = []
        for key, _ in pairs:
            if key in seen and key not in obj.duplicate_keys:
                obj.duplicate_keys.append(key)
            seen.add(key)
        return obj


def _key_path(parent: str, key: str) -> str:
    if _IDENTIFIER_RE.match(key):
        return f"{parent}.{key}" if parent else key
    return f"{parent}[{json.dumps(key)}]"


class _JsonChecker:
    """Collects problems while walking one anchor JSON document."""

    def __init__(self, source: str):
        self.source = source
        self.problems: list[FileProblem] = []

    def add(self, location: str, message: str) -> None:
        self.problems.append(FileProblem(self.source, location, message))

    def object(
        self, value: object, path: str, allowed_keys: Sequence[str], required: Sequence[str], expected: str
    ) -> dict | None:
        """``value`` if it is an object with only ``allowed_keys`` and all ``required`` ones."""
        if not isinstance(value, dict):
            self.add(path, f"found {describe_value(value)}; expected {expected}")
            return None
        for key in getattr(value, "duplicate_keys", []):
            self.add(_key_path(path, key), "key appears more than once in this object; expected it once")
        for key in value:
            if key not in allowed_keys:
                self.add(_key_path(path, key), f"unexpected key; expected only {', '.join(allowed_keys)}")
        for key in required:
            if key not in value:
                self.add(path or "(top level)", f"missing key {json.dumps(key)}; expected {expected}")
        return value


def _load_json(text: str, source: str) -> tuple[object, list[FileProblem]]:
    if not text.strip():
        message = 'the file is empty; expected a scenemark JSON document {"format": "scenemark.anchors", ...}'
        return None, [FileProblem(source, "", message)]
    try:
        return json.loads(text, object_pairs_hook=_JsonObject.from_pairs), []
    except json.JSONDecodeError as e:
        message = f"malformed JSON: {e.msg}; expected a valid JSON document"
        return None, [FileProblem(source, f"line {e.lineno} column {e.colno}", message)]
    except RecursionError:
        return None, [FileProblem(source, "", "malformed JSON: nested too deeply; expected a scenemark JSON document")]
    except ValueError as e:  # e.g. an integer literal over 4300 digits
        return None, [FileProblem(source, "", f"malformed JSON: {e}; expected a scenemark JSON document")]


def parse_anchor_json(
    data: bytes | str,
    *,
    source: str,
    n_frames: int,
    known_labels: Sequence[str],
    fingerprint: str | None = None,
) -> AnchorImport:
    """Validate a scenemark anchor JSON document against a video of ``n_frames`` frames.

    Returns the whole AnchorImport or raises AnchorFileError listing every problem found, each
    with its JSON path (``anchors[3].frame``). ``fingerprint`` None skips the fingerprint check.
    Pure: reads nothing, writes nothing. See the decisions at the top of this section.
    """
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    text, problems = decode_text(data, source=source)
    if problems:
        raise AnchorFileError(problems)
    doc, problems = _load_json(text, source)
    if problems:
        raise AnchorFileError(problems)

    check = _JsonChecker(source)
    top_expected = f'a JSON object {{"format": "{FORMAT_NAME}", "version": {FORMAT_VERSION}, "anchors": [...], ...}}'
    if not isinstance(doc, dict):
        check.add("(top level)", f"found {describe_value(doc)}; expected {top_expected}")
        raise AnchorFileError(check.problems)
    fmt = doc.get("format")
    if fmt != FORMAT_NAME:
        found = "no \"format\" key" if "format" not in doc else describe_value(fmt)
        check.add("format", f"found {found}; expected {json.dumps(FORMAT_NAME)}: this is not a scenemark anchor file")
        raise AnchorFileError(check.problems)
    version = doc.get("version")
    if isinstance(version, bool) or version != FORMAT_VERSION or not isinstance(version, int):
        found = "no \"version\" key" if "version" not in doc else describe_value(version)
        check.add("version", f"found {found}; expected {FORMAT_VERSION} (the version this scenemark reads)")
        raise AnchorFileError(check.problems)
    check.object(doc, "", _TOP_KEYS, ("format", "version", "anchors"), top_expected)

    video = _parse_video(check, doc.get("video"), n_frames, fingerprint) if "video" in doc else None
    categories = _parse_categories(check, doc.get("categories", []))
    declared = [c.code for c in categories]
    allowed = set(known_labels) | set(declared)
    expected_label = _expected_labels(known_labels, declared, can_declare=True)
    anchors = _parse_json_anchors(check, doc.get("anchors", []), n_frames, allowed, expected_label)
    typical = (
        _parse_typical_frames(check, doc["typical_frames"], n_frames, allowed, expected_label)
        if "typical_frames" in doc
        else None
    )

    if check.problems:
        raise AnchorFileError(check.problems)
    known = set(known_labels)
    return AnchorImport(
        source=source,
        video=video,
        categories=categories,
        anchors=sorted(anchors, key=lambda a: a.frame),
        typical_frames=typical,
        new_categories=[c for c in categories if c.code not in known],
    )


def _parse_video(check: _JsonChecker, value: object, n_frames: int, fingerprint: str | None) -> VideoInfo | None:
    expected = 'an object {"name": ..., "frames": ..., "fps": ..., "fingerprint": ...}'
    obj = check.object(value, "video", _VIDEO_KEYS, ("name", "frames", "fps"), expected)
    if obj is None:
        return None
    ok = True
    name, frames, fps, file_fp = obj.get("name"), obj.get("frames"), obj.get("fps"), obj.get("fingerprint")
    if "name" in obj and not isinstance(name, str):
        check.add("video.name", f"found {describe_value(name)}; expected the video's file name as a string")
        ok = False
    if "frames" in obj:
        if isinstance(frames, bool) or not isinstance(frames, int):
            check.add("video.frames", f"found {describe_value(frames)}; expected the frame count {n_frames} as an integer")
            ok = False
        elif frames != n_frames:
            check.add(
                "video.frames",
                f"found {describe_value(frames)}; expected {n_frames}, the frame count of the video being "
                "annotated (is this file for another video?)",
            )
            ok = False
    if "fps" in obj and (isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0):
        check.add("video.fps", f"found {describe_value(fps)}; expected a positive number of frames per second")
        ok = False
    if file_fp is not None and not isinstance(file_fp, str):
        check.add("video.fingerprint", f"found {describe_value(file_fp)}; expected a string or null")
        ok = False
    elif isinstance(file_fp, str) and fingerprint is not None and file_fp != fingerprint:
        check.add(
            "video.fingerprint",
            f"found {describe_value(file_fp)}; expected {json.dumps(fingerprint)}, the fingerprint of the "
            "video being annotated (is this file for another video?)",
        )
        ok = False
    if not ok or not all(k in obj for k in ("name", "frames", "fps")):
        return None
    return VideoInfo(name=name, frames=frames, fps=float(fps), fingerprint=file_fp)


def _parse_categories(check: _JsonChecker, value: object) -> list[Category]:
    if not isinstance(value, list):
        check.add("categories", f'found {describe_value(value)}; expected a list of {{"code", "name", "color"}} objects')
        return []
    out: list[Category] = []
    first_index: dict[str, int] = {}
    for i, item in enumerate(value):
        path = f"categories[{i}]"
        expected = 'an object {"code": ..., "name": ..., "color": "#rrggbb"}'
        obj = check.object(item, path, _CATEGORY_KEYS, _CATEGORY_KEYS, expected)
        if obj is None or not all(k in obj for k in _CATEGORY_KEYS):
            continue
        try:
            category = validate_category(obj["code"], obj["name"], obj["color"])
        except ValueError as e:
            found = ", ".join(f"{k} {describe_value(obj[k])}" for k in _CATEGORY_KEYS)
            check.add(path, f"{e} (found {found})")
            continue
        if category.code in first_index:
            first = first_index[category.code]
            check.add(f"{path}.code", f"code {category.code!r} is also categories[{first}]; expected each code once")
            continue
        first_index[category.code] = i
        out.append(category)
    return out


def _parse_json_anchors(
    check: _JsonChecker, value: object, n_frames: int, allowed: set[str], expected_label: str
) -> list[Anchor]:
    if not isinstance(value, list):
        check.add("anchors", f'found {describe_value(value)}; expected a list of {{"frame": ..., "label": ...}} objects')
        return []
    out: list[Anchor] = []
    first_index: dict[int, int] = {}
    for i, item in enumerate(value):
        path = f"anchors[{i}]"
        expected = 'an object {"frame": <integer>, "label": <category code>}'
        obj = check.object(item, path, _ANCHOR_KEYS, _ANCHOR_KEYS, expected)
        if obj is None:
            continue
        frame = label = None
        if "frame" in obj:
            try:
                frame = check_frame(obj["frame"], n_frames)
            except ValueError as e:
                check.add(f"{path}.frame", str(e))
        if "label" in obj:
            try:
                label = _check_label(obj["label"], allowed, expected_label)
            except ValueError as e:
                check.add(f"{path}.label", str(e))
        if frame is not None and frame in first_index:
            message = f"frame {frame} already has an anchor at anchors[{first_index[frame]}]"
            check.add(f"{path}.frame", f"{message}; expected at most one anchor per frame")
            continue
        if frame is not None:
            first_index[frame] = i
        if frame is not None and label is not None:
            out.append(Anchor(frame, label))
    return out


def _parse_typical_frames(
    check: _JsonChecker, value: object, n_frames: int, allowed: set[str], expected_label: str
) -> dict[str, int]:
    if not isinstance(value, dict):
        check.add("typical_frames", f'found {describe_value(value)}; expected an object {{"<category code>": <frame>, ...}}')
        return {}
    obj = value
    for key in getattr(obj, "duplicate_keys", []):
        message = "category appears more than once; expected one typical frame per category"
        check.add(_key_path("typical_frames", key), message)
    out: dict[str, int] = {}
    for code, frame_value in obj.items():
        path = _key_path("typical_frames", code)
        ok = True
        try:
            _check_label(code, allowed, expected_label)
        except ValueError as e:
            check.add(path, f"typical frame for an {e}")
            ok = False
        try:
            frame = check_frame(frame_value, n_frames)
        except ValueError as e:
            check.add(path, str(e))
            ok = False
        if ok:
            out[code] = frame
    return out


def parse_anchor_csv(
    data: bytes | str,
    *,
    source: str,
    n_frames: int,
    known_labels: Sequence[str],
    fingerprint: str | None = None,
) -> AnchorImport:
    """Validate a ``frame,label`` CSV against a video of ``n_frames`` frames.

    Returns an AnchorImport with no video, categories or typical frames (None: CSV carries none;
    ``fingerprint`` is accepted for a uniform call and ignored), or raises AnchorFileError
    listing every problem with its 1-based line number (the header is line 1).
    """
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    text, problems = decode_text(data, source=source)
    if problems:
        raise AnchorFileError(problems)
    if not text.strip():
        message = "the file is empty; expected the header line frame,label and one anchor per line"
        raise AnchorFileError([FileProblem(source, "", message)])
    rows, problems = read_csv_rows(text, source=source)
    if not rows:  # the first record is malformed, or every line is blank/empty cells
        message = "the file has no non-blank line; expected the header line frame,label"
        raise AnchorFileError(problems or [FileProblem(source, "", message)])
    header, body = rows[0], rows[1:]
    if [c.lower() for c in header.cells] != list(_ANCHOR_KEYS):
        found = ",".join(header.cells)
        hint = " (the file must be comma-separated)" if ";" in found or "\t" in found else ""
        message = f"found header {found[:60]!r}; expected the header frame,label{hint}"
        problems.insert(0, FileProblem(source, f"line {header.line}", message))
        raise AnchorFileError(problems)

    allowed = set(known_labels)
    expected_label = _expected_labels(known_labels, can_declare=False)
    anchors: list[Anchor] = []
    first_line: dict[int, int] = {}
    row_problems: list[FileProblem] = []
    for row in body:
        where = f"line {row.line}"
        if len(row.cells) != 2:
            row_problems.append(FileProblem(source, where, f"found {len(row.cells)} columns; expected 2 (frame,label)"))
            continue
        frame_cell, label_cell = row.cells
        frame = label = None
        try:
            frame = frame_from_cell(frame_cell, n_frames)
        except ValueError as e:
            row_problems.append(FileProblem(source, where, f"frame: {e}"))
        try:
            label = _check_label(label_cell, allowed, expected_label)
        except ValueError as e:
            row_problems.append(FileProblem(source, where, f"label: {e}"))
        if frame is not None and frame in first_line:
            message = f"frame {frame} already has an anchor on line {first_line[frame]}"
            row_problems.append(FileProblem(source, where, f"{message}; expected at most one anchor per frame"))
            continue
        if frame is not None:
            first_line[frame] = row.line
        if frame is not None and label is not None:
            anchors.append(Anchor(frame, label))
    problems = row_problems + problems  # a malformed-CSV problem comes after the rows read before it
    if problems:
        raise AnchorFileError(problems)
    return AnchorImport(source, None, [], sorted(anchors, key=lambda a: a.frame), None, [])


def parse_anchor_file(
    path: str | Path,
    *,
    n_frames: int,
    known_labels: Sequence[str],
    fingerprint: str | None = None,
) -> AnchorImport:
    """Read and validate an anchor file: ``.json`` as JSON, ``.csv`` as CSV, else by its content.

    Content sniffing (other extensions): a document starting with '{' or '[' is JSON, anything
    else CSV. Unreadable files and files over 16 MiB raise AnchorFileError too.
    """
    path = Path(path)
    source = str(path)
    data = read_annotation_file(path, MAX_ANCHOR_FILE_BYTES, "an anchor file")
    suffix = path.suffix.lower()
    if suffix == ".json":
        parser = parse_anchor_json
    elif suffix == ".csv":
        parser = parse_anchor_csv
    else:
        text, _ = decode_text(data, source=source)
        parser = parse_anchor_json if text.lstrip()[:1] in ("{", "[") else parse_anchor_csv
    return parser(data, source=source, n_frames=n_frames, known_labels=known_labels, fingerprint=fingerprint)
