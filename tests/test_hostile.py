"""Hostile input, through the login proxy and straight to viser: malformed, truncated, oversized and
out-of-order websocket messages, and GUI values no page would send (frames out of range, unknown
labels, huge strings, wrong types, uploads over the limit or lying about their size).

Whatever arrives, the server stays up, another browser's page keeps working (its next edit is
acknowledged), and the store holds exactly what it held plus that one edit: every refused message
changed nothing. An upload over the limit is dropped as it starts, before its parts are buffered.
"""

from __future__ import annotations

import sqlite3
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import msgspec
import pytest
from websockets.exceptions import ConnectionClosed

from server.runs.ingest import ingest
from server.runs.paths import DataDir
from server.web.app import AnnotatorApp
from server.web.transfer_panel import MAX_UPLOAD_BYTES
from store import open_store
from tests.sharing import WireClient, encode, load, shared_server, update_message
from tests.test_video import write_barcode_video
from tests.waiting import wait_for

N = 60
MARKDOWN = load.MARKDOWN


@contextmanager
def served(kind: str, tmp_path: Path) -> Iterator[tuple[AnnotatorApp, str, str | None, str | None]]:
    """(app, websocket URL, victim token, attacker token): behind the proxy, or plain viser."""
    if kind == "proxy":
        with shared_server(tmp_path, frames=N, users=("victim", "mallory")) as s:
            yield s.app, s.proxy_ws, s.tokens["victim"], s.tokens["mallory"]
        return
    data = DataDir(tmp_path / "data" / "scenemark.db")
    store = open_store(data.db)
    result = ingest(store, data, write_barcode_video(tmp_path / "clip.mp4", N))
    app = AnnotatorApp.start(store, data, result.video, result.cache, port=0, background_jobs=False)
    try:
        yield app, f"ws://127.0.0.1:{app.server.get_port()}/", None, None
    finally:
        app.close()
        store.close()


def state(db: Path) -> tuple:
    """Everything a refused message must leave alone (read through a second connection)."""
    with sqlite3.connect(db) as conn:
        return tuple(conn.execute(sql).fetchall() for sql in (
            "SELECT video_id, frame, label, author FROM anchors ORDER BY frame",
            "SELECT id, action, frame_before, frame_after, label_after, author FROM anchor_history ORDER BY id",
            "SELECT code, name, color, position FROM categories ORDER BY position",
            "SELECT * FROM typical_frames", "SELECT * FROM verdicts", "SELECT name, token_sha256 FROM users"))


def page(url: str, token: str | None) -> tuple[WireClient, dict[str, str]]:
    """A connected page and its widgets' ids by label, once it is built."""
    wire = WireClient(url, token)
    status = wire.find("GuiMarkdownMessage", content_prefix="scenemark ready", timeout=60)
    ids = {"status": status.uuid}
    for kind, label in (("GuiSliderMessage", "Frame"), ("GuiNumberMessage", "Go to frame"),
                        ("GuiButtonGroupMessage", "Drop anchor here"), ("GuiDropdownMessage", "Anchor"),
                        ("GuiButtonMessage", "Move anchor here"), ("GuiButtonMessage", "Delete anchor"),
                        ("GuiButtonMessage", "Add category"), ("GuiTextMessage", "Code"), ("GuiTextMessage", "Name"),
                        ("GuiUploadButtonMessage", "Upload anchors"), ("GuiButtonGroupMessage", "History")):
        ids[label] = wire.find(kind, label).uuid
    return wire, ids



def anchor_through(client, ids: dict, frame: int, code: str) -> None:
    """Go to ``frame`` and drop a ``code`` anchor there from ``client``'s page, waiting for each answer."""
    after = client.seq
    client.send(update_message(ids["Frame"], value=frame))
    assert client.wait_update(ids["Go to frame"], after, lambda u: u.get("value") == frame)
    client.send(update_message(ids["Drop anchor here"], value=code))
    assert client.wait_update(ids["status"], after, lambda u: u.get(MARKDOWN) == f"anchored frame {frame} as {code}")

def refusal(wire: WireClient, ids: dict[str, str], after: int, needle: str) -> str:
    """The page's status after ``after`` saying it did not do something, containing ``needle``."""
    got = wire.wait_update(ids["status"], after, lambda u: "Not done" in u.get(MARKDOWN, "") and needle in u[MARKDOWN])
    seen = [u[MARKDOWN][:300] for seq, _, uuid, u in wire.updates if seq > after and uuid == ids["status"] and MARKDOWN in u]
    assert got is not None, f"no refusal containing {needle!r} (closed: {wire.closed}); the page said {seen}"
    return got[1][MARKDOWN]


