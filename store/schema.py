"""Schema versions of the scenemark database and the migrations between them.

The file's version is ``PRAGMA user_version``: the number of migrations applied. Migrations are an
ordered list; version N is reached by applying migration N to a file at version N-1. A later schema
change appends a migration (never edits an old one) so that old files upgrade without loss. For the
same reason a migration holds its own literals (tables, seed rows) rather than reading constants the
code may change later.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

from .errors import MigrationError


@dataclass(frozen=True)
class Migration:
    """Step from schema version ``version - 1`` to ``version``; ``apply`` runs inside one transaction."""

    version: int
    name: str
    apply: Callable[[sqlite3.Connection], None]


def sql_statements(sql: str) -> Iterator[str]:
    """Split a script into complete statements (``executescript`` would commit the open transaction)."""
    pending = ""
    for piece in sql.split(";"):
        pending += piece + ";"
        if sqlite3.complete_statement(pending):
            if pending.strip(" \t\r\n;"):
                yield pending.strip()
            pending = ""
    if pending.strip(" \t\r\n;"):
        raise MigrationError(f"incomplete SQL statement at the end of a migration script: {pending!r}")


def sql_migration(version: int, name: str, sql: str) -> Migration:
    """A migration that runs a SQL script, statement by statement, in the migration's transaction."""

    def apply(conn: sqlite3.Connection) -> None:
        for statement in sql_statements(sql):
            conn.execute(statement)

    return Migration(version, name, apply)


_V1_TABLES = """
CREATE TABLE videos (
    id INTEGER PRIMARY KEY,
    path TEXT NOT NULL,
    name TEXT NOT NULL,
    fingerprint TEXT NOT NULL UNIQUE,
    fps REAL NOT NULL CHECK (fps > 0),
    frame_count INTEGER NOT NULL CHECK (frame_count >= 0),
    width INTEGER NOT NULL CHECK (width > 0),
    height INTEGER NOT NULL CHECK (height > 0),
    kind TEXT NOT NULL CHECK (kind IN ('file', 'images')),
    cache_dir TEXT,
    created_at TEXT NOT NULL
);
CREATE INDEX videos_path ON videos (path);
CREATE INDEX videos_name ON videos (name);

CREATE TABLE categories (
    code TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    color TEXT NOT NULL,
    position INTEGER NOT NULL
);

CREATE TABLE anchors (
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    frame INTEGER NOT NULL CHECK (frame >= 0),
    label TEXT NOT NULL REFERENCES categories (code),
    author TEXT NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    UNIQUE (video_id, frame)
);

CREATE TABLE typical_frames (
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    category TEXT NOT NULL REFERENCES categories (code),
    frame INTEGER NOT NULL CHECK (frame >= 0),
    PRIMARY KEY (video_id, category)
);

CREATE TABLE trajectories (
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    frame INTEGER NOT NULL CHECK (frame >= 0),
    x REAL NOT NULL,
    y REAL NOT NULL,
    source TEXT NOT NULL,
    PRIMARY KEY (video_id, frame)
);

CREATE TABLE runs (
    id INTEGER PRIMARY KEY,
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    preset TEXT NOT NULL,
    config_json TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('queued', 'running', 'done', 'failed', 'cancelled')),
    error TEXT,
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    checkpoint_path TEXT,
    embeddings_path TEXT,
    anchor_revision INTEGER NOT NULL,
    metrics_json TEXT
);
CREATE INDEX runs_video ON runs (video_id);

-- One row per (run, video) that has predictions: the order of the divergence columns.
CREATE TABLE prediction_sets (
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    codes_json TEXT NOT NULL,
    created_at TEXT NOT NULL,
    PRIMARY KEY (run_id, video_id)
);

CREATE TABLE predictions (
    run_id INTEGER NOT NULL,
    video_id INTEGER NOT NULL,
    frame INTEGER NOT NULL CHECK (frame >= 0),
    label TEXT NOT NULL,
    divergences_json TEXT NOT NULL,
    PRIMARY KEY (run_id, video_id, frame),
    FOREIGN KEY (run_id, video_id) REFERENCES prediction_sets (run_id, video_id) ON DELETE CASCADE
);

CREATE TABLE verdicts (
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    start_frame INTEGER NOT NULL CHECK (start_frame >= 0),
    end_frame INTEGER NOT NULL CHECK (end_frame >= start_frame),
    verdict TEXT NOT NULL CHECK (verdict IN ('FN', 'AG')),
    note TEXT NOT NULL DEFAULT '',
    author TEXT NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    PRIMARY KEY (run_id, video_id, start_frame, end_frame)
);

-- Every change to anchors and typical frames, in order. A group is one user action (an import is
-- one group); undo/redo write their own groups (action 'undo'/'redo', ref_group = the group they
-- reverted or re-applied), so replaying all rows in id order reproduces the current state.
CREATE TABLE anchor_history (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    group_id INTEGER NOT NULL,
    action TEXT NOT NULL
        CHECK (action IN ('add', 'relabel', 'move', 'delete', 'import', 'undo', 'redo')),
    target TEXT NOT NULL CHECK (target IN ('anchor', 'typical')),
    frame_before INTEGER,
    label_before TEXT,
    frame_after INTEGER,
    label_after TEXT,
    author TEXT NOT NULL,
    at TEXT NOT NULL,
    undone INTEGER NOT NULL DEFAULT 0 CHECK (undone IN (0, 1)),
    discarded INTEGER NOT NULL DEFAULT 0 CHECK (discarded IN (0, 1)),
    ref_group INTEGER,
    CHECK ((frame_before IS NULL) = (label_before IS NULL)),
    CHECK ((frame_after IS NULL) = (label_after IS NULL)),
    CHECK (frame_before IS NOT NULL OR frame_after IS NOT NULL)
);
CREATE INDEX anchor_history_video_group ON anchor_history (video_id, group_id);
"""


