"""benchmarks/sim_sensitivity.py: the per-episode cache (keyed by code and configuration, resumable)
and the paired table, without running an episode."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import sim_sensitivity as S


def test_an_episode_key_changes_with_the_code_the_cell_and_the_seed() -> None:
    cell = S.Cell("fn_gain", 0.5, "reflex")
    key = S.episode_key("abc", cell, 3)
    assert key == S.episode_key("abc", cell, 3)
    assert len({key, S.episode_key("abd", cell, 3), S.episode_key("abc", cell, 4),
                S.episode_key("abc", S.Cell("fn_gain", 1.5, "reflex"), 3),
                S.episode_key("abc", S.Cell("fn_gain", 0.5, "manual"), 3)}) == 5
    assert len(S.code_fingerprint()) == 16


def test_cached_episodes_are_read_and_missing_ones_skipped_in_report_only(tmp_path: Path) -> None:
    cell = S.Cell("slip_floor_px", 0.6, "manual")
    row = {"parameter": cell.parameter, "value": cell.value, "mode": cell.mode, "seed": 1,
           "label": "loose", "reasons": ["visible dent"], "cpu_s": 1.0, "wall_s": 1.0, "sim_s": 11.0}
    (tmp_path / f"{S.episode_key('fp', cell, 1)}.json").write_text(json.dumps(row))
    (tmp_path / f"{S.episode_key('fp', cell, 2)}.json").write_text('{"torn')  # a killed writer's file
    out = S.run_task(S.Task(cell, (0, 1, 2), "fp", tmp_path, report_only=True))
    assert out == [row | {"cached": True}]


def test_the_table_gives_wilson_intervals_and_paired_discordance() -> None:
    def rows(parameter: str, value: float, labels: list[str]) -> list[dict[str, object]]:
        return [{"parameter": parameter, "value": value, "mode": "manual", "seed": s, "label": lab,
                 "reasons": []} for s, lab in enumerate(labels)]

    cells = [S.Cell("default", 0.0, "manual"), S.Cell("manual_step_mm", 3.0, "manual")]
    data = rows("default", 0.0, ["stable"] * 10) + rows("manual_step_mm", 3.0, ["stable"] * 7 + ["loose"] * 3)
    lines = S.table(cells, data)
    assert lines[2] == ("| default | default | manual | 10/10 (100 %, 72–100) | 0/10 (0 %, 0–28) | "
                        "0/10 (0 %, 0–28) | — |")
    assert lines[3] == ("| manual_step_mm | 3 | manual | 7/10 (70 %, 40–89) | 3/10 (30 %, 11–60) | "
                        "0/10 (0 %, 0–28) | 3/10 |")
