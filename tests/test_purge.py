"""Purge (``storage.compact``): soft-deleted episodes physically leave the LeRobot files, the rest are
renumbered 0..N-1 with their frames, videos, sidecar records and step logs, the index moves labels
with their episodes, and a kill -9 before or after the directory swap leaves a whole dataset."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from test_storage_helpers import enums, image, record, small_features, state

from storage import fsck
from storage.compact import NEW_SUFFIX, OLD_SUFFIX, load_compactions, purge_deleted
from storage.errors import DatasetError, DatasetLockedError
from storage.features import image_key
from storage.index.models import Dataset, Episode, EpisodeStatus
from storage.index.reindex import reader_source, reindex
from storage.index.repo import ensure_annotator, set_label
from storage.index.schema import open_index
from storage.reader import DatasetReader
from storage.recovery import recover_dataset, sync_index
from storage.steplogs import episode_log_name
from storage.writer import DatasetWriter

REPO = Path(__file__).resolve().parent.parent
LENGTHS = (5, 7, 6, 8)
TASKS = ("grasp the cup", "grasp the egg", "grasp the cup", "grasp the plum")


def _dataset(root: Path) -> None:
    with DatasetWriter(root, small_features(), enums=enums()) as w:
        for e, n in enumerate(LENGTHS):
            record(w, e, n, task=TASKS[e])
            log = root / episode_log_name(e)
            log.parent.mkdir(exist_ok=True)
            log.write_text(f"step log of episode {e}\n")


def _check_kept(root: Path, kept_old: list[int]) -> None:
    r = DatasetReader(root)
    assert r.total_episodes == len(kept_old) and r.total_frames == sum(LENGTHS[e] for e in kept_old)
    start = 0
    for new, old in enumerate(kept_old):
        info = r.episode(new)
        assert (info.length, info.task, info.from_index) == (LENGTHS[old], TASKS[old], start)
        cols = r.frames(new)
        np.testing.assert_array_equal(cols["episode_index"], new)
        np.testing.assert_array_equal(cols["index"], np.arange(start, start + LENGTHS[old]))
        np.testing.assert_array_equal(cols["observation.state"],
                                      np.stack([state(old, i) for i in range(LENGTHS[old])]))
        key = image_key("front")
        video = r.video_array(new, key)
        want = np.stack([image(r.features[key].shape, old, i) for i in range(LENGTHS[old])])
        assert np.abs(video.astype(int) - want).mean() < 15
        assert (root / episode_log_name(new)).read_text() == f"step log of episode {old}\n"
        record_json = json.loads((root / f"meta/reflex_station/episodes/chunk-000/episode-{new:06d}.json")
                                 .read_text())
        assert record_json["episode_index"] == new and record_json.get("original_episode_index", new) == old
        start += LENGTHS[old]
    assert fsck.check(root).clean, fsck.check(root).lines()


def test_purge_removes_deleted_episodes_and_renumbers_the_rest(tmp_path):
    root = tmp_path / "ds"
    _dataset(root)
    with DatasetWriter(root) as w:
        w.delete_episode(1, reason="bumped the table")
        w.delete_episode(3)
        report = w.purge_deleted()
        assert report.compaction is not None and report.compaction.purged == (1, 3)
        assert report.compaction.renumbered == {0: 0, 2: 1}
        assert not (root.parent / f".{root.name}{NEW_SUFFIX}").exists()
        assert not (root.parent / f".{root.name}{OLD_SUFFIX}").exists()
        _check_kept(root, [0, 2])
        assert DatasetReader(root).active_episode_indices() == [0, 1]
        assert not (root / episode_log_name(2)).exists() and not (root / episode_log_name(3)).exists()
        with pytest.raises(DatasetLockedError):  # the swapped-in tree is locked by this writer
            DatasetWriter(root)
        record(w, 9, 4, task="after the purge")  # recording continues, as episode 2
        assert w.purge_deleted().compaction is None  # nothing deleted: nothing changes
    r = DatasetReader(root)
    assert r.total_episodes == 3 and r.episode(2).task == "after the purge" and r.episode(2).from_index == 11
    assert fsck.check(root).clean
    assert [c.purged for c in load_compactions(root)] == [(1, 3)]


def test_purge_is_refused_while_recording_and_while_another_writer_holds_the_dataset(tmp_path):
    root = tmp_path / "ds"
    _dataset(root)
    with DatasetWriter(root) as w:
        w.delete_episode(0)
        w.start_episode("t")
        with pytest.raises(DatasetError, match="being recorded"):
            w.purge_deleted()
        with pytest.raises(DatasetLockedError):
            purge_deleted(root)
        w.discard_episode()
    assert DatasetReader(root).total_episodes == 4


def test_the_index_moves_labels_and_flags_with_their_episodes(tmp_path):
    root = tmp_path / "ds"
    _dataset(root)
    rec = root / "meta/reflex_station/episodes/chunk-000/episode-000003.json"
    rec.write_text(json.dumps({**json.loads(rec.read_text()), "report": {"recovered": True}}))  # interrupted
    with open_index(f"sqlite:///{tmp_path / 'index.sqlite'}") as db:
        db.run(lambda s: reindex(s, root, reader_source(root)))

        def label(session, index, who, value):
            ep = session.query(Episode).filter_by(episode_index=index).one()
            set_label(session, ep.id, ensure_annotator(session, who).id, value, note=f"{who} on {index}")
        db.run(lambda s: [label(s, 1, "ann", "drop"), label(s, 2, "ann", "stable"),
                          label(s, 3, "bob", "loose")])
        with db.session() as s:
            ids = {ep.episode_index: ep.id for ep in s.query(Episode)}
            assert s.get(Episode, ids[3]).interrupted
        with DatasetWriter(root) as w:
            w.delete_episode(1)
            w.purge_deleted()
        # The index follows on its next write path (start-up sync here; reindex and saves too).
        assert sync_index(db, root)
        assert not sync_index(db, root)  # applied once
        with db.session() as s:
            rows = {ep.id: ep for ep in s.query(Episode)}
            live = {ep.episode_index: ep for ep in rows.values()
                    if ep.dataset.root_path == str(root.resolve())}
            assert sorted(live) == [0, 1, 2]
            assert live[1].id == ids[2] and [lb.label for lb in live[1].labels] == ["stable"]
            assert live[2].id == ids[3] and [lb.label for lb in live[2].labels] == ["loose"]
            assert live[2].interrupted and not live[1].interrupted
            gone = rows[ids[1]]
            assert gone.status == EpisodeStatus.MISSING.value and gone.dataset.root_path.endswith(
                "#purged-" + load_compactions(root)[-1].id)
            assert [lb.label for lb in gone.labels] == ["drop"] and gone.extra["purged"]["episode_index"] == 1
            assert s.query(Dataset).filter_by(root_path=str(root.resolve())).one().compaction_id == \
                load_compactions(root)[-1].id
        again = db.run(lambda s: reindex(s, root, reader_source(root)))
        assert again.missing == [] and again.added == 0


_KILLER = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    import storage.compact as compact
    root, where = Path(sys.argv[1]), sys.argv[2]
    if where == "after":
        real = compact.exchange_dirs
        def exchange_then_die(a, b):
            real(a, b)
            os.kill(os.getpid(), signal.SIGKILL)
        compact.exchange_dirs = exchange_then_die
    compact.purge_deleted(root, before_swap=(lambda tmp: os.kill(os.getpid(), signal.SIGKILL))
                          if where == "before" else None)
""")


