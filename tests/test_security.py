"""Nobody in: loopback by default, a loud warning for anything else, no path from the page to the
data folder, and SQL that treats every user string as a value."""

from __future__ import annotations

import argparse
import sqlite3
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from server.cli import CliError, check_serve_host, warn_if_remote
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from server.web.app import AnnotatorApp
from store import open_store
from tests.test_video import write_barcode_video

NASTY = "x'); DROP TABLE anchors; --"


def test_sql_injection_strings_are_stored_as_text(tmp_path: Path) -> None:
    with open_store(tmp_path / "s.db") as store:
        video = store.add_video(str(tmp_path / NASTY), NASTY, "f" * 32, 10.0, 20, 64, 48)
        store.add_category("QQ", NASTY, "#123456")
        store.set_anchor(video.id, 3, "QQ", author=NASTY[:60])
        run = store.create_run(video.id, "fast", {"note": NASTY})
        store.update_run(run.id, status="running")
        store.update_run(run.id, status="done")
        store.set_verdict(run.id, video.id, 0, 2, "AG", NASTY, NASTY[:60])
        assert store.get_video(video.id).name == NASTY
        assert [c.name for c in store.categories() if c.code == "QQ"] == [NASTY]
        assert store.verdicts(run.id)[0].note == NASTY
        assert store.get_run(run.id).config == {"note": NASTY}
    with sqlite3.connect(tmp_path / "s.db") as conn:
        assert conn.execute("SELECT count(*) FROM anchors").fetchone() == (1,)
        assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)


def test_serving_binds_loopback_and_refuses_other_hosts_without_the_flag(capsys) -> None:
    for host in ("127.0.0.1", "localhost", "::1"):
        check_serve_host(host, allow_remote=False)
    with pytest.raises(CliError, match="--host 0.0.0.0: expected a loopback address"):
        check_serve_host("0.0.0.0", allow_remote=False)
    check_serve_host("0.0.0.0", allow_remote=True)
    warn_if_remote(argparse.Namespace(host="0.0.0.0", port=8080))
    assert "anyone who can reach port 8080 sees and edits" in capsys.readouterr().err
    warn_if_remote(argparse.Namespace(host="127.0.0.1", port=8080))
    assert capsys.readouterr().err == ""


def test_the_page_server_serves_nothing_from_the_data_folder(tmp_path: Path) -> None:
    data = DataDir(tmp_path / "data" / "scenemark.db")
    store = open_store(data.db)
    result = ingest(store, data, write_barcode_video(tmp_path / "clip.mp4", 10))
    app = AnnotatorApp.start(store, data, result.video, result.cache, port=0, per_client=False)
    try:
        base = f"http://127.0.0.1:{app.server.get_port()}"
        cache_rel = result.cache.path.relative_to(data.root)
        probes = ["/scenemark.db", "/../scenemark.db", "/%2e%2e/scenemark.db", "/%2e%2e/%2e%2e/etc/passwd",
                  f"/{cache_rel}/display.bin", f"/../data/{cache_rel}/model.npy", "/..%2fscenemark.db"]
        for probe in probes:
            try:
                with urllib.request.urlopen(base + probe, timeout=5) as response:
                    body = response.read()
            except urllib.error.HTTPError as exc:
                body = exc.read()
            assert b"SQLite format 3" not in body and b"root:" not in body and b"\x93NUMPY" not in body, probe
    finally:
        app.close()
        store.close()
