"""The browser annotator without a browser: a real viser server in-process, every handler driven
through its viser handle (``handle.value = x`` fires the callbacks), checked in the store and in
what the page shows (image bytes, slider, markdown, timeline pixels). Also the pure parts:
timeline geometry, the frame-time text and the render loop's "latest request wins" and real-clock
playback."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import msgspec
import numpy as np
import pytest
import viser
from viser import _messages
from websockets.sync.client import connect

from annotator.core.anchors import Anchor
from annotator.formats.problems import AnchorFileError
from annotator.formats.scenemark import anchor_set_to_json, anchors_to_csv, parse_anchor_file
from server.cli import anchor_set_of
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from server.web import timeline
from server.web.app import AnnotatorApp
from server.web.gui import fire_command, fire_upload, handle_id, jpeg_of, slider_marks_of
from server.web.player import PlaybackClock, PlayerError, RenderLoop, format_frame_time
from server.web.session import READY_TEXT, ClientSession
from server.web.transfer_panel import MAX_UPLOAD_BYTES
from store import open_store
from tests.test_video import read_barcode, write_barcode_video

N = 60  # frames in the clip, 30 fps: frame k shows the barcode of k
SR, TR, AT = (59, 130, 246), (245, 158, 11), (239, 68, 68)  # the default category colours


# ----------------------------------------------------------------------------- fixtures and helpers


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    return write_barcode_video(tmp_path_factory.mktemp("clip") / "clip.mp4", N)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")  # one cache folder for every test: decoded once


@pytest.fixture
def app(clip, data_root, request):
    data = DataDir(data_root / f"{request.node.name}.db")
    store = open_store(data.db)
    result = ingest(store, data, clip)
    annotator = AnnotatorApp.start(store, data, result.video, result.cache, port=0, per_client=False, poll_interval_s=0.1)
    yield annotator
    annotator.close()
    store.close()


@pytest.fixture
def page(app) -> ClientSession:
    session = app.open_session(app.server.gui, None)
    assert session.wait_shown()
    return session


def shown_barcode(session: ClientSession) -> int:
    """The frame index the player image shows, read from the JPEG bytes sent to viser."""
    jpeg = jpeg_of(session.player.image)
    return read_barcode(cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))


def settle(session: ClientSession) -> None:
    assert session.wait_listeners()


def press(session: ClientSession, command: str) -> None:
    """A hotkey: fire the command's trigger callbacks as viser would."""
    fire_command(session.commands[command])
    settle(session)


def click(session: ClientSession, label: str) -> None:
    session.buttons[label].value = True
    settle(session)


def group(session: ClientSession, name: str, option: str) -> None:
    """Click ``option`` of a button group: the player's "seek", or the anchor panel's "drop", "nav", "history"."""
    handle = session.player.seek if name == "seek" else getattr(session.panels["anchors"].handles, name)
    handle.value = option  # a button group fires on every assignment
    settle(session)


def upload(session: ClientSession, name: str, content: bytes) -> None:
    """What viser does when a file arrives: set the value, call the upload callbacks."""
    fire_upload(session.panels["transfer"].handles.upload, name, content)


def anchors(app: AnnotatorApp) -> list[tuple[int, str]]:
    return [(a.frame, a.label) for a in app.store.anchors(app.video.id)]


def drop_at(session: ClientSession, frame: int, code: str) -> None:
    session.player.slider.value = frame
    settle(session)
    group(session, "drop", code)


# ----------------------------------------------------------------------------- player


def test_page_is_ready_with_frame_zero(page, app) -> None:
    assert page.status.startswith(READY_TEXT)
    assert jpeg_of(page.player.image) == app.cache.display_jpeg(0)  # the cached bytes, not re-encoded
    assert (shown_barcode(page), page.player.slider.value, page.player.frame_box.value) == (0, 0, 0)
    assert page.player.time.content == "frame 0 · 00:00.00"
    assert (page.player.slider.min, page.player.slider.max) == (0, N - 1)


