"""Index schema: pragmas, constraints, migrations that keep labels, schema-version errors."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import MetaData, delete, insert, inspect, select, text
from sqlalchemy.exc import IntegrityError

from storage.index.db import IndexDatabaseError, IndexDB, create_index_engine
from storage.index.models import Annotator, Base, Dataset, Episode, Job, Label
from storage.index.reindex import DatasetInfo, EpisodeRecord, ensure_dataset, index_episode
from storage.index.repo import IndexRequestError, ensure_annotator, set_label
from storage.index.schema import (
    NotAnIndexError,
    SchemaTooNewError,
    current_revision,
    head_revision,
    open_index,
    upgrade,
)

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
INFO = DatasetInfo(name="cups", fps=30.0, features={"action": {"dtype": "float32"}}, codebase_version="v3.0")


def _url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'index.sqlite'}"


def _record(index: int, fn_min: list[float] | None = None) -> EpisodeRecord:
    trace = np.array(fn_min if fn_min is not None else [0.5] * 5 + [2.4] * 25)
    return EpisodeRecord(index=index, length=trace.size, fps=30.0, task="grasp the cup",
                         metadata={"mode": "reflex", "operator": "ana", "seed": 7}, fn_min=trace)


@pytest.fixture
def db(tmp_path: Path) -> IndexDB:
    index = open_index(_url(tmp_path))
    yield index
    index.close()


def _episode_with_label(db: IndexDB, tmp_path: Path) -> tuple[int, int, int]:
    with db.transaction() as s:
        dataset = ensure_dataset(s, tmp_path / "ds", INFO, now=T0)
        episode = index_episode(s, dataset, _record(0), now=T0)
        annotator = ensure_annotator(s, "ana", now=T0)
        set_label(s, episode.id, annotator.id, "stable", now=T0)
        return dataset.id, episode.id, annotator.id


def test_every_pooled_connection_has_wal_foreign_keys_and_busy_timeout(db: IndexDB) -> None:
    connections = [db.engine.connect() for _ in range(3)]  # distinct pool members
    try:
        for conn in connections:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 1000
    finally:
        for conn in connections:
            conn.close()


def test_models_match_the_head_migration(db: IndexDB) -> None:
    with db.engine.connect() as conn:
        assert current_revision(conn) == head_revision() == "0006_i16"
        context = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(context, Base.metadata) == []
        inspector = inspect(conn)
        for table in Base.metadata.sorted_tables:
            in_db = {c["name"] for c in inspector.get_check_constraints(table.name)}
            in_model = {c.name for c in table.constraints if c.__class__.__name__ == "CheckConstraint"}
            assert in_db == in_model, table.name


def test_timestamps_come_back_timezone_aware_utc(db: IndexDB, tmp_path: Path) -> None:
    _, episode_id, _ = _episode_with_label(db, tmp_path)
    with db.session() as s:
        assert s.get(Episode, episode_id).created_at == T0
        assert s.get(Episode, episode_id).created_at.tzinfo is not None
    with pytest.raises(Exception, match="naive datetime"), db.transaction() as s:
        ensure_annotator(s, "bob", now=datetime(2026, 5, 1))


def test_a_second_label_by_the_same_annotator_is_impossible(db: IndexDB, tmp_path: Path) -> None:
    _, episode_id, annotator_id = _episode_with_label(db, tmp_path)
    with pytest.raises(IntegrityError, match=r"(?i)unique"), db.transaction() as s:
        s.add(Label(episode_id=episode_id, annotator_id=annotator_id, label="drop", deformation=False,
                    note="", revision=1, created_at=T0, updated_at=T0))
    with db.session() as s:
        assert s.execute(select(Label.label)).scalars().all() == ["stable"]


def test_dangling_labels_are_impossible(db: IndexDB, tmp_path: Path) -> None:
    _, episode_id, annotator_id = _episode_with_label(db, tmp_path)
    for bad_episode, bad_annotator in ((999, annotator_id), (episode_id, 999)):
        with pytest.raises(IntegrityError, match=r"(?i)foreign key"), db.transaction() as s:
            s.execute(insert(Label).values(episode_id=bad_episode, annotator_id=bad_annotator, label="drop",
                                           deformation=False, note="", revision=1, created_at=T0,
                                           updated_at=T0))
    # Deleting what a label points at is refused (RESTRICT), so labels are never dropped by a delete.
    for stmt in (delete(Episode), delete(Annotator), delete(Dataset)):
        with pytest.raises(IntegrityError, match=r"(?i)foreign key"), db.transaction() as s:
            s.execute(stmt)
    with db.session() as s:
        assert s.execute(select(Label.label)).scalars().all() == ["stable"]


def test_bad_enum_values_are_rejected_by_the_database(db: IndexDB, tmp_path: Path) -> None:
    _, episode_id, annotator_id = _episode_with_label(db, tmp_path)
    bad = [
        text("UPDATE episodes SET mode = 'autopilot'"),
        text("UPDATE episodes SET status = 'gone'"),
        text("UPDATE episodes SET suggested_outcome = 'wobbly'"),
        text("UPDATE episodes SET cq_near_frames = cq_frames + 1"),
        text("UPDATE labels SET label = 'great'"),
        text("UPDATE annotators SET role = 'boss'"),
        text("UPDATE datasets SET fps = 0"),
        insert(Job).values(kind="Dance party", status="queued", params={}, created_at=T0),
        insert(Job).values(kind="train", status="failed", params={}, created_at=T0),  # no error text
    ]
    for stmt in bad:
        with pytest.raises(IntegrityError, match=r"(?i)check"), db.transaction() as s:
            s.execute(stmt)
    with pytest.raises(IntegrityError, match=r"(?i)not.null"), db.transaction() as s:
        s.execute(text("UPDATE episodes SET task = NULL"))
    # The repository says the same in words before the database has to.
    with pytest.raises(IndexRequestError, match="stable, loose, drop"), db.transaction() as s:
        set_label(s, episode_id, annotator_id, "great")


def test_upgrade_from_the_initial_revision_keeps_labels(tmp_path: Path) -> None:
    upgrade_keeps_labels(_url(tmp_path))


def upgrade_keeps_labels(url: str) -> None:
    """Data written at revision 0001 survives the upgrade to head (also run against PostgreSQL)."""
    engine = create_index_engine(url)
    assert upgrade(engine, "0001") == "0001"
    ts = datetime(2026, 5, 1, 12, 0)  # SQLite stores naive UTC
    with engine.begin() as conn:  # data as the 0001 schema had it, through the reflected 0001 tables
        tables = MetaData()
        tables.reflect(conn)
        conn.execute(insert(tables.tables["datasets"]).values(
            id=1, name="cups", root_path="/data/cups", fps=30.0, features={}, codebase_version="v3.0",
            created_at=ts, updated_at=ts))
        conn.execute(insert(tables.tables["episodes"]), [dict(
            id=10 + i, dataset_id=1, episode_index=i, mode="reflex", operator="ana", object="cup",
            condition="id", seed=1, task="grasp", length_frames=30, duration_s=1.0, cq_frames=20,
            teacher_near_frames=15, cq_near_frames=15, longest_teacher_near_run=12,
            has_teacher_near_run_10=True, suggested_outcome="stable", suggested_deformation=False,
            status="active", dropped_frames=0, extra={}, created_at=ts, updated_at=ts) for i in range(3)])
        conn.execute(insert(tables.tables["annotators"]).values(id=1, name="ana", role="annotator",
                                                                created_at=ts))
        values = ("stable", "loose", "drop")
        conn.execute(insert(tables.tables["labels"]), [dict(
            episode_id=10 + i, annotator_id=1, label=v, deformation=False, note="n", revision=1,
            created_at=ts, updated_at=ts) for i, v in enumerate(values)])
        conn.execute(insert(tables.tables["label_events"]), [dict(
            episode_id=10 + i, annotator_id=1, revision=1, action="create", label=v, deformation=False,
            note="n", changed_at=ts) for i, v in enumerate(values)])
    engine.dispose()

    with open_index(url) as db, db.session() as s:  # opening runs upgrade head
        with db.engine.connect() as conn:
            assert current_revision(conn) == head_revision()
        rows = s.execute(select(Label.episode_id, Label.label).order_by(Label.episode_id)).all()
        assert [tuple(r) for r in rows] == [(10, "stable"), (11, "loose"), (12, "drop")]
        episode = s.get(Episode, 11)
        assert episode.operator == "ana" and episode.cq_onset_3s_near_occupancy is None
        assert [label.label for label in episode.labels] == ["loose"]
        # The rebuilt table still enforces its foreign keys and the new CHECK.
        with pytest.raises(IntegrityError, match=r"(?i)check"), db.transaction() as t:
            t.execute(text("UPDATE episodes SET cq_onset_3s_near_occupancy = 1.5"))
        with pytest.raises(IntegrityError, match=r"(?i)foreign key"), db.transaction() as t:
            t.execute(delete(Episode))


def test_a_failed_migration_changes_nothing(tmp_path: Path) -> None:
    engine = create_index_engine(_url(tmp_path))
    upgrade(engine, "0001")
    engine.dispose()
    raw = sqlite3.connect(tmp_path / "index.sqlite")  # foreign keys off: plant a dangling label
    raw.execute("INSERT INTO labels (episode_id, annotator_id, label, deformation, note, revision,"
                " created_at, updated_at) VALUES (42, 42, 'drop', 0, '', 1, '2026-05-01', '2026-05-01')")
    raw.commit()
    raw.close()
    with pytest.raises(IndexDatabaseError, match="dangling"):
        open_index(_url(tmp_path))
    raw = sqlite3.connect(tmp_path / "index.sqlite")
    assert raw.execute("SELECT version_num FROM alembic_version").fetchall() == [("0001",)]
    columns = [row[1] for row in raw.execute("PRAGMA table_info(episodes)")]
    assert "cq_onset_3s_near_occupancy" not in columns
    assert raw.execute("SELECT count(*) FROM labels").fetchone() == (1,)
    raw.close()


def test_a_newer_schema_gives_a_clear_error(tmp_path: Path) -> None:
    newer_schema_is_refused(_url(tmp_path))


def newer_schema_is_refused(url: str) -> None:
    with open_index(url) as db, db.transaction() as s:
        s.execute(text("UPDATE alembic_version SET version_num = '0107_future'"))
    with pytest.raises(SchemaTooNewError, match="newer version"):
        open_index(url)


def test_a_foreign_database_is_not_taken_for_an_index(tmp_path: Path) -> None:
    raw = sqlite3.connect(tmp_path / "index.sqlite")
    raw.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY)")
    raw.commit()
    raw.close()
    with pytest.raises(NotAnIndexError, match="customers"):
        open_index(_url(tmp_path))


def test_open_without_migrate_requires_head(tmp_path: Path) -> None:
    engine = create_index_engine(_url(tmp_path))
    upgrade(engine, "0001")
    engine.dispose()
    with pytest.raises(IndexDatabaseError, match="needs upgrade"):
        open_index(_url(tmp_path), migrate=False)
    open_index(_url(tmp_path)).close()
    open_index(_url(tmp_path), migrate=False).close()


def test_unreachable_databases_give_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(IndexDatabaseError, match="does not exist"):
        open_index(f"sqlite:///{tmp_path / 'no' / 'such' / 'index.sqlite'}")
    pytest.importorskip("psycopg")
    # Port 1 on loopback: nothing listens there, so the connection is refused at once.
    with pytest.raises(IndexDatabaseError, match="cannot open index database"):
        open_index("postgresql+psycopg://nobody:secret@127.0.0.1:1/index?connect_timeout=3")
