"""Labels (upsert, audit trail, concurrent annotators), annotators and jobs."""

from __future__ import annotations

import sqlite3
import threading
from collections import Counter
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlalchemy.orm import Session

from storage.index.db import IndexDB, is_transient
from storage.index.models import Annotator, Episode, Job, Label, LabelEvent
from storage.index.reindex import DatasetInfo, EpisodeRecord, ensure_dataset, index_episode
from storage.index.repo import (
    IndexRequestError,
    create_job,
    ensure_annotator,
    label_history,
    labels_of_episode,
    set_label,
    transition_job,
)
from storage.index.schema import open_index

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
INFO = DatasetInfo(name="cups", fps=30.0, features={}, codebase_version="v3.0")


@pytest.fixture
def db(tmp_path: Path) -> IndexDB:
    index = open_index(f"sqlite:///{tmp_path / 'index.sqlite'}")
    yield index
    index.close()


def _episodes(db: IndexDB, root: Path, count: int) -> list[int]:
    with db.transaction() as s:
        dataset = ensure_dataset(s, root, INFO, now=T0)
        return [index_episode(s, dataset, EpisodeRecord(
            index=i, length=3, fps=30.0, task="grasp", metadata={"mode": "manual"},
            fn_min=np.array([0.0, 2.0, 2.5])), now=T0).id for i in range(count)]


def test_set_label_creates_then_updates_and_keeps_every_revision(db: IndexDB, tmp_path: Path) -> None:
    (episode_id,) = _episodes(db, tmp_path / "ds", 1)
    with db.transaction() as s:
        ana = ensure_annotator(s, "ana", now=T0).id
        first = set_label(s, episode_id, ana, "loose", note="slides", now=T0)
    with db.transaction() as s:
        second = set_label(s, episode_id, ana, "stable", deformation=True, now=T0 + timedelta(minutes=1))
    assert (first.created, first.revision) == (True, 1)
    assert (second.created, second.revision, second.label_id) == (False, 2, first.label_id)
    with db.session() as s:
        (label,) = labels_of_episode(s, episode_id)
        assert (label.label, label.deformation, label.note, label.revision) == ("stable", True, "", 2)
        assert (label.created_at, label.updated_at) == (T0, T0 + timedelta(minutes=1))
        history = [(e.revision, e.action, e.label, e.deformation, e.note)
                   for e in label_history(s, episode_id)]
        assert history == [(1, "create", "loose", False, "slides"), (2, "update", "stable", True, "")]


def test_labels_need_an_active_episode_and_a_known_annotator(db: IndexDB, tmp_path: Path) -> None:
    (episode_id,) = _episodes(db, tmp_path / "ds", 1)
    with db.transaction() as s:
        ana = ensure_annotator(s, "ana").id
    with pytest.raises(IndexRequestError, match="no episode"), db.transaction() as s:
        set_label(s, 999, ana, "drop")
    with pytest.raises(IndexRequestError, match="no annotator"), db.transaction() as s:
        set_label(s, episode_id, 999, "drop")
    with db.transaction() as s:
        s.get(Episode, episode_id).status = "missing"
    with pytest.raises(IndexRequestError, match="only active"), db.transaction() as s:
        set_label(s, episode_id, ana, "drop")
    with db.session() as s:
        assert s.execute(select(func.count(Label.id))).scalar_one() == 0


def test_ensure_annotator_is_idempotent_and_validates(db: IndexDB) -> None:
    with db.transaction() as s:
        first = ensure_annotator(s, " ana ", "reviewer").id
        assert ensure_annotator(s, "ana").id == first
        assert s.get(Annotator, first).role == "reviewer"  # an existing annotator keeps its role
    with pytest.raises(IndexRequestError, match="empty"), db.transaction() as s:
        ensure_annotator(s, "  ")
    with pytest.raises(IndexRequestError, match="role"), db.transaction() as s:
        ensure_annotator(s, "bob", "boss")