# The categories a new database starts with: the paper's three (annotator.core.categories'
# DEFAULT_CATEGORIES when this migration was written), frozen here so that a later change to that
# constant cannot change what migration 1 does.
V1_SEED_CATEGORIES = (
    ("SR", "straight road", "#3b82f6", 0),
    ("TR", "turn road", "#f59e0b", 1),
    ("AT", "alerting traffic", "#ef4444", 2),
)


def _v1_initial(conn: sqlite3.Connection) -> None:
    for statement in sql_statements(_V1_TABLES):
        conn.execute(statement)
    # Seeded once, here: a later rename of a default survives reopening.
    conn.executemany("INSERT INTO categories (code, name, color, position) VALUES (?, ?, ?, ?)", V1_SEED_CATEGORIES)


# Background jobs (issue 5): one row per training or prediction job, with the worker process that
# runs it, a heartbeat and live progress. A separate table rather than columns on ``runs`` so that the
# frequent progress writes touch a small row and the Run record keeps its shape. A training job's
# status mirrors its run's (Store.update_run changes both in one transaction).
_V2_JOBS = """
CREATE TABLE jobs (
    id INTEGER PRIMARY KEY,
    kind TEXT NOT NULL CHECK (kind IN ('train', 'predict')),
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    status TEXT NOT NULL CHECK (status IN ('queued', 'running', 'done', 'failed', 'cancelled')),
    error TEXT,
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    pid INTEGER,
    host TEXT,
    process_start INTEGER,
    heartbeat_at REAL NOT NULL,
    cancel_requested INTEGER NOT NULL DEFAULT 0 CHECK (cancel_requested IN (0, 1)),
    stage TEXT,
    step INTEGER NOT NULL DEFAULT 0 CHECK (step >= 0),
    total INTEGER NOT NULL DEFAULT 0 CHECK (total >= 0),
    loss REAL,
    eta_s REAL,
    frames_done INTEGER NOT NULL DEFAULT 0 CHECK (frames_done >= 0),
    frames_total INTEGER NOT NULL DEFAULT 0 CHECK (frames_total >= 0),
    loss_history_json TEXT NOT NULL DEFAULT '[]'
);
CREATE UNIQUE INDEX jobs_train_run ON jobs (run_id) WHERE kind = 'train';
-- One job per video at a time, enforced by the file itself (two servers on one database included).
CREATE UNIQUE INDEX jobs_active_video ON jobs (video_id) WHERE status IN ('queued', 'running');
CREATE INDEX jobs_run ON jobs (run_id);
"""

# Joined videos (issue 6): the clips a project video was joined from, in order, so the cut between
# two clips is recorded (a scene change the driver did not mark) rather than hidden.
_V3_CLIPS = """
CREATE TABLE clips (
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    position INTEGER NOT NULL CHECK (position >= 0),
    path TEXT NOT NULL,
    name TEXT NOT NULL,
    fingerprint TEXT NOT NULL,
    start_frame INTEGER NOT NULL CHECK (start_frame >= 0),
    frame_count INTEGER NOT NULL CHECK (frame_count >= 1),
    PRIMARY KEY (video_id, position)
);
"""

