"""A full encoder queue refuses the frame, counted and reported — never a silent drop or a wait."""

from __future__ import annotations

import time

import numpy as np

from storage.features import FeatureSpec
from storage.reader import DatasetReader
from storage.video import VideoConfig
from storage.writer import DatasetWriter


def test_queue_full_is_counted_not_silent(tmp_path):
    root = tmp_path / "ds"
    feats = {"observation.state": FeatureSpec("float32", (2,), None),
             "observation.images.front": FeatureSpec("video", (240, 320, 3)),
             "observation.images.wrist": FeatureSpec("video", (16, 16, 3))}
    # A one-frame queue and a deliberately slow encoder: frames offered back to back must overflow.
    slow = VideoConfig(preset="placebo", crf=10, gop=250, queue_frames=1, threads=1)
    rng = np.random.default_rng(1)
    offered, accepted, results = 40, [], []
    with DatasetWriter(root, feats, video=slow) as w:
        w.start_episode("overload")
        t0 = time.perf_counter()
        for i in range(offered):
            noise = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
            res = w.add_frame({"observation.state": np.array([i, -i], np.float32),
                               "observation.images.front": noise,
                               "observation.images.wrist": np.zeros((16, 16, 3), np.uint8)})
            results.append(res)
            if res.accepted:
                accepted.append(i)
        add_s = time.perf_counter() - t0
        status = w.recording_status()
        report = w.save_episode()
    refused = [r for r in results if not r.accepted]
    assert refused, "the slow encoder never fell behind"
    assert all(r.refused_streams and r.frame_index is None for r in refused)
    assert status.refused_frames == len(refused) == report.refused_frames
    for key in feats:
        if key.startswith("observation.images."):
            assert report.refused_by_stream[key] == sum(key in r.refused_streams for r in refused)
    assert len(accepted) + len(refused) == offered
    assert report.length == len(accepted)
    assert [r.frame_index for r in results if r.accepted] == list(range(len(accepted)))
    # add_frame never waited for the encoder (40 placebo-preset frames would take seconds).
    assert add_s < 0.5 * offered * 0.033
    r = DatasetReader(root)
    cols = r.frames(0)
    np.testing.assert_array_equal(cols["observation.state"][:, 0], np.array(accepted, np.float32))
    for key in ("observation.images.front", "observation.images.wrist"):
        assert len(r.video_array(0, key)) == len(accepted)  # rows and video frames stay aligned
    stored = r.episode(0).report
    assert stored["refused_frames"] == len(refused)
    assert stored["refused_at_frame"] == sorted(stored["refused_at_frame"])
