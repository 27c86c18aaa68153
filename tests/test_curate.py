"""Curated datasets: a screened selection exported as a new LeRobot v3.0 dataset that lerobot loads."""

from __future__ import annotations

import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from test_storage_helpers import enums, record, small_features

from storage.curate import SELECTION_PATH, export_selection, read_selection_record
from storage.errors import DatasetError, EpisodeIndexError
from storage.index.adjudication import CuratedSelection
from storage.index.reindex import DatasetInfo, EpisodeRecord, ensure_dataset, index_episode
from storage.index.repo import ensure_annotator, set_label
from storage.index.schema import open_index
from storage.metadata import CollectionMode, EpisodeMetadata
from storage.outcomes import record_selection
from storage.reader import DatasetReader
from storage.screening import SelectMethod, VisualScreening, load_pool, visual_screening
from storage.writer import DatasetWriter

sys.path.insert(0, str(Path(__file__).resolve().parent / "lerobot_compat"))
from venv_helper import run_check, venv_python

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
LENGTHS = (12, 9, 15, 10)
TASKS = ("grasp the cup", "grasp the egg", "grasp the paper cup", "grasp the cup")
NO_NETWORK = ("Network is unreachable", "Temporary failure in name resolution", "No matching distribution",
              "Could not find a version", "Connection refused", "Max retries exceeded", "timed out")


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("pool") / "manual-pool"
    with DatasetWriter(root, small_features(), enums=enums()) as writer:
        for e, (n, task) in enumerate(zip(LENGTHS, TASKS, strict=True)):
            meta = EpisodeMetadata(CollectionMode.MANUAL, operator="op", object_name="cup", seed=e,
                                   extra={"suggested_outcome": "stable"})
            record(writer, e, n, task=task, metadata=meta)
        writer.mark_deleted(3, reason="operator bumped the table")  # a delete still pending (recorder busy)
    return root


def test_export_copies_the_selected_episodes_in_order(source: Path, tmp_path: Path) -> None:
    rule = {"kind": "visual", "n": 2, "method": "first"}
    dest = tmp_path / "curated"
    result = export_selection(source, [2, 0], dest, rule, now=T0)
    assert (result.root, result.source_episode_indices, result.frames) == (dest.resolve(), (2, 0), 27)
    src, out = DatasetReader(source), DatasetReader(dest)
    assert (out.total_episodes, out.total_frames, out.fps) == (2, 27, src.fps)
    assert out.features == src.features and out.enum_names("reflex.state") == src.enum_names("reflex.state")
    for new, old in enumerate((2, 0)):
        a, b = src.frames(old), out.frames(new)
        for key in src.features:
            if key in b and key not in src.video_keys:
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)  # parquet values copied exactly
        np.testing.assert_array_equal(b["episode_index"], np.full(LENGTHS[old], new))
        info = out.episode(new)
        assert (info.task, info.length) == (TASKS[old], LENGTHS[old])
        assert info.metadata.seed == old and info.metadata.extra["suggested_outcome"] == "stable"
        assert info.metadata.extra["curated_from"] == {"dataset": str(source.resolve()), "episode_index": old}
        for key in src.video_keys:
            diff = np.abs(src.video_array(old, key).astype(int) - out.video_array(new, key).astype(int))
            assert diff.mean() < 6, key  # one more generation of lossy coding of smooth content
    selection = read_selection_record(dest)
    assert selection["rule"] == rule and selection["created_at"] == T0.isoformat()
    mapping = [(e["episode_index"], e["source_episode_index"]) for e in selection["episodes"]]
    assert mapping == [(0, 2), (1, 0)]
    assert not [p for p in dest.parent.iterdir() if p.name.startswith(".curated")]