@pytest.mark.parametrize("where", ["before", "after"])
def test_a_kill_9_around_the_swap_leaves_the_old_or_the_new_dataset_whole(tmp_path, where):
    root = tmp_path / "ds"
    _dataset(root)
    with DatasetWriter(root) as w:
        w.delete_episode(2)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", _KILLER, str(root), where], env=env, cwd=REPO, timeout=120)
    assert proc.returncode == -9
    leftover = root.parent / f".{root.name}{NEW_SUFFIX}"
    assert leftover.exists()  # the copy (before) or the old tree (after) is left beside the dataset
    _check_kept(root, [0, 1, 2, 3] if where == "before" else [0, 1, 3])
    assert recover_dataset(root) == () and not leftover.exists()
    with DatasetWriter(root) as w:  # and the dataset is writable again
        assert w.purge_deleted().compaction is not None if where == "before" else True
    _check_kept(root, [0, 1, 3])


def test_purge_cli(tmp_path, capsys):
    from server.cli import main

    root = tmp_path / "ds"
    _dataset(root)
    with DatasetWriter(root) as w:
        w.delete_episode(0)
    assert main(["purge", str(root), "--db", f"sqlite:///{tmp_path / 'index.sqlite'}"]) == 0
    assert "purged episodes [0]" in capsys.readouterr().out
    assert DatasetReader(root).total_episodes == 3
    assert main(["purge", str(tmp_path / "nothing-here")]) == 2