def test_slider_box_and_seek_buttons_show_exact_frames(page) -> None:
    page.player.slider.value = 17
    settle(page)
    assert (page.shown_frame, shown_barcode(page), page.player.frame_box.value) == (17, 17, 17)
    assert page.player.time.content == "frame 17 · 00:00.57"
    page.player.frame_box.value = 40
    settle(page)
    assert (shown_barcode(page), page.player.slider.value) == (40, 40)
    seen = []
    for option in ("-10", "+1", "Start", "End", "-1", "+10", "-10"):
        group(page, "seek", option)
        seen.append(shown_barcode(page))
    assert seen == [30, 31, 0, 59, 58, 59, 49]


def test_frame_outside_the_video_is_refused(page) -> None:
    page.attempt(lambda: page.seek(N))
    assert "frame 60: expected 0..59" in page.status and "Not done" in page.player.status.content
    assert page.shown_frame == 0


def test_hotkeys_step_and_jump(page) -> None:
    seen = []
    for command in ("Forward 1 frame", "Forward 10 frames", "Forward 10 frames (O)", "Back 1 frame",
                    "Back 10 frames", "Back 10 frames (U)", "Last frame", "Forward 1 frame", "First frame", "Back 1 frame"):
        press(page, command)
        seen.append(shown_barcode(page))
    assert seen == [1, 11, 21, 20, 10, 0, 59, 59, 0, 0]
    keys = {label: (c.hotkey, c.modifier) for label, c in page.commands.items()}
    assert keys["Play / pause"] == ("space", None) and keys["Back 10 frames"] == ("J", "shift")
    assert keys["Drop anchor with category 3"] == ("3", None) and keys["Undo"] == ("Z", None)
    camera_keys = {"W", "A", "S", "D", "Q", "E", "arrowup", "arrowdown", "arrowleft", "arrowright"}
    assert not camera_keys & {hotkey for hotkey, _ in keys.values()}


def test_r_and_t_nudge_the_anchor_at_or_before_the_frame_one_undo_step_each(page, app) -> None:
    drop_at(page, 10, "SR")
    drop_at(page, 20, "TR")
    page.player.slider.value = 22
    settle(page)
    press(page, "Nudge anchor 1 frame earlier")
    assert anchors(app) == [(10, "SR"), (19, "TR")] and page.frame == 19  # the cursor follows the anchor
    press(page, "Nudge anchor 10 frames earlier")
    assert anchors(app) == [(10, "SR"), (11, "TR")]  # stopped short of its neighbour at 10
    press(page, "Nudge anchor 1 frame earlier")
    assert page.status == "the anchor at frame 11 cannot move earlier: the anchor at frame 10 is next to it"
    press(page, "Nudge anchor 10 frames later")
    assert anchors(app) == [(10, "SR"), (21, "TR")]
    press(page, "Undo")
    assert anchors(app) == [(10, "SR"), (11, "TR")]  # each nudge one undo step
    keys = {label: (c.hotkey, c.modifier) for label, c in page.commands.items()}
    assert keys["Nudge anchor 1 frame later"] == ("T", None) and keys["Nudge anchor 10 frames earlier"] == ("R", "shift")
    press(page, "Snap anchor to the run's change")
    assert page.status == "snapping needs a run's labels of this video: train one, or label this video with one"
    run = app.store.create_run(app.video.id, "fast", {})
    labels = [0] * 14 + [1] * (page.n_frames - 14)  # the run's change at 14, the anchor at 11
    app.store.put_predictions(run.id, app.video.id, labels, [[0.0, 0.0]] * page.n_frames, codes=["SR", "TR"])
    page.set_review_run(app.store.get_run(run.id))
    page.player.slider.value = 12
    settle(page)
    press(page, "Snap anchor to the run's change")
    assert anchors(app) == [(10, "SR"), (14, "TR")] and page.frame == 14


def test_play_pause_follows_the_clock_and_stops_at_the_end(page) -> None:
    page.player.slider.value = 45
    settle(page)
    click(page, "Play / pause")
    assert page.playing
    deadline = time.monotonic() + 3.0
    while page.playing and time.monotonic() < deadline:
        time.sleep(0.02)
    # 14 frames at 30 fps: ~0.47 s; it stops by itself on the last frame.
    assert not page.playing and page.shown_frame == N - 1 and shown_barcode(page) == N - 1
    assert page.player.slider.value == N - 1 and "last frame" in page.status
    page.player.speed.value = "4x"
    assert page.speed == 4.0
    click(page, "Play / pause")  # at the end: plays again from the start
    time.sleep(0.1)
    click(page, "Play / pause")
    paused_at = page.shown_frame
    assert not page.playing and 0 < paused_at < N - 1 and page.frame == paused_at
    assert page.status == f"paused at frame {paused_at}"


