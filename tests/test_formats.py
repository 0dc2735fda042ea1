"""Label Studio / CVAT / VIA 3 interchange: exact off-by-one rules, round trips, every import rule, fuzzing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from annotator.core.anchors import Anchor, Segment, reference_labels
from annotator.core.categories import DEFAULT_CATEGORIES, Category
from annotator.formats import detection
from annotator.formats.common import ANCHOR_FORMATS, FormatError, FormatImport
from annotator.formats.cvat import cvat_document, parse_cvat
from annotator.formats.detection import detect_format, export_anchors, parse_format, read_format_file
from annotator.formats.labelstudio import labelstudio_config, labelstudio_tasks, parse_labelstudio
from annotator.formats.pairs import parse_anchor_pairs
from annotator.formats.predictions import export_predictions, predictions_to_csv, ranges_from_frame_labels
from annotator.formats.problems import AnchorFileError
from annotator.formats.scenemark import AnchorSet, VideoInfo, anchor_set_to_json, anchors_to_csv
from annotator.formats.via import frame_at_time, parse_via_csv, via_csv

KNOWN = list(DEFAULT_CATEGORIES)
N = 10


def _set(anchors: list[Anchor], n: int = N, fps: float = 10.0) -> AnchorSet:
    return AnchorSet(VideoInfo("drive.mp4", n, fps), KNOWN, anchors)


def _import(text: str, fmt: str, *, n: int = N, fps: float = 10.0, **kw) -> FormatImport:
    if fmt == "labelstudio":
        return parse_labelstudio(text, source="f", n_frames=n, known_categories=KNOWN, **kw)
    if fmt == "cvat":
        return parse_cvat(text, source="f", n_frames=n, known_categories=KNOWN, **kw)
    return parse_via_csv(text, source="f", n_frames=n, fps=fps, known_categories=KNOWN, **kw)


def _problems(text: str, fmt: str, **kw) -> list[str]:
    with pytest.raises(AnchorFileError) as e:
        _import(text, fmt, **kw)
    return [str(p) for p in e.value.problems]


def _ls(*ranges: tuple[int, int, str], extra: list | None = None) -> str:
    """A one-task Label Studio export with 1-based (start, end, label) regions."""
    result = [
        {"type": "timelinelabels", "from_name": "scene", "to_name": "video",
         "value": {"ranges": [{"start": a, "end": b}], "timelinelabels": [lab]}}
        for a, b, lab in ranges
    ]
    return json.dumps([{"data": {"video": "drive.mp4"}, "annotations": [{"id": 1, "result": result + (extra or [])}]}])


def _cvat(*tags: tuple[int, int], **extra) -> str:
    doc = {"version": 0, "tags": [{"frame": f, "label_id": i, "group": 0} for f, i in tags], "shapes": [], "tracks": []}
    doc.update({"labels": [{"id": 1, "name": "SR"}, {"id": 2, "name": "TR"}, {"id": 3, "name": "AT"}]}, **extra)
    return json.dumps(doc)


VIA_HEAD = "# CSV_HEADER = metadata_id,file_list,flags,temporal_coordinates,spatial_coordinates,metadata\n"


def _via(*rows: tuple[str, str], head: str = VIA_HEAD, xy: str = "[]") -> str:
    """VIA rows from (temporal_coordinates, label) pairs, label in attribute 1."""
    lines = [
        f'"1_{i}","[""drive.mp4""]",0,"{z}","{xy}","{{""1"":""{lab}""}}"' for i, (z, lab) in enumerate(rows)
    ]
    return head + "\n".join(lines) + "\n"


def _pairs(text: str, n: int = N) -> FormatImport:
    return parse_anchor_pairs(text, source="f", n_frames=n, known_categories=KNOWN)


def _pairs_problems(text: str) -> list[str]:
    with pytest.raises(AnchorFileError) as e:
        _pairs(text)
    return [str(p) for p in e.value.problems]


# --- exact export text: each format's off-by-one rule ------------------------------------------

EDGE = [Anchor(2, "SR"), Anchor(5, "TR"), Anchor(6, "TR"), Anchor(9, "AT")]  # first after 0, 1-frame segs, last frame


def test_labelstudio_writes_1_based_inclusive_ranges_one_region_per_segment():
    tasks = json.loads(export_anchors(_set(EDGE), "labelstudio"))
    result = tasks[0]["annotations"][0]["result"]
    assert [(r["value"]["ranges"], r["value"]["timelinelabels"]) for r in result] == [
        ([{"start": 3, "end": 5}], ["SR"]),
        ([{"start": 6, "end": 6}], ["TR"]),
        ([{"start": 7, "end": 9}], ["TR"]),
        ([{"start": 10, "end": 10}], ["AT"]),
    ]
    assert {(r["type"], r["from_name"], r["to_name"], r["origin"]) for r in result} == {
        ("timelinelabels", "scene", "video", "manual")
    }
    assert tasks[0]["data"] == {"video": "drive.mp4", "fps": 10.0}


def test_labelstudio_config_names_the_controls_the_tasks_use():
    assert labelstudio_config(KNOWN[:2]) == (
        "<View>\n"
        '  <Video name="video" value="$video" frameRate="$fps"/>\n'
        '  <TimelineLabels name="scene" toName="video">\n'
        '    <Label value="SR" background="#3b82f6"/>\n'
        '    <Label value="TR" background="#f59e0b"/>\n'
        "  </TimelineLabels>\n"
        "</View>\n"
    )


def test_cvat_writes_one_0_based_tag_per_frame_grouped_by_segment():
    doc = json.loads(export_anchors(_set(EDGE), "cvat"))
    assert [(t["frame"], t["label_id"], t["group"]) for t in doc["tags"]] == [
        (2, 1, 1), (3, 1, 1), (4, 1, 1), (5, 2, 2), (6, 2, 3), (7, 2, 3), (8, 2, 3), (9, 3, 4)
    ]
    assert doc["labels"] == [{"id": 1, "name": "SR"}, {"id": 2, "name": "TR"}, {"id": 3, "name": "AT"}]
    assert (doc["version"], doc["shapes"], doc["tracks"]) == (0, [], [])
    assert {(t["source"], json.dumps(t["attributes"])) for t in doc["tags"]} == {("manual", "[]")}


def test_cvat_label_ids_follow_the_callers_map_and_must_cover_every_label():
    doc = cvat_document([Segment(0, 1, "TR")], ["SR", "TR"], label_ids={"SR": 7, "TR": 9})
    assert [(t["frame"], t["label_id"]) for t in doc["tags"]] == [(0, 9), (1, 9)]
    with pytest.raises(FormatError, match="no CVAT label id for TR"):
        cvat_document([Segment(0, 1, "TR")], ["SR"], label_ids={"SR": 7})


def test_via_writes_seconds_from_first_frame_start_to_last_frame_end():
    text = export_anchors(_set(EDGE), "via")
    rows = [line for line in text.splitlines() if not line.startswith("#")]
    assert rows == [
        '"1_sm000000","[""drive.mp4""]",0,"[0.2,0.5]","[]","{""1"":""SR""}"',
        '"1_sm000001","[""drive.mp4""]",0,"[0.5,0.6]","[]","{""1"":""TR""}"',
        '"1_sm000002","[""drive.mp4""]",0,"[0.6,0.9]","[]","{""1"":""TR""}"',
        '"1_sm000003","[""drive.mp4""]",0,"[0.9,1]","[]","{""1"":""AT""}"',
    ]
    assert "# CSV_HEADER = metadata_id,file_list,flags,temporal_coordinates,spatial_coordinates,metadata" in text.splitlines()
    assert '"anchor_id":"FILE1_Z2_XY0"' in text


def test_via_times_at_29_97_fps_have_six_decimals():
    text = via_csv([Segment(0, 0, "SR"), Segment(1, 29, "TR")], VideoInfo("v.mp4", 30, 29.97))
    assert [line.split(",")[3:5] for line in text.splitlines() if not line.startswith("#")] == [
        ['"[0', '0.033367]"'],
        ['"[0.033367', '1.001001]"'],
    ]


def test_via_needs_a_positive_fps():
    with pytest.raises(FormatError, match="fps 0.0: expected a positive frame rate"):
        via_csv([Segment(0, 0, "SR")], VideoInfo("v.mp4", 1, 0.0))


def test_unknown_format_names_are_refused():
    with pytest.raises(FormatError, match="format 'xml': expected one of labelstudio, cvat, via"):
        export_anchors(_set(EDGE), "xml")


def test_frames_before_the_first_anchor_get_no_range_and_no_anchors_give_an_empty_file():
    assert json.loads(export_anchors(_set([]), "labelstudio"))[0]["annotations"][0]["result"] == []
    assert json.loads(export_anchors(_set([]), "cvat"))["tags"] == []
    assert _import(export_anchors(_set([]), "cvat"), "cvat").imported.anchors == []


# --- round trips -------------------------------------------------------------------------------

ROUND_TRIP_CASES = [
    [Anchor(0, "SR")],  # one segment over the whole video
    [Anchor(9, "AT")],  # a single anchor on the last frame
    [Anchor(0, "SR"), Anchor(1, "TR"), Anchor(2, "AT"), Anchor(9, "SR")],  # one-frame segments
    EDGE,  # first anchor after 0, repeated label
]


@pytest.mark.parametrize("fmt", ANCHOR_FORMATS)
@pytest.mark.parametrize("anchors", ROUND_TRIP_CASES)
@pytest.mark.parametrize("fps", [10.0, 29.97, 30000 / 1001, 0.5])
def test_anchors_round_trip_through_every_format(fmt, anchors, fps):
    result = _import(export_anchors(_set(anchors, fps=fps), fmt), fmt, fps=fps)
    assert result.imported.anchors == anchors
    assert result.imported.new_categories == [] and result.notes == []
    assert result.imported.video is None and result.imported.typical_frames is None
    assert result.format == fmt


def test_round_trip_on_a_long_29_97_fps_video_keeps_every_frame_in_via():
    anchors = [Anchor(f, ["SR", "TR", "AT"][i % 3]) for i, f in enumerate(range(0, 200_000, 997))]
    s = _set(anchors, n=200_000, fps=29.97)
    assert _import(export_anchors(s, "via"), "via", n=200_000, fps=29.97).imported.anchors == anchors


# --- import: Label Studio ------------------------------------------------------------------------


def test_labelstudio_import_turns_each_range_start_into_an_anchor():
    result = _import(_ls((4, 6, "SR"), (7, 10, "TR")), "labelstudio")
    assert result.imported.anchors == [Anchor(3, "SR"), Anchor(6, "TR")]
    assert result.imported.categories == [KNOWN[0], KNOWN[1]]


def test_labelstudio_accepts_one_task_object_integral_floats_and_regions_with_two_ranges():
    task = json.loads(_ls((1, 2, "SR"), (3, 10.0, "TR")))[0]
    task["annotations"][0]["result"][0]["value"]["ranges"].append({"start": 5, "end": 5})
    task["annotations"][0]["result"][1]["value"]["ranges"] = [{"start": 3, "end": 4}, {"start": 6, "end": 10.0}]
    assert _import(json.dumps(task), "labelstudio").imported.anchors == [
        Anchor(0, "SR"), Anchor(2, "TR"), Anchor(4, "SR"), Anchor(5, "TR")
    ]


def test_labelstudio_skips_other_region_types_and_says_so():
    extra = [{"type": "choices", "value": {"choices": ["day"]}}, {"type": "videorectangle", "value": {}},
             {"type": "choices", "value": {"choices": ["dry"]}}]
    result = _import(_ls((1, 10, "SR"), extra=extra), "labelstudio")
    assert result.notes == [
        "skipped 2 Label Studio regions of type 'choices'",
        "skipped 1 Label Studio regions of type 'videorectangle'",
    ]


def test_labelstudio_frame_errors_name_the_region_and_use_1_based_numbers():
    assert _problems(_ls((0, 3, "SR"), (4, 11, "TR"), (5, 4.5, "AT")), "labelstudio") == [
        "f: [0].annotations[0].result[0].value.ranges[0]: found start 0, end 3; expected 1-based frames "
        "1 <= start <= end <= 10 (the video has 10 frames)",
        "f: [0].annotations[0].result[1].value.ranges[0]: found start 4, end 11; expected 1-based frames "
        "1 <= start <= end <= 10 (the video has 10 frames)",
        "f: [0].annotations[0].result[2].value.ranges[0]: found start 5, end 4.5; expected whole 1-based frames "
        "1 <= start <= end <= 10 (the video has 10 frames)",
    ]


def test_overlap_gap_and_tail_are_errors_in_the_files_own_numbering():
    assert _problems(_ls((1, 4, "SR"), (4, 6, "TR"), (8, 9, "AT")), "labelstudio") == [
        "f: [0].annotations[0].result[1].value.ranges[0]: frames 4..6 (1-based) overlaps the range at "
        "[0].annotations[0].result[0].value.ranges[0] on frame 4 (1-based); expected ranges that share no frame "
        "(one scene label per frame)",
        "f: [0].annotations[0].result[2].value.ranges[0]: no range covers frame 7 (1-based), between the range at "
        "[0].annotations[0].result[1].value.ranges[0] and this one (frames 8..9 (1-based)); expected "
        "every frame from the first range on to be in a range (scenemark labels every frame after the first anchor)",
        "f: [0].annotations[0].result[2].value.ranges[0]: no range covers frame 10 (1-based), after the last range; "
        "expected the last range to end at the video's last frame, frame 10 (1-based) (scenemark's last segment "
        "runs to the end)",
    ]


def test_ranges_may_come_in_any_order_and_start_after_frame_0():
    assert _import(_ls((8, 10, "AT"), (3, 7, "SR")), "labelstudio").imported.anchors == [Anchor(2, "SR"), Anchor(7, "AT")]


def test_labelstudio_region_needs_exactly_one_label():
    assert _problems(_ls((1, 10, "SR")).replace('["SR"]', '["SR", "TR"]'), "labelstudio") == [
        'f: [0].annotations[0].result[0].value.timelinelabels: found a list of 2; expected a list of exactly one '
        "label (one scene per frame)"
    ]


def test_labelstudio_picks_the_one_live_annotation_then_falls_back_to_predictions():
    task = json.loads(_ls((1, 10, "SR")))[0]
    cancelled = {"id": 2, "was_cancelled": True, "result": []}
    task["annotations"].append(cancelled)
    assert _import(json.dumps([task]), "labelstudio").imported.anchors == [Anchor(0, "SR")]
    task["annotations"].append({"id": 3, "result": []})
    assert _problems(json.dumps([task]), "labelstudio") == [
        "f: [0].annotations: found 2 annotations (ids 1, 3); expected one: say which by its id"
    ]
    assert _import(json.dumps([task]), "labelstudio", annotation_id=3).imported.anchors == []
    prediction_only = {"data": {}, "predictions": [{"result": task["annotations"][0]["result"]}]}
    assert _import(json.dumps(prediction_only), "labelstudio").imported.anchors == [Anchor(0, "SR")]
    assert _problems(json.dumps({"data": {}}), "labelstudio") == [
        "f: (top level): the task has no annotation or prediction; expected one with a result"
    ]


def test_labelstudio_several_tasks_need_the_video_name():
    one = json.loads(_ls((1, 10, "SR")))[0]
    other = {"data": {"video": "/data/upload/3/other.mp4"}, "annotations": [{"result": []}]}
    text = json.dumps([other, one])
    assert _problems(text, "labelstudio") == [
        "f: (top level): found 2 tasks; expected one (or say which video, to pick its task)"
    ]
    assert _import(text, "labelstudio", video_name="drive.mp4").imported.anchors == [Anchor(0, "SR")]
    assert _import(text, "labelstudio", video_name="other.mp4").imported.anchors == []
    assert _problems(text, "labelstudio", video_name="x.mp4") == [
        "f: (top level): found 2 tasks and none names it in \"data\"; expected exactly one task for video 'x.mp4'"
    ]


def test_labelstudio_two_timeline_controls_need_from_name():
    second = {"type": "timelinelabels", "from_name": "weather", "value": {"ranges": [{"start": 1, "end": 10}],
                                                                            "timelinelabels": ["SR"]}}
    text = _ls((1, 10, "TR"), extra=[second])
    assert _problems(text, "labelstudio") == [
        "f: [0].annotations[0].result: found TimelineLabels from 2 controls: 'scene' (first at "
        "[0].annotations[0].result[0]), 'weather' (first at [0].annotations[0].result[1]); expected one (say which)"
    ]
    result = _import(text, "labelstudio", from_name="scene")
    assert result.imported.anchors == [Anchor(0, "TR")]
    assert result.notes == ["skipped 1 Label Studio regions of type 'timelinelabels from weather'"]


def test_labelstudio_top_level_errors():
    assert _problems("", "labelstudio") == [
        'f: the file is empty; expected a Label Studio export: a list of tasks [{"data": ..., "annotations": '
        '[{"result": [...]}]}]'
    ]
    assert _problems("[1, {}]", "labelstudio") == ["f: [0]: found 1; expected a task object"]
    assert _problems("[", "labelstudio")[0].startswith("f: line 1 column 2: malformed JSON: Expecting value")


# --- import: labels and new categories -------------------------------------------------------------


def test_unknown_valid_codes_become_new_categories_and_names_map_to_codes():
    result = _import(_ls((1, 3, "straight road"), (4, 6, "RB"), (7, 8, "Turn Road "), (9, 10, "RB")), "labelstudio")
    assert result.imported.anchors == [Anchor(0, "SR"), Anchor(3, "RB"), Anchor(6, "TR"), Anchor(8, "RB")]
    assert result.imported.new_categories == [Category("RB", "RB", "#10b981")]
    assert result.imported.categories == [KNOWN[0], KNOWN[1], Category("RB", "RB", "#10b981")]


def test_labels_that_are_neither_known_nor_valid_codes_are_errors_with_a_case_hint():
    known = "(known: SR (straight road), TR (turn road), AT (alerting traffic))"
    assert _problems(_ls((1, 5, "sr"), (6, 10, "1 lane")), "labelstudio") == [
        "f: [0].annotations[0].result[0].value.ranges[0]: label \"sr\" (a string) (codes are case-sensitive: did you "
        f"mean 'SR'?): expected a category code or name {known} or a new code of 1-16 letters, digits or '_' "
        "starting with a letter",
        "f: [0].annotations[0].result[1].value.ranges[0]: label \"1 lane\" (a string): expected a category code or "
        f"name {known} or a new code of 1-16 letters, digits or '_' starting with a letter",
    ]


# --- import: CVAT ----------------------------------------------------------------------------------


# --- [frame, label] pairs: the MetaDrive recorder's anchors -----------------------------------


def test_recorder_pairs_import_sorted_with_names_new_codes_and_its_own_keys_noted():
    doc = {"video": "md_s101.mp4", "frames": N, "fps": 10, "map": "SXSC", "seed": 101, "traffic_density": 0.4,
           "anchors": [[6, "AT"], [0, "straight road"], [3, "TR"], [8.0, "RB"]]}
    result = _pairs(json.dumps(doc))
    assert result.format == "pairs"
    assert result.imported.anchors == [Anchor(0, "SR"), Anchor(3, "TR"), Anchor(6, "AT"), Anchor(8, "RB")]
    assert [c.code for c in result.imported.new_categories] == ["RB"]
    assert [c.code for c in result.imported.categories] == ["SR", "TR", "AT", "RB"]
    assert result.notes == ["skipped the writer's own keys: fps, map, seed, traffic_density, video"]
    assert result.imported.video is None and result.imported.typical_frames is None
    assert _pairs('{"anchors": []}').imported.anchors == [] and _pairs('{"anchors": []}').notes == []


def test_every_recorded_drives_anchors_import_as_they_are():
    paths = sorted((Path(__file__).resolve().parents[1] / "bench" / "drives" / "metadrive").glob("*_anchors.json"))
    assert len(paths) >= 17  # every recorded drive but md_dev, which lies in shared/data
    for path in paths:
        doc = json.loads(path.read_text())
        result = parse_format(path.read_bytes(), source=path.name, n_frames=doc["frames"], fps=doc["fps"],
                              known_categories=KNOWN)
        assert result.format == "pairs" and not result.imported.new_categories
        assert result.imported.anchors == sorted(Anchor(f, label) for f, label in doc["anchors"])


def test_pairs_errors_name_the_pair_and_say_what_was_expected():
    assert _pairs_problems(json.dumps({"frames": 11, "anchors": [
        [0, "SR"], [0, "TR"], [10, "SR"], [1.5, "TR"], [2, 7], [3], {"frame": 4, "label": "SR"}, [5, "sr"]]})) == [
        "f: frames: found 11; expected 10, the frame count of the video being annotated (is this file for another video?)",
        "f: anchors[1][0]: frame 0 already has an anchor at anchors[0]; expected at most one anchor per frame",
        "f: anchors[2][0]: found 10, past the end of the video; expected an integer frame 0..9 (the video has 10 frames, numbered from 0)",
        "f: anchors[3][0]: found 1.5, not a whole number; expected an integer frame 0..9 (the video has 10 frames, numbered from 0)",
        "f: anchors[4][1]: found 7; expected a category code or name as a string",
        "f: anchors[5]: found a list of 1; expected a [<frame>, <label>] pair",
        'f: anchors[6]: found an object; expected a [<frame>, <label>] pair ({"frame", "label"} objects belong in a '
        'scenemark JSON file, which starts with "format": "scenemark.anchors")',
        "f: anchors[7][1]: label \"sr\" (a string) (codes are case-sensitive: did you mean 'SR'?): expected a category code or "
        "name (known: SR (straight road), TR (turn road), AT (alerting traffic)) or a new code of 1-16 letters, "
        "digits or '_' starting with a letter",
    ]
    assert _pairs_problems('{"anchors": {"0": "SR"}}') == [
        "f: anchors: found an object; expected a list of [<frame>, <label>] pairs"]
    assert _pairs_problems('[[0, "SR"]]') == [
        'f: (top level): found a list of 1; expected a JSON object {"anchors": [[<frame>, <label>], ...], '
        '"frames": <frame count>, ...}']
    assert _pairs_problems('{"anchors": [[0, "SR"]') == [
        "f: line 1 column 23: malformed JSON: Expecting ',' delimiter; expected a JSON object "
        '{"anchors": [[<frame>, <label>], ...], "frames": <frame count>, ...}']


def test_cvat_runs_of_tags_become_ranges_and_groups_split_equal_labels():
    assert _import(_cvat((3, 1), (4, 1), (5, 2), (6, 2), (7, 2), (8, 2), (9, 3)), "cvat").imported.anchors == [
        Anchor(3, "SR"), Anchor(5, "TR"), Anchor(9, "AT")
    ]
    doc = json.loads(_cvat((0, 1), (1, 1), (2, 1)))
    doc["tags"][2]["group"] = 5
    doc["tags"] += [{"frame": f, "label_id": 1, "group": 5} for f in range(3, 10)]
    assert _import(json.dumps(doc), "cvat").imported.anchors == [Anchor(0, "SR"), Anchor(2, "SR")]


def test_cvat_errors_name_the_tag():
    doc = json.loads(_cvat((0, 1), (0, 2), (1, 9), (2, True), (10, 1)))
    doc["tags"].append({"frame": 3, "label_id": 9})
    doc["tags"].append("x")
    assert _problems(json.dumps(doc), "cvat") == [
        "f: tags[1]: frame 0 already has a tag at tags[0]; expected one scene tag per frame",
        "f: tags[3].label_id: found true; expected a CVAT label id (an integer)",
        "f: tags[4].frame: found 10, past the end of the video; expected an integer frame 0..9 (the video has 10 "
        "frames, numbered from 0)",
        'f: tags[6]: found "x" (a string); expected {"frame": <int>, "label_id": <int>, ...}',
        'f: tags[2].label_id: label id 9 has no name (and 1 more tags with it); the file\'s "labels" and the given '
        "names list: 1=SR, 2=TR, 3=AT; expected an id with a name: pass the CVAT task's labels",
    ]


def test_cvat_gap_between_tags_is_an_error():
    assert _problems(_cvat(*[(f, 1) for f in range(0, 4)], *[(f, 2) for f in range(6, 10)]), "cvat") == [
        "f: tags[4]: no range covers frames 4..5, between the range at tags[0] and this one (frames 6..9); expected "
        "every frame from the first range on to be in a range (scenemark labels every frame after the first anchor)"
    ]


def test_cvat_label_names_come_from_the_caller_when_the_file_has_none_and_shapes_are_skipped():
    doc = {"version": 3, "tags": [{"frame": f, "label_id": 41} for f in range(10)],
           "shapes": [{"type": "rectangle"}], "tracks": []}
    result = _import(json.dumps(doc), "cvat", label_names={41: "AT"})
    assert result.imported.anchors == [Anchor(0, "AT")]
    assert result.notes == ["skipped 1 CVAT shapes (only frame tags hold scene labels)"]
    assert _problems(json.dumps({"version": 1}), "cvat") == [
        'f: tags: found null under "tags"; expected CVAT task annotations JSON {"version": ..., "tags": '
        '[{"frame": ..., "label_id": ...}], ...}'
    ]
    assert _problems("[]", "cvat") == [
        'f: (top level): found a list of 0; expected CVAT task annotations JSON {"version": ..., "tags": '
        '[{"frame": ..., "label_id": ...}], ...}'
    ]


# --- import: VIA 3 ---------------------------------------------------------------------------------


def test_via_segment_ends_snap_to_the_nearest_frame_boundary():
    # 10 fps: 0.04 s is frame boundary 0.4 -> 0; 0.349 s is 3.49 -> 3; so the first segment is frames 0..2.
    result = _import(_via(("[0.04,0.349]", "SR"), ("[0.349,1.0]", "TR")), "via")
    assert result.imported.anchors == [Anchor(0, "SR"), Anchor(3, "TR")]
    # Hand-drawn ends that miss each other by under half a frame still meet: 0.31 -> 3 and 0.27 -> 3.
    assert _import(_via(("[0,0.31]", "SR"), ("[0.27,1.02]", "TR")), "via").imported.anchors == [
        Anchor(0, "SR"), Anchor(3, "TR")
    ]
    assert [frame_at_time(t, 10.0) for t in (0.0, 0.049, 0.05, 0.149, 0.15)] == [0, 0, 1, 1, 2]
    assert frame_at_time(1 / 29.97 * 7, 29.97) == 7


def test_via_skips_spatial_regions_markers_and_file_attributes():
    text = _via(("[0,1]", "SR")) + '"1_a","[""drive.mp4""]",0,"[0.5]","[2,1,2,3,4]","{}"\n'
    text += '"1_b","[""drive.mp4""]",0,"[0.5]","[]","{""2"":""x""}"\n"1_c","[""drive.mp4""]",0,"[]","[]","{}"\n'
    result = _import(text, "via")
    assert result.imported.anchors == [Anchor(0, "SR")]
    assert result.notes == [
        "skipped 1 VIA rows that are file attributes ([]), not temporal segments",
        "skipped 1 VIA rows that are spatial regions, not temporal segments",
        "skipped 1 VIA rows that are time markers ([t]), not temporal segments",
    ]


def test_via_row_errors_name_the_line():
    text = _via(("[0,0.5]", "SR"), ("[0.5,0.52]", "TR"), ("[0.6,1.2]", "AT"), ("[0.9,0.8]", "SR"), ("[1,", "SR"))
    assert _problems(text, "via") == [
        "f: line 6: temporal_coordinates: found '[1,', not JSON; expected VIA's JSON cell (e.g. [1.5,2.25])",
        "f: line 3: segment [0.5,0.52] s is shorter than half a frame at 10 fps; expected it to cover a frame",
        "f: line 4: segment [0.6,1.2] s ends at frame 11, past the end; expected t_end <= 1 s (the video has 10 "
        "frames at 10 fps)",
        "f: line 5: temporal_coordinates: found [0.9,0.8]; expected 0 <= t_start < t_end seconds",
    ]


def test_via_gap_message_uses_seconds_and_frames():
    assert _problems(_via(("[0,0.3]", "SR"), ("[0.5,1]", "TR")), "via") == [
        "f: line 3: no range covers 0.300..0.500 s (frames 3..4 at 10 fps), between the range at line 2 and this one "
        "(0.500..1.000 s (frames 5..9 at 10 fps)); expected every frame from the first range on to be in a range "
        "(scenemark labels every frame after the first anchor)"
    ]


def test_via_picks_the_label_attribute_and_maps_select_option_ids_to_their_text():
    attribute = {"1": {"aname": "Activity", "type": 1, "options": {}},
                 "2": {"aname": "scene", "type": 4, "options": {"0": "straight road", "1": "TR"}}}
    head = f"# ATTRIBUTE = {json.dumps(attribute)}\n" + VIA_HEAD
    rows = ['"a","[""drive.mp4""]",0,"[0,0.5]","[]","{""1"":""walk"",""2"":""0""}"',
            '"b","[""drive.mp4""]",0,"[0.5,1]","[]","{""2"":""1""}"',
            '"c","[""drive.mp4""]",0,"[0,1]","[]","{""1"":""run""}"']
    result = _import(head + "\n".join(rows) + "\n", "via")
    assert result.imported.anchors == [Anchor(0, "SR"), Anchor(5, "TR")]
    assert result.notes == ["skipped 1 VIA segments without attribute 2 (other timelines)"]
    plain = VIA_HEAD + "\n".join(rows) + "\n"
    assert _problems(plain, "via") == [
        "f: temporal segments use 2 attributes: 1 (unnamed), 2 (unnamed); expected one, or say which holds the scene"
    ]
    # Without the "# ATTRIBUTE" line the option ids cannot be turned into their text.
    assert _problems(plain, "via", attribute="2") == [
        "f: line 2: label \"0\" (a string): expected a category code or name (known: SR (straight road), TR (turn "
        "road), AT (alerting traffic)) or a new code of 1-16 letters, digits or '_' starting with a letter",
        "f: line 3: label \"1\" (a string): expected a category code or name (known: SR (straight road), TR (turn "
        "road), AT (alerting traffic)) or a new code of 1-16 letters, digits or '_' starting with a letter",
    ]
    assert _import(head + "\n".join(rows) + "\n", "via", attribute="scene").imported.anchors == [
        Anchor(0, "SR"), Anchor(5, "TR")
    ]
    assert _problems(plain, "via", attribute="Phase") == [
        "f: found 0 attributes named 'Phase'; expected exactly one (by id or name)"
    ]


def test_via_columns_follow_the_csv_header_and_padding_commas_are_dropped():
    head = "# CSV_HEADER = metadata,temporal_coordinates,spatial_coordinates,file_list,,,\n"
    text = head + '"{""1"":""SR""}","[0,1]","[]","[""drive.mp4""]",,,\n'
    assert _import(text, "via").imported.anchors == [Anchor(0, "SR")]
    assert _problems(VIA_HEAD + "a\tb\n", "via") == [
        "f: line 2: found 1 columns; expected 6 (metadata_id,file_list,flags,temporal_coordinates,"
        "spatial_coordinates,metadata) (the file must be comma-separated)"
    ]


def test_via_several_files_need_the_video_name():
    text = _via(("[0,1]", "SR")) + '"1_x","[""other.mp4""]",0,"[0,1]","[]","{""1"":""TR""}"\n'
    assert _problems(text, "via") == [
        "f: found segments of 2 files ([\"drive.mp4\"], [\"other.mp4\"]); expected one (say which video)"
    ]
    result = _import(text, "via", video_name="other.mp4")
    assert (result.imported.anchors, result.notes) == (
        [Anchor(0, "TR")], ["skipped 1 VIA segments of other files than 'other.mp4'"]
    )


def test_via_needs_the_fps():
    with pytest.raises(ValueError, match="fps nan: expected the video's positive frame rate"):
        parse_via_csv(_via(), source="f", n_frames=N, fps=float("nan"), known_categories=KNOWN)


def _via_row(z: str = "[0,1]", xy: str = "[]", av: str = '{""1"":""SR""}') -> str:
    return VIA_HEAD + f'"m","[""drive.mp4""]",0,"{z}","{xy}","{av}"\n'


LS_WHAT = 'a Label Studio export: a list of tasks [{"data": ..., "annotations": [{"result": [...]}]}]'
TIMELINE = '[{"annotations": [{"result": [{"type": "timelinelabels", "value": %s}]}]}]'
STRUCTURE_ERRORS = [
    ("labelstudio", "7", f"f: (top level): found 7; expected {LS_WHAT}"),
    ("labelstudio", "[]", f"f: (top level): found an empty list of tasks; expected {LS_WHAT}"),
    ("labelstudio", '[{"annotations": {}}]', 'f: [0].annotations: found an object; expected a list of {"result": [...]} objects'),
    ("labelstudio", '[{"annotations": [3]}]', 'f: [0].annotations[0]: found 3; expected an object {"result": [...]}'),
    ("labelstudio", '[{"annotations": [{"result": {}}]}]', "f: [0].annotations[0].result: found an object; expected a list of regions"),
    ("labelstudio", '[{"annotations": [{"result": [5]}]}]', "f: [0].annotations[0].result[0]: found 5; expected a region object"),
    ("labelstudio", TIMELINE % "2", 'f: [0].annotations[0].result[0].value: found 2; expected {"ranges": [...], "timelinelabels": [...]}'),
    ("labelstudio", TIMELINE % '{"ranges": [], "timelinelabels": ["SR"]}',
     'f: [0].annotations[0].result[0].value.ranges: found a list of 0; expected a list of {"start", "end"} frames'),
    ("labelstudio", TIMELINE % '{"ranges": [4], "timelinelabels": ["SR"]}',
     'f: [0].annotations[0].result[0].value.ranges[0]: found 4; expected {"start": <frame>, "end": <frame>}'),
    ("labelstudio", "[" * 100_000, f"f: malformed JSON: nested too deeply; expected {LS_WHAT}"),
    ("cvat", '{"tags": [], "labels": 3}', 'f: labels: found 3; expected a list of {"id": <int>, "name": <label>}'),
    ("cvat", '{"tags": [], "labels": [{"id": 1, "name": "SR"}, {"id": 1, "name": "TR"}]}',
     "f: labels[1]: label id 1 is also 'SR'; expected each id once"),
    ("cvat", '{"tags": [], "labels": [{"id": "a"}]}', 'f: labels[0]: found an object; expected {"id": <integer>, "name": <label>}'),
    ("cvat", '{"tags": [], "shapes": 4}', "f: shapes: found 4; expected a list"),
    ("cvat", '{"tags": [{"frame": 0, "label_id": 1, "group": "g"}]}',
     'f: tags[0].group: found "g" (a string); expected an integer group or null'),
    ("via", "# ATTRIBUTE = {oops\n" + VIA_HEAD, 'f: line 1: # ATTRIBUTE: expected a JSON object {"<id>": {"aname": ...}}'),
    ("via", "# CSV_HEADER = a,b\n", "f: found # CSV_HEADER = a,b, without file_list, temporal_coordinates, spatial_coordinates, "
     "metadata; expected metadata_id,file_list,flags,temporal_coordinates,spatial_coordinates,metadata"),
    ("via", "  \n", "f: the file is empty; expected a VIA 3 CSV export (# CSV_HEADER = metadata_id,file_list,flags,"
     "temporal_coordinates,spatial_coordinates,metadata)"),
    ("via", _via_row(z="{}"), "f: line 2: temporal_coordinates: found an object; expected [t_start, t_end] in seconds"),
    ("via", _via_row(z="[0,1,2]"), "f: line 2: temporal_coordinates: found 3 numbers; expected [t_start, t_end] in seconds"),
    ("via", _via_row(xy="{}"), "f: line 2: spatial_coordinates: found an object; expected a list ([] for a segment)"),
    ("via", _via_row(av="[]"), 'f: line 2: metadata: found a list of 0; expected an object {"<attribute id>": <value>}'),
    ("via", _via_row(av='{""1"":""""}'), 'f: line 2: metadata: found "" (a string) for attribute 1; expected the scene label'),
    ("via", _via_row(av='{""1"":3}'), "f: line 2: metadata: found 3 for attribute 1; expected the scene label"),
]


