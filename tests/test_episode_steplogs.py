"""Every recorded episode keeps its control loop's CSV step log beside it, and replay reproduces it:
the live station (``serve``'s runtime) and ``collect``."""

from __future__ import annotations

import time
from pathlib import Path

from controller.replay import replay_log
from server.app import ServerSettings, create_app
from server.runtime import RuntimeConfig
from server.testing import add_user, loopback_client
from storage.reader import DatasetReader


def _record(path: Path) -> dict:
    reader = DatasetReader(path)
    return reader.episode(reader.total_episodes - 1)


def test_live_station_episode_keeps_a_replayable_step_log(tmp_path: Path) -> None:
    op = add_user(tmp_path, "op", "operator")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path)))
    with loopback_client(app, op) as c:
        assert c.post("/api/recording/start", json={"task": "steplog"}).status_code == 200
        time.sleep(1.5)
        r = c.post("/api/recording/stop")
        assert r.status_code == 200, r.text
        index = r.json()["episode"]["episode_index"]
    root = tmp_path / "datasets" / "station"
    log = root / "steplogs" / f"episode_{index:06d}.csv"
    assert log.is_file()
    result = replay_log(log)
    assert result.ok and result.steps_total >= 20, result.summary()
    assert _record(root).metadata.extra["step_log"] == f"steplogs/episode_{index:06d}.csv"


def test_collect_episode_keeps_a_replayable_step_log(tmp_path: Path) -> None:
    from server.commands.collect import main

    argv = ["--mode", "reflex", "--out", str(tmp_path), "--episodes", "1", "--dataset", "d",
            "--no-render-process"]
    assert main(argv) == 0
    log = tmp_path / "datasets" / "d" / "steplogs" / "episode_000000.csv"
    assert log.is_file()
    result = replay_log(log)
    assert result.ok and result.steps_total > 50, result.summary()