# ----------------------------------------------------------------------------- anchors


def test_drop_by_button_and_digit_relabel_in_place(page, app) -> None:
    drop_at(page, 5, "SR")
    press(page, "Forward 10 frames")
    press(page, "Drop anchor with category 2")
    assert anchors(app) == [(5, "SR"), (15, "TR")]
    assert page.status == "anchored frame 15 as TR"
    press(page, "Drop anchor with category 3")  # same frame: relabels
    assert anchors(app) == [(5, "SR"), (15, "AT")] and page.status == "relabelled frame 15 as AT"
    assert page.panels["anchors"].handles.anchor.value == "15 · AT"
    assert page.panels["anchors"].handles.anchor.options == ("5 · SR", "15 · AT")
    press(page, "Drop anchor with category 9")
    assert "key 9: expected 1..3" in page.status and anchors(app) == [(5, "SR"), (15, "AT")]


def test_anchor_table_flags_repeated_labels(page, app) -> None:
    for frame, code in ((0, "SR"), (30, "SR"), (45, "TR")):
        drop_at(page, frame, code)
    assert page.panels["anchors"].handles.anchor_table.content.splitlines() == [
        "| # | frame | time | label | note |",
        "|---|---|---|---|---|",
        "| 1 | 0 | 00:00.00 | SR straight road |  |",
        "| 2 | 30 | 00:01.00 | SR straight road | same label as previous |",
        "| 3 | 45 | 00:01.50 | TR turn road |  |",
    ]


def test_timeline_strip_shows_segments_ticks_flag_and_cursor(page, app) -> None:
    drop_at(page, 12, "SR")
    drop_at(page, 30, "SR")
    drop_at(page, 45, "AT")
    strip = page.player.timeline.image
    assert strip.shape == (timeline.DEFAULT_HEIGHT, timeline.DEFAULT_WIDTH, 3)
    col = lambda frame: timeline.frame_column(frame, N)  # noqa: E731
    assert tuple(strip[5, col(5)]) == timeline.NO_LABEL_RGB  # before the first anchor
    assert tuple(strip[5, col(20)]) == SR and tuple(strip[5, col(55)]) == AT
    assert tuple(strip[5, col(12)]) == timeline.TICK_RGB
    marks = slider_marks_of(page.player.slider)
    assert marks == [(0.0, "0"), (12.0, None), (30.0, None), (45.0, None), (59.0, "59")]
    assert tuple(strip[-1, col(30) + 2]) == timeline.FLAG_RGB  # 30 repeats SR: flagged
    assert tuple(strip[-1, col(12) + 2]) == SR  # 12 is not
    # The cursor sits on the current frame (45) and moves with it.
    assert tuple(strip[5, col(45)]) == timeline.CURSOR_CORE_RGB
    assert tuple(strip[5, col(45) - 1]) == timeline.CURSOR_EDGE_RGB
    press(page, "First frame")
    strip = page.player.timeline.image
    assert tuple(strip[5, 0]) == timeline.CURSOR_CORE_RGB and tuple(strip[5, col(45) + 3]) == AT


