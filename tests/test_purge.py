"""Delete, trash, restore and purge (``storage.trash`` over ``storage.compact``): a deleted episode leaves
the LeRobot files at once (the rest renumbered 0..N-1 with their frames, videos, sidecar records and
step logs) into a trash beside the dataset, a restore appends it again, a purge empties the trash; the
index keeps labels with their episodes; a kill -9 before or after the directory swap leaves a whole
dataset; lerobot 0.6.1 loads the dataset after a delete and after a restore."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from test_storage_helpers import enums, frame, image, record, small_features, state

from storage import fsck
from storage.compact import NEW_SUFFIX, OLD_SUFFIX, load_compactions
from storage.errors import DatasetError, DatasetLockedError
from storage.features import image_key
from storage.index.models import Dataset, Episode
from storage.index.reindex import reader_source, reindex
from storage.index.repo import ensure_annotator, set_label
from storage.index.schema import open_index
from storage.reader import DatasetReader
from storage.recovery import recover_dataset, sync_index
from storage.steplogs import episode_log_name
from storage.trash import list_trash, trash_dir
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


def _trash_dirs(root: Path) -> list[str]:
    top = trash_dir(root)
    return sorted(p.name for p in top.iterdir()) if top.is_dir() else []


def test_delete_moves_the_episode_to_the_trash_restore_appends_it_purge_empties_the_trash(tmp_path):
    root = tmp_path / "ds"
    _dataset(root)
    with DatasetWriter(root) as w:
        assert w.delete_episode(1, reason="bumped the table") is True  # left the LeRobot files now
        _check_kept(root, [0, 2, 3])
        assert w.deleted_episodes() == {}  # nothing pending
        (item,) = w.trash()
        assert (item.original_episode_index, item.length, item.task, item.reason) == (
            1, LENGTHS[1], TASKS[1], "bumped the table")
        assert _trash_dirs(root) == [f"{item.slot:06d}"] and not (root / ".trash").exists()
        assert not (root.parent / f".{root.name}{NEW_SUFFIX}").exists()
        assert not (root.parent / f".{root.name}{OLD_SUFFIX}").exists()
        with pytest.raises(DatasetLockedError):  # the swapped-in tree is locked by this writer
            DatasetWriter(root)
        assert w.restore_trashed(item.slot) == 3  # appended as the last episode
        _check_kept(root, [0, 2, 3, 1])
        assert w.trash() == [] and _trash_dirs(root) == []
        with pytest.raises(DatasetError, match="no episode in trash slot"):
            w.restore_trashed(item.slot)
        record(w, 9, 4, task="after the restore")  # recording continues, as episode 4
        w.delete_episode(0)
        w.delete_episode(0)  # what was episode 2
        assert [t.original_episode_index for t in w.trash()] == [0, 0]
        report = w.purge_deleted()
        assert [e.task for e in report.emptied] == [TASKS[0], TASKS[2]] and "for good" in report.line()
        assert w.trash() == [] and _trash_dirs(root) == []
        assert w.purge_deleted().compaction is None  # an empty trash: nothing changes
    r = DatasetReader(root)
    assert [r.episode(i).task for i in range(r.total_episodes)] == [TASKS[3], TASKS[1], "after the restore"]
    assert fsck.check(root).clean
    assert [c.kind for c in load_compactions(root)] == ["trash", "restore", "trash", "trash", "empty_trash"]


def test_a_delete_while_recording_waits_for_the_save_and_a_pending_delete_is_restored_by_a_mark(tmp_path):
    root = tmp_path / "ds"
    _dataset(root)
    with DatasetWriter(root) as w:
        w.start_episode("recording", None)
        for i in range(3):
            assert w.add_frame(frame(4, i, w.features)).accepted
        assert w.delete_episode(1) is False  # deferred: the recording keeps its index 4
        assert w.delete_episode(2) is False
        assert DatasetReader(root).total_episodes == 4 and sorted(w.deleted_episodes()) == [1, 2]
        with pytest.raises(DatasetError, match="being recorded"):
            w.restore_trashed(1)
        w.restore_episode(2)  # a pending delete: the mark is cleared, nothing moves
        w.save_episode()
        assert DatasetReader(root).total_episodes == 5
        assert w.apply_pending_deletes() is True  # what the station does after each save
        assert [t.original_episode_index for t in w.trash()] == [1]
        r = DatasetReader(root)
        assert [r.episode(i).task for i in range(4)] == [TASKS[0], TASKS[2], TASKS[3], "recording"]
    # A pending delete the station did not apply (stopped or killed): start-up recovery applies it.
    with DatasetWriter(root) as w:
        w.mark_deleted(0)
    assert recover_dataset(root) == ("moved deleted episodes [0] to the trash",)
    assert DatasetReader(root).total_episodes == 3 and len(list_trash(root)) == 2
    assert fsck.check(root).clean


def test_the_index_keeps_labels_and_flags_with_their_episodes_through_delete_restore_and_purge(tmp_path):
    root = tmp_path / "ds"
    _dataset(root)
    rec = root / "meta/reflex_station/episodes/chunk-000/episode-000003.json"
    rec.write_text(json.dumps({**json.loads(rec.read_text()), "report": {"recovered": True}}))  # interrupted
    live_key = str(root.resolve())
    with open_index(f"sqlite:///{tmp_path / 'index.sqlite'}") as db:
        db.run(lambda s: reindex(s, root, reader_source(root)))

        def label(session, index, who, value):
            ep = session.query(Episode).filter_by(episode_index=index).one()
            set_label(session, ep.id, ensure_annotator(session, who).id, value, note=f"{who} on {index}")
        db.run(lambda s: [label(s, 1, "ann", "drop"), label(s, 2, "ann", "stable"),
                          label(s, 3, "bob", "loose")])
        with db.session() as s:
            ids = {ep.episode_index: ep.id for ep in s.query(Episode)}

        def rows():
            with db.session() as s:
                return {ep.id: (ep.dataset.root_path, ep.episode_index, ep.status,
                                [lb.label for lb in ep.labels], ep.interrupted) for ep in s.query(Episode)}
        with DatasetWriter(root) as w:
            w.delete_episode(1)
            w.delete_episode(2)  # what was episode 3 (interrupted)
        # The index follows on its next write path (start-up sync here; reindex and saves too).
        assert sync_index(db, root) and not sync_index(db, root)  # applied once
        got = rows()
        assert got[ids[0]] == (live_key, 0, "active", [], False)
        assert got[ids[2]] == (live_key, 1, "active", ["stable"], False)
        assert got[ids[1]][0] == live_key + "#trash" and got[ids[1]][2:] == ("deleted", ["drop"], False)
        assert got[ids[3]][0] == live_key + "#trash" and got[ids[3]][2:] == ("deleted", ["loose"], True)
        slot3 = got[ids[3]][1]
        with DatasetWriter(root) as w:
            assert w.restore_trashed(slot3) == 2
        assert sync_index(db, root)
        got = rows()
        assert got[ids[3]] == (live_key, 2, "active", ["loose"], True)  # the same row, labels and flag
        with DatasetWriter(root) as w:
            w.purge_deleted()
        assert sync_index(db, root)
        got = rows()
        assert "#purged-" in got[ids[1]][0] and got[ids[1]][2:4] == ("missing", ["drop"])
        assert got[ids[3]] == (live_key, 2, "active", ["loose"], True)
        with db.session() as s:
            assert s.query(Dataset).filter_by(root_path=live_key).one().compaction_id == \
                load_compactions(root)[-1].id
        again = db.run(lambda s: reindex(s, root, reader_source(root)))
        assert again.missing == [] and again.added == 0


_KILLER = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    import storage.compact as compact
    import storage.trash as trash
    root, op, where = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
    if where == "after":
        real = compact.exchange_dirs
        def exchange_then_die(a, b):
            real(a, b)
            os.kill(os.getpid(), signal.SIGKILL)
        compact.exchange_dirs = exchange_then_die
    hook = (lambda tmp: os.kill(os.getpid(), signal.SIGKILL)) if where == "before" else None
    if op == "delete":
        trash.apply_deletes(root, before_swap=hook)
    else:
        trash.restore(root, trash.list_trash(root)[0].slot, before_swap=hook)
""")


