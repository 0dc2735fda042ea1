"""scenemark's SQLite store (sqlite-utils, WAL): plain values in and out, no torch."""

from .database import BUSY_TIMEOUT_S, DEFAULT_DB_PATH, Store, open_store, utc_now
from .errors import JobConflictError, MigrationError, StoreError
from .records import (
    ACTIVE_JOB_STATUSES,
    JOB_KINDS,
    RUN_STATUSES,
    VERDICTS,
    VIDEO_KINDS,
    HistoryEntry,
    Job,
    Predictions,
    Run,
    StoredAnchor,
    TrainingSnapshot,
    Trajectory,
    UndoStep,
    Verdict,
    Video,
)
from .schema import MIGRATIONS, Migration, migrate, sql_migration, user_version

__all__ = [
    "ACTIVE_JOB_STATUSES",
    "BUSY_TIMEOUT_S",
    "DEFAULT_DB_PATH",
    "MIGRATIONS",
    "RUN_STATUSES",
    "VERDICTS",
    "VIDEO_KINDS",
    "HistoryEntry",
    "JOB_KINDS",
    "Job",
    "JobConflictError",
    "Migration",
    "MigrationError",
    "Predictions",
    "Run",
    "Store",
    "StoreError",
    "StoredAnchor",
    "TrainingSnapshot",
    "Trajectory",
    "UndoStep",
    "Verdict",
    "Video",
    "migrate",
    "open_store",
    "sql_migration",
    "user_version",
    "utc_now",
]