def test_zoom_narrows_the_strips_and_the_frame_slider_and_follows_the_cursor(page, app) -> None:
    drop_at(page, 12, "SR")
    drop_at(page, 30, "AT")  # the cursor is at 30
    press(page, "Zoom in")  # 59 frames -> 30, the cursor keeps its place on the strip
    assert page.view == (15, 45)
    assert (page.player.slider.min, page.player.slider.max, page.player.zoom.value) == (15, 45, (15, 45))
    assert slider_marks_of(page.player.slider) == [(15.0, "15"), (30.0, None), (45.0, "45")]
    strip = page.player.timeline.image
    col = lambda frame: timeline.frame_column(frame, N, view=(15, 45))  # noqa: E731
    assert tuple(strip[5, 0]) == SR and tuple(strip[5, col(30)]) == timeline.CURSOR_CORE_RGB
    assert tuple(strip[5, col(30) + 40]) == AT  # 33 columns a frame now: the frames past 30
    press(page, "Zoom in")  # 15 frames is under the narrowest view: widened to 20
    assert page.view[1] - page.view[0] == 19 and timeline.in_view(30, page.view)
    # A seek outside the view pans it (same span), the frame a tenth of the way in.
    page.seek(55)
    settle(page)
    assert page.view == (40, 59) and page.player.slider.value == 55
    # The Zoom range, moved by the browser: the current frame moves into the new view.
    page.player.zoom.value = (0, 29)
    settle(page)
    assert page.view == (0, 29) and page.frame == 29 and shown_barcode(page) == 29
    press(page, "Whole video")
    assert page.view == (0, N - 1) and page.player.slider.max == N - 1 and page.player.zoom.value == (0, N - 1)
    press(page, "Zoom out")
    assert page.view == (0, N - 1)  # never wider than the video


def test_every_key_the_page_answers_is_in_the_keyboard_help(page) -> None:
    import re

    from server.web.app import HELP_MARKDOWN

    rows = [line for line in HELP_MARKDOWN.splitlines() if line.startswith("| ") and "---" not in line]
    assert {"Accept suggested anchor", "Zoom in", "Next in the doubt queue", "Snap anchor to the run's change"} <= set(page.commands)
    for label, command in page.commands.items():
        key = command.hotkey
        token = "1 … 9" if key.isdigit() and key != "0" else key if len(key) == 1 else key.capitalize()
        found = [r for r in rows if re.search(rf"(^|[^\w]){re.escape(token)}([^\w]|$)", r.split("|")[1])]
        assert found, f"{label!r} ({key}) is not in the Keyboard help"
        if command.modifier == "shift":
            assert any("Shift" in r.split("|")[1] for r in found), f"{label!r} (Shift+{key}) is not in the Keyboard help"


def test_speed_keys_step_through_the_speeds(page) -> None:
    press(page, "Faster playback")
    assert page.speed == 2.0 and page.player.speed.value == "2x"
    for _ in range(4):
        press(page, "Slower playback")
    assert page.speed == 0.25


def test_select_go_move_relabel_delete(page, app) -> None:
    drop_at(page, 10, "SR")
    drop_at(page, 40, "TR")
    page.panels["anchors"].handles.anchor.value = "10 · SR"
    click(page, "Go to anchor")
    assert shown_barcode(page) == 10
    page.player.slider.value = 20
    settle(page)
    click(page, "Move anchor here")
    assert anchors(app) == [(20, "SR"), (40, "TR")] and page.panels["anchors"].handles.anchor.value == "20 · SR"
    page.panels["anchors"].handles.category.value = "AT"
    click(page, "Relabel anchor")
    assert anchors(app) == [(20, "AT"), (40, "TR")]
    page.panels["anchors"].handles.anchor.value = "40 · TR"
    click(page, "Delete anchor")
    assert anchors(app) == [(20, "AT")] and page.status == "deleted the anchor at frame 40 (TR)"
    click(page, "Delete anchor")  # the list moved on to the remaining anchor
    assert anchors(app) == [] and page.panels["anchors"].handles.anchor.options == ("(no anchors)",)
    click(page, "Go to anchor")
    assert "no anchor selected" in page.status


def test_move_onto_an_anchor_is_refused_and_changes_nothing(page, app) -> None:
    drop_at(page, 10, "SR")
    drop_at(page, 40, "TR")
    revision = app.store.anchor_revision(app.video.id)
    page.panels["anchors"].handles.anchor.value = "10 · SR"
    click(page, "Move anchor here")  # the current frame, 40, has an anchor
    assert "to_frame 40" in page.status and "already has an anchor (TR)" in page.status
    assert "**Not done:**" in page.player.status.content
    assert anchors(app) == [(10, "SR"), (40, "TR")] and app.store.anchor_revision(app.video.id) == revision


