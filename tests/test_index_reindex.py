"""Reindexing from datasets on disk keeps labels; the reindex subcommand's errors and exit codes."""

from __future__ import annotations

import io
import json
import sqlite3
from collections.abc import Iterable
from dataclasses import replace
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from storage.index.db import IndexDB
from storage.index.models import Dataset, Episode, Label
from storage.index.reindex import (
    DatasetInfo,
    EpisodeRecord,
    NotADatasetError,
    ReaderSource,
    index_episode,
    main,
    read_dataset_info,
    reindex,
)
from storage.index.repo import IndexRequestError, ensure_annotator, label_history, set_label
from storage.index.schema import open_index

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
INFO = DatasetInfo(name="cups", fps=10.0, features={"action": {"dtype": "float32"}}, codebase_version="v3.0")
# 10 fps: 2 frames no contact, 12 teacher-near, 2 too hard, 4 near -> cq 18, near 16, run 12.
TRACE = np.array([0.2, 0.9] + [2.4] * 12 + [3.5, 3.6] + [2.2] * 4)


def _record(index: int, **metadata: object) -> EpisodeRecord:
    meta = {"mode": "reflex", "operator": "ana", "object": "paper cup", "condition": "id", "seed": index,
            "suggested_outcome": "stable", "suggested_deformation": False, "software_version": "0.1.0"}
    meta.update(metadata)
    return EpisodeRecord(index=index, length=TRACE.size, fps=10.0, task="pick up the cup", metadata=meta,
                         fn_min=TRACE)


class FakeSource:
    def __init__(self, records: Iterable[EpisodeRecord], info: DatasetInfo = INFO) -> None:
        self.records = list(records)
        self._info = info

    def info(self) -> DatasetInfo:
        return self._info

    def episodes(self) -> Iterable[EpisodeRecord]:
        return iter(self.records)


@pytest.fixture
def db(tmp_path: Path) -> IndexDB:
    index = open_index(f"sqlite:///{tmp_path / 'index.sqlite'}")
    yield index
    index.close()


def _label_all(db: IndexDB, annotator: str, value: str) -> None:
    with db.transaction() as s:
        who = ensure_annotator(s, annotator).id
        for episode in s.execute(select(Episode).where(Episode.status == "active")).scalars():
            set_label(s, episode.id, who, value, now=T0)


def _rows(db: IndexDB) -> dict[int, Episode]:
    with db.session() as s:
        return {e.episode_index: e for e in s.execute(select(Episode)).scalars()}


def test_reindex_fills_rows_with_metadata_and_tactile_summary(db: IndexDB, tmp_path: Path) -> None:
    with db.transaction() as s:
        source = FakeSource([_record(0), _record(1, mode="policy + arbiter")])
        report = reindex(s, tmp_path / "ds", source, now=T0)
    assert (report.episodes, report.added, report.updated, report.missing) == (2, 2, 0, [])
    rows = _rows(db)
    ep = rows[0]
    assert (ep.mode, ep.operator, ep.object, ep.condition, ep.seed, ep.task) == (
        "reflex", "ana", "paper cup", "id", 0, "pick up the cup")
    assert (ep.length_frames, ep.duration_s, ep.status, ep.dropped_frames) == (20, 2.0, "active", 0)
    summary = (ep.cq_frames, ep.teacher_near_frames, ep.cq_near_frames, ep.longest_teacher_near_run)
    assert summary == (18, 16, 16, 12)
    assert ep.has_teacher_near_run_10
    assert ep.cq_onset_3s_near_occupancy == pytest.approx(16 / 18)  # 3 s = 30 frames > the 18 after onset
    assert (ep.suggested_outcome, ep.suggested_deformation) == ("stable", False)
    assert ep.extra == {"software_version": "0.1.0"}
    assert rows[1].mode == "policy_arbiter"
    with db.session() as s:
        dataset = s.execute(select(Dataset)).scalar_one()
        assert (dataset.root_path, dataset.fps, dataset.codebase_version) == (
            str((tmp_path / "ds").resolve()), 10.0, "v3.0")


