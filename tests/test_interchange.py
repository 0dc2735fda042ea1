"""Anchor-file readers: round trips with the writers, every validation error, and fuzzing."""

from __future__ import annotations

import codecs
import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from annotator.core.anchors import Anchor
from annotator.core.categories import DEFAULT_CATEGORIES, Category
from annotator.formats import scenemark
from annotator.formats.problems import AnchorFileError
from annotator.formats.scenemark import (
    AnchorImport,
    AnchorSet,
    VideoInfo,
    anchor_set_to_dict,
    anchor_set_to_json,
    anchors_to_csv,
    parse_anchor_csv,
    parse_anchor_file,
    parse_anchor_json,
)

KNOWN = ["SR", "TR", "AT"]
N = 100
RANGE = "an integer frame 0..99 (the video has 100 frames, numbered from 0)"
LABELS = "one of SR, TR, AT, or a code declared in the file's \"categories\""


def _anchor_set(**video) -> AnchorSet:
    info = dict(name="drive.mp4", frames=N, fps=30.0, fingerprint="abc123") | video
    return AnchorSet(
        VideoInfo(**info),
        list(DEFAULT_CATEGORIES),
        [Anchor(0, "SR"), Anchor(40, "TR"), Anchor(70, "AT")],
        {"SR": 5, "TR": 45},
    )


def _doc(**overrides: object) -> dict:
    doc = anchor_set_to_dict(_anchor_set())
    doc.update(overrides)
    return doc


def pj(data: bytes | str | dict, *, n_frames: int = N, known=KNOWN, fingerprint: str | None = None) -> AnchorImport:
    if isinstance(data, dict):
        data = json.dumps(data)
    return parse_anchor_json(data, source="a.json", n_frames=n_frames, known_labels=known, fingerprint=fingerprint)


def pc(data: bytes | str, *, n_frames: int = N, known=KNOWN) -> AnchorImport:
    return parse_anchor_csv(data, source="a.csv", n_frames=n_frames, known_labels=known)


def json_problems(data: bytes | str | dict, **kw) -> list[str]:
    with pytest.raises(AnchorFileError) as e:
        pj(data, **kw)
    return [str(p) for p in e.value.problems]


def csv_problems(data: bytes | str, **kw) -> list[str]:
    with pytest.raises(AnchorFileError) as e:
        pc(data, **kw)
    return [str(p) for p in e.value.problems]


# --- JSON: round trips and accepted variants --------------------------------------------------


def test_json_round_trip_gives_the_same_anchor_set():
    s = _anchor_set()
    text = anchor_set_to_json(s)
    for data in (text, text.encode("utf-8")):
        imp = pj(data, fingerprint="abc123")
        assert imp.to_anchor_set() == s
        assert imp.new_categories == []
        assert imp.source == "a.json"


def test_json_file_may_declare_new_categories_which_the_caller_must_create():
    roundabout = Category("RB", "roundabout", "#10b981")
    s = _anchor_set()
    s.categories.append(roundabout)
    s.anchors.append(Anchor(90, "RB"))
    imp = pj(anchor_set_to_json(s))
    assert imp.new_categories == [roundabout]
    assert imp.to_anchor_set() == s


def test_json_declared_known_category_is_not_new():
    doc = _doc(categories=[{"code": "SR", "name": "motorway", "color": "#000000"}])
    imp = pj(doc)
    assert imp.new_categories == []
    assert imp.categories == [Category("SR", "motorway", "#000000")]


def test_json_optional_blocks_may_be_missing_and_anchors_come_back_sorted():
    doc = {"format": "scenemark.anchors", "version": 1, "anchors": [{"frame": 50, "label": "TR"}, {"frame": 3, "label": "SR"}]}
    imp = pj(doc)
    assert imp.anchors == [Anchor(3, "SR"), Anchor(50, "TR")]
    assert (imp.video, imp.categories, imp.typical_frames, imp.new_categories) == (None, [], None, [])
    with pytest.raises(ValueError, match=r'a.json: the file has no "video" block'):
        imp.to_anchor_set()


def test_json_empty_anchor_list_is_a_valid_empty_import_and_empty_typical_frames_mean_none():
    imp = pj(_doc(anchors=[], typical_frames={}))
    assert (imp.anchors, imp.typical_frames) == ([], {})