@pytest.mark.parametrize("op", ["delete", "restore"])
@pytest.mark.parametrize("where", ["before", "after"])
def test_a_kill_9_around_the_swap_leaves_the_old_or_the_new_dataset_whole(tmp_path, op, where):
    root = tmp_path / "ds"
    _dataset(root)
    with DatasetWriter(root) as w:
        if op == "delete":
            w.mark_deleted(2)  # pending; the killed process applies it
        else:
            w.delete_episode(1)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", _KILLER, str(root), op, where], env=env, cwd=REPO,
                          timeout=120)
    assert proc.returncode == -9
    leftover = root.parent / f".{root.name}{NEW_SUFFIX}"
    assert leftover.exists()  # the copy (before) or the old tree (after) is left beside the dataset
    expect = {("delete", "before"): [0, 1, 2, 3], ("delete", "after"): [0, 1, 3],
              ("restore", "before"): [0, 2, 3], ("restore", "after"): [0, 2, 3, 1]}[op, where]
    _check_kept(root, expect)
    recover_dataset(root)  # removes the leftovers (and applies a delete still pending)
    assert not leftover.exists()
    assert _trash_dirs(root) == [f"{t.slot:06d}" for t in list_trash(root)]  # the trash matches the dataset
    assert len(list_trash(root)) == {"delete": 1, "restore": 1 if where == "before" else 0}[op]
    with DatasetWriter(root) as w:  # and the dataset is writable again
        if op == "restore" and where == "before":
            w.restore_trashed(list_trash(root)[0].slot)
    _check_kept(root, [0, 1, 3] if op == "delete" else [0, 2, 3, 1])