@pytest.mark.parametrize(("fmt", "text", "message"), STRUCTURE_ERRORS)
def test_each_structural_error_has_its_message(fmt, text, message):
    assert _problems(text, fmt) == [message]


# --- detection and the one entry point -------------------------------------------------------------


def test_detect_format_tells_every_format_apart():
    s = _set(EDGE)
    assert detect_format(export_anchors(s, "labelstudio")) == "labelstudio"
    assert detect_format(export_anchors(s, "cvat")) == "cvat"
    assert detect_format(export_anchors(s, "via").encode()) == "via"
    assert detect_format(anchor_set_to_json(s)) == "scenemark-json"
    assert detect_format(anchors_to_csv(s.anchors)) == "scenemark-csv"
    assert detect_format('{"format": "other"}') == "scenemark-json"
    assert detect_format('[{"x": "timelinelabels"') == "labelstudio"
    assert (detect_format(""), detect_format(b"\xff\xfe"), detect_format('{"x": 1}')) == (None, None, None)
    assert detect_format('{"video": "md_s101.mp4", "anchors": [[0, "SR"]]}') == "pairs"


def test_parse_format_detects_and_delegates_scenemark_files_to_interchange():
    s = _set(EDGE)
    kw = dict(source="f", n_frames=N, fps=10.0, known_categories=KNOWN)
    for text, fmt in ((anchor_set_to_json(s), "scenemark-json"), (anchors_to_csv(s.anchors), "scenemark-csv"),
                      *((export_anchors(s, f), f) for f in ANCHOR_FORMATS)):
        result = parse_format(text, **kw)
        assert (result.format, result.imported.anchors) == (fmt, EDGE)
    with pytest.raises(AnchorFileError) as e:
        parse_format('{"x": 1}', **kw)
    assert [str(p) for p in e.value.problems] == [
        "f: the content is not a known anchor format; expected scenemark JSON/CSV, Label Studio JSON, CVAT JSON, "
        "VIA 3 CSV or [frame, label] pairs JSON"
    ]
    with pytest.raises(FormatError):
        parse_format("x", fmt="xml", **kw)