def test_five_threads_labeling_at_once_lose_nothing_and_duplicate_nothing(
    db: IndexDB, tmp_path: Path
) -> None:
    episodes = _episodes(db, tmp_path / "ds", 8)
    names = ["ana", "bob", "cyd"]
    threads_n, rounds = 5, 3
    barrier = threading.Barrier(threads_n)
    errors: list[BaseException] = []
    writes: Counter[tuple[int, str]] = Counter()
    written: dict[tuple[int, str, int], str] = {}
    lock = threading.Lock()

    def annotate(worker: int) -> None:
        # Workers 0/3 and 1/4 share an annotator, so the same (episode, annotator) pair is written
        # concurrently; the annotator rows themselves are created concurrently too.
        name = names[worker % len(names)]
        try:
            annotator = db.run(lambda s: ensure_annotator(s, name).id)
            barrier.wait()
            for r in range(rounds):
                for episode_id in episodes:
                    value = ("stable", "loose", "drop")[(worker + r + episode_id) % 3]
                    result = db.run(lambda s, e=episode_id, v=value: set_label(s, e, annotator, v, note=name))
                    with lock:
                        writes[(episode_id, name)] += 1
                        written[(episode_id, name, result.revision)] = value
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=annotate, args=(w,)) for w in range(threads_n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in threads)
    assert errors == []

    total = threads_n * rounds * len(episodes)
    assert sum(writes.values()) == total
    with db.session() as s:
        assert s.execute(select(func.count(Annotator.id))).scalar_one() == len(names)
        labels = s.execute(select(Label, Annotator.name).join(Annotator)).all()
        assert len(labels) == len(episodes) * len(names)  # one label per pair, no duplicate
        events = s.execute(select(LabelEvent, Annotator.name).join(Annotator)).all()
        assert len(events) == total  # no write lost from the audit
        # Every write got its own revision: 1..n per pair, and each event is the value written then.
        for (episode_id, name), n in writes.items():
            revisions = sorted(e.revision for e, who in events if (e.episode_id, who) == (episode_id, name))
            assert revisions == list(range(1, n + 1))
        for event, name in events:
            assert written[(event.episode_id, name, event.revision)] == event.label
        for label, name in labels:
            assert label.revision == writes[(label.episode_id, name)]
            assert label.label == written[(label.episode_id, name, label.revision)]  # the last write wins


def test_jobs_move_only_forward(db: IndexDB) -> None:
    with db.transaction() as s:
        job = create_job(s, "train", {"policy": "act", "steps": 1000}, now=T0)
        job_id = job.id
    with pytest.raises(IndexRequestError, match="cannot go from queued to succeeded"), db.transaction() as s:
        transition_job(s, job_id, "succeeded")
    with db.transaction() as s:
        transition_job(s, job_id, "running", now=T0 + timedelta(seconds=5))
    with pytest.raises(IndexRequestError, match="error message"), db.transaction() as s:
        transition_job(s, job_id, "failed")
    with db.transaction() as s:
        done = transition_job(s, job_id, "succeeded", result={"checkpoint": "ckpt/last"},
                              now=T0 + timedelta(hours=1))
        assert (done.status, done.started_at, done.finished_at) == (
            "succeeded", T0 + timedelta(seconds=5), T0 + timedelta(hours=1))
    with db.session() as s:
        assert s.get(Job, job_id).result == {"checkpoint": "ckpt/last"}
        assert s.get(Job, job_id).params == {"policy": "act", "steps": 1000}
    with pytest.raises(IndexRequestError, match="job kind"), db.transaction() as s:
        create_job(s, "Dance party", {})
    with pytest.raises(IndexRequestError, match="no job"), db.transaction() as s:
        transition_job(s, 999, "running")


def _locked() -> OperationalError:
    return OperationalError("INSERT INTO labels", {}, sqlite3.OperationalError("database is locked"))


def test_run_retries_transient_errors_and_only_those(db: IndexDB) -> None:
    calls: list[int] = []
    sleeps: list[float] = []

    def flaky(s: Session) -> int:
        calls.append(1)
        if len(calls) < 3:
            raise _locked()
        return ensure_annotator(s, "ana").id

    assert db.run(flaky, sleep=sleeps.append) > 0
    assert len(calls) == 3 and len(sleeps) == 2 and all(0 < d < 1 for d in sleeps)

    def always_locked(s: Session) -> None:
        calls.append(1)
        raise _locked()

    calls.clear()
    with pytest.raises(OperationalError, match="locked"):
        db.run(always_locked, attempts=4, sleep=sleeps.append)
    assert len(calls) == 4

    def duplicate(s: Session) -> None:
        calls.append(1)
        s.add(Annotator(name="ana", role="annotator", created_at=T0))
        s.flush()

    calls.clear()
    with pytest.raises(IntegrityError):
        db.run(duplicate, sleep=sleeps.append)
    assert len(calls) == 1  # a constraint violation is not retried

    class PgError(Exception):
        sqlstate = "40001"

    assert is_transient(DBAPIError("UPDATE", {}, PgError("could not serialize access")))
    assert not is_transient(DBAPIError("UPDATE", {}, sqlite3.OperationalError("disk I/O error")))


def test_a_writer_waits_for_another_writers_lock_instead_of_failing(db: IndexDB, tmp_path: Path) -> None:
    (episode_id,) = _episodes(db, tmp_path / "ds", 1)
    with db.transaction() as s:
        ana = ensure_annotator(s, "ana").id
    holding, order = threading.Event(), []

    def hold_lock() -> None:
        with db.transaction() as s:  # BEGIN IMMEDIATE: holds SQLite's write lock until commit
            s.execute(select(Annotator)).all()
            holding.set()
            threading.Event().wait(0.3)
            order.append("holder committed")

    holder = threading.Thread(target=hold_lock)
    holder.start()
    assert holding.wait(30)
    # One attempt only: success must come from waiting on the busy timeout, not from a retry.
    db.run(lambda s: set_label(s, episode_id, ana, "drop"), attempts=1)
    order.append("label written")
    holder.join(30)
    assert order == ["holder committed", "label written"]