def test_export_refuses_bad_requests_and_leaves_nothing(source: Path, tmp_path: Path) -> None:
    taken = tmp_path / "taken"
    taken.mkdir()
    with pytest.raises(DatasetError, match="exists"):
        export_selection(source, [0], taken, {})
    with pytest.raises(DatasetError, match="soft-deleted"):
        export_selection(source, [0, 3], tmp_path / "a", {})
    with pytest.raises(EpisodeIndexError):
        export_selection(source, [0, 7], tmp_path / "b", {})
    with pytest.raises(DatasetError, match="repeat"):
        export_selection(source, [1, 1], tmp_path / "c", {})
    with pytest.raises(DatasetError, match="inside the source"):
        export_selection(source, [1], source / "curated", {})
    with pytest.raises(DatasetError, match="not JSON"):
        export_selection(source, [1], tmp_path / "d", {"seed": object()})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]
    with pytest.raises(DatasetError, match="not a curated dataset"):
        read_selection_record(source)


def test_a_failure_mid_export_leaves_no_dataset(source: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    real = DatasetReader.frames

    def failing(self: DatasetReader, episode: int) -> dict[str, np.ndarray]:
        if episode == 1:
            raise OSError("disk went away")
        return real(self, episode)

    monkeypatch.setattr(DatasetReader, "frames", failing)
    with pytest.raises(OSError, match="disk went away"):
        export_selection(source, [0, 1], tmp_path / "curated", {})
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor its hidden work directory


@pytest.fixture(scope="module")
def lerobot_python():  # type: ignore[no-untyped-def]
    try:
        return venv_python(build=True)
    except RuntimeError as exc:
        if any(s in str(exc) for s in NO_NETWORK):
            pytest.skip(f"cannot build the lerobot 0.6.1 venv without network access: {str(exc)[-300:]}")
        raise


def test_screened_selection_from_the_index_loads_in_lerobot(source: Path, tmp_path: Path,
                                                             lerobot_python: Path) -> None:
    reader = DatasetReader(source)
    outcomes = ["stable", "drop", "stable"]  # episode 3 is soft-deleted: not in the index pool
    with open_index(f"sqlite:///{tmp_path / 'index.sqlite'}") as db:
        with db.transaction() as s:
            info = DatasetInfo("manual-pool", float(reader.fps), {}, "v3.0")
            dataset = ensure_dataset(s, source, info, now=T0)
            people = [ensure_annotator(s, n, now=T0).id for n in "abcde"]
            for e, outcome in enumerate(outcomes):
                episode = index_episode(s, dataset, EpisodeRecord(
                    index=e, length=LENGTHS[e], fps=float(reader.fps), task=TASKS[e],
                    metadata={"mode": "manual"}, fn_min=reader.frames(e)["tactile.fn_min"].astype(float)),
                    now=T0)
                for person in people:
                    set_label(s, episode.id, person, outcome, now=T0)
            dataset_id = dataset.id
        with db.session() as s:
            selection = visual_screening(load_pool(s, dataset_id=dataset_id),
                                         VisualScreening(n=2, method=SelectMethod.FIRST))
        assert selection.selected_episode_indices == [0, 2]
        dest = tmp_path / "visually-screened"
        export_selection(source, selection.selected_episode_indices, dest, selection.to_json(), now=T0)
        with db.transaction() as s:
            record_selection(s, selection.kind, selection.rule, selection.source_episode_ids,
                             selection.selected_episode_ids, output_root=str(dest), now=T0)
        with db.session() as s:
            stored = s.execute(select(CuratedSelection)).scalar_one()
            assert stored.output_root == str(dest)
            assert stored.selected_episode_ids == selection.selected_episode_ids
    assert read_selection_record(dest)["rule"]["selected_episodes"][1]["episode_index"] == 2
    assert (dest / SELECTION_PATH).is_file()

    out = DatasetReader(dest)
    arrays = {}
    for new in range(out.total_episodes):
        values = out.frames(new)
        arrays[f"ep{new}/task"] = np.array(out.episode(new).task)
        arrays[f"ep{new}/observation.state"] = values["observation.state"]
        arrays[f"ep{new}/action"] = values["action"]
        for key in out.video_keys:
            arrays[f"ep{new}/{key}"] = out.video_array(new, key)
    np.savez(tmp_path / "expected.npz", **arrays)
    summary = run_check(lerobot_python, [dest], f"--expected={dest}={tmp_path / 'expected.npz'}")
    assert summary["ok"], summary
    (check,) = summary["lerobot_checks"]
    assert (check["episodes"], check["frames"]) == (2, LENGTHS[0] + LENGTHS[2])
