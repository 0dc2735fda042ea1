"""Label Studio: TimelineLabels task JSON, ``value.ranges`` 1-based with the end inclusive (frame k is ``k + 1``)."""

from __future__ import annotations

from collections import Counter
from typing import Sequence
from xml.sax.saxutils import quoteattr

from ..core.anchors import Segment
from ..core.categories import Category
from .common import (
    LS_FROM_NAME,
    LS_TO_NAME,
    FormatImport,
    FrameRange,
    Problems,
    basename,
    finish,
    load_json,
    whole_number,
)
from .problems import decode_text, describe_value
from .scenemark import VideoInfo

_LS_WHAT = 'a Label Studio export: a list of tasks [{"data": ..., "annotations": [{"result": [...]}]}]'


def _ls_span(a: int, b: int) -> str:
    return f"frame {a + 1} (1-based)" if a == b else f"frames {a + 1}..{b + 1} (1-based)"


def _pick_task(doc: object, problems: Problems, video_name: str | None) -> tuple[dict, str] | None:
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
            and any(isinstance(v, str) and basename(v) == video_name for v in t["data"].values())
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


def _pick_annotation(task: dict, where: str, problems: Problems, annotation_id: int | None) -> tuple[list, str] | None:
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
    result: list, where: str, problems: Problems, n_frames: int, from_name: str | None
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
            start, end = whole_number(rng.get("start")), whole_number(rng.get("end"))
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
    problems = Problems(source)
    text, decode_problems = decode_text(data, source=source)
    problems.items += decode_problems
    doc = load_json(text, problems, _LS_WHAT) if not problems.items else None
    ranges: list[FrameRange] = []
    notes: list[str] = []
    if not problems.items:
        picked = _pick_task(doc, problems, video_name)
        annotation = _pick_annotation(picked[0], picked[1], problems, annotation_id) if picked else None
        if annotation:
            ranges, notes = _ls_ranges(annotation[0], annotation[1], problems, n_frames, from_name)
    return finish("labelstudio", source, ranges, problems, notes, n_frames, known_categories, _ls_span)


# =============================================================================================
# Import: CVAT
# =============================================================================================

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
    scores: Sequence[float] | None = None,
    prediction_score: float | None = None,
    from_name: str = LS_FROM_NAME,
    to_name: str = LS_TO_NAME,
) -> list[dict]:
    """One Label Studio task for ``video`` whose result has a TimelineLabels region per segment.

    Frames are written 1-based with an inclusive end (Label Studio's video timeline starts at
    frame 1). ``predictions`` puts the result under "predictions" (with ``model_version``)
    instead of "annotations", so Label Studio shows it as a pre-annotation to review.
    ``scores`` (one per segment, predictions only) become each region's "score", and
    ``prediction_score`` the prediction's: Label Studio sorts and filters tasks by it, so the
    least sure drives are reviewed first.
    """
    if scores is not None and len(scores) != len(segments):
        raise ValueError(f"scores: expected {len(segments)} (one per segment), got {len(scores)}")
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
    if predictions and scores is not None:
        for region, score in zip(result, scores):
            region["score"] = round(float(score), 6)
    task: dict = {"data": {"video": video.name, "fps": video.fps}}
    if predictions:
        task["predictions"] = [{"model_version": model_version or "scenemark", "result": result}]
        if prediction_score is not None:
            task["predictions"][0]["score"] = round(float(prediction_score), 6)
    else:
        task["annotations"] = [{"result": result}]
    return [task]