def test_read_format_file_reads_checks_size_and_reports_missing_files(tmp_path, monkeypatch):
    path = tmp_path / "a.via.csv"
    path.write_text(export_anchors(_set(EDGE), "via"))
    kw = dict(n_frames=N, fps=10.0, known_categories=KNOWN)
    assert read_format_file(path, **kw).imported.anchors == EDGE
    monkeypatch.setattr(detection, "MAX_FORMAT_FILE_BYTES", 100)
    with pytest.raises(AnchorFileError, match="expected an annotation file of at most 100 bytes"):
        read_format_file(path, **kw)
    with pytest.raises(AnchorFileError, match="cannot read the file"):
        read_format_file(tmp_path / "missing.json", **kw)


# --- predictions -----------------------------------------------------------------------------------


def test_ranges_from_frame_labels_splits_at_label_changes_and_frame_gaps():
    assert ranges_from_frame_labels([0, 1, 2, 3, 5, 6], ["SR", "SR", "TR", "TR", "TR", "SR"]) == [
        Segment(0, 1, "SR"), Segment(2, 3, "TR"), Segment(5, 5, "TR"), Segment(6, 6, "SR")
    ]
    assert ranges_from_frame_labels([], []) == []
    with pytest.raises(FormatError, match="strictly increasing"):
        ranges_from_frame_labels([1, 1], ["SR", "SR"])


