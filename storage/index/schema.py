"""Schema versioning: run the Alembic revisions shipped in ``storage/migrations`` programmatically.

The Alembic configuration is built in code (no alembic.ini), so this works from an installed package.
``upgrade`` runs the whole upgrade in one transaction that holds the database's write lock (SQLite
``BEGIN IMMEDIATE``; a PostgreSQL advisory lock), so two stations opening the same index at once
migrate it once, and a failed migration leaves the previous schema and every label untouched. On
SQLite, foreign-key enforcement is switched off for the migration connection only (table rebuilds in
batch migrations would otherwise trip it) and ``PRAGMA foreign_key_check`` must come back empty
before the commit.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util.exc import CommandError
from sqlalchemy import Connection, Engine, inspect, text
from sqlalchemy.exc import OperationalError

from storage.index.db import IndexDatabaseError, IndexDB, create_index_engine, write_engine

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"
_PG_LOCK_KEY = 0x5EF1E5  # advisory lock id for "reflex-station index migration"


class SchemaTooNewError(IndexDatabaseError):
    """The database was migrated by a newer Reflex Station than this one."""


class NotAnIndexError(IndexDatabaseError):
    """The database holds tables but no Reflex Station schema version."""


def alembic_config(connection: Connection | None = None) -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("path_separator", "os")
    if connection is not None:
        config.attributes["connection"] = connection
    return config


def head_revision() -> str:
    heads = ScriptDirectory.from_config(alembic_config()).get_heads()
    if len(heads) != 1:
        raise IndexDatabaseError(f"migration scripts have {len(heads)} heads, expected one: {heads}")
    return heads[0]


def current_revision(connection: Connection) -> str | None:
    heads = MigrationContext.configure(connection).get_current_heads()
    return heads[0] if heads else None


def _check_known(connection: Connection) -> None:
    current = current_revision(connection)
    if current is None:
        tables = set(inspect(connection).get_table_names()) - {"alembic_version"}
        if tables:
            raise NotAnIndexError(
                f"database has tables {sorted(tables)} but no Reflex Station schema version; not an index"
            )
        return
    script = ScriptDirectory.from_config(alembic_config())
    try:
        script.get_revision(current)
    except CommandError as exc:
        raise SchemaTooNewError(
            f"index database schema revision {current!r} is unknown to this Reflex Station (its newest is "
            f"{head_revision()!r}): the database was written by a newer version; upgrade reflex-station"
        ) from exc


def upgrade(engine: Engine, revision: str = "head") -> str:
    """Migrate the database to ``revision`` (default head) and return the revision it is at."""
    sqlite = engine.dialect.name == "sqlite"
    with write_engine(engine).connect() as conn:
        try:
            if sqlite:
                # Must run outside a transaction (inside one it is a no-op); the connection is
                # invalidated below so it never returns to the pool with enforcement off.
                conn.connection.dbapi_connection.execute("PRAGMA foreign_keys=OFF")  # type: ignore[union-attr]
            with conn.begin():
                if engine.dialect.name == "postgresql":
                    conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _PG_LOCK_KEY})
                _check_known(conn)
                command.upgrade(alembic_config(conn), revision)
                if sqlite:
                    broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if broken:
                        raise IndexDatabaseError(f"migration would leave dangling rows: {broken[:5]}")
                reached = current_revision(conn)
        finally:
            if sqlite:
                conn.invalidate()
    return reached or "base"


def open_index(url: str, *, migrate: bool = True, **engine_kwargs: object) -> IndexDB:
    """Open the index at ``url``, upgrading its schema to head (``migrate=False``: require head).

    Raises ``IndexDatabaseError`` (or its subclasses ``SchemaTooNewError``/``NotAnIndexError``) with a
    readable message when the database is unreachable or its schema is not usable by this version.
    """
    engine = create_index_engine(url, **engine_kwargs)  # type: ignore[arg-type]
    try:
        if migrate:
            upgrade(engine)
        else:
            with engine.connect() as conn:
                _check_known(conn)
                current = current_revision(conn)
            if current != head_revision():
                raise IndexDatabaseError(f"index schema is at {current or 'base'}, needs upgrade to head")
    except OperationalError as exc:
        engine.dispose()
        where = engine.url.render_as_string(hide_password=True)
        raise IndexDatabaseError(f"cannot open index database {where}: {exc.orig}") from exc
    except BaseException:
        engine.dispose()
        raise
    return IndexDB(engine)