# Annotators of a shared server (issue 18): one row per name; only the SHA-256 of the login token is
# kept (the token itself is shown once, when the user is added). Revoking clears the hash and keeps
# the row, so the name on past edits still names someone known; a revoked name can be given a new
# token later. Names are unique without regard to case: "Ana" and "ana" would read as one person.
_V4_USERS = """
CREATE TABLE users (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE COLLATE NOCASE,
    token_sha256 TEXT UNIQUE CHECK (token_sha256 IS NULL OR length(token_sha256) = 64),
    created_at TEXT NOT NULL,
    token_issued_at TEXT,
    revoked_at TEXT,
    CHECK ((token_sha256 IS NULL) = (revoked_at IS NOT NULL)),
    CHECK ((token_sha256 IS NULL) = (token_issued_at IS NULL))
);
"""

# Many edits on one video (issue 18's load bench: 30,000 in ten minutes): the latest revision
# (MAX(id)) and "edits since revision R" by an index instead of a scan of the whole history, and the
# undo count from a small covering index of the edit rows. The IN list is the one store.anchors
# queries with (a partial index is used only when the query's WHERE repeats it).
_V5_HISTORY_INDEXES = """
CREATE INDEX anchor_history_video_id ON anchor_history (video_id, id);
CREATE INDEX anchor_history_undo ON anchor_history (video_id, undone, group_id)
    WHERE action IN ('add', 'relabel', 'move', 'delete', 'import');
"""

# Every statement an anchor edit runs must cost the same at 30,000 edits as at 30 (issue 18: ten
# annotators for ten minutes). Schema 5 left four that read the whole history: the next group id
# (a global MAX(group_id)), reading and flagging one group (WHERE group_id = ?), emptying the redo
# stack, and counting undoable edits and edits since a revision (COUNT over every edit). Here:
# an index on group_id; a partial index on the live redo stack (the rows that statement touches);
# ``video_seq``, the per-video ordinal of the row's group, so "edits since revision R" is two index
# lookups; and ``anchor_undo``, the count of undoable edit groups, kept by store.anchors in the
# same transaction as each edit, undo and redo (the redo count comes from the small partial index).
_V6_HISTORY_COUNTS = """
CREATE INDEX anchor_history_group ON anchor_history (group_id);
CREATE INDEX anchor_history_redo ON anchor_history (video_id, group_id) WHERE undone = 1 AND discarded = 0;
ALTER TABLE anchor_history ADD COLUMN video_seq INTEGER NOT NULL DEFAULT 0;
UPDATE anchor_history SET video_seq = ranked.seq
    FROM (SELECT id, DENSE_RANK() OVER (PARTITION BY video_id ORDER BY group_id) AS seq FROM anchor_history) AS ranked
    WHERE ranked.id = anchor_history.id;
CREATE TABLE anchor_undo (
    video_id INTEGER PRIMARY KEY REFERENCES videos (id) ON DELETE CASCADE,
    groups INTEGER NOT NULL CHECK (groups >= 0)
);
INSERT INTO anchor_undo (video_id, groups)
    SELECT video_id, COUNT(DISTINCT group_id) FROM anchor_history
    WHERE undone = 0 AND action IN ('add', 'relabel', 'move', 'delete', 'import') GROUP BY video_id;
"""

# How sure a run is of each frame's label (issue 14's calibrated scores, which issue 16's review
# ranks by): a probability, NULL for predictions stored before there was one or by a run without
# a calibration.
_V7_CONFIDENCE = """
ALTER TABLE predictions ADD COLUMN confidence REAL CHECK (confidence IS NULL OR (confidence >= 0 AND confidence <= 1));
"""

# Runs trained on several videos (issue 17): one row per training video in the order the run was
# asked for; position 0 is ``runs.video_id`` (the video its jobs and the page's run list key on) and
# its ``anchor_revision`` repeats the run's. Every run made before has its one video copied here, so
# "which videos trained run R" has one answer for every run.
_V8_RUN_VIDEOS = """
CREATE TABLE run_videos (
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    position INTEGER NOT NULL CHECK (position >= 0),
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    anchor_revision INTEGER NOT NULL CHECK (anchor_revision >= 0),
    PRIMARY KEY (run_id, position),
    UNIQUE (run_id, video_id)
);
CREATE INDEX run_videos_video ON run_videos (video_id);
INSERT INTO run_videos (run_id, position, video_id, anchor_revision) SELECT id, 0, video_id, anchor_revision FROM runs;
"""

# Anchor sets per annotator (issue 17): each annotator's own copy of a video's anchors, kept beside
# the stored anchors (the reference), compared and merged (store.anchor_sets).
_V9_ANCHOR_SETS = """
CREATE TABLE anchor_sets (
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    author TEXT NOT NULL,
    anchors_json TEXT NOT NULL,
    saved_at TEXT NOT NULL,
    PRIMARY KEY (video_id, author)
);
"""

