"""The scenemark store: one SQLite file (WAL) shared by the UI process and training processes.

Every public method that writes is one ``BEGIN IMMEDIATE ... COMMIT`` transaction and returns after
the commit. IMMEDIATE takes the write lock before the first read, so a second process waits (busy
timeout) instead of failing with "database is locked" when it upgrades a read to a write. A Store
may be shared by threads (viser runs callbacks on a pool): a lock serialises its transactions.
"""

from __future__ import annotations

import os
import sqlite3
import threading
from contextlib import AbstractContextManager, contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from sqlite_utils import Database

from .anchor_sets import AnchorSetTable
from .anchors import AnchorTable
from .errors import StoreError
from .jobs import JobTable
from .runs import RunTable
from .schema import MIGRATIONS, Migration, migrate
from .users import UserTable
from .videos import VideoTable

DEFAULT_DB_PATH = Path("./scenemark-data/scenemark.db")
BUSY_TIMEOUT_S = 10.0


def utc_now() -> str:
    """The current time as ISO 8601 UTC with milliseconds (the store's timestamp format)."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def open_store(
    path: str | os.PathLike[str] = DEFAULT_DB_PATH,
    *,
    migrations: Sequence[Migration] = MIGRATIONS,
    clock: Callable[[], str] = utc_now,
    busy_timeout_s: float = BUSY_TIMEOUT_S,
) -> "Store":
    """Open (creating parent folders and the file if needed) and migrate the store at ``path``.

    The connection uses WAL, ``synchronous=NORMAL``, ``foreign_keys=ON`` and a busy timeout, so a
    UI process and a training process can both write. ``migrations`` and ``clock`` are injectable
    for tests.
    """
    file_path = Path(path)
    file_path.parent.mkdir(parents=True, exist_ok=True)
    # isolation_level=None: the driver opens no implicit transactions; the store's are explicit.
    conn = sqlite3.connect(
        str(file_path), timeout=busy_timeout_s, isolation_level=None, check_same_thread=False
    )
    try:
        conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
        db = Database(conn, execute_plugins=False)
        db.enable_wal()
        conn.execute("PRAGMA synchronous = NORMAL")
        migrate(conn, migrations)
        conn.execute("PRAGMA foreign_keys = ON")
    except BaseException:
        conn.close()
        raise
    return Store(db, file_path, clock)


class Store(VideoTable, AnchorTable, AnchorSetTable, RunTable, JobTable, UserTable):
    """Videos, categories, anchors with undo/redo, trajectories, runs, predictions, verdicts, jobs and users.

    This class holds the connection, its lock and the transactions; the methods live in one mixin
    per concern: VideoTable (store.videos), AnchorTable (store.anchors), RunTable (store.runs),
    JobTable (store.jobs) and UserTable (store.users).
    """

    def __init__(self, db: Database, path: Path, clock: Callable[[], str] = utc_now) -> None:
        self.db = db
        self.path = path
        self._clock = clock
        self._lock = threading.RLock()
        self._depth = 0  # >0 while this Store has a transaction open
        self._closed = False

    # ---------------------------------------------------------------- lifecycle and transactions

    def close(self) -> None:
        """Close the connection (idempotent)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self.db.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _connection(self) -> sqlite3.Connection:
        if self._closed:
            raise StoreError(f"store {str(self.path)!r} is closed")
        return self.db.conn

    @contextmanager
    def _transaction(self, begin: str) -> Iterator[sqlite3.Connection]:
        with self._lock:
            conn = self._connection()
            if self._depth:  # called from inside another of this Store's transactions: join it
                yield conn
                return
            conn.execute(begin)
            self._depth = 1
            try:
                yield conn
                conn.execute("COMMIT")
            except sqlite3.IntegrityError as exc:
                # Validation should have caught it; still report it as a refused input.
                self._rollback(conn)
                raise StoreError(f"the database refused the change: {exc}") from exc
            except BaseException:
                self._rollback(conn)
                raise
            finally:
                self._depth = 0

    @staticmethod
    def _rollback(conn: sqlite3.Connection) -> None:
        if conn.in_transaction:
            conn.execute("ROLLBACK")

    def _write(self) -> AbstractContextManager[sqlite3.Connection]:
        return self._transaction("BEGIN IMMEDIATE")

    def _read(self) -> AbstractContextManager[sqlite3.Connection]:
        # One snapshot for methods that read several statements.
        return self._transaction("BEGIN")

    @staticmethod
    def _rows(conn: sqlite3.Connection, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        cursor = conn.cursor()
        cursor.row_factory = sqlite3.Row
        return cursor.execute(sql, params).fetchall()

    def _row(self, conn: sqlite3.Connection, sql: str, params: Sequence[Any] = ()) -> sqlite3.Row | None:
        rows = self._rows(conn, sql, params)
        return rows[0] if rows else None