def test_next_previous_and_delete_at_or_before(page, app) -> None:
    for frame in (10, 30, 50):
        drop_at(page, frame, "SR")
    press(page, "First frame")
    seen = []
    for command in ("Next anchor", "Next anchor", "Next anchor", "Previous anchor"):
        press(page, command)
        seen.append(shown_barcode(page))
    assert seen == [10, 30, 50, 30] and page.panels["anchors"].handles.anchor.value == "30 · SR"
    press(page, "Next anchor")
    press(page, "Next anchor")
    assert "no anchor after frame 50" in page.status
    page.player.slider.value = 45
    settle(page)
    press(page, "Delete anchor at or before this frame")
    assert anchors(app) == [(10, "SR"), (50, "SR")]
    group(page, "nav", "Delete at or before")
    assert anchors(app) == [(50, "SR")]
    group(page, "nav", "Delete at or before")
    assert "no anchor at or before frame 45" in page.status and anchors(app) == [(50, "SR")]


def test_undo_redo_by_button_and_key_with_counts(page, app) -> None:
    drop_at(page, 10, "SR")
    drop_at(page, 20, "TR")
    assert page.panels["anchors"].handles.undo_counts.content == "Undo: 2 · Redo: 0"
    group(page, "history", "Undo")
    assert anchors(app) == [(10, "SR")] and page.panels["anchors"].handles.undo_counts.content == "Undo: 1 · Redo: 1"
    press(page, "Undo")
    press(page, "Redo")
    assert anchors(app) == [(10, "SR")] and page.panels["anchors"].handles.undo_counts.content == "Undo: 1 · Redo: 1"
    group(page, "history", "Redo")
    assert anchors(app) == [(10, "SR"), (20, "TR")] and page.status.startswith("redid add")
    press(page, "Redo")
    assert page.status == "nothing to redo"


# ----------------------------------------------------------------------------- typical frames, categories


def test_typical_frame_and_thumbnail(page, app) -> None:
    page.player.slider.value = 33
    settle(page)
    page.panels["anchors"].handles.category.value = "TR"
    click(page, "Use this frame as typical")
    assert app.store.typical_frames(app.video.id) == {"TR": 33}
    expected = cv2.resize(app.cache.display_frame(33), (160, 90), interpolation=cv2.INTER_AREA)
    assert np.array_equal(page.panels["anchors"].thumbnails["TR"].image, expected)
    assert page.panels["anchors"].thumbnail_texts["TR"].content == "**TR** turn road: frame 33"
    assert page.panels["anchors"].thumbnail_texts["SR"].content == "**SR** straight road: no typical frame"
    assert "| 2 | TR | turn road | #f59e0b | 33 |" in page.panels["anchors"].handles.categories_table.content
    click(page, "Clear typical")
    assert app.store.typical_frames(app.video.id) == {}
    assert page.panels["anchors"].thumbnails["TR"].image.max() == 48
    click(page, "Clear typical")
    assert page.status == "category TR has no typical frame to clear"


def test_add_rename_recolour_categories(page, app) -> None:
    h = page.panels["anchors"].handles
    h.code.value, h.name.value, h.colour.value = "PK", "parking", (16, 185, 129)
    click(page, "Add category")
    assert [c.code for c in app.store.categories()] == ["SR", "TR", "AT", "PK"]
    assert h.drop.options == ("SR", "TR", "AT", "PK") and h.category.options == ("SR", "TR", "AT", "PK")
    assert page.commands["Drop anchor with category 4"].description == "PK parking"
    press(page, "Drop anchor with category 4")
    assert anchors(app) == [(0, "PK")]
    click(page, "Add category")  # the same code again
    assert "category code 'PK' already exists" in page.status
    h.name.value = "car park"
    click(page, "Rename category")
    h.colour.value = (1, 2, 3)
    click(page, "Recolour category")
    assert app.store.categories()[3].name == "car park" and app.store.categories()[3].color == "#010203"
    assert tuple(page.player.timeline.image[5, 500]) == (1, 2, 3)
    h.code.value = "9bad"
    click(page, "Add category")
    assert "category code '9bad'" in page.status and len(app.store.categories()) == 4


# ----------------------------------------------------------------------------- import / export


