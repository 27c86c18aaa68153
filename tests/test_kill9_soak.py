"""The short kill -9 soak (``benchmarks/soak_kill9.py``): ``serve`` killed -9 while recording or
saving, then ``collect`` killed -9 mid-run, on one dataset; after each restart recording starts at
once, every episode reported saved is on disk and in the index, and the dataset passes a deep
``fsck``. The long soak (20 + 20 kills) also loads the dataset with lerobot 0.6.1; here that costs
minutes of venv start-up and decoding, so it runs only with ``REFLEX_SOAK_LEROBOT=1``."""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from soak_kill9 import soak


def test_kill9_soak_short(tmp_path: Path) -> None:
    summary = soak(1, seed=3, data=tmp_path / "data",
                   check_lerobot=bool(os.environ.get("REFLEX_SOAK_LEROBOT")), collect_max_s=20.0)
    assert summary["failures"] == [], summary
    assert summary["serve_saved"] >= 1 and summary["episodes_on_disk"] >= summary["serve_saved"]