def test_lerobot_loads_the_purged_dataset_with_the_right_frames(tmp_path):
    """The real lerobot 0.6.1: N-1 episodes, each with its own frames, images and task after the purge."""
    sys.path.insert(0, str(Path(__file__).resolve().parent / "lerobot_compat"))
    from test_storage_helpers import frame
    from venv_helper import run_check, venv_python

    python = venv_python(build=False)
    if python is None:
        pytest.skip("the lerobot 0.6.1 venv is not built (tests/test_lerobot_compat.py builds it)")
    root = tmp_path / "ds"
    lengths, tasks = (9, 6, 7), ("grasp the cup", "grasp the egg", "grasp the plum")
    with DatasetWriter(root, small_features(), enums=enums()) as w:
        for e, n in enumerate(lengths):
            record(w, e, n, task=tasks[e])
        w.delete_episode(1)
        w.purge_deleted()
    arrays = {}
    for new, old in enumerate((0, 2)):
        frames = [frame(old, i, small_features()) for i in range(lengths[old])]
        arrays[f"ep{new}/task"] = np.array(tasks[old])
        arrays[f"ep{new}/observation.state"] = np.stack([f["observation.state"] for f in frames])
        arrays[f"ep{new}/action"] = np.stack([f["action"] for f in frames])
        for key, spec in small_features().items():
            if spec.is_video:
                arrays[f"ep{new}/{key}"] = np.stack([image(spec.shape, old, i) for i in range(lengths[old])])
    np.savez(tmp_path / "expected.npz", **arrays)
    summary = run_check(python, [root], f"--expected={root}={tmp_path / 'expected.npz'}", timeout=900)
    assert summary["ok"], summary
    check = summary["lerobot_checks"][0]
    assert check["episodes"] == 2 and check["frames"] == lengths[0] + lengths[2]
    assert check["decoded_images"] == (lengths[0] + lengths[2]) * 4


def test_delete_restore_and_purge_over_rest(tmp_path):
    import time

    from server.app import ServerSettings, create_app
    from server.runtime import RuntimeConfig
    from server.testing import add_user, loopback_client

    op = add_user(tmp_path, "op", "operator")
    adm = add_user(tmp_path, "adm", "admin")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path)))
    root = tmp_path / "datasets" / "station"
    with loopback_client(app, op) as c:
        for n in range(3):
            assert c.post("/api/recording/start", json={"task": f"take {n}"}).status_code == 200
            time.sleep(0.5)
            assert c.post("/api/recording/stop").status_code == 200
        ids = {e["episode_index"]: e["id"] for e in c.get("/api/episodes").json()["episodes"]}
        r = c.post(f"/api/episodes/{ids[1]}/delete", json={"reason": "bumped"})
        assert r.json()["status"] == "deleted" and DatasetReader(root).episode(1).deleted
        assert c.post(f"/api/episodes/{ids[1]}/restore").json()["status"] == "active"
        assert c.post(f"/api/episodes/{ids[1]}/delete").status_code == 200
        assert c.post("/api/episodes/999999/delete").status_code == 404
        (dataset_id,) = [d["id"] for d in c.get("/api/admin/datasets", headers=adm).json()["datasets"]]
        assert c.post(f"/api/datasets/{dataset_id}/purge").status_code == 403  # operators cannot purge
        assert c.post("/api/recording/start", json={"task": "open"}).status_code == 200
        r = c.post(f"/api/datasets/{dataset_id}/purge", headers=adm)
        assert r.status_code == 409 and "being recorded" in r.text
        c.post("/api/recording/discard")
        r = c.post(f"/api/datasets/{dataset_id}/purge", headers=adm)
        assert r.status_code == 200, r.text
        assert r.json()["purged"] == [1] and r.json()["episodes"] == 2 and r.json()["renumbered"] == {"2": 1}
        listed = {e["id"]: e for e in c.get("/api/episodes").json()["episodes"]}
        assert listed[ids[2]]["episode_index"] == 1 and listed[ids[2]]["task"] == "take 2"
        assert listed[ids[1]]["status"] == "missing"
        assert listed[ids[1]]["dataset"].startswith("station (purged")
        assert c.post("/api/recording/start", json={"task": "after"}).json()["episode_index"] == 2
        time.sleep(0.5)  # a stop before the first frame is refused (409): record some, as above
        assert c.post("/api/recording/stop").status_code == 200
        assert c.post(f"/api/episodes/{ids[1]}/delete").status_code == 409  # purged: not on disk
    reader = DatasetReader(root)
    assert [reader.episode(i).task for i in range(3)] == ["take 0", "take 2", "after"]
    assert fsck.check(root).clean
