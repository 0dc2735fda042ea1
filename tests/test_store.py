"""The SQLite store: schema migrations, round trips, validation, undo/redo, two writers."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import threading
import time
from itertools import count
from pathlib import Path

import numpy as np
import pytest

from annotator.core.anchors import Anchor
from annotator.core.categories import DEFAULT_CATEGORIES, Category
from store import (
    MIGRATIONS,
    JobConflictError,
    Migration,
    MigrationError,
    Store,
    StoreError,
    open_store,
    sql_migration,
    user_version,
)


class FakeClock:
    """Timestamps t001, t002, ... so tests can assert them exactly."""

    def __init__(self) -> None:
        self._ticks = count(1)

    def __call__(self) -> str:
        return f"t{next(self._ticks):03d}"


@pytest.fixture
def db_path(tmp_path: Path) -> Path:
    return tmp_path / "data" / "nested" / "scenemark.db"


@pytest.fixture
def store(db_path: Path):
    with open_store(db_path, clock=FakeClock()) as s:
        yield s


def add_demo_video(s: Store, frames: int = 100, fingerprint: str = "fp-a", name: str = "a.mp4") -> int:
    return s.add_video(f"/videos/{name}", name, fingerprint, 30.0, frames, 640, 360).id


def dump(path: Path) -> list[str]:
    """Everything in the file, as SQL (read through a separate connection)."""
    conn = sqlite3.connect(str(path))
    try:
        return list(conn.iterdump())
    finally:
        conn.close()


# ------------------------------------------------------------------------------ opening, migrations


def test_open_creates_file_with_pragmas_schema_and_default_categories(db_path: Path) -> None:
    with open_store(db_path) as s:
        conn = s.db.conn
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
        assert conn.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL
        assert conn.execute("PRAGMA busy_timeout").fetchone()[0] == 10000
        assert user_version(conn) == len(MIGRATIONS) == 11
        assert set(s.db.table_names()) >= {
            "videos", "categories", "anchors", "typical_frames", "trajectories", "runs",
            "prediction_sets", "predictions", "verdicts", "anchor_history", "jobs", "clips", "users",
        }
        assert s.categories() == list(DEFAULT_CATEGORIES)
    assert db_path.is_file()


def test_migration_one_seeds_its_own_frozen_rows_whatever_the_defaults_are(db_path: Path, monkeypatch) -> None:
    """Editing DEFAULT_CATEGORIES must not change what an old migration does to a new file."""
    import annotator.core.categories
    import store.schema

    changed = (Category("XX", "something else", "#000000"),)
    monkeypatch.setattr(annotator.core.categories, "DEFAULT_CATEGORIES", changed)
    monkeypatch.setattr(store.schema, "DEFAULT_CATEGORIES", changed, raising=False)
    with open_store(db_path) as s:
        rows = s.db.conn.execute("SELECT code, name, color, position FROM categories ORDER BY position").fetchall()
    assert rows == [
        ("SR", "straight road", "#3b82f6", 0),
        ("TR", "turn road", "#f59e0b", 1),
        ("AT", "alerting traffic", "#ef4444", 2),
    ]


def counting(migration: Migration, calls: list[int]) -> Migration:
    def apply(conn: sqlite3.Connection) -> None:
        calls.append(migration.version)
        migration.apply(conn)

    return Migration(migration.version, migration.name, apply)


def test_reopen_runs_no_migration_and_keeps_edits(db_path: Path) -> None:
    calls: list[int] = []
    migrations = [counting(m, calls) for m in MIGRATIONS]
    with open_store(db_path, migrations=migrations) as s:
        s.rename_category("SR", "straight")
    assert calls == list(range(1, len(MIGRATIONS) + 1))
    with open_store(db_path, migrations=migrations) as s:
        assert s.categories()[0] == Category("SR", "straight", "#3b82f6")
        assert len(s.categories()) == 3  # not seeded twice
    assert calls == list(range(1, len(MIGRATIONS) + 1))


FAKE_V1 = sql_migration(1, "notes table", "CREATE TABLE notes (id INTEGER PRIMARY KEY, body TEXT NOT NULL);")
# v2 rebuilds the table (the pattern for changes ALTER TABLE cannot make) and adds a column.
FAKE_V2 = sql_migration(
    2,
    "notes.length",
    """
    CREATE TABLE notes_new (id INTEGER PRIMARY KEY, body TEXT NOT NULL, length INTEGER NOT NULL);
    INSERT INTO notes_new (id, body, length) SELECT id, body, length(body) FROM notes;
    DROP TABLE notes;
    ALTER TABLE notes_new RENAME TO notes;
    """,
)


def test_file_at_version_1_upgrades_to_2_keeping_rows(tmp_path: Path) -> None:
    path = tmp_path / "fake.db"
    with open_store(path, migrations=[FAKE_V1]) as s:
        s.db.conn.executemany("INSERT INTO notes (body) VALUES (?)", [("one",), ("three",)])
        assert user_version(s.db.conn) == 1
    with open_store(path, migrations=[FAKE_V1, FAKE_V2]) as s:
        assert user_version(s.db.conn) == 2
        rows = s.db.conn.execute("SELECT id, body, length FROM notes ORDER BY id").fetchall()
    assert rows == [(1, "one", 3), (2, "three", 5)]


def test_failed_migration_rolls_back_and_keeps_version(tmp_path: Path) -> None:
    path = tmp_path / "fake.db"
    with open_store(path, migrations=[FAKE_V1]) as s:
        s.db.conn.execute("INSERT INTO notes (body) VALUES ('kept')")
    broken = sql_migration(2, "broken", "ALTER TABLE notes ADD COLUMN extra TEXT; INSERT INTO nowhere VALUES (1);")
    with pytest.raises(MigrationError, match=r"migration 2 \(broken\) failed: no such table: nowhere"):
        open_store(path, migrations=[FAKE_V1, broken])
    conn = sqlite3.connect(str(path))
    assert user_version(conn) == 1
    assert [c[1] for c in conn.execute("PRAGMA table_info(notes)")] == ["id", "body"]
    assert conn.execute("SELECT body FROM notes").fetchall() == [("kept",)]
    conn.close()


def test_newer_file_and_misnumbered_migrations_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "fake.db"
    open_store(path, migrations=[FAKE_V1, FAKE_V2]).close()
    with pytest.raises(MigrationError, match="schema version 2 is newer than this scenemark .knows versions up to 1"):
        open_store(path, migrations=[FAKE_V1])
    with pytest.raises(MigrationError, match="'notes.length' has version 2; expected 1"):
        open_store(tmp_path / "other.db", migrations=[FAKE_V2])


def test_real_schema_upgrades_with_an_appended_migration_keeping_anchors(db_path: Path) -> None:
    with open_store(db_path) as s:
        video = add_demo_video(s)
        s.set_anchor(video, 5, "TR", "ann")
    note = sql_migration(len(MIGRATIONS) + 1, "anchors.note", "ALTER TABLE anchors ADD COLUMN note TEXT NOT NULL DEFAULT ''")
    with open_store(db_path, migrations=[*MIGRATIONS, note]) as s:
        assert s.anchors(video) == [Anchor(5, "TR")]
        assert s.db.conn.execute("SELECT frame, note FROM anchors").fetchall() == [(5, "")]
        s.set_anchor(video, 6, "AT", "ann")  # the store still works on the upgraded file
        assert s.anchors(video) == [Anchor(5, "TR"), Anchor(6, "AT")]


def test_store_imports_no_torch() -> None:
    code = "import sys, store; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=Path(__file__).parents[1])
    assert out.stdout.strip() == "False"


# ------------------------------------------------------------------------------ round trips


def test_video_round_trip_idempotent_on_fingerprint(store: Store) -> None:
    video = store.add_video("/v/a.mp4", "a.mp4", "fp-a", 29.97, 1200, 1280, 720, kind="file", cache_dir="/c/a")
    assert (video.id, video.path, video.name, video.fingerprint, video.fps, video.frame_count) == (
        1, "/v/a.mp4", "a.mp4", "fp-a", 29.97, 1200)
    assert (video.width, video.height, video.kind, video.cache_dir, video.created_at) == (1280, 720, "file", "/c/a", "t001")
    moved = store.add_video("/moved/a.mp4", "renamed", "fp-a", 29.97, 1200, 1280, 720)
    assert moved == video.__class__(**{**video.__dict__, "path": "/moved/a.mp4"})
    frames = store.add_video("/v/frames", "frames", "fp-b", 10, 50, 64, 48, kind="images")
    assert [v.id for v in store.list_videos()] == [1, 2]
    assert store.get_video(1) == moved
    assert store.get_video("/moved/a.mp4") == moved
    assert store.get_video("frames") == frames
    assert store.get_video("2") == frames
    updated = store.update_video(2, name="frames-2", cache_dir="/c/b")
    assert (updated.name, updated.cache_dir, updated.path) == ("frames-2", "/c/b", "/v/frames")


def test_category_round_trip(store: Store) -> None:
    added = store.add_category("JN", "junction", "#10B981")
    assert added == Category("JN", "junction", "#10b981")
    assert store.rename_category("JN", "  crossing ") == Category("JN", "crossing", "#10b981")
    assert store.recolour_category("SR", "#000000") == Category("SR", "straight road", "#000000")
    assert [c.code for c in store.categories()] == ["SR", "TR", "AT", "JN"]
    assert store.categories()[3] == Category("JN", "crossing", "#10b981")


def test_anchor_and_typical_frame_round_trip(store: Store) -> None:
    video = add_demo_video(store)  # clock t001
    assert store.set_anchor(video, 0, "SR", "ann") == Anchor(0, "SR")  # t002
    assert store.set_anchor(video, 40, "TR", "bob") == Anchor(40, "TR")  # t003
    assert store.set_anchor(video, 40, "AT", "ann") == Anchor(40, "AT")  # relabel, t004
    assert store.set_anchor(video, 40, "AT", "ann") == Anchor(40, "AT")  # no change, no history
    assert store.move_anchor(video, 40, 45, "cy") == Anchor(45, "AT")  # t005
    assert store.set_anchor(video, 70, "SR", "ann") == Anchor(70, "SR")  # t006
    assert store.delete_anchor(video, 0, "ann") == Anchor(0, "SR")  # t007
    assert store.anchors(video) == [Anchor(45, "AT"), Anchor(70, "SR")]
    records = store.anchor_records(video)
    assert [(r.frame, r.label, r.author, r.created_at, r.updated_at) for r in records] == [
        (45, "AT", "cy", "t003", "t005"),
        (70, "SR", "ann", "t006", "t006"),
    ]
    assert store.set_typical_frame(video, "AT", 50, "ann") == 50
    assert store.set_typical_frame(video, "SR", 75, "ann") == 75
    assert store.set_typical_frame(video, "SR", 80, "ann") == 80
    assert store.typical_frames(video) == {"SR": 80, "AT": 50}
    assert store.clear_typical_frame(video, "AT", "ann") is True
    assert store.clear_typical_frame(video, "AT", "ann") is False
    assert store.typical_frames(video) == {"SR": 80}
    actions = [(h.action, h.target, h.before, h.after) for h in store.history(video)]
    assert actions == [
        ("add", "anchor", None, (0, "SR")),
        ("add", "anchor", None, (40, "TR")),
        ("relabel", "anchor", (40, "TR"), (40, "AT")),
        ("move", "anchor", (40, "AT"), (45, "AT")),
        ("add", "anchor", None, (70, "SR")),
        ("delete", "anchor", (0, "SR"), None),
        ("add", "typical", None, (50, "AT")),
        ("add", "typical", None, (75, "SR")),
        ("move", "typical", (75, "SR"), (80, "SR")),
        ("delete", "typical", (50, "AT"), None),
    ]


def test_trajectory_round_trip_sorted_and_replaced(store: Store) -> None:
    video = add_demo_video(store)
    assert store.trajectory(video) is None
    assert store.set_trajectory(video, [2, 0, 1], [2.5, 0.0, 1.25], [-1.0, 0.5, 0.25], "synthetic") == 3
    trajectory = store.trajectory(video)
    assert trajectory is not None and trajectory.source == "synthetic"
    assert trajectory.frames.tolist() == [0, 1, 2] and trajectory.frames.dtype == np.int64
    assert trajectory.x.tolist() == [0.0, 1.25, 2.5]
    assert trajectory.y.tolist() == [0.5, 0.25, -1.0]
    store.set_trajectory(video, np.array([10, 20]), np.array([1.0, 2.0]), np.array([3.0, 4.0]), "gps")
    replaced = store.trajectory(video)
    assert replaced is not None
    assert (replaced.frames.tolist(), replaced.x.tolist(), replaced.source) == ([10, 20], [1.0, 2.0], "gps")


def test_run_lifecycle_round_trip(store: Store) -> None:
    video = add_demo_video(store)  # t001
    store.set_anchor(video, 0, "SR", "ann")  # t002, history id 1
    run = store.create_run(video, "fast", {"epochs": 2, "size": 112})  # t003
    assert (run.id, run.video_id, run.preset, run.config, run.status) == (1, video, "fast", {"epochs": 2, "size": 112}, "queued")
    assert (run.created_at, run.started_at, run.finished_at, run.anchor_revision, run.metrics) == ("t003", None, None, 1, None)
    running = store.update_run(run.id, status="running", anchor_revision=1)  # t004
    assert (running.status, running.started_at) == ("running", "t004")
    with pytest.raises(StoreError, match="run 1 is 'running': cannot become 'running'"):
        store.update_run(run.id, status="running")  # a second process cannot claim it too
    done = store.update_run(
        run.id, status="done", checkpoint_path="/ck/1.pt", embeddings_path="/emb/1.npy", metrics={"acc": 0.75}
    )  # t005
    assert (done.status, done.finished_at, done.checkpoint_path, done.embeddings_path, done.metrics) == (
        "done", "t005", "/ck/1.pt", "/emb/1.npy", {"acc": 0.75})
    assert store.get_run(run.id) == done
    failed = store.update_run(store.create_run(video, "full", {}).id, status="failed", error="out of memory")
    assert (failed.status, failed.error, failed.started_at, failed.finished_at) == ("failed", "out of memory", None, "t007")
    assert [r.id for r in store.list_runs()] == [2, 1]
    assert [r.id for r in store.list_runs(video_id=video, status="done")] == [1]


def test_predictions_round_trip_exact(store: Store) -> None:
    video = add_demo_video(store, frames=10)
    other = add_demo_video(store, frames=10, fingerprint="fp-b", name="b.mp4")
    run = store.create_run(video, "fast", {})
    divergences = np.array([[0.1, 0.2, 0.3], [1 / 3, 0.0, 0.6931471805599453]])
    assert store.put_predictions(run.id, video, ["TR", "SR"], divergences) == 2
    got = store.predictions(run.id, video)
    assert got is not None
    assert (got.codes, got.frames.tolist(), got.labels.tolist(), got.label_index.tolist()) == (
        ("SR", "TR", "AT"), [0, 1], ["TR", "SR"], [1, 0])
    assert np.array_equal(got.divergences, divergences)  # bit-exact
    # Integer labels index into ``codes``; explicit frames and a subset of codes in another order.
    store.put_predictions(run.id, other, np.array([1, 1, 0]), [[0.5, 0.25]] * 3, codes=["AT", "SR"], frames=[7, 3, 5])
    got_other = store.predictions(run.id, other)
    assert got_other is not None
    assert (got_other.codes, got_other.frames.tolist(), got_other.labels.tolist()) == (("AT", "SR"), [3, 5, 7], ["SR", "AT", "SR"])
    # Replacing predictions for one video leaves the other's alone.
    store.put_predictions(run.id, video, ["AT"], [[0.0, 0.0, 0.0]])
    replaced = store.predictions(run.id, video)
    assert replaced is not None and replaced.labels.tolist() == ["AT"]
    assert store.predicted_videos(run.id) == [video, other]
    assert store.predictions(store.create_run(video, "fast", {}).id, video) is None


def test_predictions_keep_a_confidence_per_frame_or_none(store: Store) -> None:
    video = add_demo_video(store, frames=10)
    run = store.create_run(video, "fast", {})
    store.put_predictions(run.id, video, ["TR", "SR", "SR"], np.zeros((3, 3)), confidence=[0.25, 1.0, 0.0])
    got = store.predictions(run.id, video)
    assert got is not None and got.confidence is not None and got.confidence.tolist() == [0.25, 1.0, 0.0]
    store.put_predictions(run.id, video, ["TR", "SR"], np.zeros((2, 3)))  # a run without a calibration
    again = store.predictions(run.id, video)
    assert again is not None and again.confidence is None and again.labels.tolist() == ["TR", "SR"]


def test_bulk_predictions_36924_rows(store: Store) -> None:
    n = 36_924
    video = add_demo_video(store, frames=n)
    run = store.create_run(video, "fast", {})
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 3, n)
    divergences = rng.random((n, 3))
    started = time.perf_counter()
    assert store.put_predictions(run.id, video, labels, divergences) == n
    seconds = time.perf_counter() - started  # printed for the record, not asserted (shared machine)
    got = store.predictions(run.id, video)
    assert got is not None
    assert np.array_equal(got.label_index, labels) and np.array_equal(got.divergences, divergences)
    assert np.array_equal(got.frames, np.arange(n))
    print(f"put_predictions {n} rows: {seconds:.3f} s")


def test_verdict_set_change_clear(store: Store) -> None:
    video = add_demo_video(store)  # t001
    run = store.create_run(video, "fast", {})  # t002
    first = store.set_verdict(run.id, video, 10, 19, "FN", "missed the turn", "ann")  # t003
    assert (first.verdict, first.note, first.author, first.created_at, first.updated_at) == ("FN", "missed the turn", "ann", "t003", "t003")
    changed = store.set_verdict(run.id, video, 10, 19, "AG", "", "bob")  # t004
    assert (changed.verdict, changed.note, changed.author, changed.created_at, changed.updated_at) == ("AG", "", "bob", "t003", "t004")
    store.set_verdict(run.id, video, 0, 4, "FN", "", "ann")
    assert [(v.start_frame, v.end_frame, v.verdict) for v in store.verdicts(run.id)] == [(0, 4, "FN"), (10, 19, "AG")]
    assert store.clear_verdict(run.id, video, 10, 19) is True
    assert store.clear_verdict(run.id, video, 10, 19) is False
    assert [(v.start_frame, v.verdict) for v in store.verdicts(run.id, video)] == [(0, "FN")]


# ------------------------------------------------------------------------------ validation


def bad_calls(s: Store, video: int, run: int) -> list[tuple[str, object]]:
    """(expected message pattern, call) pairs; each call must raise StoreError and change nothing."""
    return [
        (r"unknown label 'XX': expected one of \['SR', 'TR', 'AT'\]", lambda: s.set_anchor(video, 3, "XX", "ann")),
        (r"frame -1 is outside video 'a.mp4': expected 0..99", lambda: s.set_anchor(video, -1, "SR", "ann")),
        (r"frame 100 is outside video 'a.mp4': expected 0..99", lambda: s.set_anchor(video, 100, "SR", "ann")),
        (r"frame 2.0: expected an integer", lambda: s.set_anchor(video, 2.0, "SR", "ann")),
        (r"unknown video id 9: expected one of the stored videos: 1 \('a.mp4'\)", lambda: s.set_anchor(9, 3, "SR", "ann")),
        (r"unknown video 'nope.mp4'", lambda: s.get_video("nope.mp4")),
        (r"author '': expected 1-80 characters", lambda: s.set_anchor(video, 3, "SR", "")),
        (r"to_frame 50 of video 'a.mp4' already has an anchor \(TR\)", lambda: s.move_anchor(video, 10, 50, "ann")),
        (r"has no anchor at frame 11: expected one of its anchor frames \[10, 50\]", lambda: s.move_anchor(video, 11, 12, "ann")),
        (r"has no anchor at frame 12", lambda: s.delete_anchor(video, 12, "ann")),
        (r"anchor 1 \(frame 20\): unknown label 'ZZ'",
         lambda: s.replace_anchors(video, [Anchor(0, "SR"), Anchor(20, "ZZ")], None, "ann")),
        (r"anchor 1: frame 0 appears twice",
         lambda: s.replace_anchors(video, [Anchor(0, "SR"), Anchor(0, "TR")], None, "ann")),
        (r"anchor 0 frame 100 is outside video", lambda: s.replace_anchors(video, [Anchor(100, "SR")], None, "ann")),
        (r"typical frame for unknown category 'QQ'", lambda: s.replace_anchors(video, [], {"QQ": 1}, "ann")),
        (r"typical frame of SR 100 is outside video", lambda: s.set_typical_frame(video, "SR", 100, "ann")),
        (r"unknown category 'QQ'", lambda: s.clear_typical_frame(video, "QQ", "ann")),
        (r"category code 'SR' already exists", lambda: s.add_category("SR", "again", "#123456")),
        (r"colour 'red': expected '#rrggbb'", lambda: s.recolour_category("TR", "red")),
        (r"category code '9x'", lambda: s.add_category("9x", "bad", "#123456")),
        (r"unknown category 'QQ'", lambda: s.rename_category("QQ", "x")),
        (r"video kind 'stream': expected one of \['file', 'images'\]",
         lambda: s.add_video("/v", "v", "fp-new", 30, 10, 8, 8, kind="stream")),
        (r"video fps 0: expected a finite number > 0", lambda: s.add_video("/v", "v", "fp-new", 0, 10, 8, 8)),
        (r"fingerprint 'fp-a' already belongs to video 'a.mp4' \(100 frames, 640x360\)",
         lambda: s.add_video("/v", "v", "fp-a", 30, 99, 640, 360)),
        (r"trajectory xs: expected shape \(2,\), got \(3,\)", lambda: s.set_trajectory(video, [0, 1], [0, 1, 2], [0, 1], "gps")),
        (r"trajectory frames: expected each frame at most once", lambda: s.set_trajectory(video, [1, 1], [0, 1], [0, 1], "gps")),
        (r"trajectory ys: expected finite numbers", lambda: s.set_trajectory(video, [0, 1], [0, 1], [0, np.nan], "gps")),
        (r"trajectory source 'GPS!'", lambda: s.set_trajectory(video, [0], [0], [0], "GPS!")),
        (r"unknown run id 99", lambda: s.put_predictions(99, video, ["SR"], [[0, 0, 0]])),
        (r"prediction label 'XX': expected one of \['SR', 'TR', 'AT'\]",
         lambda: s.put_predictions(run, video, ["SR", "XX"], [[0, 0, 0]] * 2)),
        (r"prediction label index 3: expected 0..2", lambda: s.put_predictions(run, video, [0, 3], [[0, 0, 0]] * 2)),
        (r"prediction divergences: expected shape \(2, 3\), got \(2, 2\)",
         lambda: s.put_predictions(run, video, ["SR", "TR"], [[0, 0]] * 2)),
        (r"prediction codes: unknown category 'QQ'", lambda: s.put_predictions(run, video, [0], [[0]], codes=["QQ"])),
        (r"prediction frames: frame 100 is outside video", lambda: s.put_predictions(run, video, [0], [[0, 0, 0]], frames=[100])),
        (r"prediction confidence: expected shape \(2,\), got \(1,\)",
         lambda: s.put_predictions(run, video, ["SR", "TR"], [[0, 0, 0]] * 2, confidence=[0.5])),
        (r"prediction confidence: expected probabilities in \[0, 1\], got 1.5",
         lambda: s.put_predictions(run, video, ["SR", "TR"], [[0, 0, 0]] * 2, confidence=[0.5, 1.5])),
        (r"prediction confidence: expected finite numbers",
         lambda: s.put_predictions(run, video, ["SR"], [[0, 0, 0]], confidence=[np.nan])),
        (r"verdict 'TP': expected one of \['FN', 'AG'\]", lambda: s.set_verdict(run, video, 0, 5, "TP", "", "ann")),
        (r"verdict span 6..5: expected start_frame <= end_frame", lambda: s.set_verdict(run, video, 6, 5, "FN", "", "ann")),
        (r"end_frame 100 is outside video", lambda: s.set_verdict(run, video, 0, 100, "FN", "", "ann")),
        (r"run 1 is 'done': cannot become 'running'; expected one of \[\]", lambda: s.update_run(run, status="running")),
        (r"run status 'paused'", lambda: s.update_run(run, status="paused")),
        (r"run config: expected JSON-serialisable values", lambda: s.create_run(video, "fast", {"x": object()})),
    ]


def test_every_validation_error_leaves_data_unchanged(db_path: Path) -> None:
    with open_store(db_path, clock=FakeClock()) as s:
        video = add_demo_video(s)
        s.set_anchor(video, 10, "SR", "ann")
        s.set_anchor(video, 50, "TR", "ann")
        s.set_typical_frame(video, "SR", 12, "ann")
        s.undo(video)  # leave something on the redo stack: a refused edit must not clear it
        s.set_trajectory(video, [0, 1], [0.0, 1.0], [0.0, 0.0], "gps")
        run = s.create_run(video, "fast", {}).id
        s.update_run(run, status="running")
        s.update_run(run, status="done")
        s.put_predictions(run, video, ["SR"], [[0.1, 0.2, 0.3]])
        s.set_verdict(run, video, 0, 5, "FN", "", "ann")
        before = dump(db_path)
        for pattern, call in bad_calls(s, video, run):
            with pytest.raises(StoreError, match=pattern):
                call()
            assert dump(db_path) == before, pattern
        assert s.undo_counts(video) == (2, 1)


def test_a_failure_mid_import_rolls_back_the_whole_import(store: Store, db_path: Path) -> None:
    video = add_demo_video(store)
    store.replace_anchors(video, [Anchor(0, "SR"), Anchor(30, "TR")], {"SR": 1}, "ann")
    # Make the database itself fail on the import's third history row (after two changes applied).
    store.db.conn.execute(
        "CREATE TRIGGER fail_third AFTER INSERT ON anchor_history WHEN NEW.frame_after = 60 "
        "BEGIN SELECT RAISE(ABORT, 'disk on fire'); END"
    )
    before = dump(db_path)
    with pytest.raises(StoreError, match="disk on fire"):
        store.replace_anchors(video, [Anchor(5, "AT"), Anchor(30, "SR"), Anchor(60, "TR")], {"AT": 2}, "ann")
    assert dump(db_path) == before
    assert store.anchors(video) == [Anchor(0, "SR"), Anchor(30, "TR")]


def test_an_edit_is_committed_when_the_call_returns(store: Store, db_path: Path) -> None:
    video = add_demo_video(store)
    store.set_anchor(video, 7, "AT", "ann")
    other = sqlite3.connect(str(db_path))
    assert other.execute("SELECT frame, label FROM anchors").fetchall() == [(7, "AT")]
    other.close()


# ------------------------------------------------------------------------------ undo / redo


def test_undo_redo_sequence_and_new_edit_clears_redo(store: Store) -> None:
    video = add_demo_video(store)
    assert store.undo(video) is None and store.redo(video) is None
    store.set_anchor(video, 0, "SR", "ann")  # group 1
    store.set_anchor(video, 20, "TR", "ann")  # group 2
    store.move_anchor(video, 20, 25, "ann")  # group 3
    step = store.undo(video)
    assert step is not None
    assert (step.action, step.reverted_group, step.reverted_action) == ("undo", 3, "move")
    assert [(c.before, c.after) for c in step.changes] == [((25, "TR"), (20, "TR"))]
    assert store.anchors(video) == [Anchor(0, "SR"), Anchor(20, "TR")]
    store.undo(video)
    assert store.anchors(video) == [Anchor(0, "SR")]
    assert store.undo_counts(video) == (1, 2)
    redone = store.redo(video)  # the most recently undone: the add at 20
    assert redone is not None and (redone.reverted_group, redone.reverted_action) == (2, "add")
    assert store.anchors(video) == [Anchor(0, "SR"), Anchor(20, "TR")]
    store.set_anchor(video, 50, "AT", "ann")  # a new edit drops the undone move from the redo stack
    assert store.redo(video) is None
    assert store.undo_counts(video) == (3, 0)
    store.undo(video)
    store.undo(video)
    store.undo(video)
    assert store.anchors(video) == [] and store.undo(video) is None
    store.redo(video)
    assert store.anchors(video) == [Anchor(0, "SR")]


def test_undo_redo_survive_reopen(db_path: Path) -> None:
    with open_store(db_path) as s:
        video = add_demo_video(s)
        s.set_anchor(video, 0, "SR", "ann")
        s.set_anchor(video, 0, "AT", "ann")
        s.set_anchor(video, 9, "TR", "ann")
        s.undo(video)
    with open_store(db_path) as s:
        assert s.anchors(video) == [Anchor(0, "AT")]
        s.undo(video)
        assert s.anchors(video) == [Anchor(0, "SR")]
    with open_store(db_path) as s:
        s.redo(video)
        s.redo(video)
        assert s.anchors(video) == [Anchor(0, "AT"), Anchor(9, "TR")]
        assert s.redo(video) is None


def test_import_is_one_undo_step_restoring_the_previous_set(store: Store) -> None:
    video = add_demo_video(store)
    store.set_anchor(video, 0, "SR", "ann")
    store.set_anchor(video, 30, "TR", "ann")
    store.set_anchor(video, 60, "AT", "ann")
    store.set_typical_frame(video, "SR", 5, "ann")
    store.set_typical_frame(video, "TR", 35, "ann")
    old_anchors, old_typical = store.anchors(video), store.typical_frames(video)
    changes = store.replace_anchors(
        video, [Anchor(0, "SR"), Anchor(30, "AT"), Anchor(80, "TR")], {"SR": 6, "AT": 31}, "ann"
    )
    assert len({c.group_id for c in changes}) == 1 and {c.action for c in changes} == {"import"}
    assert [(c.target, c.before, c.after) for c in changes] == [
        ("anchor", (60, "AT"), None),
        ("anchor", (30, "TR"), (30, "AT")),
        ("anchor", None, (80, "TR")),
        ("typical", (5, "SR"), (6, "SR")),
        ("typical", (35, "TR"), None),
        ("typical", None, (31, "AT")),
    ]
    new_anchors, new_typical = store.anchors(video), store.typical_frames(video)
    assert new_anchors == [Anchor(0, "SR"), Anchor(30, "AT"), Anchor(80, "TR")]
    assert new_typical == {"SR": 6, "AT": 31}
    step = store.undo(video)
    assert step is not None and step.reverted_action == "import" and len(step.changes) == 6
    assert (store.anchors(video), store.typical_frames(video)) == (old_anchors, old_typical)
    store.redo(video)
    assert (store.anchors(video), store.typical_frames(video)) == (new_anchors, new_typical)
    # Importing the same set again changes nothing and adds no undo step.
    assert store.replace_anchors(video, new_anchors, new_typical, "ann") == ()
    assert store.undo_counts(video) == (6, 0)


def test_replaying_the_history_reproduces_the_anchors(store: Store) -> None:
    video = add_demo_video(store)
    store.set_anchor(video, 1, "SR", "ann")
    store.replace_anchors(video, [Anchor(2, "TR"), Anchor(4, "AT")], None, "ann")
    store.move_anchor(video, 4, 6, "ann")
    store.undo(video)
    store.undo(video)
    store.redo(video)
    store.delete_anchor(video, 2, "ann")
    replayed: dict[int, str] = {}
    for entry in store.history(video):
        if entry.target == "anchor":
            if entry.before:
                del replayed[entry.before[0]]
            if entry.after:
                replayed[entry.after[0]] = entry.after[1]
    assert sorted(Anchor(f, l) for f, l in replayed.items()) == store.anchors(video) == [Anchor(4, "AT")]


def test_anchor_revision_and_edits_since(store: Store) -> None:
    video = add_demo_video(store)
    other = add_demo_video(store, fingerprint="fp-b", name="b.mp4")
    assert store.anchor_revision(video) == 0
    store.set_anchor(video, 0, "SR", "ann")  # history id 1
    run = store.create_run(video, "fast", {})
    assert run.anchor_revision == 1
    store.set_anchor(other, 0, "SR", "ann")  # id 2, another video: not counted
    store.replace_anchors(video, [Anchor(3, "TR"), Anchor(5, "AT")], None, "ann")  # ids 3-5, one action
    store.undo(video)  # ids 6-8
    assert store.anchor_revision(video) == 8
    assert store.edits_since(video, run.anchor_revision) == 2
    snapshot = store.training_snapshot(video)
    assert (snapshot.anchors, snapshot.typical_frames, snapshot.anchor_revision) == ([Anchor(0, "SR")], {}, 8)


# ------------------------------------------------------------------------------ two writers


def test_two_stores_on_one_file_write_alternately(db_path: Path) -> None:
    first = open_store(db_path)
    second = open_store(db_path)
    try:
        video = add_demo_video(first)
        for frame in range(20):
            writer = first if frame % 2 == 0 else second
            writer.set_anchor(video, frame, "SR" if frame % 3 else "TR", f"process-{frame % 2}")
        second.undo(video)  # undo sees the other process's edit (frame 18 by the first store)
        first.undo(video)
        assert [a.frame for a in second.anchors(video)] == list(range(18))
        run = first.create_run(video, "fast", {})
        second.update_run(run.id, status="running")
        first.put_predictions(run.id, video, np.zeros(100, dtype=np.int64), np.zeros((100, 3)))
        assert second.predictions(run.id, video).frames.size == 100
    finally:
        first.close()
        second.close()


def test_a_writer_waits_for_the_other_process_transaction(db_path: Path) -> None:
    with open_store(db_path) as s:
        video = add_demo_video(s)
        s.set_anchor(video, 0, "SR", "ann")
    holding = threading.Event()

    def hold_write_lock() -> None:
        # Another process in the middle of a long write transaction.
        with open_store(db_path) as other:
            conn = other.db.conn
            conn.execute("BEGIN IMMEDIATE")
            conn.execute("UPDATE anchors SET author = 'other'")
            holding.set()
            time.sleep(0.4)
            conn.execute("COMMIT")

    holder = threading.Thread(target=hold_write_lock)
    holder.start()
    assert holding.wait(5)
    with open_store(db_path) as s:
        s.set_anchor(video, 10, "TR", "ann")  # blocks on the busy timeout, then succeeds
        assert [(r.frame, r.author) for r in s.anchor_records(video)] == [(0, "other"), (10, "ann")]
    holder.join()


def test_one_store_shared_by_threads(store: Store) -> None:
    video = add_demo_video(store)
    errors: list[BaseException] = []

    def edit(offset: int) -> None:
        try:
            for frame in range(offset, 100, 4):
                store.set_anchor(video, frame, "SR", f"thread-{offset}")
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=edit, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert [a.frame for a in store.anchors(video)] == list(range(100))
    assert store.undo_counts(video) == (100, 0)


def test_import_creates_declared_categories_in_the_same_transaction(store: Store, db_path: Path) -> None:
    video = add_demo_video(store)
    store.replace_anchors(
        video, [Anchor(0, "SR"), Anchor(10, "PK")], None, "ann", new_categories=[Category("PK", "parking", "#00ff00")]
    )
    assert [c.code for c in store.categories()][-1] == "PK"
    assert store.anchors(video) == [Anchor(0, "SR"), Anchor(10, "PK")]
    before = dump(db_path)
    # A rejected import (frame out of range) must not leave its new category behind.
    with pytest.raises(StoreError, match="frame"):
        store.replace_anchors(
            video, [Anchor(500, "XX")], None, "ann", new_categories=[Category("XX", "other", "#000000")]
        )
    assert dump(db_path) == before


# ------------------------------------------------------------------------------ jobs (schema version 2)


def old_schema_anchors(s: Store, video: int, anchors: list[tuple[int, str]]) -> None:
    """Anchors added one per group, as a file before schema 6 holds them (this code's edits write
    schema 6's history columns, so raw SQL)."""
    s.db.conn.executemany(
        "INSERT INTO anchors (video_id, frame, label, author, created_at, updated_at) VALUES (?, ?, ?, 'ann', 't', 't')",
        [(video, frame, label) for frame, label in anchors])
    s.db.conn.executemany(
        "INSERT INTO anchor_history (video_id, group_id, action, target, frame_after, label_after, author, at) "
        "VALUES (?, ?, 'add', 'anchor', ?, ?, 'ann', 't')",
        [(video, group, frame, label) for group, (frame, label) in enumerate(anchors, start=1)])


def test_version_1_file_upgrades_to_jobs_schema_keeping_every_row(db_path: Path) -> None:
    with open_store(db_path, migrations=MIGRATIONS[:1], clock=FakeClock()) as s:
        video = add_demo_video(s, frames=10)
        old_schema_anchors(s, video, [(0, "SR"), (5, "TR")])
        # create_run and update_run of this code also write schema 8's run_videos and schema 2's jobs
        # tables, which a version-1 file lacks: raw SQL here.
        def old_run(config: str) -> int:
            return int(s.db.conn.execute(
                "INSERT INTO runs (video_id, preset, config_json, status, created_at, anchor_revision) "
                "VALUES (?, 'fast', ?, 'queued', 't', 0)", (video, config)).lastrowid)

        done_id = old_run('{"steps": 3}')
        s.db.conn.execute("UPDATE runs SET status = 'done', metrics_json = '{\"acc\": 0.5}' WHERE id = ?", (done_id,))
        # put_predictions of this code writes schema 7's confidence column: raw SQL here too.
        s.db.conn.execute("INSERT INTO prediction_sets (run_id, video_id, codes_json, created_at) VALUES (?, ?, ?, 't')",
                          (done_id, video, '["SR", "TR", "AT"]'))
        s.db.conn.executemany(
            "INSERT INTO predictions (run_id, video_id, frame, label, divergences_json) VALUES (?, ?, ?, ?, '[0, 0, 0]')",
            [(done_id, video, f, "SR" if f < 5 else "TR") for f in range(10)])
        s.db.conn.execute("INSERT INTO verdicts (run_id, video_id, start_frame, end_frame, verdict, note, author, created_at, "
                          "updated_at) VALUES (?, ?, 2, 4, 'AG', 'fine', 'ann', 't', 't')", (done_id, video))
        old_run('{"steps": 4}')  # a queued run from before jobs existed
        assert user_version(s.db.conn) == 1
    before = dump(db_path)
    with open_store(db_path, clock=FakeClock()) as s:
        assert user_version(s.db.conn) == len(MIGRATIONS)
        after = dump(db_path)
        # Every old row and table unchanged, but for schema 6's new history column (checked below)
        # and schema 7's confidence column, NULL in every old prediction row.
        history = ('INSERT INTO "anchor_history"', 'CREATE TABLE anchor_history', 'INSERT INTO "predictions"',
                   'CREATE TABLE predictions')
        assert {l for l in before if not l.startswith(history)} <= set(after)
        old_rows = sorted(l for l in before if l.startswith('INSERT INTO "predictions"'))
        assert sorted(l for l in after if l.startswith('INSERT INTO "predictions"')) == [
            l.removesuffix(");") + ",NULL);" for l in old_rows] and len(old_rows) == 10
        added = [line for line in after if line not in before and line.startswith("INSERT")]
        assert all(line.startswith(('INSERT INTO "anchor_history"', 'INSERT INTO "anchor_undo"', 'INSERT INTO "predictions"',
                                    'INSERT INTO "run_videos"', 'INSERT INTO "reviewer_verdicts"'))
                   for line in added), added
        # schema 10: the old verdict is its author's own
        assert [(v.start_frame, v.author, v.verdict) for v in s.reviewer_verdicts(done_id)] == [(2, "ann", "AG")]
        done = s.get_run(done_id)  # schema 8: each old run trains on its one video
        assert done.training_videos == (video,) and s.run_videos(done_id) == {video: 0}
        assert [(h.frame_after, h.label_after, h.group_id) for h in s.history(video)] == [(0, "SR", 1), (5, "TR", 2)]
        assert s.undo_counts(video) == (2, 0) and s.edits_since(video, 0) == 2 and s.edits_since(video, 1) == 1
        assert s.list_jobs() == [] and s.training_job(done.id) is None
        assert [r.status for r in s.list_runs()] == ["queued", "done"]
        job = s.create_training_job(video, "fast", {"steps": 5}, now=100.0)  # the new table works
        assert (job.id, job.run_id, job.status, job.heartbeat_at, job.loss_history) == (1, 3, "queued", 100.0, ())
        old = s.predictions(done.id, video)  # schema 7: the old rows have no confidence
        assert old is not None and old.confidence is None and old.labels.tolist() == ["SR"] * 5 + ["TR"] * 5


def test_training_job_is_created_with_its_run_and_refuses_a_busy_video(store: Store) -> None:
    video = add_demo_video(store)
    job = store.create_training_job(video, "fast", {"steps": 3}, now=5.0)
    assert (job.kind, job.run_id, job.video_id, job.status, job.pid, job.cancel_requested) == ("train", 1, video, "queued", None, False)
    with pytest.raises(JobConflictError, match=r"^run 1 is already training video 1 \(queued\); cancel it or wait"):
        store.create_training_job(video, "fast", {"steps": 3})
    assert [r.id for r in store.list_runs()] == [1]  # the refused job left no run behind
    with pytest.raises(StoreError, match=r"run 1 is 'queued': labelling a video needs a finished \('done'\) run"):
        store.create_prediction_job(1, video)
    other = add_demo_video(store, fingerprint="fp-b", name="b.mp4")
    assert store.create_training_job(other, "fast", {}).run_id == 2  # another video is free
    assert store.active_job(video) == job and [j.id for j in store.list_jobs(active_only=True)] == [2, 1]


def test_run_status_moves_its_training_job_in_the_same_transaction(store: Store) -> None:
    video = add_demo_video(store)  # t001
    job = store.create_training_job(video, "fast", {})  # run t002, job t003
    store.update_run(job.run_id, status="running")  # t004
    assert (store.get_job(job.id).status, store.get_job(job.id).started_at) == ("running", "t004")
    store.update_run(job.run_id, status="failed", error="boom")  # t005
    failed = store.get_job(job.id)
    assert (failed.status, failed.error, failed.finished_at, failed.active) == ("failed", "boom", "t005", False)
    assert store.active_job(video) is None
    store.create_training_job(video, "fast", {})  # the video is free again


def test_prediction_job_status_transitions_and_cancel_flag(store: Store) -> None:
    video = add_demo_video(store)
    other = add_demo_video(store, fingerprint="fp-b", name="b.mp4")
    run = store.create_training_job(video, "fast", {}).run_id
    store.update_job_status(store.training_job(run).id, "running")  # a training job moves its run
    store.update_job_status(store.training_job(run).id, "done")
    assert store.get_run(run).status == "done"
    job = store.create_prediction_job(run, other)
    with pytest.raises(JobConflictError, match=rf"job {job.id} is already labelling video {other} with run {run} \(queued\)"):
        store.create_prediction_job(run, other)
    assert store.job_heartbeat(job.id, now=7.0) is False
    assert store.request_job_cancel(job.id).cancel_requested is True
    assert store.update_job_progress(job.id, frames_done=3, frames_total=10, now=8.0) is True
    stored = store.get_job(job.id)
    assert (stored.frames_done, stored.frames_total, stored.heartbeat_at) == (3, 10, 8.0)
    assert store.update_job_status(job.id, "cancelled").status == "cancelled"
    assert store.get_run(run).status == "done"  # a prediction job leaves its run alone
    with pytest.raises(StoreError, match=rf"job {job.id} is 'cancelled': cannot become 'running'"):
        store.update_job_status(job.id, "running")
    with pytest.raises(StoreError, match=rf"job {job.id} \(run {run}\) is 'cancelled': expected a queued or running job"):
        store.request_job_cancel(job.id)


def test_job_progress_and_worker_validation(store: Store) -> None:
    video = add_demo_video(store)
    job = store.create_training_job(video, "fast", {})
    attached = store.attach_job_worker(job.id, 4321, "box", 99, now=3.0)
    assert (attached.pid, attached.host, attached.process_start, attached.heartbeat_at) == (4321, "box", 99, 3.0)
    store.update_job_progress(job.id, stage="training", step=2, total=9, loss=0.5, eta_s=7.0, loss_history=[(1, 0.7), (2, 0.5)])
    stored = store.get_job(job.id)
    assert (stored.stage, stored.step, stored.total, stored.loss, stored.eta_s, stored.loss_history) == (
        "training", 2, 9, 0.5, 7.0, ((1, 0.7), (2, 0.5)))
    before = store.get_job(job.id)
    for kwargs, message in [
        ({"step": -1}, r"job step -1: expected an integer >= 0"),
        ({"loss": float("nan")}, r"job loss nan: expected a finite number or None"),
        ({"loss_history": [(1, 0.5, 2)]}, r"loss history point 0 \(1, 0.5, 2\): expected a \(step, loss\) pair"),
        ({"loss_history": [(0, 1.0)] * 2001}, r"loss history of 2001 points: expected at most 2000"),
    ]:
        with pytest.raises(StoreError, match=message):
            store.update_job_progress(job.id, **kwargs)
    with pytest.raises(StoreError, match=r"worker pid 0: expected a process id >= 1"):
        store.attach_job_worker(job.id, 0, "box", None)
    with pytest.raises(StoreError, match=r"unknown job id 9: expected one of the stored jobs \(latest: \[1\]\)"):
        store.get_job(9)
    assert store.get_job(job.id) == before


def test_second_active_job_on_a_video_is_refused_by_the_file_itself(db_path: Path) -> None:
    with open_store(db_path) as s:
        video = add_demo_video(s)
        job = s.create_training_job(video, "fast", {})
        conn = s.db.conn
        # Another process that skipped the check would still be stopped by the partial unique index.
        with pytest.raises(sqlite3.IntegrityError, match="UNIQUE constraint failed: jobs.video_id"):
            conn.execute(
                "INSERT INTO jobs (kind, run_id, video_id, status, created_at, heartbeat_at) VALUES ('predict', ?, ?, 'running', 't', 0)",
                (job.run_id, video),
            )


# ------------------------------------------------------------------------------ clips (schema version 3)


def test_version_2_file_upgrades_to_clips_keeping_every_row(db_path: Path) -> None:
    with open_store(db_path, migrations=MIGRATIONS[:2], clock=FakeClock()) as s:
        video = add_demo_video(s, frames=10)
        old_schema_anchors(s, video, [(0, "SR")])
        # A run and its training job as a version-2 file holds them (this code's create_training_job
        # also writes schema 8's run_videos).
        run = s.db.conn.execute("INSERT INTO runs (video_id, preset, config_json, status, created_at, anchor_revision) "
                                "VALUES (?, 'fast', '{\"steps\": 3}', 'queued', 't', 0)", (video,)).lastrowid
        s.db.conn.execute("INSERT INTO jobs (kind, run_id, video_id, status, created_at, heartbeat_at) "
                          "VALUES ('train', ?, ?, 'queued', 't', 1.0)", (run, video))
    before = dump(db_path)
    with open_store(db_path, migrations=MIGRATIONS[:3], clock=FakeClock()) as s:
        assert user_version(s.db.conn) == 3
        after = dump(db_path)
        assert set(before) <= set(after)
        assert s.clips(video) == []


def test_clips_tile_the_video_in_order(store: Store) -> None:
    video = add_demo_video(store, frames=10)
    clips = store.set_clips(video, [("/a.mp4", "a.mp4", "fa", 0, 4), ("/b.mp4", "b.mp4", "fb", 4, 6)])
    assert [(c.position, c.name, c.start_frame, c.frame_count) for c in store.clips(video)] == [(0, "a.mp4", 0, 4), (1, "b.mp4", 4, 6)]
    assert store.clips(video) == clips
    with pytest.raises(StoreError, match=r"clip 2 \(b.mp4\): starts at frame 5 with 5 frames; expected to start at frame 4"):
        store.set_clips(video, [("/a.mp4", "a.mp4", "fa", 0, 4), ("/b.mp4", "b.mp4", "fb", 5, 5)])
    with pytest.raises(StoreError, match="cover 9 frames; expected its 10"):
        store.set_clips(video, [("/a.mp4", "a.mp4", "fa", 0, 4), ("/b.mp4", "b.mp4", "fb", 4, 5)])
    assert len(store.clips(video)) == 2  # a refused call changed nothing


def test_relabel_never_creates_an_anchor(store: Store) -> None:
    video = add_demo_video(store, frames=10)
    store.set_anchor(video, 3, "SR", "a")
    assert store.relabel_anchor(video, 3, "TR", "b") == Anchor(3, "TR")
    assert [h.action for h in store.history(video)] == ["add", "relabel"]
    store.delete_anchor(video, 3, "a")
    with pytest.raises(StoreError, match="has no anchor at frame 3"):
        store.relabel_anchor(video, 3, "AT", "b")
    assert store.anchors(video) == []


def recounted(store: Store, video: int, revision: int = 0) -> tuple[int, int, int]:
    """(undo count, redo count, edits since ``revision``) counted from the whole history, as schema 5
    did: the oracle for schema 6's kept counts."""
    from store.anchors import _EDIT_ACTIONS_SQL

    conn = store.db.conn

    def count(sql: str, *args: int) -> int:
        return conn.execute(sql, (video, *args)).fetchone()[0]

    return (
        count(f"SELECT COUNT(DISTINCT group_id) FROM anchor_history WHERE video_id = ? AND undone = 0 AND action IN {_EDIT_ACTIONS_SQL}"),
        count(f"SELECT COUNT(DISTINCT group_id) FROM anchor_history WHERE video_id = ? AND undone = 1 AND discarded = 0 "
              f"AND action IN {_EDIT_ACTIONS_SQL}"),
        count("SELECT COUNT(DISTINCT group_id) FROM anchor_history WHERE video_id = ? AND id > ?", revision),
    )


def test_kept_undo_counts_and_edits_since_match_a_recount_through_every_kind_of_change(store: Store) -> None:
    import random

    codes = ("SR", "TR", "AT")
    rng = random.Random(7)
    videos = [add_demo_video(store, frames=40), add_demo_video(store, frames=40, fingerprint="fp-b", name="b.mp4")]
    revisions = {v: [0] for v in videos}
    for step in range(400):
        video = rng.choice(videos)
        anchors = store.anchors(video)
        kind = rng.choice(["set", "set", "move", "delete", "import", "typical", "undo", "undo", "redo", "redo"])
        free = [f for f in range(40) if f not in {a.frame for a in anchors}]
        if kind == "set":
            store.set_anchor(video, rng.randrange(40), rng.choice(codes), "a")
        elif kind == "move" and anchors:
            store.move_anchor(video, rng.choice(anchors).frame, rng.choice(free), "a")
        elif kind == "delete" and anchors:
            store.delete_anchor(video, rng.choice(anchors).frame, "a")
        elif kind == "import":
            frames = sorted(rng.sample(range(40), rng.randrange(1, 5)))
            store.replace_anchors(video, [Anchor(f, rng.choice(codes)) for f in frames], None, "a")
        elif kind == "typical" and anchors:
            store.set_typical_frame(video, anchors[0].label, anchors[0].frame, "a")
        elif kind == "undo":
            store.undo(video, "a")
        elif kind == "redo":
            store.redo(video, "a")
        revisions[video].append(store.anchor_revision(video))
        for v in videos:
            undo, redo, _ = recounted(store, v)
            assert store.undo_counts(v) == (undo, redo), (step, kind, v)
            for r in rng.sample(revisions[v], min(3, len(revisions[v]))):
                assert store.edits_since(v, r) == recounted(store, v, r)[2], (step, kind, v, r)
    assert all(store.undo_counts(v) != (0, 0) for v in videos)  # the walk did build up history


def test_an_edit_costs_the_same_at_thousands_of_edits_as_at_a_few(store: Store) -> None:
    # Schema 6: no statement an edit or a page refresh runs may read the whole history. Counted in
    # SQLite virtual-machine steps (exact, unlike time): a scan of 2,000 rows would cost many times more.
    from server.web.snapshot import read_snapshot

    codes = ("SR", "TR", "AT")
    video = add_demo_video(store, frames=60)
    conn = store.db.conn

    def vm_steps(action) -> int:
        steps = [0]

        def tick() -> int:
            steps[0] += 1
            return 0

        conn.set_progress_handler(tick, 10)
        try:
            action()
        finally:
            conn.set_progress_handler(None, 0)
        return steps[0]

    def edit(k: int) -> None:
        store.set_anchor(video, k % 50, codes[k % 3], "a")  # a new label every time: always one history row

    def one_round(k: int) -> int:
        return (vm_steps(lambda: edit(k)) + vm_steps(lambda: store.undo(video, "a")) + vm_steps(lambda: store.redo(video, "a"))
                + vm_steps(lambda: read_snapshot(store, video)) + vm_steps(lambda: store.edits_since(video, 1)))

    for k in range(60):
        edit(k)
    few = one_round(60)
    for k in range(61, 2000):
        edit(k)
    assert store.edits_since(video, 0) > 1900
    many = one_round(2000)
    assert many <= 1.5 * few, (few, many)


def test_a_version_5_history_gets_its_group_numbers_and_undo_count_from_migration_6(db_path: Path) -> None:
    with open_store(db_path, migrations=MIGRATIONS[:5], clock=FakeClock()) as s:
        a, b = add_demo_video(s, frames=10), add_demo_video(s, frames=10, fingerprint="fp-b", name="b.mp4")
        # (video, group, action, undone, discarded): two videos interleaved; on a, group 3 was undone
        # (group 5 is that undo) and is redoable, group 2 was undone and then discarded by an edit.
        rows = [(a, 1, "add", 0, 0), (b, 2, "add", 1, 1), (a, 3, "move", 1, 0), (b, 4, "undo", 0, 0),
                (a, 5, "undo", 0, 0), (b, 6, "import", 0, 0), (b, 6, "import", 0, 0), (a, 7, "add", 0, 0)]
        s.db.conn.executemany(
            "INSERT INTO anchor_history (video_id, group_id, action, target, frame_after, label_after, author, at, undone, discarded) "
            "VALUES (?, ?, ?, 'anchor', 1, 'SR', 'ann', 't', ?, ?)", rows)
    with open_store(db_path, clock=FakeClock()) as s:
        seqs = s.db.conn.execute("SELECT video_id, group_id, video_seq FROM anchor_history ORDER BY id").fetchall()
        assert seqs == [(a, 1, 1), (b, 2, 1), (a, 3, 2), (b, 4, 2), (a, 5, 3), (b, 6, 3), (b, 6, 3), (a, 7, 4)]
        for video in (a, b):
            undo, redo, _ = recounted(s, video)
            assert s.undo_counts(video) == (undo, redo)
            ends = [0, 1, 2, 3, 4, 5, 7, 8]  # revisions fall between groups (id 6 is inside group 6)
            assert [s.edits_since(video, r) for r in ends] == [recounted(s, video, r)[2] for r in ends]
        assert s.undo_counts(a) == (2, 1) and s.undo_counts(b) == (1, 0)


def test_a_version_7_run_gets_its_one_training_video_from_migration_8(db_path: Path) -> None:
    with open_store(db_path, migrations=MIGRATIONS[:7], clock=FakeClock()) as s:
        video = add_demo_video(s, frames=10)
        s.db.conn.execute("INSERT INTO runs (video_id, preset, config_json, status, created_at, anchor_revision) "
                          "VALUES (?, 'transfer', '{}', 'done', 't', 4)", (video,))
    with open_store(db_path, clock=FakeClock()) as s:
        (run,) = s.list_runs(video_id=video)
        assert run.training_videos == (video,) and s.run_videos(run.id) == {video: 4} and run.trains_on(video)


def test_a_run_on_several_videos_records_each_one_and_its_revision(store: Store) -> None:
    a, b = add_demo_video(store, frames=10), add_demo_video(store, frames=10, fingerprint="fp-b", name="b.mp4")
    c = add_demo_video(store, frames=10, fingerprint="fp-c", name="c.mp4")
    store.set_anchor(b, 3, "SR", "ann")
    run = store.create_run([b, a], "transfer", {"train": {}})
    assert (run.video_id, run.training_videos, run.anchor_revision) == (b, (b, a), store.anchor_revision(b))
    assert store.run_videos(run.id) == {b: store.anchor_revision(b), a: 0}
    assert [r.id for r in store.list_runs(video_id=a)] == [run.id] == [r.id for r in store.list_runs(video_id=b)]
    assert store.list_runs(video_id=c) == [] and run.trains_on(a) and not run.trains_on(c)
    store.set_anchor(a, 1, "TR", "ann")
    moved = store.update_run(run.id, status="running", anchor_revisions={a: store.anchor_revision(a)})
    assert store.run_videos(run.id)[a] == store.anchor_revision(a) and moved.anchor_revision == store.anchor_revision(b)
    with pytest.raises(StoreError, match=rf"run {run.id} does not train on video\(s\) \[{c}\]"):
        store.update_run(run.id, anchor_revisions={c: 0})
    with pytest.raises(StoreError, match="each video may be listed once"):
        store.create_run([a, a], "transfer", {})
    with pytest.raises(StoreError, match="at least one training video"):
        store.create_run([], "transfer", {})
    with pytest.raises(StoreError, match="unknown video id 99"):
        store.create_run([a, 99], "transfer", {})
    assert [r.id for r in store.list_runs()] == [run.id]  # the refused runs left nothing behind


def test_each_annotator_keeps_an_anchor_set_of_a_video(store: Store) -> None:
    video = add_demo_video(store, frames=10)
    store.set_anchor(video, 0, "SR", "ana")
    store.set_anchor(video, 4, "TR", "ana")
    ana = store.save_anchor_set(video, "ana")  # the stored anchors as they are now
    assert ana.anchors == (Anchor(0, "SR"), Anchor(4, "TR")) and ana.author == "ana"
    store.save_anchor_set(video, "bo", [Anchor(6, "AT"), Anchor(0, "SR")])
    assert [s.author for s in store.anchor_sets(video)] == ["ana", "bo"]
    assert store.anchor_set(video, "bo").anchors == (Anchor(0, "SR"), Anchor(6, "AT"))
    store.save_anchor_set(video, "bo", [Anchor(1, "TR")])  # saved again: replaced
    assert store.anchor_set(video, "bo").anchors == (Anchor(1, "TR"),)
    assert store.anchors(video) == [Anchor(0, "SR"), Anchor(4, "TR")]  # the reference is untouched
    with pytest.raises(StoreError, match=r"video 1 has no anchor set by 'cy'; its sets: ana, bo"):
        store.anchor_set(video, "cy")
    with pytest.raises(StoreError, match=r"frame 10 is outside video 1 \(0..9\)"):
        store.save_anchor_set(video, "cy", [Anchor(10, "SR")])
    with pytest.raises(StoreError, match="unknown label 'XX'"):
        store.save_anchor_set(video, "cy", [Anchor(1, "XX")])
    store.delete_anchor_set(video, "bo")
    assert [s.author for s in store.anchor_sets(video)] == ["ana"]
    store.add_user("dee")
    with pytest.raises(StoreError, match=r"author 'ana' is not an annotator of this project: expected one of \['dee'\]"):
        store.save_anchor_set(video, "ana")


def test_each_reviewer_keeps_a_verdict_and_the_span_shows_the_latest(store: Store) -> None:
    video = add_demo_video(store, frames=10)
    run = store.create_run(video, "fast", {})
    store.set_verdict(run.id, video, 2, 4, "FN", "wrong", "ana")
    store.set_verdict(run.id, video, 2, 4, "AG", "could be", "bo")
    store.set_verdict(run.id, video, 6, 7, "AG", "", "ana")
    mine = [(v.start_frame, v.author, v.verdict) for v in store.reviewer_verdicts(run.id, video)]
    assert mine == [(2, "ana", "FN"), (2, "bo", "AG"), (6, "ana", "AG")]
    assert [(v.start_frame, v.verdict, v.author) for v in store.verdicts(run.id, video)] == [(2, "AG", "bo"), (6, "AG", "ana")]
    assert store.clear_verdict(run.id, video, 2, 4, author="bo")  # bo withdraws: ana's stands again
    assert [(v.verdict, v.author) for v in store.verdicts(run.id, video)][0] == ("FN", "ana")
    assert not store.clear_verdict(run.id, video, 2, 4, author="bo")
    assert store.clear_verdict(run.id, video, 6, 7)  # no author: the span's verdicts, every reviewer's
    assert [(v.start_frame, v.author) for v in store.reviewer_verdicts(run.id)] == [(2, "ana")]


def test_dismissed_suggestions_are_remembered_per_run_and_video(store: Store) -> None:
    video = add_demo_video(store, frames=10)
    run = store.create_run(video, "fast", {})
    other = store.create_run(video, "fast", {})
    assert store.dismiss_suggestion(run.id, video, 4, "add", "ana")
    assert not store.dismiss_suggestion(run.id, video, 4, "add", "bo")  # already dismissed
    assert store.dismiss_suggestion(run.id, video, 4, "check", "ana")  # another kind at the same frame
    assert store.dismissed_suggestions(run.id, video) == {(4, "add"), (4, "check")}
    assert store.dismissed_suggestions(other.id, video) == set()  # a new run's suggestions start afresh
    with pytest.raises(StoreError, match="suggestion kind"):
        store.dismiss_suggestion(run.id, video, 4, "move", "ana")
    with pytest.raises(StoreError, match="frame 10"):
        store.dismiss_suggestion(run.id, video, 10, "add", "ana")
    assert store.dismissed_suggestions(run.id, video) == {(4, "add"), (4, "check")}  # refusals changed nothing
    assert store.restore_suggestions(run.id, video) == 2 and store.dismissed_suggestions(run.id, video) == set()