def test_predictions_csv_has_one_row_per_frame_with_divergences():
    div = np.array([[0.1, 0.25, 1 / 3], [0.5, 0.0, 2.0]])
    assert predictions_to_csv([0, 1], ["SR", "TR"], ["SR", "TR", "AT"], div) == (
        "frame,label,divergence_SR,divergence_TR,divergence_AT\n"
        "0,SR,0.1,0.25,0.3333333333333333\n"
        "1,TR,0.5,0.0,2.0\n"
    )
    with pytest.raises(FormatError, match=r"divergences: expected shape \(2, 3\), got \(2, 2\)"):
        predictions_to_csv([0, 1], ["SR", "TR"], ["SR", "TR", "AT"], div[:, :2])
    with pytest.raises(FormatError, match=r"labels \['XX'\]: expected codes from"):
        predictions_to_csv([0, 1], ["SR", "XX"], ["SR", "TR", "AT"], div)
    # A run with a calibration adds how sure it is of each label, rounded to 6 places.
    assert predictions_to_csv([0, 1], ["SR", "TR"], ["SR", "TR", "AT"], div, np.array([0.5, 2 / 3])).splitlines() == [
        "frame,label,divergence_SR,divergence_TR,divergence_AT,confidence",
        "0,SR,0.1,0.25,0.3333333333333333,0.5",
        "1,TR,0.5,0.0,2.0,0.666667",
    ]
    with pytest.raises(FormatError, match=r"confidence: expected 2 values \(one per frame\), got 1"):
        predictions_to_csv([0, 1], ["SR", "TR"], ["SR", "TR", "AT"], div, np.array([0.5]))


