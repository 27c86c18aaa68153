"""Regime figures and the measured teacher band read back from a dataset the station's writer made."""

from __future__ import annotations

import numpy as np
import pytest
from test_storage_helpers import enums, record, small_features

from experiment.metrics import PAPER_BAND, band_mean_sd, episode_regime
from experiment.rollouts import RolloutDataError, measured_band, regime_of_episode
from storage.reader import DatasetReader
from storage.writer import DatasetWriter


@pytest.fixture
def reader(tmp_path) -> DatasetReader:  # type: ignore[no-untyped-def]
    root = tmp_path / "ds"
    with DatasetWriter(root, small_features(), enums=enums()) as w:
        for e, n in enumerate((40, 31)):
            record(w, e, n)
    return DatasetReader(root)


def test_regime_matches_the_recorded_columns(reader: DatasetReader) -> None:
    cols = reader.frames(1)
    want = episode_regime(cols["tactile.fn_min"], cols["timestamp"], PAPER_BAND,
                          gripper_mm=cols["observation.state"][:, 6])
    assert regime_of_episode(reader, 1) == want
    assert want.frames == 31


def test_band_measured_on_holding_frames_only(reader: DatasetReader) -> None:
    holding = []
    for e in (0, 1):
        cols = reader.frames(e)
        states = reader.decode_enum("reflex.state", cols["reflex.state"])
        holding += [f for f, s in zip(cols["tactile.fn_min"], states, strict=True) if s == "holding"]
    band = measured_band(reader, [0, 1])
    want = band_mean_sd(np.array(holding), "x")
    assert band.center == pytest.approx(want.center) and band.half_width == pytest.approx(want.half_width)
    assert band.frames == len(holding) and "measured" in band.source


def test_no_stable_episodes_falls_back_to_the_paper_band(reader: DatasetReader) -> None:
    assert measured_band(reader, []) is PAPER_BAND
    with pytest.raises(ValueError, match="variant"):
        measured_band(reader, [0], variant="median")


def test_missing_feature_is_a_clear_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    feats = {k: v for k, v in small_features().items() if k != "tactile.fn_min"}
    root = tmp_path / "nofn"
    with DatasetWriter(root, feats, enums=enums()) as w:
        w.start_episode("t", None)
        from test_storage_helpers import frame
        for i in range(3):
            f = frame(0, i, feats)
            f.pop("tactile.fn_min", None)
            w.add_frame(f)
        w.save_episode()
    with pytest.raises(RolloutDataError, match=r"tactile\.fn_min"):
        regime_of_episode(DatasetReader(root), 0)