def test_json_integral_float_frame_is_accepted():
    doc = _doc(anchors=[{"frame": 12.0, "label": "SR"}], typical_frames={"SR": 1e1})
    imp = pj(doc)
    assert imp.anchors == [Anchor(12, "SR")]
    assert imp.typical_frames == {"SR": 10}
    assert type(imp.anchors[0].frame) is int


def test_json_null_fingerprint_or_no_caller_fingerprint_skips_the_check():
    assert pj(_doc(video={"name": "v", "frames": N, "fps": 25, "fingerprint": None}), fingerprint="abc").video == VideoInfo("v", N, 25.0, None)
    assert pj(_doc(), fingerprint=None).video.fingerprint == "abc123"


def test_json_utf8_bom_is_skipped():
    text = anchor_set_to_json(_anchor_set())
    assert pj(codecs.BOM_UTF8 + text.encode()).to_anchor_set() == _anchor_set()
    assert pj("\ufeff" + text).to_anchor_set() == _anchor_set()


# --- JSON: errors ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "frame_literal, found",
    [
        ("1.5", "found 1.5, not a whole number"),
        ('"12"', 'found "12" (a string)'),
        ("true", "found true"),
        ("null", "found null"),
        ("[3]", "found a list of 1"),
        ("-1", "found -1, a negative frame"),
        ("100", "found 100, past the end of the video"),
        ("1" + "0" * 30, "found 100000000000... (31 digits), past the end of the video"),
        ("1e400", "found inf"),
        ("NaN", "found nan"),
    ],
)
def test_json_bad_frame_names_path_found_and_expected(frame_literal, found):
    text = '{"format": "scenemark.anchors", "version": 1, "anchors": [{"frame": 0, "label": "SR"}, {"frame": %s, "label": "TR"}]}'
    assert json_problems(text % frame_literal) == [f"a.json: anchors[1].frame: {found}; expected {RANGE}"]


def test_json_unknown_label():
    doc = _doc(anchors=[{"frame": 0, "label": "SR"}, {"frame": 9, "label": "XX"}])
    assert json_problems(doc) == [f'a.json: anchors[1].label: unknown label "XX" (a string); expected {LABELS}']


def test_json_label_with_wrong_case_gets_a_hint_and_non_string_label_is_rejected():
    doc = _doc(anchors=[{"frame": 0, "label": "sr"}, {"frame": 1, "label": 7}])
    assert json_problems(doc) == [
        f"a.json: anchors[0].label: unknown label \"sr\" (a string) (codes are case-sensitive: did you mean 'SR'?); expected {LABELS}",
        f"a.json: anchors[1].label: found 7; expected a category code: {LABELS}",
    ]


def test_json_duplicate_frame():
    doc = _doc(anchors=[{"frame": 5, "label": "SR"}, {"frame": 6, "label": "SR"}, {"frame": 5, "label": "TR"}])
    assert json_problems(doc) == ["a.json: anchors[2].frame: frame 5 already has an anchor at anchors[0]; expected at most one anchor per frame"]


def test_json_wrong_fingerprint():
    assert json_problems(_doc(), fingerprint="def456") == [
        'a.json: video.fingerprint: found "abc123" (a string); expected "def456", the fingerprint of the video being annotated (is this file for another video?)'
    ]


def test_json_video_frames_disagreeing_with_the_video():
    assert json_problems(_doc(), n_frames=120) == [
        "a.json: video.frames: found 100; expected 120, the frame count of the video being annotated (is this file for another video?)"
    ]


