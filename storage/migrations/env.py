"""Alembic environment of the episode index.

``storage.index.schema.upgrade`` passes an open connection (already inside the locked migration
transaction) through ``config.attributes["connection"]``. Without one (a developer running the
``alembic`` command with ``-x url=...`` or ``sqlalchemy.url``), an engine is created from the URL.
"""

from __future__ import annotations

from alembic import context

from storage.index.db import create_index_engine
from storage.index.models import Base

config = context.config
target_metadata = Base.metadata


def _run(connection) -> None:  # type: ignore[no-untyped-def]
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        # SQLite cannot ALTER constraints; batch mode rebuilds the table (copy, drop, rename).
        render_as_batch=connection.dialect.name == "sqlite",
        transactional_ddl=True,
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option("sqlalchemy.url")
    if not url:
        raise RuntimeError("no database: pass -x url=sqlite:///path/index.sqlite")
    engine = create_index_engine(url)
    try:
        with engine.connect() as conn:
            _run(conn)
    finally:
        engine.dispose()


if context.is_offline_mode():
    raise RuntimeError("offline (--sql) migrations are not supported for the episode index")
run_migrations_online()