def test_downloads_are_the_cli_exports(page, app) -> None:
    drop_at(page, 3, "SR")
    drop_at(page, 30, "TR")
    click(page, "Download JSON")
    name, content = page.last_download
    assert name == "clip.anchors.json"
    assert content.decode() == anchor_set_to_json(anchor_set_of(app.store, app.video))
    click(page, "Download CSV")
    assert page.last_download == ("clip.anchors.csv", b"frame,label\n3,SR\n30,TR\n")
    assert anchors_to_csv(app.store.anchors(app.video.id)).encode() == page.last_download[1]


def test_upload_replaces_anchors_as_one_undo_step(page, app) -> None:
    drop_at(page, 3, "SR")
    upload(page, "new.csv", b"frame,label\n0,TR\n25,AT\n")
    assert anchors(app) == [(0, "TR"), (25, "AT")] and page.status == "imported 2 anchors from new.csv (scenemark-csv)"
    assert page.panels["anchors"].handles.anchor.options == ("0 · TR", "25 · AT")
    press(page, "Undo")
    assert anchors(app) == [(3, "SR")]


def test_bad_upload_shows_the_cli_error_and_changes_nothing(page, app, tmp_path) -> None:
    drop_at(page, 3, "SR")
    revision = app.store.anchor_revision(app.video.id)
    bad = b"frame,label\n5,XX\n99,SR\n"
    upload(page, "bad.csv", bad)
    (tmp_path / "bad.csv").write_bytes(bad)
    with pytest.raises(AnchorFileError) as cli_error:
        parse_anchor_file(tmp_path / "bad.csv", n_frames=N, known_labels=["SR", "TR", "AT"], fingerprint=app.video.fingerprint)
    assert page.status == str(cli_error.value).replace(str(tmp_path / "bad.csv"), "bad.csv")
    assert 'line 2: label: unknown label "XX"' in page.status and "line 3: frame: found 99, past the end" in page.status
    assert anchors(app) == [(3, "SR")] and app.store.anchor_revision(app.video.id) == revision
    upload(page, "huge.json", b" " * (MAX_UPLOAD_BYTES + 1))
    assert f"the file is {MAX_UPLOAD_BYTES + 1} bytes; expected an anchor file of at most {MAX_UPLOAD_BYTES}" in page.status
    assert anchors(app) == [(3, "SR")]


# ----------------------------------------------------------------------------- several browsers


def test_changes_reach_every_browser(app, page) -> None:
    other = app.open_session(app.server.gui, None)
    settle(other)
    drop_at(page, 8, "TR")
    assert other.panels["anchors"].handles.anchor_table.content == page.panels["anchors"].handles.anchor_table.content
    assert "| 1 | 8 | 00:00.27 | TR turn road |  |" in other.panels["anchors"].handles.anchor_table.content
    assert other.shown_frame == 0  # each browser keeps its own frame
    # A write from another process (another connection to the same file) arrives by the poll.
    with open_store(app.store.path) as cli_store:
        cli_store.set_anchor(app.video.id, 50, "AT", "cli")
    deadline = time.monotonic() + 1.0
    while "| 50 |" not in other.panels["anchors"].handles.anchor_table.content and time.monotonic() < deadline:
        time.sleep(0.02)
    assert "| 2 | 50 | 00:01.67 | AT alerting traffic |  |" in other.panels["anchors"].handles.anchor_table.content
    assert page.panels["anchors"].handles.anchor.options == ("8 · TR", "50 · AT")