@pytest.mark.parametrize("fmt", ANCHOR_FORMATS)
def test_predictions_export_as_ranges_reads_back_frame_for_frame(fmt):
    labels = ["SR", "SR", "TR", "TR", "TR", "AT", "SR", "SR", "SR", "AT"]
    text = export_predictions(fmt, frames=np.arange(10), labels=labels, codes=["SR", "TR", "AT"],
                              divergences=np.zeros((10, 3)), video=VideoInfo("drive.mp4", 10, 29.97),
                              categories=KNOWN, run_id=4)
    anchors = _import(text, fmt, fps=29.97).imported.anchors
    codes = ["SR", "TR", "AT"]
    assert [codes[i] for i in reference_labels(anchors, 10, codes)] == labels


def test_labelstudio_predictions_carry_each_ranges_mean_confidence_and_the_tasks():
    labels = ["SR", "SR", "TR", "TR", "TR"]
    sure = np.array([0.5, 1.0, 0.25, 0.25, 0.4])
    common = dict(frames=np.arange(5), labels=labels, codes=["SR", "TR"], divergences=np.zeros((5, 2)),
                  video=VideoInfo("d.mp4", 5, 10.0), categories=KNOWN, run_id=2)
    prediction = json.loads(export_predictions("labelstudio", confidence=sure, **common))[0]["predictions"][0]
    assert [r["score"] for r in prediction["result"]] == [0.75, 0.3] and prediction["score"] == 0.48
    for missing in (None, np.array([0.5, np.nan, 0.2, 0.2, 0.2])):  # a run from before schema 7
        prediction = json.loads(export_predictions("labelstudio", confidence=missing, **common))[0]["predictions"][0]
        assert "score" not in prediction and all("score" not in r for r in prediction["result"])
    assert json.loads(export_predictions("cvat", confidence=sure, **common))  # no score field there: ignored
    with pytest.raises(FormatError, match=r"confidence: expected 5 values \(one per frame\), got 2"):
        export_predictions("labelstudio", confidence=sure[:2], **common)
    with pytest.raises(ValueError, match="expected 1 \\(one per segment\\), got 2"):
        labelstudio_tasks([Segment(0, 4, "SR")], VideoInfo("d.mp4", 5, 10.0), predictions=True, scores=[0.1, 0.2])


