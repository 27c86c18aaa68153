"""Training data: dataset checks, the episode split, normalization from the stats, the frame cache,
screened selections from the index, and that a tactile-free policy never decodes a tactile stream."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from policy_helpers import LENGTHS, tiny_policy, write_dataset
from test_storage_helpers import enums, frame, small_features

from policy.config import TACTILE_CAMERAS
from policy.data import (
    STD_FLOOR,
    ChunkSampler,
    DataError,
    FrameCache,
    check_dataset,
    compute_normalization,
    load_episode_arrays,
    make_batch,
    resize_rgb,
    resolve_source,
    split_episodes,
)
from storage.features import FeatureSpec
from storage.reader import DatasetReader
from storage.writer import DatasetWriter


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("policy-data") / "datasets" / "pool")


def test_split_is_episode_level_seeded_and_disjoint() -> None:
    eps = list(range(30))
    train, val = split_episodes(eps, 42, 0.1)
    assert (len(train), len(val)) == (27, 3) and not set(train) & set(val) and sorted(train + val) == eps
    assert split_episodes(eps, 42, 0.1) == (train, val)
    assert split_episodes(eps, 3407, 0.1)[1] != val
    assert split_episodes([4, 9], 1, 0.5) in (([4], [9]), ([9], [4]))


def test_normalization_comes_from_the_training_episodes_stats(dataset: Path) -> None:
    reader = DatasetReader(dataset)
    cfg = tiny_policy()
    norm = compute_normalization(reader, cfg, [0, 2])
    states = np.concatenate([reader.frames(e)["observation.state"] for e in (0, 2)])
    np.testing.assert_allclose(norm.state_mean, states.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(norm.state_std, np.maximum(states.std(0), STD_FLOOR), rtol=1e-4, atol=1e-6)
    actions = np.concatenate([reader.frames(e)["action"] for e in (0, 2)])
    np.testing.assert_allclose(norm.action_mean, actions.mean(0), rtol=1e-5, atol=1e-6)
    front = reader.stats["observation.images.front"]
    np.testing.assert_allclose(norm.image_mean["observation.images.front"], np.ravel(front["mean"]),
                               rtol=1e-6)
    assert set(norm.image_mean) == set(cfg.camera_keys)


def test_cache_decodes_once_and_holds_the_resized_frames(dataset: Path, tmp_path: Path) -> None:
    reader = DatasetReader(dataset)
    cache = FrameCache(tmp_path / "cache", 32, 32)
    arr = cache.get(reader, 1, "observation.images.front")
    assert arr.shape == (LENGTHS[1], 32, 32, 3) and arr.dtype == np.uint8
    decoded = reader.video_array(1, "observation.images.front")
    np.testing.assert_array_equal(arr, np.stack([resize_rgb(f, 32, 32) for f in decoded]))
    assert cache.decoded_frames == LENGTHS[1]
    again = FrameCache(tmp_path / "cache", 32, 32)
    np.testing.assert_array_equal(again.get(reader, 1, "observation.images.front"), arr)
    assert again.decoded_frames == 0  # a later run reuses the memory map
    other = FrameCache(tmp_path / "cache", 48, 32)  # another resolution: its own file
    assert other.get(reader, 1, "observation.images.front").shape[1:3] == (48, 32)
    assert other.decoded_frames == LENGTHS[1]


def test_batches_pad_past_the_episode_end(dataset: Path, tmp_path: Path) -> None:
    reader = DatasetReader(dataset)
    cfg = tiny_policy()
    norm = compute_normalization(reader, cfg, [0, 1])
    arrays = load_episode_arrays(reader, cfg, norm, FrameCache(tmp_path, 32, 32), [0, 1])
    last = LENGTHS[1] - 2
    b = make_batch(arrays, [(1, last), (0, 0)], cfg.chunk_size)
    assert b.action_is_pad[0].tolist() == [False, False, True, True, True]
    assert not b.action_is_pad[1].any()
    np.testing.assert_array_equal(b.actions[0, 2:], 0)
    raw = reader.frames(1)["action"]
    np.testing.assert_allclose(b.actions[0, :2] * norm.action_std + norm.action_mean, raw[last:], rtol=1e-5,
                               atol=1e-5)
    s1 = ChunkSampler(arrays, 5, seed=7).sample(6)
    s2 = ChunkSampler(arrays, 5, seed=7).sample(6)
    np.testing.assert_array_equal(s1.actions, s2.actions)


def test_a_tactile_free_policy_never_reads_a_tactile_stream(dataset: Path, tmp_path: Path,
                                                            monkeypatch) -> None:
    reader = DatasetReader(dataset)
    read: list[str] = []
    original = DatasetReader.video_frames

    def spy(self, episode, key):
        read.append(key)
        return original(self, episode, key)

    monkeypatch.setattr(DatasetReader, "video_frames", spy)
    cfg = tiny_policy()
    norm = compute_normalization(reader, cfg, [0, 1, 2, 3])
    load_episode_arrays(reader, cfg, norm, FrameCache(tmp_path, 32, 32), [0, 1, 2, 3])
    assert read and not set(read) & set(TACTILE_CAMERAS)
    read.clear()
    tactile = tiny_policy("rgb+tactile")
    load_episode_arrays(reader, tactile, norm, FrameCache(tmp_path, 32, 32), [0])
    assert set(TACTILE_CAMERAS) <= set(read)


def test_clear_errors_for_unusable_datasets(dataset: Path, tmp_path: Path) -> None:
    no_tactile = write_dataset(tmp_path / "no-tactile", lengths=(6, 6), tactile_video=False)
    reader = DatasetReader(no_tactile)
    check_dataset(reader, tiny_policy(), [0, 1])
    with pytest.raises(DataError, match=r"lacks the video stream 'observation\.images\.tactile_left'"):
        check_dataset(reader, tiny_policy("rgb+tactile"), [0, 1])
    with pytest.raises(DataError, match=r"'observation.state' has shape \(7,\), the policy needs \(6,\)"):
        check_dataset(reader, dataclasses.replace(tiny_policy(), state_dim=6), [0, 1])
    feats = small_features(tactile_video=False)
    feats["observation.state"] = FeatureSpec("float32", (6,), tuple(f"j{i}" for i in range(6)))
    with pytest.raises(DataError, match="has shape"):
        check_dataset(DatasetReader(_write_odd_state(tmp_path / "six", feats)), tiny_policy(), [0, 1])
    with pytest.raises(DataError, match="no episode"):
        check_dataset(reader, tiny_policy(), [])
    with pytest.raises(DataError, match="at least 2"):
        check_dataset(reader, tiny_policy(), [0])
    empty = tmp_path / "empty"
    DatasetWriter(empty, small_features()).close()
    source = resolve_source(str(empty))
    with pytest.raises(DataError, match="no episode"):
        check_dataset(DatasetReader(empty), tiny_policy(), source.episodes)
    with pytest.raises(DataError, match="not found"):
        resolve_source("no-such-dataset", data_dir=tmp_path)


def _write_odd_state(root: Path, feats: dict) -> Path:
    """A dataset whose observation.state is 6-D."""
    with DatasetWriter(root, feats, enums=enums()) as writer:
        for e in range(2):
            writer.start_episode("t")
            for i in range(5):
                fr = frame(e, i, feats)
                fr["observation.state"] = np.zeros(6, np.float32)
                assert writer.add_frame(fr).accepted
            writer.save_episode()
    return root


def test_dataset_by_name_and_a_screened_selection_from_the_index(dataset: Path, tmp_path: Path) -> None:
    from storage.index.reindex import reader_source, reindex
    from storage.index.schema import open_index
    from storage.outcomes import record_selection

    data_dir = dataset.parent.parent
    assert resolve_source("pool", data_dir=data_dir).root == dataset.resolve()
    url = f"sqlite:///{tmp_path / 'index.sqlite'}"
    with open_index(url) as db, db.transaction() as s:
        reindex(s, dataset, reader_source(dataset))
        from sqlalchemy import select

        from storage.index.models import Episode

        ids = {e.episode_index: e.id for e in s.scalars(select(Episode))}
        sel = record_selection(s, "visual", {"n": 2}, list(ids.values()), [ids[3], ids[1]])
        sel_id = sel.id
    src = resolve_source("pool", data_dir=tmp_path / "elsewhere", db_url=url, selection=sel_id)
    assert src.root == dataset.resolve() and src.episodes == (1, 3) and src.selection_id == sel_id
    with pytest.raises(DataError, match="selection 999 not found"):
        resolve_source(str(dataset), db_url=url, selection=999)


def test_a_missing_index_is_a_data_error(dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="index"):
        resolve_source(str(dataset), db_url=f"sqlite:///{tmp_path / 'absent' / 'index.sqlite'}", selection=1)