def test_json_video_block_fields_are_checked():
    doc = _doc(video={"name": 3, "frames": "100", "fps": 0, "fingerprint": 5, "codec": "h264"})
    assert json_problems(doc) == [
        "a.json: video.codec: unexpected key; expected only name, frames, fps, fingerprint",
        "a.json: video.name: found 3; expected the video's file name as a string",
        'a.json: video.frames: found "100" (a string); expected the frame count 100 as an integer',
        "a.json: video.fps: found 0; expected a positive number of frames per second",
        "a.json: video.fingerprint: found 5; expected a string or null",
    ]


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"format": "geojson", "anchors": 5}, 'format: found "geojson" (a string); expected "scenemark.anchors": this is not a scenemark anchor file'),
        ({"anchors": []}, 'format: found no "format" key; expected "scenemark.anchors": this is not a scenemark anchor file'),
        ({"format": "scenemark.anchors", "version": 2, "anchors": 5}, "version: found 2; expected 1 (the version this scenemark reads)"),
        ({"format": "scenemark.anchors", "version": "1"}, 'version: found "1" (a string); expected 1 (the version this scenemark reads)'),
        ({"format": "scenemark.anchors", "version": True}, "version: found true; expected 1 (the version this scenemark reads)"),
        ({"format": "scenemark.anchors", "version": 1.0}, "version: found 1.0; expected 1 (the version this scenemark reads)"),
        ({"format": "scenemark.anchors"}, 'version: found no "version" key; expected 1 (the version this scenemark reads)'),
    ],
)
def test_json_wrong_format_or_version_is_reported_alone(doc, message):
    assert json_problems(doc) == [f"a.json: {message}"]


def test_json_typical_frames_out_of_range_unknown_category_or_odd_key():
    doc = _doc(typical_frames={"SR": 100, "XX": 3, "a b": -2})
    assert json_problems(doc) == [
        f"a.json: typical_frames.SR: found 100, past the end of the video; expected {RANGE}",
        f'a.json: typical_frames.XX: typical frame for an unknown label "XX" (a string); expected {LABELS}',
        f'a.json: typical_frames["a b"]: typical frame for an unknown label "a b" (a string); expected {LABELS}',
        f'a.json: typical_frames["a b"]: found -2, a negative frame; expected {RANGE}',
    ]


def test_json_categories_are_validated():
    doc = _doc(
        categories=[
            {"code": "RB", "name": "roundabout", "color": "red"},
            {"code": "TR", "name": "turn", "color": "#ffffff"},
            {"code": "TR", "name": "turn again", "color": "#000000"},
            {"code": "XY", "name": "no colour"},
        ]
    )
    assert json_problems(doc) == [
        "a.json: categories[0]: category RB: colour 'red': expected '#rrggbb' (found code \"RB\" (a string), name \"roundabout\" (a string), color \"red\" (a string))",
        "a.json: categories[2].code: code 'TR' is also categories[1]; expected each code once",
        'a.json: categories[3]: missing key "color"; expected an object {"code": ..., "name": ..., "color": "#rrggbb"}',
    ]


def test_json_unknown_repeated_and_missing_keys():
    text = '{"format": "scenemark.anchors", "version": 1, "typical_frame": {}, "video": {"name": "v", "frames": 100, "fps": 30, "frames": 100}}'
    assert json_problems(text) == [
        "a.json: typical_frame: unexpected key; expected only format, version, video, categories, anchors, typical_frames",
        f'a.json: (top level): missing key "anchors"; expected a JSON object {{"format": "scenemark.anchors", "version": 1, "anchors": [...], ...}}',
        "a.json: video.frames: key appears more than once in this object; expected it once",
    ]


def test_json_wrong_container_types():
    doc = _doc(anchors={"frame": 1}, categories="SR", typical_frames=[1], video=None)
    assert json_problems(doc) == [
        'a.json: video: found null; expected an object {"name": ..., "frames": ..., "fps": ..., "fingerprint": ...}',
        'a.json: categories: found "SR" (a string); expected a list of {"code", "name", "color"} objects',
        'a.json: anchors: found an object; expected a list of {"frame": ..., "label": ...} objects',
        'a.json: typical_frames: found a list of 1; expected an object {"<category code>": <frame>, ...}',
    ]


def test_json_anchor_entry_shape():
    doc = _doc(anchors=[5, {"frame": 1}, {"frame": 2, "label": "SR", "note": "x"}], typical_frames={})
    assert json_problems(doc) == [
        'a.json: anchors[0]: found 5; expected an object {"frame": <integer>, "label": <category code>}',
        'a.json: anchors[1]: missing key "label"; expected an object {"frame": <integer>, "label": <category code>}',
        "a.json: anchors[2].note: unexpected key; expected only frame, label",
    ]