def connect_browser(app: AnnotatorApp):
    """A minimal browser stand-in: a websocket that drains what it is sent and sends the first
    camera message (viser registers a client, and calls on_client_connect, only after that)."""
    socket = connect(f"ws://127.0.0.1:{app.server.get_port()}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)

    def drain() -> None:
        try:
            while True:
                socket.recv()
        except Exception:  # closed: the test is over
            return

    threading.Thread(target=drain, daemon=True).start()
    camera = _messages.ViewerCameraMessage((1.0, 0, 0, 0), (0, 0, 1.0), 1.0, 0.01, 100.0, 720, 1280, (0, 0, 0), (0, 0, 1.0))
    socket.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
    return socket


def wait_for(condition, timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_each_connected_browser_gets_its_own_session(clip, data_root) -> None:
    data = DataDir(data_root / "websocket.db")
    with open_store(data.db) as store:
        result = ingest(store, data, clip)
        app = AnnotatorApp.start(store, data, result.video, result.cache, port=0)
        try:
            first, second = connect_browser(app), connect_browser(app)
            assert wait_for(lambda: len(app.sessions) == 2)
            one, two = (app.sessions[key] for key in sorted(app.sessions))  # by client id: connection order
            assert one.client is not None and one.gui is one.client.gui and one.status.startswith(READY_TEXT)
            # A slider message from the browser, as viser delivers it: the frame goes out to that browser only.
            update = _messages.GuiUpdateMessage(handle_id(one.player.slider), {"value": 25})
            first.send(msgspec.msgpack.encode(update.as_serializable_dict()))
            assert wait_for(lambda: one.shown_frame == 25)
            assert two.shown_frame == 0 and shown_barcode(one) == 25
            # A fast drag: the newest value wins, and the server never writes an older frame back
            # into the slider being dragged (that would lose the newer request).
            for frame in (3, 41, 7, 58, 12, 33, 49, 2, 30, 44):
                update = _messages.GuiUpdateMessage(handle_id(one.player.slider), {"value": frame})
                first.send(msgspec.msgpack.encode(update.as_serializable_dict()))
            assert wait_for(lambda: one.shown_frame == 44 and one.player.slider.value == 44)
            assert one.wait_shown() and shown_barcode(one) == 44 and one.frame == 44
            two.panels["anchors"].handles.drop.value = "AT"
            assert two.wait_listeners() and one.panels["anchors"].handles.anchor.options == ("0 · AT",)
            first.close()
            assert wait_for(lambda: len(app.sessions) == 1) and one.loop._stopped
        finally:
            second.close()
            app.close()


# ----------------------------------------------------------------------------- pure parts


def test_timeline_geometry_is_exact() -> None:
    assert timeline.column_frames(5, 9).tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4]
    assert [timeline.frame_column(k, 5, 9) for k in range(5)] == [0, 2, 4, 6, 8]
    assert [timeline.frame_column(k, 3, 10) for k in range(3)] == [0, 5, 9]  # 4.5 rounds up
    strip = timeline.render_static([Anchor(2, "A"), Anchor(3, "A")], 5, {"A": "#0000ff"}, width=9, height=8)
    blue, grey, tick, flag = (0, 0, 255), timeline.NO_LABEL_RGB, timeline.TICK_RGB, timeline.FLAG_RGB
    assert [tuple(p) for p in strip[0]] == [grey] * 4 + [tick, blue, tick, blue, blue]
    # Frame 3 repeats label A: a white mark 5 columns wide on the bottom 6 rows.
    assert [tuple(p) for p in strip[1]] == [tuple(p) for p in strip[0]]
    assert [tuple(p) for p in strip[2]] == [grey] * 4 + [flag] * 5
    assert [tuple(p) for p in strip[7]] == [grey] * 4 + [flag] * 5
    with pytest.raises(timeline.TimelineError, match="anchor at frame 7: expected 0..4"):
        timeline.render_static([Anchor(7, "A")], 5, {}, width=9, height=6)


def test_timeline_geometry_of_a_zoomed_view_is_exact() -> None:
    view = (5, 10)
    assert timeline.column_frames(11, 6, view).tolist() == [5, 6, 7, 8, 9, 10]
    assert timeline.column_frames(11, 11, view).tolist() == [5, 5, 6, 6, 7, 7, 8, 8, 9, 9, 10]
    assert [timeline.frame_column(k, 11, 11, view) for k in range(5, 11)] == [0, 2, 4, 6, 8, 10]
    with pytest.raises(timeline.TimelineError, match="frame 4: outside the view 5..10"):
        timeline.frame_column(4, 11, 11, view)
    with pytest.raises(timeline.TimelineError, match="view 5..11: expected frames 0 <= first <= last <= 10"):
        timeline.column_frames(11, 6, (5, 11))
    blue, red, grey = (0, 0, 255), (255, 0, 0), timeline.NO_LABEL_RGB
    tick, ghost = timeline.TICK_RGB, timeline.GHOST_RGB
    strip = timeline.render_static([Anchor(2, "A"), Anchor(7, "B")], 11, {"A": "#0000ff", "B": "#ff0000"}, width=6,
                                   height=8, view=view, ghosts=[(10, "add"), (7, "check"), (1, "add")])
    # Frames 5..10, one a column: A until 7, B from it; the anchor at 2 and the ghost at 1 are out of view.
    assert [tuple(p) for p in strip[7]] == [blue, blue, tick, red, red, red]
    # The suggested anchor at 10: a dotted tick (even rows); the anchor at 7 a run sees no change at:
    # a cap over its top 6 rows, 5 columns wide.
    assert [tuple(strip[r, 5]) for r in range(8)] == [ghost, red] * 4
    assert [tuple(p) for p in strip[1]] == [ghost] * 5 + [red]
    assert [tuple(p) for p in strip[6]] == [blue, blue, tick, red, red, ghost]
    cursor = timeline.draw_cursor(strip, 8, 11, view)
    assert tuple(cursor[7, 3]) == timeline.CURSOR_CORE_RGB
    assert np.array_equal(timeline.draw_cursor(strip, 3, 11, view), strip)  # out of view: no cursor
    with pytest.raises(timeline.TimelineError, match="suggested anchor kind 'move'"):
        timeline.render_static([], 11, {}, width=6, height=8, ghosts=[(3, "move")])


def test_frame_time_text() -> None:
    assert format_frame_time(45, 30) == "frame 45 · 00:01.50"
    assert format_frame_time(1799, 30) == "frame 1799 · 00:59.97"
    assert format_frame_time(1800 * 61 + 3, 30) == "frame 109803 · 61:00.10"
    assert format_frame_time(7, 29.97) == "frame 7 · 00:00.23"
    with pytest.raises(PlayerError):
        format_frame_time(1, 0)


def test_playback_clock() -> None:
    clock = PlaybackClock(start_frame=10, start_time=100.0, fps=30.0, speed=2.0, n_frames=100)
    assert [clock.frame_at(t) for t in (99.0, 100.0, 100.5, 101.0, 200.0)] == [10, 10, 40, 70, 99]
    assert clock.time_of(40) == 100.5


def test_render_loop_latest_request_wins() -> None:
    gate, shown = threading.Event(), []

    def show(frame: int) -> None:
        shown.append(frame)
        if frame == 1:
            gate.wait(2.0)

    loop = RenderLoop(show, n_frames=100, fps=30).start()
    loop.request(1)
    deadline = time.monotonic() + 2.0
    while not shown and time.monotonic() < deadline:
        time.sleep(0.005)
    for frame in (2, 3, 4):
        loop.request(frame)
    gate.set()
    assert loop.wait_idle()
    loop.stop()
    assert shown == [1, 4] and (loop.stats.requests, loop.stats.coalesced, loop.stats.shown) == (4, 2, 2)


def test_render_loop_playback_skips_frames_instead_of_stretching_time() -> None:
    now = [0.0]
    shown: list[int] = []
    ended = threading.Event()

    def show(frame: int) -> None:
        shown.append(frame)
        now[0] += 5 / 128  # each frame takes 2.5 frame periods at 64 fps (exact in binary)

    loop = RenderLoop(show, n_frames=20, fps=64, clock=lambda: now[0], on_stop=lambda _: ended.set()).start()
    loop.play(0, 1.0)
    assert ended.wait(2.0)
    loop.stop()
    assert shown == [0, 2, 5, 7, 10, 12, 15, 17, 19]
    assert (loop.stats.shown, loop.stats.skipped, loop.playing) == (9, 11, False)


@pytest.mark.parametrize("tool", ["Label Studio (TimelineLabels JSON)", "CVAT (tags JSON)", "VIA 3 (temporal segments CSV)"])
def test_other_tools_formats_download_and_upload_back(app, page, tool) -> None:
    drop_at(page, 0, "SR")
    drop_at(page, 20, "TR")
    drop_at(page, 41, "AT")
    page.panels["transfer"].handles.other_tool.value = tool
    page.buttons["Download for the other tool"].value = True
    name, content = page.last_download
    assert name.startswith("clip.anchors.") and content
    want = app.store.anchors(app.video.id)
    press(page, "Undo")  # change the anchors, then bring them back from the file
    upload(page, name, content)
    assert app.store.anchors(app.video.id) == want
    assert "imported 3 anchors" in page.status