def test_purge_cli(tmp_path, capsys):
    from server.cli import main

    root = tmp_path / "ds"
    _dataset(root)
    with DatasetWriter(root) as w:
        w.delete_episode(0)
    assert main(["purge", str(root), "--db", f"sqlite:///{tmp_path / 'index.sqlite'}"]) == 0
    assert "purged 1 episode(s) for good" in capsys.readouterr().out
    assert DatasetReader(root).total_episodes == 3 and list_trash(root) == [] and _trash_dirs(root) == []
    assert main(["purge", str(tmp_path / "nothing-here")]) == 2


def test_lerobot_loads_the_dataset_without_a_deleted_episode_and_with_it_after_restore(tmp_path):
    """The real lerobot 0.6.1, one run over two datasets: right after a delete (N-1 episodes) and after
    the restore (N, the restored one last), each episode with its own frames, images and task."""
    import shutil

    sys.path.insert(0, str(Path(__file__).resolve().parent / "lerobot_compat"))
    from venv_helper import run_check, venv_python

    python = venv_python(build=False)
    if python is None:
        pytest.skip("the lerobot 0.6.1 venv is not built (tests/test_lerobot_compat.py builds it)")
    root, deleted = tmp_path / "ds", tmp_path / "after-delete"
    lengths, tasks = (9, 6, 7), ("grasp the cup", "grasp the egg", "grasp the plum")
    with DatasetWriter(root, small_features(), enums=enums()) as w:
        for e, n in enumerate(lengths):
            record(w, e, n, task=tasks[e])
        assert w.delete_episode(1)
        shutil.copytree(root, deleted, ignore=shutil.ignore_patterns(".reflex-station.lock"))
        (slot,) = [t.slot for t in w.trash()]
        assert w.restore_trashed(slot) == 2

    def expected(order: tuple[int, ...], path: Path) -> Path:
        arrays = {}
        for new, old in enumerate(order):
            frames = [frame(old, i, small_features()) for i in range(lengths[old])]
            arrays[f"ep{new}/task"] = np.array(tasks[old])
            arrays[f"ep{new}/observation.state"] = np.stack([f["observation.state"] for f in frames])
            arrays[f"ep{new}/action"] = np.stack([f["action"] for f in frames])
            for key, spec in small_features().items():
                if spec.is_video:
                    arrays[f"ep{new}/{key}"] = np.stack([image(spec.shape, old, i)
                                                         for i in range(lengths[old])])
        np.savez(path, **arrays)
        return path

    summary = run_check(python, [deleted, root],
                        f"--expected={deleted}={expected((0, 2), tmp_path / 'deleted.npz')}",
                        f"--expected={root}={expected((0, 2, 1), tmp_path / 'restored.npz')}", timeout=900)
    assert summary["ok"], summary
    after_delete, after_restore = summary["lerobot_checks"]
    assert after_delete["episodes"] == 2 and after_delete["frames"] == lengths[0] + lengths[2]
    assert after_delete["decoded_images"] == (lengths[0] + lengths[2]) * 4
    assert after_restore["episodes"] == 3 and after_restore["frames"] == sum(lengths)
    assert after_restore["decoded_images"] == sum(lengths) * 4


