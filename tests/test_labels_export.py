"""Labels export (CSV and JSON) with consensus, from a real SQLite index."""

from __future__ import annotations

import csv
import io
import json
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from storage.consensus import ConsensusRule
from storage.index.db import IndexDB
from storage.index.models import Episode
from storage.index.reindex import DatasetInfo, EpisodeRecord, ensure_dataset, index_episode
from storage.index.repo import ensure_annotator, set_label
from storage.index.schema import open_index
from storage.labels_export import FIELDS, export_rows, to_csv, to_json, write_labels
from storage.outcomes import adjudicate

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
NAMES = ("ana", "bob", "cem", "dia", "eli")
NOTE = 'slid 2 cm, then "settled",\nsee wrist cam'


@pytest.fixture
def db(tmp_path: Path) -> IndexDB:
    index = open_index(f"sqlite:///{tmp_path / 'index.sqlite'}")
    yield index
    index.close()


def _fill(db: IndexDB, tmp_path: Path) -> dict[str, int]:
    """cups: #0 consensus drop (bob first said loose), #1 tie adjudicated, #2 two labels; bowls: #0 stable."""
    with db.transaction() as s:
        people = {n: ensure_annotator(s, n, now=T0).id for n in NAMES}
        admin = ensure_annotator(s, "root", "admin", now=T0).id
        ids = {}
        for name, count in (("cups", 3), ("bowls", 1)):
            dataset = ensure_dataset(s, tmp_path / name, DatasetInfo(name, 30.0, {}, "v3.0"), now=T0)
            for i in range(count):
                ids[f"{name}{i}"] = index_episode(s, dataset, EpisodeRecord(
                    index=i, length=2, fps=30.0, task="grasp", metadata={"mode": "manual"},
                    fn_min=np.array([0.0, 2.0])), now=T0).id
        plan = {
            "cups0": ("drop", "loose", "drop", "drop", "stable"),
            "cups1": ("stable", "stable", "loose", "loose", "drop"),
            "cups2": ("loose", "loose"),
            "bowls0": ("stable",) * 5,
        }
        for key, labels in plan.items():
            for k, (name, label) in enumerate(zip(NAMES, labels, strict=False)):
                set_label(s, ids[key], people[name], label, deformation=key == "bowls0" and k < 3,
                          note=NOTE if (key, name) == ("cups0", "ana") else "", now=T0 + timedelta(minutes=k))
    with db.transaction() as s:
        set_label(s, ids["cups0"], people["bob"], "drop", now=T0 + timedelta(hours=1))
        adjudicate(s, ids["cups1"], admin, "loose", reason="migrates", now=T0 + timedelta(hours=2))
    return ids


def test_rows_carry_labels_and_consensus(db: IndexDB, tmp_path: Path) -> None:
    ids = _fill(db, tmp_path)
    with db.session() as s:
        rows = export_rows(s)
    assert [(r.dataset, r.episode_index, r.annotator) for r in rows][:6] == [
        ("cups", 0, "ana"), ("cups", 0, "bob"), ("cups", 0, "cem"), ("cups", 0, "dia"), ("cups", 0, "eli"),
        ("cups", 1, "ana")]
    assert len(rows) == 5 + 5 + 2 + 5
    bob = rows[1]
    assert (bob.label, bob.revision, bob.created_at, bob.updated_at) == (
        "drop", 2, "2026-05-01T12:01:00Z", "2026-05-01T13:00:00Z")
    assert rows[0].note == NOTE
    by_episode = {r.episode_id: (r.consensus_status, r.consensus_label, r.consensus_deformation)
                  for r in rows}
    assert by_episode == {
        ids["cups0"]: ("consensus", "drop", False),
        ids["cups1"]: ("adjudicated", "loose", False),
        ids["cups2"]: ("pending", None, None),
        ids["bowls0"]: ("consensus", "stable", True),
    }
    with db.session() as s:
        bowls = s.get(Episode, ids["bowls0"]).dataset_id
        only = export_rows(s, dataset_id=bowls)
        three = export_rows(s, rule=ConsensusRule(required_labels=2))
    assert {r.dataset for r in only} == {"bowls"} and len(only) == 5
    assert {r.consensus_status for r in three if r.episode_id == ids["cups2"]} == {"consensus"}


def test_csv_round_trips_through_a_csv_reader(db: IndexDB, tmp_path: Path) -> None:
    _fill(db, tmp_path)
    with db.session() as s:
        rows = export_rows(s)
    parsed = list(csv.DictReader(io.StringIO(to_csv(rows))))
    assert tuple(parsed[0].keys()) == FIELDS
    assert len(parsed) == len(rows)
    assert parsed[0]["note"] == NOTE  # commas, quotes and a newline survive
    assert (parsed[0]["deformation"], parsed[0]["consensus_label"], parsed[0]["episode_index"]) == (
        "false", "drop", "0")
    pending = [p for p in parsed if p["consensus_status"] == "pending"]
    assert len(pending) == 2
    assert pending[0]["consensus_label"] == "" and pending[0]["consensus_deformation"] == ""


def test_json_document(db: IndexDB, tmp_path: Path) -> None:
    _fill(db, tmp_path)
    with db.session() as s:
        rows = export_rows(s)
    document = json.loads(to_json(rows, exported_at=T0 + timedelta(days=1)))
    assert (document["format"], document["version"], document["exported_at"]) == (
        "reflex-station-labels", 1, "2026-05-02T12:00:00Z")
    assert document["consensus_rule"] == {"required_labels": 5, "agreement_threshold": 3}
    assert document["fields"] == list(FIELDS)
    assert document["labels"][0] == rows[0].to_json()
    assert document["labels"][-1]["consensus_deformation"] is True
    assert [r["consensus_label"] for r in document["labels"] if r["episode_index"] == 2] == [None, None]


def test_files_are_written_whole_and_identically(db: IndexDB, tmp_path: Path) -> None:
    _fill(db, tmp_path)
    out = tmp_path / "exports"
    out.mkdir()
    with db.session() as s:
        assert write_labels(s, out / "labels.csv", "csv", exported_at=T0) == 17
        first = (out / "labels.csv").read_bytes()
        write_labels(s, out / "labels.csv", "csv", exported_at=T0)
        assert write_labels(s, out / "labels.json", "json", exported_at=T0) == 17
        with pytest.raises(ValueError):
            write_labels(s, out / "labels.xml", "xml", exported_at=T0)
    assert (out / "labels.csv").read_bytes() == first
    assert len(json.loads((out / "labels.json").read_text())["labels"]) == 17
    assert sorted(p.name for p in out.iterdir()) == ["labels.csv", "labels.json"]  # no temp files left
