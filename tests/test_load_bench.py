"""bench/load.py in its short mode (3 clients x 5 edits/s x 20 s through the login proxy), and its
check of the store, which must catch a lost or an unacknowledged edit."""

from __future__ import annotations

from pathlib import Path

from store import open_store
from tests.sharing import load


def test_short_load_every_acknowledged_edit_is_stored(tmp_path: Path) -> None:
    r = load.run(clients=3, rate=5.0, seconds=20.0, frames=300, workdir=tmp_path)
    assert r["errors"] == 0, r["error_samples"]
    # One edit per tick: 3 clients x 5/s x 20 s, each acknowledged by its page.
    assert r["edits_acked"] == 300 and sum(r["by_kind"].values()) == 300
    assert all(r["by_kind"][kind] > 0 for kind in ("add", "move", "delete", "verdict")), r["by_kind"]
    assert (r["acked_edits_lost"], r["stored_edits_without_ack"]) == (0, 0)
    assert r["anchors_match"] and r["verdicts_match"] and r["integrity_check"] == "ok"
    # Latency is the bench's figure (README); here only that no edit waited behind a backlog.
    assert r["ack_ms"]["max"] < load.ACK_TIMEOUT_S * 1000


def test_the_store_check_catches_a_lost_and_an_extra_edit(tmp_path: Path) -> None:
    with open_store(tmp_path / "s.db") as store:
        video = store.add_video("/v.mp4", "v.mp4", "fp", 10.0, 20, 64, 48)
        run = store.create_run(video.id, "fast", {})
        store.set_anchor(video.id, 0, "SR", "bench")
        store.set_anchor(video.id, 3, "SR", "load-0")
        store.move_anchor(video.id, 3, 5, "load-0")

        def edit(kind, before, after):
            return {"kind": kind, "frame_before": before, "frame_after": after, "verdict": None, "span": None, "ack_ms": 1.0}

        acked = {"user": "load-0", "edits": [edit("add", None, 3), edit("move", 3, 5)], "anchors": {"5": "SR"}, "verdicts": {}}
        assert load.verify(store, video.id, run.id, [acked]) == {
            "acked_edits_lost": 0, "stored_edits_without_ack": 0, "anchors_match": True, "verdicts_match": True,
            "integrity_check": "ok"}
        lost = {**acked, "edits": [*acked["edits"], edit("delete", 5, None)], "anchors": {}}
        checked = load.verify(store, video.id, run.id, [lost])
        assert (checked["acked_edits_lost"], checked["stored_edits_without_ack"], checked["anchors_match"]) == (1, 0, False)
        unacked = {**acked, "edits": acked["edits"][:1]}
        assert load.verify(store, video.id, run.id, [unacked])["stored_edits_without_ack"] == 1
        assert load.verify(store, video.id, run.id, [acked], ordered=False)["acked_edits_lost"] == 0