def test_json_top_level_not_an_object():
    assert json_problems("[1, 2]") == [
        'a.json: (top level): found a list of 2; expected a JSON object {"format": "scenemark.anchors", "version": 1, "anchors": [...], ...}'
    ]


def test_json_malformed_names_line_and_column():
    assert json_problems('{\n  "format": "scenemark.anchors",\n  "version": \n}') == [
        "a.json: line 4 column 1: malformed JSON: Expecting value; expected a valid JSON document"
    ]


def test_json_too_deep_or_too_long_numbers_are_malformed():
    (deep,) = json_problems("[" * 200_000)
    assert deep == "a.json: malformed JSON: nested too deeply; expected a scenemark JSON document"
    (long_number,) = json_problems('{"format": "scenemark.anchors", "version": %s}' % ("9" * 5000))
    assert long_number.startswith("a.json: malformed JSON: Exceeds the limit (4300 digits)")


@pytest.mark.parametrize("data", [b"", b"   \n\t\n", ""])
def test_json_empty_file(data):
    assert json_problems(data) == ['a.json: the file is empty; expected a scenemark JSON document {"format": "scenemark.anchors", ...}']


def test_json_non_utf8_names_byte_and_line():
    assert json_problems(b'{"format":\n "scenemark.anchors",\n "x": "\xff"}') == [
        "a.json: line 3: the byte at offset 40 (0xff) is not valid UTF-8; expected UTF-8 text (re-save the file as UTF-8)"
    ]


def test_json_utf16_and_nul_are_rejected():
    text = anchor_set_to_json(_anchor_set())
    assert json_problems(text.encode("utf-16")) == [
        "a.json: found a UTF-16 byte-order mark; expected UTF-8 text (re-save the file as UTF-8)"
    ]
    assert json_problems("{\n\x00}") == ["a.json: line 2: found a NUL character; expected a text file, not a binary one"]


def test_all_problems_are_collected_and_the_message_lists_ten():
    doc = _doc(anchors=[{"frame": 1000 + i, "label": "SR"} for i in range(15)], typical_frames={})
    with pytest.raises(AnchorFileError) as e:
        pj(doc)
    assert len(e.value.problems) == 15
    assert e.value.problems[14].location == "anchors[14].frame"
    lines = str(e.value).splitlines()
    assert lines[0] == "anchor file 'a.json' has 15 problems:"
    assert lines[1] == f"  a.json: anchors[0].frame: found 1000, past the end of the video; expected {RANGE}"
    assert len(lines) == 12 and lines[-1] == "  ... and 5 more"
    assert isinstance(e.value, ValueError)


def test_negative_n_frames_is_a_caller_error():
    with pytest.raises(ValueError, match="n_frames must be >= 0, got -1"):
        pj(_doc(), n_frames=-1)


# --- CSV ----------------------------------------------------------------------------------------


def test_csv_round_trip_with_the_writer():
    anchors = [Anchor(70, "AT"), Anchor(0, "SR"), Anchor(40, "TR")]
    imp = pc(anchors_to_csv(anchors))
    assert imp == AnchorImport("a.csv", None, [], sorted(anchors), None, [])


def test_csv_tolerates_blank_lines_spaces_crlf_header_case_and_integral_floats():
    text = "\r\nFrame , Label\r\n\r\n 0 , SR\r\n   \r\n5.0,TR\r\n\r\n"
    assert pc(text.encode()).anchors == [Anchor(0, "SR"), Anchor(5, "TR")]
    assert pc(codecs.BOM_UTF8 + b"frame,label\n3,AT\n").anchors == [Anchor(3, "AT")]
    assert pc('frame,label\n"7","SR"\n').anchors == [Anchor(7, "SR")]


def test_csv_header_only_is_an_empty_import():
    assert pc("frame,label\n").anchors == []


