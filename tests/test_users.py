"""Annotators of a shared server: tokens made with secrets, only their SHA-256 stored, revocation,
and the ``scenemark users`` commands (errors name the input and change nothing)."""

from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

import pytest

from server.cli import main
from store import MIGRATIONS, StoreError, User, open_store, user_version
from store.users import looks_like_token, token_digest
from tests.test_store import FakeClock, dump


@pytest.fixture
def db(tmp_path: Path) -> Path:
    return tmp_path / "data" / "scenemark.db"


def test_version_3_file_upgrades_to_users_keeping_every_row(db: Path) -> None:
    with open_store(db, migrations=MIGRATIONS[:3], clock=FakeClock()) as s:
        s.add_video("/v.mp4", "v.mp4", "fp", 10.0, 20, 64, 48)
        s.rename_category("SR", "straight")  # (anchor edits write schema 6's history columns)
    before = dump(db)
    with open_store(db, clock=FakeClock()) as s:
        assert user_version(s.db.conn) == len(MIGRATIONS)
        # Every old row and table is kept; schema 6 adds a column to anchor_history's definition and
        # schema 7 one to predictions'.
        changed = ("CREATE TABLE anchor_history", "CREATE TABLE predictions")
        assert {line for line in before if not line.startswith(changed)} <= set(dump(db))
        assert s.users() == []


def test_a_token_is_returned_once_and_only_its_sha256_is_stored(db: Path) -> None:
    with open_store(db, clock=FakeClock()) as s:
        user, token = s.add_user("ana")
        assert user == User("ana", "t001", "t001", None) and user.active
        assert looks_like_token(token) and len(token) == 43
        assert s.user_for_token(token) == user
        other, other_token = s.add_user("Bo Li")
        assert other_token != token and s.user_for_token(other_token).name == "Bo Li"
    with sqlite3.connect(db) as conn:
        rows = conn.execute("SELECT name, token_sha256 FROM users ORDER BY name").fetchall()
    assert rows == [("ana", token_digest(token)), ("Bo Li", hashlib.sha256(other_token.encode()).hexdigest())]  # NOCASE order
    raw = b"".join(p.read_bytes() for p in db.parent.glob("scenemark.db*"))  # the file and its WAL
    assert token.encode() not in raw and other_token.encode() not in raw


def test_wrong_malformed_and_revoked_tokens_log_nobody_in(db: Path) -> None:
    with open_store(db, clock=FakeClock()) as s:
        _, token = s.add_user("ana")
        flipped = token[:-1] + ("A" if token[-1] != "A" else "B")
        for bad in (flipped, "", token + "x", token[:-1], "x" * 10_000, None, 42, b"bytes", token.upper()):
            if bad != token:
                assert s.user_for_token(bad) is None, bad
        revoked = s.revoke_user("ana")
        assert revoked == User("ana", "t001", None, "t002") and not revoked.active
        assert s.user_for_token(token) is None
        # A revoked name can come back with a new token; the old one stays dead.
        again, new_token = s.add_user("ana")
        assert again == User("ana", "t001", "t003", None)
        assert s.user_for_token(token) is None and s.user_for_token(new_token) == again


def test_user_errors_name_the_input_and_change_nothing(db: Path) -> None:
    with open_store(db, clock=FakeClock()) as s:
        s.add_user("ana")
        before = dump(db)
        with pytest.raises(StoreError, match=r"user 'ana' already exists: expected a new name .*scenemark users revoke ana"):
            s.add_user("ana")
        with pytest.raises(StoreError, match="user 'ana' already exists"):
            s.add_user("ANA")  # one person, whatever the case
        for bad in ("", " ana", "ana ", "a\nb", "-x", "x" * 81, "<script>", None, 7):
            with pytest.raises(StoreError, match="user name .*: expected 1-80 characters"):
                s.add_user(bad)
        with pytest.raises(StoreError, match=r"user 'bo' is unknown: expected one of \['ana'\]"):
            s.revoke_user("bo")
        assert dump(db) == before
        s.revoke_user("ana")
        revoked = dump(db)
        with pytest.raises(StoreError, match="user 'ana' was already revoked at t00.: expected an active user"):
            s.revoke_user("ana")
        assert dump(db) == revoked


def test_users_commands_print_the_token_once_and_list_without_it(db: Path, capsys) -> None:
    assert main(["users", "add", "ana", "--url", "https://annot.example:8443", "--db", str(db)]) == 0
    out = capsys.readouterr().out
    lines = out.strip().splitlines()
    url = next(line for line in lines if "?token=" in line).split()[-1]
    token = url.split("?token=")[1]
    assert url == f"https://annot.example:8443/?token={token}" and looks_like_token(token)
    assert main(["users", "add", "bo", "--db", str(db)]) == 0
    bo_url = [w for w in capsys.readouterr().out.split() if "?token=" in w][0]
    assert bo_url.startswith("http://localhost:8080/?token=")

    assert main(["users", "list", "--db", str(db)]) == 0
    listed = capsys.readouterr().out
    assert token not in listed and "ana" in listed and "bo" in listed and listed.count("active") == 2
    assert main(["users", "revoke", "ana", "--db", str(db)]) == 0
    assert "ana: revoked" in capsys.readouterr().out
    assert main(["users", "list", "--db", str(db)]) == 0
    assert [line.split()[:2] for line in capsys.readouterr().out.strip().splitlines()[1:]] == [["ana", "revoked"], ["bo", "active"]]


def test_db_before_or_after_the_command_name_is_the_one_used(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # the default database would land here
    before, after = tmp_path / "a" / "s.db", tmp_path / "b" / "s.db"
    assert main(["--db", str(before), "users", "add", "ana"]) == 0
    assert main(["users", "add", "bo", "--db", str(after)]) == 0
    capsys.readouterr()
    with open_store(before) as s:
        assert [u.name for u in s.users()] == ["ana"]
    with open_store(after) as s:
        assert [u.name for u in s.users()] == ["bo"]
    assert not (tmp_path / "scenemark-data").exists()


def test_users_command_errors_exit_1_with_one_line_and_change_nothing(db: Path, capsys) -> None:
    assert main(["users", "add", "ana", "--db", str(db)]) == 0
    capsys.readouterr()
    before = dump(db)
    cases = [
        (["users", "add", "ana"], "scenemark: error: user 'ana' already exists: expected a new name"),
        (["users", "revoke", "zed"], "scenemark: error: user 'zed' is unknown: expected one of ['ana']"),
        (["users", "add", "a/b"], "scenemark: error: user name 'a/b': expected 1-80 characters"),
        (["users", "add", "bo", "--url", "ftp://x"], "scenemark: error: --url ftp://x: expected http://HOST[:PORT] or https://HOST[:PORT]"),
    ]
    for argv, message in cases:
        assert main([*argv, "--db", str(db)]) == 1, argv
        captured = capsys.readouterr()
        assert captured.err.startswith(message) and captured.err.count("\n") == 1 and captured.out == "", (argv, captured)
    assert dump(db) == before