def test_labelstudio_predictions_go_under_predictions_with_the_run():
    tasks = labelstudio_tasks([Segment(0, 9, "SR")], VideoInfo("d.mp4", 10, 10.0), predictions=True,
                              model_version="scenemark run 4")
    assert list(tasks[0]) == ["data", "predictions"]
    assert tasks[0]["predictions"][0]["model_version"] == "scenemark run 4"
    assert tasks[0]["predictions"][0]["result"][0]["origin"] == "prediction"


# --- properties ------------------------------------------------------------------------------------

FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def anchor_sets(draw):
    n = draw(st.integers(1, 400))
    frames = draw(st.lists(st.integers(0, n - 1), unique=True, max_size=12))
    labels = draw(st.lists(st.sampled_from(["SR", "TR", "AT"]), min_size=len(frames), max_size=len(frames)))
    fps = draw(st.sampled_from([29.97, 30000 / 1001, 25.0, 59.94, 7.5, 1.0, 120.0]))
    return _set(sorted(Anchor(f, lab) for f, lab in zip(frames, labels)), n=n, fps=fps)


@FUZZ
@given(anchor_sets(), st.sampled_from(ANCHOR_FORMATS))
def test_any_anchor_set_round_trips_through_any_format(s, fmt):
    text = export_anchors(s, fmt)
    result = parse_format(text, source="f", n_frames=s.video.frames, fps=s.video.fps, known_categories=KNOWN)
    assert (result.format, result.imported.anchors) == (fmt, s.anchors)