@pytest.mark.parametrize(
    "cell, message",
    [
        ("1.5", f"frame: found 1.5, not a whole number; expected {RANGE}"),
        ("-3", f"frame: found -3, a negative frame; expected {RANGE}"),
        ("100", f"frame: found 100, past the end of the video; expected {RANGE}"),
        ("9" * 25, f"frame: found 999999999999... (25 digits), past the end of the video; expected {RANGE}"),
        ("9" * 5000, f"frame: found inf; expected {RANGE}"),
        ("1e999", f"frame: found inf; expected {RANGE}"),
        ("1_000", f"frame: found '1_000', not a number; expected {RANGE}"),
        ("nan", f"frame: found 'nan', not a number; expected {RANGE}"),
        ("", f"frame: found '', not a number; expected {RANGE}"),
        ("twelve", f"frame: found 'twelve', not a number; expected {RANGE}"),
    ],
)
def test_csv_bad_frame_names_line_found_and_expected(cell, message):
    assert csv_problems(f"frame,label\n0,SR\n\n{cell},TR\n") == [f"a.csv: line 4: {message}"]


def test_csv_unknown_label_cannot_be_declared():
    assert csv_problems("frame,label\n0,XX\n1,tr\n") == [
        'a.csv: line 2: label: unknown label "XX" (a string); expected one of SR, TR, AT',
        "a.csv: line 3: label: unknown label \"tr\" (a string) (codes are case-sensitive: did you mean 'TR'?); expected one of SR, TR, AT",
    ]


def test_csv_duplicate_frame():
    assert csv_problems("frame,label\n4,SR\n9,TR\n4.0,AT\n") == [
        "a.csv: line 4: frame 4 already has an anchor on line 2; expected at most one anchor per frame"
    ]


def test_csv_wrong_number_of_columns():
    assert csv_problems("frame,label\n0,SR,extra\n1\n2,TR\n") == [
        "a.csv: line 2: found 3 columns; expected 2 (frame,label)",
        "a.csv: line 3: found 1 columns; expected 2 (frame,label)",
    ]


@pytest.mark.parametrize(
    "text, message",
    [
        ("frame;label\n0;SR\n", "line 1: found header 'frame;label'; expected the header frame,label (the file must be comma-separated)"),
        ("0,SR\n5,TR\n", "line 1: found header '0,SR'; expected the header frame,label"),
        ("\n\nlabel,frame\n", "line 3: found header 'label,frame'; expected the header frame,label"),
        ('""\n', "the file has no non-blank line; expected the header line frame,label"),
        ("", "the file is empty; expected the header line frame,label and one anchor per line"),
        (" \n\n", "the file is empty; expected the header line frame,label and one anchor per line"),
    ],
)
def test_csv_header_and_empty_file(text, message):
    assert csv_problems(text) == [f"a.csv: {message}"]


def test_csv_errors_collected_across_lines_and_malformed_quoting_stops_reading():
    problems = csv_problems('frame,label\n200,SR\n1,"S"R\n2,TR\n')
    assert problems == [
        f"a.csv: line 2: frame: found 200, past the end of the video; expected {RANGE}",
        "a.csv: line 3: malformed CSV (',' expected after '\"'); the rest of the file was not read",
    ]


def test_csv_non_utf8_names_line():
    assert csv_problems(b"frame,label\n0,SR\n1,\xe9\n") == [
        "a.csv: line 3: the byte at offset 19 (0xe9) is not valid UTF-8; expected UTF-8 text (re-save the file as UTF-8)"
    ]


# --- parse_anchor_file --------------------------------------------------------------------------


def test_parse_anchor_file_dispatches_on_extension_then_content(tmp_path):
    s = _anchor_set()
    kw = dict(n_frames=N, known_labels=KNOWN, fingerprint="abc123")
    (tmp_path / "a.JSON").write_text(anchor_set_to_json(s))
    (tmp_path / "a.csv").write_text(anchors_to_csv(s.anchors))
    (tmp_path / "json.txt").write_text("\n  " + anchor_set_to_json(s))
    (tmp_path / "csv").write_text(anchors_to_csv(s.anchors))
    assert parse_anchor_file(tmp_path / "a.JSON", **kw).to_anchor_set() == s
    assert parse_anchor_file(tmp_path / "json.txt", **kw).to_anchor_set() == s
    for name in ("a.csv", "csv"):
        imp = parse_anchor_file(str(tmp_path / name), **kw)
        assert (imp.anchors, imp.video, imp.source) == (s.anchors, None, str(tmp_path / name))
    (tmp_path / "bad.csv").write_text(anchor_set_to_json(s))
    with pytest.raises(AnchorFileError, match=r"bad.csv: line 1: found header '\{'; expected the header frame,label"):
        parse_anchor_file(tmp_path / "bad.csv", **kw)