def test_reindex_keeps_labels_updates_metadata_and_marks_vanished_episodes(
    db: IndexDB, tmp_path: Path
) -> None:
    root = tmp_path / "ds"
    with db.transaction() as s:
        reindex(s, root, FakeSource([_record(0), _record(1), _record(2)]), now=T0)
    _label_all(db, "ana", "loose")
    _label_all(db, "bob", "stable")

    # On disk now: episode 1 re-annotated metadata, episode 2 gone, episode 3 new, episode 0 soft-deleted.
    changed = [replace(_record(0), deleted=True), _record(1, operator="cyd", condition="ood"), _record(3)]
    with db.transaction() as s:
        report = reindex(s, root, FakeSource(changed), now=T0 + timedelta(hours=1))
    counts = (report.added, report.updated, report.restored, report.missing, report.labels_kept)
    assert counts == (1, 2, 0, [2], 6)
    rows = _rows(db)
    assert {i: e.status for i, e in rows.items()} == {0: "deleted", 1: "active", 2: "missing", 3: "active"}
    assert (rows[1].operator, rows[1].condition) == ("cyd", "ood")
    assert rows[1].updated_at == T0 + timedelta(hours=1)
    assert rows[1].created_at == T0
    with db.session() as s:
        labels = s.execute(select(Episode.episode_index, Label.label).join(Label)
                           .order_by(Episode.episode_index, Label.label)).all()
        assert [tuple(r) for r in labels] == [(0, "loose"), (0, "stable"), (1, "loose"), (1, "stable"),
                                              (2, "loose"), (2, "stable")]
        assert len(label_history(s, rows[2].id)) == 2

    # Episode 2 comes back (e.g. restored from a backup): same row, same labels, active again.
    with db.transaction() as s:
        report = reindex(s, root, FakeSource([*changed, _record(2)]), now=T0 + timedelta(hours=2))
    assert (report.added, report.updated, report.restored, report.missing) == (0, 1, 1, [])
    again = _rows(db)
    assert again[2].id == rows[2].id and again[2].status == "active"
    assert len(again) == 4


def test_an_unchanged_dataset_changes_nothing(db: IndexDB, tmp_path: Path) -> None:
    source = FakeSource([_record(0), _record(1)])
    with db.transaction() as s:
        reindex(s, tmp_path / "ds", source, now=T0)
    with db.transaction() as s:
        report = reindex(s, tmp_path / "ds", source, now=T0 + timedelta(days=1))
    assert (report.added, report.updated, report.restored, report.missing) == (0, 0, 0, [])
    assert {e.updated_at for e in _rows(db).values()} == {T0}


def test_index_episode_is_an_idempotent_upsert(db: IndexDB, tmp_path: Path) -> None:
    with db.transaction() as s:
        reindex(s, tmp_path / "ds", FakeSource([]), now=T0)
        dataset = s.execute(select(Dataset)).scalar_one()
        first = index_episode(s, dataset, _record(5), now=T0).id
        again = index_episode(s, dataset, _record(5, object="wine glass"), now=T0).id
    assert first == again
    assert _rows(db)[5].object == "wine glass"


@pytest.mark.parametrize(
    ("record", "message"),
    [
        (_record(0, mode=None), "mode"),
        (_record(0, mode="autopilot"), "episode mode must be one of"),
        (_record(0, suggested_outcome="wobbly"), "suggested_outcome"),
        (_record(0, seed="seven"), "seed"),
        (_record(0, operator=3), "operator"),
        (_record(0, station_config=object()), "JSON"),
        (replace(_record(0), fn_min=TRACE[:-1]), "shape"),
        (replace(_record(0), fps=30.0), "fps"),
    ],
)
def test_bad_episode_metadata_is_refused_and_nothing_is_written(
    db: IndexDB, tmp_path: Path, record: EpisodeRecord, message: str
) -> None:
    with pytest.raises(IndexRequestError, match=message):
        db.run(lambda s: reindex(s, tmp_path / "ds", FakeSource([_record(1), record])))
    with db.session() as s:
        assert s.execute(select(Episode)).first() is None
        assert s.execute(select(Dataset)).first() is None


def test_duplicate_episode_indices_are_refused(db: IndexDB, tmp_path: Path) -> None:
    with pytest.raises(IndexRequestError, match="twice"):
        db.run(lambda s: reindex(s, tmp_path / "ds", FakeSource([_record(1), _record(1)])))


def _dataset_dir(root: Path, version: str = "v3.0") -> Path:
    (root / "meta").mkdir(parents=True)
    features = {"action": {"dtype": "float32", "shape": [7]}}
    info = {"codebase_version": version, "fps": 10, "features": features}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def test_read_dataset_info(tmp_path: Path) -> None:
    info = read_dataset_info(_dataset_dir(tmp_path / "cups"))
    assert (info.name, info.fps, info.codebase_version) == ("cups", 10.0, "v3.0")
    with pytest.raises(NotADatasetError, match="not a directory"):
        read_dataset_info(tmp_path / "nothing")
    with pytest.raises(NotADatasetError, match=r"no meta/info\.json"):
        read_dataset_info(tmp_path)
    with pytest.raises(NotADatasetError, match=r"v2\.1"):
        read_dataset_info(_dataset_dir(tmp_path / "old", "v2.1"))
    (tmp_path / "cups" / "meta" / "info.json").write_text("{not json")
    with pytest.raises(NotADatasetError, match="unreadable"):
        read_dataset_info(tmp_path / "cups")


