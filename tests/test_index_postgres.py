"""The index against a real PostgreSQL server started on loopback (skipped where none is installed).

The same scenarios as the SQLite tests (constraints, migrations keeping labels, concurrent labeling,
reindex keeping labels) run through the same code with a ``postgresql+psycopg://`` URL.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import test_index_labels as labels
import test_index_reindex as reindexing
import test_index_schema as schema
from sqlalchemy import create_engine, text

from storage.index.db import IndexDB
from storage.index.schema import open_index

pytest.importorskip("psycopg")


def _pg_bin(name: str) -> str | None:
    found = shutil.which(name) or sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return found[-1] if isinstance(found, list) and found else (found or None)  # type: ignore[return-value]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _skip(reason: str) -> None:
    # CI (.ci/run) installs Debian's postgresql and sets REFLEX_REQUIRE_POSTGRES: there a skip is a failure.
    if os.environ.get("REFLEX_REQUIRE_POSTGRES"):
        pytest.fail(f"PostgreSQL is required here: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def pg_server() -> Iterator[str]:
    initdb, pg_ctl = _pg_bin("initdb"), _pg_bin("pg_ctl")
    if not initdb or not pg_ctl:
        _skip("PostgreSQL server binaries (initdb, pg_ctl) not installed")
    prefix: list[str] = []
    base = Path(tempfile.mkdtemp(prefix="reflex-pg-"))
    if os.geteuid() == 0:  # initdb refuses to run as root
        try:
            user = pwd.getpwnam("postgres")
        except KeyError:
            _skip("running as root and there is no 'postgres' user to run the server")
        os.chown(base, user.pw_uid, user.pw_gid)
        prefix = ["runuser", "-u", "postgres", "--"]
    data, port = base / "data", _free_port()
    try:
        subprocess.run([*prefix, initdb, "-D", str(data), "-A", "trust", "-U", "reflex", "-E", "UTF8",
                        "--no-sync"], check=True, capture_output=True, timeout=120)
        options = f"-c listen_addresses=127.0.0.1 -p {port} -k {base} -c fsync=off"
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-l", str(base / "log"), "-o", options, "-w",
                        "-t", "60", "start"], check=True, capture_output=True, timeout=120)
    except (subprocess.SubprocessError, OSError) as exc:
        shutil.rmtree(base, ignore_errors=True)
        _skip(f"could not start a PostgreSQL server: {exc}")
    try:
        yield f"postgresql+psycopg://reflex@127.0.0.1:{port}"
    finally:
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "-w", "stop"],
                       capture_output=True, timeout=60, check=False)
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture
def pg_url(pg_server: str) -> Iterator[str]:
    name = f"index_{uuid.uuid4().hex[:12]}"
    admin = create_engine(f"{pg_server}/postgres", isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield f"{pg_server}/{name}"
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture
def pg_db(pg_url: str) -> Iterator[IndexDB]:
    db = open_index(pg_url)
    yield db
    db.close()


def test_schema_matches_models(pg_db: IndexDB) -> None:
    assert pg_db.engine.dialect.name == "postgresql"
    schema.test_models_match_the_head_migration(pg_db)


def test_constraints(pg_db: IndexDB, tmp_path: Path) -> None:
    schema.test_a_second_label_by_the_same_annotator_is_impossible(pg_db, tmp_path / "a")
    schema.test_dangling_labels_are_impossible(pg_db, tmp_path / "a")
    schema.test_timestamps_come_back_timezone_aware_utc(pg_db, tmp_path / "a")


def test_bad_enum_values(pg_db: IndexDB, tmp_path: Path) -> None:
    schema.test_bad_enum_values_are_rejected_by_the_database(pg_db, tmp_path)


def test_upgrade_keeps_labels(pg_url: str) -> None:
    schema.upgrade_keeps_labels(pg_url)


def test_newer_schema_is_refused(pg_url: str) -> None:
    schema.newer_schema_is_refused(pg_url)


def test_label_revisions(pg_db: IndexDB, tmp_path: Path) -> None:
    labels.test_set_label_creates_then_updates_and_keeps_every_revision(pg_db, tmp_path)


def test_annotators(pg_db: IndexDB) -> None:
    labels.test_ensure_annotator_is_idempotent_and_validates(pg_db)


def test_jobs(pg_db: IndexDB) -> None:
    labels.test_jobs_move_only_forward(pg_db)


def test_concurrent_labeling(pg_db: IndexDB, tmp_path: Path) -> None:
    labels.test_five_threads_labeling_at_once_lose_nothing_and_duplicate_nothing(pg_db, tmp_path)


def test_reindex_keeps_labels(pg_db: IndexDB, tmp_path: Path) -> None:
    reindexing.test_reindex_keeps_labels_updates_metadata_and_marks_vanished_episodes(pg_db, tmp_path)


def test_reindex_metadata(pg_db: IndexDB, tmp_path: Path) -> None:
    reindexing.test_reindex_fills_rows_with_metadata_and_tactile_summary(pg_db, tmp_path)