def raw_attacks(url: str, token: str | None, victim_drop: str) -> list[str]:
    """Messages no page sends, each on a fresh connection (most end it); how each connection ended."""
    start = {"type": "FileTransferStartUpload", "source_component_uuid": "nobody", "transfer_uuid": "t",
             "filename": "x", "mime_type": "x", "part_count": 1, "size_bytes": 1}
    valid = update_message(victim_drop, value="TR")
    attacks = [
        b"\x00\x01garbage\xff" * 10,
        valid[: len(valid) // 2],  # truncated msgpack
        encode({"type": "NoSuchMessage", "x": 1}),
        encode({"type": "GuiUpdateMessage"}),  # fields missing
        encode({"type": "GuiUpdateMessage", "uuid": 5, "updates": "value"}),  # wrong types
        msgspec.msgpack.encode([1, 2, 3]),
        encode(start),  # an upload for a widget that does not exist
        encode({"type": "FileTransferPart", "source_component_uuid": None, "transfer_uuid": "t", "part_index": 0,
                "content": b"x"}),  # a part without its start
        valid,  # out of order: before the first camera message, and aimed at another page's button
        b"\x00" * (9 * 1024 * 1024),  # oversized: over the proxy's per-message limit
    ]
    ends = []
    for attack in attacks:
        wire = WireClient(url, token, send_camera=False)
        try:
            try:
                wire.socket.send(attack)
                wire.socket.send("text, not binary")  # viser speaks binary only
            except ConnectionClosed:  # already ended by the first
                pass
            wait_for(lambda: wire.closed is not None, 15, "the hostile connection to end")
            ends.append(wire.closed)
        finally:
            wire.close()
    return ends


@pytest.mark.parametrize("kind", ["proxy", "viser"])
def test_hostile_messages_change_nothing_and_another_page_keeps_working(kind, tmp_path) -> None:
    with served(kind, tmp_path) as (app, url, victim_token, mallory_token):
        victim, victim_ids = page(url, victim_token)
        mallory, ids = page(url, mallory_token)
        try:
            # One anchor of the victim's to aim at.
            anchor_through(victim, victim_ids, 30, "SR")
            before = state(app.store.path)

            ends = raw_attacks(url, mallory_token, victim_ids["Drop anchor here"])
            assert len(ends) == 10 and all(e is not None for e in ends)  # test_share: the proxy's size refusal

            # GUI values no page would send, on a page of mallory's own. A value viser itself cannot
            # cast ends in its own handler (no status); one that reaches the annotator is refused with
            # a status line, awaited before the next (the page shows only the newest status).
            def send(label: str, needle: str | None = None, **updates) -> None:
                after = mallory.seq
                mallory.send(update_message(ids[label], **updates))
                if needle is not None:
                    refusal(mallory, ids, after, needle)

            for label in ("Frame", "Go to frame"):
                for value in ("abc", None, [1, 2], {"x": 1}):
                    send(label, value=value)
                send(label, "frame 1000000000: expected 0..59", value=10**9)
                send(label, "frame -5: expected 0..59", value=-5)
                send(label, "expected 0..59", value=1e300)
            send("Drop anchor here", "unknown label 'ZZ'", value="ZZ")
            assert len(mallory.widgets[ids["status"]].content) < 2100  # a huge value is not echoed back whole
            send("Drop anchor here", "unknown label 'QQQQ", value="Q" * 2_000_000)
            assert len(mallory.widgets[ids["status"]].content) < 2100
            send("Drop anchor here", "unknown label '5'", value=5)
            send("Drop anchor here", "unknown label \"['SR']\"", value=["SR"])
            send("Anchor", value="59 · SR")
            send("Delete anchor", "has no anchor at frame 59", value=True)
            send("Anchor", value="58 · SR")
            send("Move anchor here", "has no anchor at frame 58", value=True)
            send("Anchor", value="not a frame")
            send("Move anchor here", "no anchor selected", value=True)
            send("Code", value="X" * 100_000)
            send("Name", value="\x00" * 1000)
            send("Add category", "category code", value=True)
            send("Drop anchor here", nonexistent=1)  # a property the widget does not have
            send("Drop anchor here", options=["ZZ"], disabled=False)  # the page's own option list: no category
            send("Drop anchor here", "unknown label 'ZZ'", value="ZZ")

            # Uploads: one declaring more than the limit is dropped as it starts; one lying about its
            # size is dropped at the first part past what it declared. Neither is ever read whole.
            transfers = app.sessions[max(app.sessions)].gui._current_file_upload_states
            upload = {"type": "FileTransferStartUpload", "source_component_uuid": ids["Upload anchors"], "mime_type": "x"}
            after = mallory.seq
            mallory.send(encode({**upload, "transfer_uuid": "big", "filename": "big.json", "part_count": 10_000,
                                 "size_bytes": 10**10}))
            mallory.send(encode({"type": "FileTransferPart", "source_component_uuid": ids["Upload anchors"],
                                 "transfer_uuid": "big", "part_index": 0, "content": b"[" * 1_000_000}))
            text = refusal(mallory, ids, after, "big.json")
            assert f"it is {10**10} bytes; expected an anchor file of at most {MAX_UPLOAD_BYTES} bytes" in text
            after = mallory.seq
            mallory.send(encode({**upload, "transfer_uuid": "liar", "filename": "liar.json", "part_count": 2, "size_bytes": 100}))
            mallory.send(encode({"type": "FileTransferPart", "source_component_uuid": ids["Upload anchors"],
                                 "transfer_uuid": "liar", "part_index": 0, "content": b"{" * 3_000_000}))
            refusal(mallory, ids, after, "liar.json")
            assert transfers == {} and mallory.closed is None

            # The other page still works, and the store holds exactly its one new edit.
            assert victim.closed is None
            anchor_through(victim, victim_ids, 45, "AT")
            now = state(app.store.path)
            author = "victim" if kind == "proxy" else "browser"
            assert now[0] == [*before[0], (app.video.id, 45, "AT", author)]
            assert now[1][:-1] == before[1] and now[1][-1][1:] == ("add", None, 45, "AT", author)
            assert now[2:] == before[2:]
            with sqlite3.connect(app.store.path) as conn:
                assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        finally:
            victim.close()
            mallory.close()