class FakeReader:
    """Duck-typed stand-in for storage.reader.DatasetReader."""

    def episodes(self) -> list[dict[str, object]]:
        # Metadata as storage.metadata.EpisodeMetadata.to_json writes it.
        return [{"episode_index": 0, "length": 4, "tasks": ["pick up the cup"], "collection_mode": "manual",
                 "operator": "ana", "dropped_frames": 2, "software_version": "0.1.0",
                 "extra": {"suggested_outcome": "loose", "suggested_deformation": True, "note": "sim"}},
                {"episode_index": 1, "length": 4, "task": "place", "mode": "reflex", "deleted": True,
                 "extra": {"suggested_outcome": "drop"}}]

    def frames(self, index: int) -> dict[str, np.ndarray]:
        return {"tactile.fn_min": np.array([[0.0], [2.4], [2.4], [1.0]], dtype=np.float32) + index,
                "action": np.zeros((4, 7))}


def test_reader_source_adapts_reader_metadata(tmp_path: Path) -> None:
    source = ReaderSource(_dataset_dir(tmp_path / "cups"), FakeReader())
    first, second = list(source.episodes())
    assert (first.index, first.length, first.fps, first.task, first.dropped_frames) == (0, 4, 10.0,
                                                                                       "pick up the cup", 2)
    assert dict(first.metadata) == {"mode": "manual", "operator": "ana", "software_version": "0.1.0",
                                    "suggested_outcome": "loose", "suggested_deformation": True,
                                    "extra": {"note": "sim"}}
    np.testing.assert_allclose(first.fn_min, [0.0, 2.4, 2.4, 1.0], rtol=1e-6)
    assert (second.task, second.deleted) == ("place", True)
    assert dict(second.metadata) == {"mode": "reflex", "suggested_outcome": "drop"}
    np.testing.assert_allclose(second.fn_min, [1.0, 3.4, 3.4, 2.0], rtol=1e-6)
    bad = ReaderSource(tmp_path / "cups", FakeReader(), fn_min_feature="observation.tactile.missing")
    with pytest.raises(NotADatasetError, match=r"observation\.tactile\.missing"):
        list(bad.episodes())


def _cli(argv: list[str], records: list[EpisodeRecord]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()

    def factory(root: Path) -> FakeSource:
        info = read_dataset_info(root)
        return FakeSource(records, info)

    code = main(argv, source_factory=factory, stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def test_cli_reindexes_into_the_default_database_and_keeps_labels(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("REFLEX_STATION_DB", raising=False)
    root = _dataset_dir(tmp_path / "cups")
    code, out, err = _cli([str(root)], [_record(0), _record(1)])
    assert (code, err) == (0, "")
    assert "2 episodes (2 added" in out
    default_db = tmp_path / "index.sqlite"  # next to the dataset
    with open_index(f"sqlite:///{default_db}") as db:
        _label_all(db, "ana", "drop")
    code, out, _ = _cli([str(root)], [_record(0)])
    assert code == 0 and "missing [1]" in out and "2 labels kept" in out


def test_cli_errors_and_exit_codes(tmp_path: Path) -> None:
    root = _dataset_dir(tmp_path / "cups")
    code, _, err = _cli([str(tmp_path / "nowhere")], [])
    assert code == 2 and "not a directory" in err
    code, _, err = _cli([str(root), "--db", f"sqlite:///{tmp_path / 'no' / 'dir' / 'index.sqlite'}"], [])
    assert code == 3 and "does not exist" in err
    code, _, err = _cli([str(root), "--db", f"sqlite:///{tmp_path / 'x.sqlite'}"],
                        [_record(0, mode="autopilot")])
    assert code == 2 and "episode mode" in err
    newer = tmp_path / "newer.sqlite"
    open_index(f"sqlite:///{newer}").close()
    raw = sqlite3.connect(newer)
    raw.execute("UPDATE alembic_version SET version_num = '0107_future'")
    raw.commit()
    raw.close()
    code, _, err = _cli([str(root), "--db", f"sqlite:///{newer}"], [_record(0)])
    assert code == 3 and "newer version" in err
    assert _cli([], [])[0] == 2  # argparse usage error