def test_parse_anchor_file_unreadable_or_too_big(tmp_path, monkeypatch):
    kw = dict(n_frames=N, known_labels=KNOWN)
    missing = tmp_path / "nope.json"
    with pytest.raises(AnchorFileError) as e:
        parse_anchor_file(missing, **kw)
    assert [str(p) for p in e.value.problems] == [f"{missing}: cannot read the file: No such file or directory"]
    with pytest.raises(AnchorFileError, match="cannot read the file: Is a directory"):
        parse_anchor_file(tmp_path, **kw)
    big = tmp_path / "big.json"
    big.write_text(" " * 2000)
    monkeypatch.setattr(scenemark, "MAX_ANCHOR_FILE_BYTES", 1024)
    with pytest.raises(AnchorFileError) as e:
        parse_anchor_file(big, **kw)
    assert str(e.value.problems[0]) == f"{big}: the file is 2000 bytes; expected an anchor file of at most 1024 bytes (is it the video?)"


# --- properties ---------------------------------------------------------------------------------

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8) | st.sampled_from(["SR", "TR", "RB", "scenemark.anchors"]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.sampled_from(["frame", "label", "code", "name", "color", "x"]) | st.text(max_size=4), inner, max_size=4),
    max_leaves=12,
)
field_values = {
    "format": st.just("scenemark.anchors") | json_values,
    "version": st.just(1) | json_values,
    "video": st.fixed_dictionaries({"name": json_values, "frames": st.just(N) | json_values, "fps": json_values}) | json_values,
    "categories": st.lists(st.fixed_dictionaries({"code": st.sampled_from(["RB", "SR", "1x"]) | json_values, "name": json_values, "color": st.just("#aabbcc") | json_values}), max_size=3) | json_values,
    "anchors": st.lists(st.fixed_dictionaries({"frame": st.integers(-5, 120) | json_values, "label": st.sampled_from(["SR", "TR", "RB", "XX"]) | json_values}), max_size=5) | json_values,
    "typical_frames": st.dictionaries(st.sampled_from(["SR", "RB", "XX"]) | st.text(max_size=3), st.integers(-5, 120) | json_values, max_size=3) | json_values,
}
# Mostly well-formed documents with junk in places (reach the deep checks), plus anything at all.
documents = (
    st.fixed_dictionaries(
        {"format": st.just("scenemark.anchors"), "version": st.just(1), "anchors": field_values["anchors"]},
        optional={k: v for k, v in field_values.items() if k not in ("format", "version", "anchors")},
    )
    | st.fixed_dictionaries({}, optional=field_values)
    | json_values
)


def _json_parse_or_file_error(data) -> None:
    try:
        result = pj(data)
    except AnchorFileError as e:
        assert e.problems and all(p.source == "a.json" for p in e.problems)
        return
    assert all(0 <= a.frame < N for a in result.anchors)
    assert len({a.frame for a in result.anchors}) == len(result.anchors)


@FUZZ
@given(st.binary(max_size=200))
def test_random_bytes_only_ever_raise_anchor_file_error(data):
    _json_parse_or_file_error(data)
    try:
        pc(data)
    except AnchorFileError as e:
        assert e.problems


@FUZZ
@given(documents)
def test_random_structured_json_only_ever_raises_anchor_file_error(doc):
    _json_parse_or_file_error(json.dumps(doc))


@FUZZ
@given(st.text(alphabet='frameLbl,"\n\r \t.-+e0123456789SRTAX;', max_size=60))
def test_random_csv_text_only_ever_raises_anchor_file_error(text):
    try:
        pc("frame,label\n" + text)
    except AnchorFileError as e:
        assert e.problems


@FUZZ
@given(st.dictionaries(st.integers(0, N - 1), st.sampled_from(KNOWN), max_size=20))
def test_any_valid_anchor_set_round_trips_through_json_and_csv(labels_by_frame):
    s = _anchor_set()
    s.anchors = [Anchor(f, lab) for f, lab in sorted(labels_by_frame.items())]
    assert pj(anchor_set_to_json(s), fingerprint="abc123").to_anchor_set() == s
    assert pc(anchors_to_csv(s.anchors)).anchors == s.anchors
