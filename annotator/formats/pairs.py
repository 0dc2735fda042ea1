"""Anchors as ``[frame, label]`` pairs in a JSON object: the MetaDrive recorder's ``NAME_anchors.json``.

    {"video": "md_s101.mp4", "frames": 1144, "fps": 10, "map": "SXSCTSXSC", "seed": 101,
     "anchors": [[0, "AT"], [21, "SR"], [155, "TR"], ...]}

``../shared/tools/metadrive/drive.py`` writes this beside each drive, and it is what a script
most often writes by hand. Decisions (the tests pin each one):

- ``anchors`` is required: a list of two-item lists, frame first (0-based, as scenemark counts;
  ``check_frame``'s rules), then the label. Pairs may come in any order; two at one frame are
  an error. An empty list is a valid, empty result.
- A label resolves as in the other tools' files (``common.resolve_labels``): a code, a known
  category's name, or a new code, which comes back in ``new_categories``.
- ``frames``, when present, must equal the video's frame count (is the file for another video?).
- Every other key (``video``, ``fps``, the recorder's ``map``, ``seed``, ``traffic_density``) is
  the writer's own metadata: skipped and named in ``notes``.
- A top-level ``format`` key means a scenemark JSON file, not this one (``detect_format``).
"""

from __future__ import annotations

from typing import Sequence

from ..core.anchors import Anchor
from ..core.categories import Category
from .common import FormatImport, Problems, format_import, load_json, resolve_labels, whole_number
from .problems import AnchorFileError, check_frame, decode_text, describe_value

FORMAT = "pairs"
_PAIRS_WHAT = 'a JSON object {"anchors": [[<frame>, <label>], ...], "frames": <frame count>, ...}'


def parse_anchor_pairs(
    data: bytes | str, *, source: str, n_frames: int, known_categories: Sequence[Category]
) -> FormatImport:
    """Validate a ``[frame, label]`` pairs file against a video of ``n_frames`` frames.

    Returns the whole FormatImport or raises AnchorFileError listing every problem, each with its
    JSON path (``anchors[3][0]``). Pure: reads nothing, writes nothing.
    """
    problems = Problems(source)
    text, decode_problems = decode_text(data, source=source)
    if decode_problems:
        raise AnchorFileError(decode_problems)
    doc = load_json(text, problems, _PAIRS_WHAT)
    if problems.items:
        raise AnchorFileError(problems.items)
    if not isinstance(doc, dict) or "anchors" not in doc:
        found = "an object without \"anchors\"" if isinstance(doc, dict) else describe_value(doc)
        problems.add("(top level)", f"found {found}; expected {_PAIRS_WHAT}")
        raise AnchorFileError(problems.items)
    if "frames" in doc:
        frames = whole_number(doc["frames"])
        if frames is None:
            problems.add("frames", f"found {describe_value(doc['frames'])}; expected the frame count {n_frames} as an integer")
        elif frames != n_frames:
            problems.add("frames", f"found {frames}; expected {n_frames}, the frame count of the video being annotated "
                                   "(is this file for another video?)")
    pairs = _read_pairs(doc["anchors"], n_frames, problems)
    codes, new = resolve_labels([(label, f"anchors[{i}][1]") for i, _, label in pairs], known_categories, problems)
    if problems.items:
        raise AnchorFileError(problems.items)
    anchors = sorted((Anchor(frame, code) for (_, frame, _), code in zip(pairs, codes)), key=lambda a: a.frame)
    skipped = sorted(k for k in doc if k not in ("anchors", "frames"))
    notes = [f"skipped the writer's own keys: {', '.join(skipped)}"] if skipped else []
    return format_import(FORMAT, source, anchors, new, known_categories, notes)


def _read_pairs(value: object, n_frames: int, problems: Problems) -> list[tuple[int, int, str]]:
    """(index, frame, label as written) of each well-formed pair; a problem for every other item."""
    if not isinstance(value, list):
        problems.add("anchors", f"found {describe_value(value)}; expected a list of [<frame>, <label>] pairs")
        return []
    out: list[tuple[int, int, str]] = []
    first_index: dict[int, int] = {}
    for i, item in enumerate(value):
        path = f"anchors[{i}]"
        if isinstance(item, dict):
            problems.add(path, 'found an object; expected a [<frame>, <label>] pair ({"frame", "label"} objects '
                               'belong in a scenemark JSON file, which starts with "format": "scenemark.anchors")')
            continue
        if not isinstance(item, list) or len(item) != 2:
            problems.add(path, f"found {describe_value(item)}; expected a [<frame>, <label>] pair")
            continue
        try:
            frame = check_frame(item[0], n_frames)
        except ValueError as e:
            problems.add(f"{path}[0]", str(e))
            frame = None
        if not isinstance(item[1], str):
            problems.add(f"{path}[1]", f"found {describe_value(item[1])}; expected a category code or name as a string")
            continue
        if frame is None:
            continue
        if frame in first_index:
            problems.add(f"{path}[0]", f"frame {frame} already has an anchor at anchors[{first_index[frame]}]; "
                                       "expected at most one anchor per frame")
            continue
        first_index[frame] = i
        out.append((i, frame, item[1]))
    return out

