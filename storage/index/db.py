"""Engine and session creation for the episode index, with SQLite tuned for concurrent annotators.

SQLite connections get ``foreign_keys=ON`` (SQLite's default is OFF, which would allow dangling
rows), ``busy_timeout`` and WAL journal mode (readers never block the writer). SQLAlchemy takes over
BEGIN from the sqlite3 driver (whose legacy mode never begins a transaction for SELECT or DDL), so
every unit of work is a real transaction and migrations are atomic; write units begin with
``BEGIN IMMEDIATE`` so concurrent writers queue on the busy timeout instead of failing on a lock
upgrade. Everything SQLite-specific is guarded by the dialect name, so a ``postgresql+psycopg://``
URL works through the same code.
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

T = TypeVar("T")

INDEX_FILENAME = "index.sqlite"
DEFAULT_BUSY_TIMEOUT_MS = 15_000
_BEGIN_OPTION = "reflex_index_sqlite_begin"
_RETRYABLE_SQLSTATES = {"40001", "40P01"}  # PostgreSQL serialization failure, deadlock


class IndexDatabaseError(RuntimeError):
    """The index database cannot be opened or used (unreachable, wrong schema, not an index)."""


def default_url(data_dir: Path) -> str:
    """``sqlite:///<data_dir>/index.sqlite``, the default index location."""
    return f"sqlite:///{Path(data_dir).resolve() / INDEX_FILENAME}"


def _is_memory_sqlite(database: str | None) -> bool:
    return not database or database == ":memory:" or database.startswith("file::memory:")


def create_index_engine(url: str, *, busy_timeout_ms: int = DEFAULT_BUSY_TIMEOUT_MS, **kwargs: Any) -> Engine:
    """Create an engine for ``url`` with the pragmas and transaction control described above."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        kwargs.setdefault("pool_pre_ping", True)
        return create_engine(parsed, **kwargs)

    memory = _is_memory_sqlite(parsed.database)
    if not memory:
        parent = Path(parsed.database or "").resolve().parent
        if not parent.is_dir():
            raise IndexDatabaseError(f"index database directory does not exist: {parent}")
        _private_file(Path(parsed.database or ""))
    engine = create_engine(parsed, **kwargs)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # None = driver autocommit: the driver emits no BEGIN of its own; _on_begin below does.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
            if not memory:
                mode = cursor.execute("PRAGMA journal_mode=WAL").fetchone()[0]
                if str(mode).lower() != "wal":
                    raise IndexDatabaseError(f"could not enable WAL journal mode on {url} (got {mode!r})")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        conn.exec_driver_sql(f"BEGIN {conn.get_execution_options().get(_BEGIN_OPTION, 'DEFERRED')}")

    return engine


def _private_file(path: Path) -> None:
    """Create the database file 0600 (or make an existing one so) before SQLite opens it: SQLite
    gives its ``-wal`` and ``-shm`` files the database file's mode, so they are private too."""
    try:
        os.close(os.open(path, os.O_RDWR | os.O_CREAT, 0o600))
        os.chmod(path, 0o600)
        for suffix in ("-wal", "-shm", "-journal"):
            side = path.with_name(path.name + suffix)
            if side.exists():
                os.chmod(side, 0o600)
    except OSError as exc:
        raise IndexDatabaseError(f"cannot create the index database {path}: {exc}") from exc


def write_engine(engine: Engine) -> Engine:
    """The same engine, but its transactions take SQLite's write lock up front (BEGIN IMMEDIATE)."""
    if engine.dialect.name != "sqlite":
        return engine
    return engine.execution_options(**{_BEGIN_OPTION: "IMMEDIATE"})


def is_transient(exc: BaseException) -> bool:
    """True for lock/serialization failures that succeed when the transaction is simply retried."""
    if isinstance(exc, OperationalError) and exc.orig is not None:
        text = str(exc.orig).lower()
        if "database is locked" in text or "database is busy" in text or "database table is locked" in text:
            return True
    if isinstance(exc, DBAPIError) and exc.orig is not None:
        state = getattr(exc.orig, "sqlstate", None) or getattr(exc.orig, "pgcode", None)
        return state in _RETRYABLE_SQLSTATES
    return False


class IndexDB:
    """An opened index: engine plus session factories. ``open_index`` creates it and migrates."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._read = sessionmaker(engine, expire_on_commit=False)
        self._write = sessionmaker(write_engine(engine), expire_on_commit=False)

    @property
    def url(self) -> str:
        return self.engine.url.render_as_string(hide_password=True)

    def session(self, *, write: bool = False) -> Session:
        """A new session; use ``with db.session() as s, s.begin():`` for one transaction."""
        return (self._write if write else self._read)()

    @contextmanager
    def transaction(self, *, write: bool = True) -> Iterator[Session]:
        """One committed transaction (rolled back on error). Not retried; see ``run``."""
        with self.session(write=write) as session, session.begin():
            yield session

    def run(
        self,
        work: Callable[[Session], T],
        *,
        attempts: int = 8,
        backoff_s: float = 0.02,
        sleep: Callable[[float], None] = time.sleep,
    ) -> T:
        """Run ``work`` in a write transaction, retrying it whole on transient lock/serialization errors.

        ``work`` must only touch the database (it may run more than once).
        """
        for attempt in range(1, attempts + 1):
            try:
                with self.transaction(write=True) as session:
                    return work(session)
            except DBAPIError as exc:
                if attempt == attempts or not is_transient(exc):
                    raise
                # Jittered exponential backoff so retrying writers do not collide again in lockstep.
                sleep(backoff_s * (2 ** (attempt - 1)) * (0.5 + random.random()))
        raise AssertionError("unreachable")

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> IndexDB:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