def _only_file_errors(text: str | bytes, fmt: str | None) -> None:
    try:
        result = parse_format(text, source="f", n_frames=N, fps=29.97, known_categories=KNOWN, fmt=fmt)
    except AnchorFileError as e:
        assert e.problems and all(p.source == "f" for p in e.problems)
        return
    frames = [a.frame for a in result.imported.anchors]
    assert frames == sorted(set(frames)) and all(0 <= f < N for f in frames)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 12) | st.floats() | st.text(max_size=6)
    | st.sampled_from(["SR", "timelinelabels", "scene", "1"]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["start", "end", "ranges", "timelinelabels", "type", "value", "result", "frame",
                         "label_id", "group", "tags", "labels", "id", "name", "annotations", "predictions"]),
        inner, max_size=4),
    max_leaves=16,
)
ls_ranges = st.fixed_dictionaries({"start": st.integers(-1, 12) | json_values, "end": st.integers(-1, 12) | json_values})
ls_regions = st.fixed_dictionaries({
    "type": st.just("timelinelabels") | json_values,
    "value": st.fixed_dictionaries({"ranges": st.lists(ls_ranges, max_size=3),
                                    "timelinelabels": st.lists(st.sampled_from(["SR", "TR", "x y", "RB"]), max_size=2)})
    | json_values,
})
ls_docs = st.lists(st.fixed_dictionaries({"annotations": st.lists(
    st.fixed_dictionaries({"result": st.lists(ls_regions, max_size=5)}), max_size=2)}), min_size=1, max_size=2)