def test_delete_trash_restore_and_purge_over_rest(tmp_path):
    """REST round trip with roles: delete (at once, and during a recording: after its save) → trash
    list → restore (labels kept) → purge (admin only, irreversible)."""
    import time

    from server.app import ServerSettings, create_app
    from server.runtime import RuntimeConfig
    from server.testing import add_user, loopback_client

    op = add_user(tmp_path, "op", "operator")
    adm = add_user(tmp_path, "adm", "admin")
    ann = add_user(tmp_path, "ann", "annotator")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path)))
    root = tmp_path / "datasets" / "station"

    def take(c, task):
        assert c.post("/api/recording/start", json={"task": task}).status_code == 200
        time.sleep(0.5)  # a stop before the first frame is refused (409): record some
        assert c.post("/api/recording/stop").status_code == 200

    with loopback_client(app, op) as c:
        for n in range(3):
            take(c, f"take {n}")
        ids = {e["episode_index"]: e["id"] for e in c.get("/api/episodes").json()["episodes"]}
        with open_index(f"sqlite:///{tmp_path / 'index.sqlite'}") as db:
            db.run(lambda s: set_label(s, ids[1], ensure_annotator(s, "ann").id, "drop", note="n"))
        (dataset_id,) = [d["id"] for d in c.get("/api/admin/datasets", headers=adm).json()["datasets"]]
        r = c.post(f"/api/episodes/{ids[1]}/delete", json={"reason": "bumped"})
        assert r.status_code == 200 and r.json()["removed_from_dataset"] is True, r.text
        assert DatasetReader(root).total_episodes == 2 and [t.task for t in list_trash(root)] == ["take 1"]
        listed = {e["id"]: e for e in c.get("/api/episodes").json()["episodes"]}
        assert listed[ids[2]]["episode_index"] == 1 and listed[ids[1]]["status"] == "deleted"
        assert c.get(f"/api/datasets/{dataset_id}/trash", headers=ann).status_code == 403
        trash = c.get(f"/api/datasets/{dataset_id}/trash").json()
        assert [(e["id"], e["pending"], e["deleted_from_index"], e["labels"]) for e in trash["episodes"]] == [
            (ids[1], False, 1, 1)]
        assert c.post(f"/api/episodes/{ids[1]}/delete").status_code == 409  # already in the trash
        assert c.post(f"/api/episodes/{ids[0]}/restore").status_code == 409  # not deleted
        assert c.post("/api/episodes/999999/delete").status_code == 404
        # During a recording the delete waits for the save; a restore of a trashed one is refused.
        assert c.post("/api/recording/start", json={"task": "open"}).status_code == 200
        r = c.post(f"/api/episodes/{ids[0]}/delete")
        assert r.json()["removed_from_dataset"] is False and DatasetReader(root).total_episodes == 2
        assert c.post(f"/api/episodes/{ids[1]}/restore").status_code == 409
        assert [e["pending"] for e in c.get(f"/api/datasets/{dataset_id}/trash").json()["episodes"]] == [
            True, False]
        time.sleep(0.5)
        assert c.post("/api/recording/stop").status_code == 200
        deadline = time.monotonic() + 60
        while len(list_trash(root)) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [t.task for t in list_trash(root)] == ["take 1", "take 0"]
        assert [DatasetReader(root).episode(i).task for i in range(2)] == ["take 2", "open"]
        r = c.post(f"/api/episodes/{ids[1]}/restore")
        assert r.status_code == 200 and r.json()["episode_index"] == 2, r.text
        got = c.get(f"/api/episodes/{ids[1]}").json()
        assert (got["status"], got["episode_index"], [lb["label"] for lb in got["labels"]]) == (
            "active", 2, ["drop"])
        assert c.post(f"/api/datasets/{dataset_id}/purge").status_code == 403  # operators cannot purge
        r = c.post(f"/api/datasets/{dataset_id}/purge", headers=adm)
        assert r.status_code == 200 and r.json()["purged"] == 1 and r.json()["irreversible"], r.text
        assert c.get(f"/api/datasets/{dataset_id}/trash").json()["count"] == 0
        assert c.get(f"/api/episodes/{ids[0]}").json()["status"] == "missing"
        assert c.post(f"/api/episodes/{ids[0]}/restore").status_code == 409  # purged: gone for good
        # The trash and the purge archive rows are told apart from the dataset (only it is screened).
        kinds = {d["id"]: d["kind"] for d in c.get("/api/admin/datasets", headers=adm).json()["datasets"]}
        assert kinds.pop(dataset_id) == "dataset" and set(kinds.values()) == {"trash", "purge_archive"}, kinds
    reader = DatasetReader(root)
    assert [reader.episode(i).task for i in range(3)] == ["take 2", "open", "take 1"]
    assert fsck.check(root).clean and list_trash(root) == []