# Verdicts per reviewer (issue 17): each reviewer's own FN/AG on a span, so two reviewers' judgements
# of the same run can be compared; ``verdicts`` keeps the span's verdict that Table I counts (the
# latest reviewer's). Every verdict made before is its author's.
_V10_REVIEWER_VERDICTS = """
CREATE TABLE reviewer_verdicts (
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    start_frame INTEGER NOT NULL CHECK (start_frame >= 0),
    end_frame INTEGER NOT NULL CHECK (end_frame >= start_frame),
    author TEXT NOT NULL,
    verdict TEXT NOT NULL CHECK (verdict IN ('FN', 'AG')),
    note TEXT NOT NULL DEFAULT '',
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    PRIMARY KEY (run_id, video_id, start_frame, end_frame, author)
);
INSERT INTO reviewer_verdicts (run_id, video_id, start_frame, end_frame, author, verdict, note, created_at, updated_at)
    SELECT run_id, video_id, start_frame, end_frame, author, verdict, note, created_at, updated_at FROM verdicts;
"""

# Suggested anchors a reviewer dismissed (issue 16): remembered per run and video, so the page and
# ``scenemark suggest`` stop offering them; a new run's suggestions start afresh.
_V11_DISMISSED_SUGGESTIONS = """
CREATE TABLE dismissed_suggestions (
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    video_id INTEGER NOT NULL REFERENCES videos (id) ON DELETE CASCADE,
    frame INTEGER NOT NULL CHECK (frame >= 0),
    kind TEXT NOT NULL CHECK (kind IN ('add', 'check')),
    author TEXT NOT NULL,
    dismissed_at TEXT NOT NULL,
    PRIMARY KEY (run_id, video_id, frame, kind)
);
"""

MIGRATIONS: tuple[Migration, ...] = (
    Migration(1, "initial schema", _v1_initial),
    sql_migration(2, "background jobs", _V2_JOBS),
    sql_migration(3, "clips of joined videos", _V3_CLIPS),
    sql_migration(4, "annotators of a shared server", _V4_USERS),
    sql_migration(5, "history indexes for many edits", _V5_HISTORY_INDEXES),
    sql_migration(6, "edit counts that do not read the whole history", _V6_HISTORY_COUNTS),
    sql_migration(7, "a confidence per predicted frame", _V7_CONFIDENCE),
    sql_migration(8, "runs trained on several videos", _V8_RUN_VIDEOS),
    sql_migration(9, "anchor sets per annotator", _V9_ANCHOR_SETS),
    sql_migration(10, "verdicts per reviewer", _V10_REVIEWER_VERDICTS),
    sql_migration(11, "dismissed suggested anchors", _V11_DISMISSED_SUGGESTIONS),
)


def user_version(conn: sqlite3.Connection) -> int:
    """The schema version recorded in the file (0 for a new, empty file)."""
    return int(conn.execute("PRAGMA user_version").fetchone()[0])


def _check_migration_list(migrations: Sequence[Migration]) -> None:
    for position, migration in enumerate(migrations, start=1):
        if migration.version != position:
            raise MigrationError(
                f"migration {migration.name!r} has version {migration.version}; "
                f"expected {position} (versions must be 1, 2, 3, ... in order)"
            )


def migrate(conn: sqlite3.Connection, migrations: Sequence[Migration] = MIGRATIONS) -> int:
    """Apply the pending migrations, each in its own IMMEDIATE transaction; return the new version.

    ``conn`` must be in driver autocommit mode (``isolation_level=None``) with no open transaction.
    Foreign keys are switched off while migrating (table rebuilds need that) and checked before
    each commit instead.
    """
    _check_migration_list(migrations)
    found = user_version(conn)
    if found > len(migrations):
        raise MigrationError(
            f"database schema version {found} is newer than this scenemark "
            f"(knows versions up to {len(migrations)}); upgrade scenemark to open it"
        )
    if found == len(migrations):
        return found
    conn.execute("PRAGMA foreign_keys = OFF")  # a no-op inside a transaction, so set it before
    try:
        for migration in migrations[found:]:
            conn.execute("BEGIN IMMEDIATE")
            try:
                # Another process may have migrated while we waited for the write lock.
                if user_version(conn) < migration.version:
                    migration.apply(conn)
                    violations = conn.execute("PRAGMA foreign_key_check").fetchall()
                    if violations:
                        raise MigrationError(
                            f"migration {migration.version} ({migration.name}) left "
                            f"{len(violations)} broken foreign keys, e.g. {violations[0]}"
                        )
                    conn.execute(f"PRAGMA user_version = {int(migration.version)}")
                conn.execute("COMMIT")
            except BaseException as exc:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                if isinstance(exc, sqlite3.Error):
                    raise MigrationError(
                        f"migration {migration.version} ({migration.name}) failed: {exc}"
                    ) from exc
                raise
    finally:
        conn.execute("PRAGMA foreign_keys = ON")
    return user_version(conn)
