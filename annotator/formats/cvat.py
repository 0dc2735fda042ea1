"""CVAT task annotations JSON: one tag a frame, 0-based (a run of equal tags is one range)."""

from __future__ import annotations

import json
from typing import Mapping, Sequence

from ..core.anchors import Segment
from ..core.categories import Category
from .common import FormatError, FormatImport, FrameRange, Problems, finish, load_json, whole_number
from .problems import AnchorFileError, check_frame, decode_text, describe_value

_CVAT_WHAT = 'CVAT task annotations JSON {"version": ..., "tags": [{"frame": ..., "label_id": ...}], ...}'


def _cvat_span(a: int, b: int) -> str:
    return f"frame {a}" if a == b else f"frames {a}..{b}"


def _cvat_label_names(doc: dict, problems: Problems, given: Mapping[int, str] | None) -> dict[int, str]:
    names: dict[int, str] = {}
    labels = doc.get("labels", [])
    if not isinstance(labels, list):
        problems.add("labels", f'found {describe_value(labels)}; expected a list of {{"id": <int>, "name": <label>}}')
        labels = []
    for i, item in enumerate(labels):
        ident = whole_number(item.get("id")) if isinstance(item, dict) else None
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
    tags: list, names: Mapping[int, str], n_frames: int, problems: Problems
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
        label_id = whole_number(tag.get("label_id"))
        group = 0 if tag.get("group") is None else whole_number(tag.get("group"))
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
    problems = Problems(source)
    text, decode_problems = decode_text(data, source=source)
    problems.items += decode_problems
    doc = load_json(text, problems, _CVAT_WHAT) if not problems.items else None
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
    return finish("cvat", source, ranges, problems, notes, n_frames, known_categories, _cvat_span)


# =============================================================================================
# Import: VIA 3 CSV
# =============================================================================================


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


