"""Writer → reader round trips: values, exact video frame counts, timestamps, append, discard, delete."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_storage_helpers import enums, frame, image, record, small_features

from storage import fsck
from storage.errors import EpisodeIndexError, NotRecordingError
from storage.features import image_key
from storage.metadata import CollectionMode, EpisodeMetadata
from storage.reader import DatasetReader
from storage.stats import STAT_KEYS
from storage.video import probe
from storage.writer import DatasetWriter

LENGTHS = (40, 25, 33)


def _write(root, lengths=LENGTHS, **kw):
    meta = EpisodeMetadata(CollectionMode.REFLEX, operator="ana", object_name="cup", condition="dry", seed=7,
                           station_config={"reflex": {"hold_band_high": 0.3}})
    with DatasetWriter(root, small_features(), enums=enums(), **kw) as w:
        reports = [record(w, e, n, task=f"task {e % 2}", metadata=meta) for e, n in enumerate(lengths)]
    return reports


def test_round_trip_values_and_videos(tmp_path):
    root = tmp_path / "ds"
    reports = _write(root)
    assert [r.length for r in reports] == list(LENGTHS)
    assert all(r.refused_frames == 0 and r.dropped_camera_frames == 0 for r in reports)
    r = DatasetReader(root)
    assert r.total_episodes == 3 and r.total_frames == sum(LENGTHS)
    assert r.tasks == ["task 0", "task 1"]
    feats = small_features()
    for e, n in enumerate(LENGTHS):
        info = r.episode(e)
        assert info.length == n and info.task == f"task {e % 2}"
        assert info.metadata.collection_mode is CollectionMode.REFLEX and info.metadata.seed == 7
        assert info.metadata.station_config == {"reflex": {"hold_band_high": 0.3}}
        assert (info["episode_index"], info["length"], info["collection_mode"], info["object"]) == (
            e, n, "reflex", "cup")
        assert info["dropped_frames"] == 0 and info["deleted"] is False
        cols = r.frames(e)
        expected = [frame(e, i, feats) for i in range(n)]
        want_state = np.stack([f["observation.state"] for f in expected])
        np.testing.assert_array_equal(cols["observation.state"], want_state)
        np.testing.assert_array_equal(cols["action"], np.stack([f["action"] for f in expected]))
        np.testing.assert_array_equal(cols["tactile.fn_right"], [f["tactile.fn_right"][0] for f in expected])
        np.testing.assert_array_equal(cols["tactile.slip"], [f["tactile.slip"][0] for f in expected])
        assert r.decode_enum("reflex.state", cols["reflex.state"][:3]) == ["idle", "closing", "holding"]
        np.testing.assert_array_equal(cols["camera.front.seq"], np.arange(n))
        np.testing.assert_array_equal(cols["index"], np.arange(info.from_index, info.from_index + n))
        np.testing.assert_array_equal(cols["frame_index"], np.arange(n))
        for cam in ("front", "tactile_left"):
            key = image_key(cam)
            video = r.video_array(e, key)
            assert video.shape == (n, *feats[key].shape)
            want = np.stack([image(feats[key].shape, e, i) for i in range(n)]).astype(np.float32)
            assert np.abs(video.astype(np.float32) - want).mean() < 8.0  # lossy, but the same pictures
    assert fsck.check(root).clean


def test_timestamps_are_exactly_n_over_fps(tmp_path):
    root = tmp_path / "ds"
    _write(root, lengths=(31, 17))
    r = DatasetReader(root)
    for e, n in enumerate((31, 17)):
        cols = r.frames(e)
        assert cols["timestamp"].dtype == np.float32
        np.testing.assert_array_equal(cols["timestamp"], (np.arange(n) / 30).astype(np.float32))
        for key in r.video_keys:
            path, start, end = r.video_path_and_range(e, key)
            assert start == 0.0 and end == pytest.approx(n / 30)
            pts = np.asarray(probe(path).pts_s)
            assert len(pts) == n
            assert np.abs(pts - np.arange(n) / 30).max() < 1e-9


def test_layout_metadata_matches_lerobot(tmp_path):
    root = tmp_path / "ds"
    _write(root, lengths=(12, 9))
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2 and info["total_frames"] == 21
    assert list(info["features"])[-5:] == ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert info["features"][image_key("front")]["names"] == ["height", "width", "channels"]
    assert info["splits"] == {"train": "0:2"}
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(info["features"])
    for key, s in stats.items():
        assert set(s) == set(STAT_KEYS), key
    front = np.asarray(stats[image_key("front")]["mean"])
    assert front.shape == (3, 1, 1) and 0.0 <= front.min() <= front.max() <= 1.0
    assert stats["index"]["count"] == [21]
    ep1 = pq.read_table(root / "meta/episodes/chunk-000/file-001.parquet").to_pylist()[0]
    assert ep1["episode_index"] == 1 and ep1["dataset_from_index"] == 12 and ep1["dataset_to_index"] == 21
    assert ep1[f"videos/{image_key('wrist')}/to_timestamp"] == pytest.approx(9 / 30)
    data = pq.read_table(root / "data/chunk-000/file-001.parquet")
    assert data.column("index").to_pylist() == list(range(12, 21))


def test_append_across_reopen_continues_numbering(tmp_path):
    root = tmp_path / "ds"
    _write(root, lengths=(10, 11))
    before = {p: p.read_bytes() for p in (root / "data").rglob("*.parquet")}
    with DatasetWriter(root, small_features()) as w:
        assert w.total_episodes == 2
        rep = record(w, 2, 12, task="task 9")
    assert rep.episode_index == 2
    r = DatasetReader(root)
    assert r.total_episodes == 3 and r.total_frames == 33 and r.tasks == ["task 0", "task 1", "task 9"]
    assert r.frames(2)["index"][0] == 21
    for p, content in before.items():
        assert p.read_bytes() == content  # nothing saved is rewritten
    with DatasetWriter(root) as w:  # features taken from the dataset
        assert w.total_episodes == 3
    assert fsck.check(root).clean


def test_discard_leaves_no_trace(tmp_path):
    root = tmp_path / "ds"
    _write(root, lengths=(10,))
    with DatasetWriter(root) as w:
        w.start_episode("to be discarded")
        for i in range(15):
            w.add_frame(frame(1, i, w.features))
        w.discard_episode()
        assert w.total_episodes == 1
        with pytest.raises(NotRecordingError):
            w.add_frame(frame(1, 0, w.features))
        rep = record(w, 1, 8)
        assert rep.episode_index == 1
    assert not any((root / ".staging").iterdir())
    assert DatasetReader(root).total_frames == 18
    assert fsck.check(root).clean


def test_a_pending_delete_and_its_restore(tmp_path):
    """The mark alone (what a delete leaves while recording; the trash is tested in test_purge.py)."""
    root = tmp_path / "ds"
    _write(root, lengths=(10, 11, 12))
    files = sorted(p for p in root.rglob("*") if p.is_file() and "reflex_station" not in str(p))
    with DatasetWriter(root) as w:
        w.mark_deleted(1, reason="cup slipped out of view")
        r = DatasetReader(root)
        assert r.episode(1).deleted and r.episode(1).deletion["reason"] == "cup slipped out of view"
        assert [e.index for e in r.episodes(include_deleted=False)] == [0, 2]
        assert r.active_episode_indices() == [0, 2]
        assert r.total_episodes == 3  # pending: everything still there
        w.restore_episode(1)
        assert not DatasetReader(root).episode(1).deleted
    assert files == sorted(p for p in root.rglob("*") if p.is_file() and "reflex_station" not in str(p))


@pytest.mark.parametrize("bad", [3, -1, 99, "1", 1.0, True])
def test_invalid_episode_index_is_an_error_never_a_wipe(tmp_path, bad):
    root = tmp_path / "ds"
    _write(root, lengths=(10, 11, 12))
    snapshot = {p: p.stat().st_size for p in root.rglob("*") if p.is_file()}
    with DatasetWriter(root) as w:
        with pytest.raises(EpisodeIndexError):
            w.delete_episode(bad)
        with pytest.raises(EpisodeIndexError):
            w.restore_episode(bad)
        with pytest.raises(EpisodeIndexError):
            w.mark_deleted(bad)
        with pytest.raises(EpisodeIndexError):
            w.restore_episode(0)  # not deleted
    with pytest.raises(EpisodeIndexError):
        DatasetReader(root).episode(bad)
    assert snapshot == {p: p.stat().st_size for p in root.rglob("*") if p.is_file()}


def test_raw_rgb_arrays_and_camera_drop_report(tmp_path):
    """Cameras given as RGB arrays with explicit seq; a seq gap and a repeat show in the report."""
    root = tmp_path / "ds"
    feats = small_features(tactile_video=False)
    with DatasetWriter(root, feats, enums=enums()) as w:
        w.start_episode("gaps")
        seqs = [0, 1, 2, 5, 6, 6, 7]  # 2 camera frames missing (3, 4), one repeated
        for i, s in enumerate(seqs):
            fr = frame(0, i, feats, bgr_frames=False)
            fr["camera.front.seq"] = np.array([s], dtype=np.int64)
            assert w.add_frame(fr).accepted
        rep = w.save_episode()
    cam = rep.cameras[image_key("front")]
    assert (cam.dropped, cam.repeated, cam.out_of_order) == (2, 1, 0)
    assert rep.cameras[image_key("wrist")].dropped == 0
    record_json = DatasetReader(root).episode(0).report
    assert record_json["cameras"][image_key("front")]["dropped"] == 2
    video = DatasetReader(root).video_array(0, image_key("front"))
    shape = feats[image_key("front")].shape
    want = np.stack([image(shape, 0, i) for i in range(len(seqs))]).astype(np.float32)
    assert np.abs(video.astype(np.float32) - want).mean() < 8.0  # RGB input stays RGB