cvat_docs = st.fixed_dictionaries(
    {"tags": st.lists(st.fixed_dictionaries({"frame": st.integers(-1, 11) | json_values,
                                             "label_id": st.integers(0, 4) | json_values}), max_size=12)},
    optional={"labels": st.lists(st.fixed_dictionaries({"id": st.integers(0, 4) | json_values,
                                                        "name": st.sampled_from(["SR", "TR", "?"]) | json_values}),
                                 max_size=4) | json_values, "shapes": json_values, "group": json_values},
)

pairs_docs = st.fixed_dictionaries(
    {"anchors": st.lists(st.lists(st.integers(-1, 11) | st.sampled_from(["SR", "TR", "sr", "x y"]) | json_values,
                                  max_size=3), max_size=6) | json_values},
    optional={"frames": st.integers(9, 11) | json_values, "video": json_values},
)


@FUZZ
@given(st.binary(max_size=300), st.sampled_from([None, *ANCHOR_FORMATS, "pairs"]))
def test_random_bytes_only_ever_raise_anchor_file_error(data, fmt):
    _only_file_errors(data, fmt)


@FUZZ
@given(ls_docs | cvat_docs | pairs_docs | json_values)
def test_random_structured_json_only_ever_raises_anchor_file_error(doc):
    text = json.dumps(doc)
    for fmt in (None, "labelstudio", "cvat", "pairs"):
        _only_file_errors(text, fmt)


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(["[0,1]", "[0.3]", "[]", "[0.2,0.9]", "[1e308,1e309]", "[-1,2]", "x",
                                           '[""a""]', "[0.5,0.33]"]),
                          st.sampled_from(["SR", "TR", "", "9", 'x""y']),
                          st.sampled_from(["[]", "[2,1,2,3,4]", "{", "7"])), max_size=6),
       st.text(alphabet='#,"[]{}0123456789.e-: \nATRS', max_size=40))
def test_random_via_text_only_ever_raises_anchor_file_error(rows, junk):
    body = "\n".join(f'"m","[""drive.mp4""]",0,"{z}","{xy}","{{""1"":""{lab}""}}"' for z, lab, xy in rows)
    _only_file_errors(VIA_HEAD + body + "\n" + junk, "via")
    _only_file_errors(junk, "via")
