"""A station killed -9 while recording: the next start recovers the partial episode itself (no
``fsck --repair`` by hand), flags it ``interrupted`` in the index, records again at once, and
screening leaves the interrupted episode out unless asked."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from sqlalchemy import select

from server.app import ServerSettings, create_app
from server.runtime import RuntimeConfig
from server.testing import add_user, loopback_client
from storage.index import open_index
from storage.index.models import Episode
from storage.screening import load_pool

KILLED_WHILE_RECORDING = textwrap.dedent("""
    import os, signal, sys, time
    from pathlib import Path
    from server.runtime import RuntimeConfig, StationRuntime
    rt = StationRuntime(RuntimeConfig(data_dir=Path(sys.argv[1])))
    rt.start()
    rt.start_recording("saved first", "op")
    time.sleep(1.5)
    rt.stop_recording()
    rt.start_recording("killed while recording", "op")
    time.sleep(2.5)  # more than a second of frames: recovered, not discarded
    print("killing", flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_killed_station_recovers_and_flags_the_partial_episode(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.run([sys.executable, "-c", KILLED_WHILE_RECORDING, str(tmp_path)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9 and "killing" in proc.stdout, proc.stderr[-2000:]
    root = tmp_path / "datasets" / "station"
    assert list((root / ".staging").glob("episode-*"))  # what the kill left

    op = add_user(tmp_path, "op", "operator")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=tmp_path)))
    with loopback_client(app, op) as c:
        assert not list((root / ".staging").glob("episode-*"))
        r = c.post("/api/recording/start", json={"task": "after the kill"})
        assert r.status_code == 200, r.text  # not 409 "run fsck --repair"
        assert r.json()["episode_index"] == 2
        c.post("/api/recording/discard")
        listed = {e["episode_index"]: e for e in c.get("/api/episodes").json()["episodes"]}
        assert set(listed) == {0, 1}
    index = open_index(f"sqlite:///{tmp_path / 'index.sqlite'}")
    with index.session() as s:
        flags = dict(s.execute(select(Episode.episode_index, Episode.interrupted)).all())
        assert flags == {0: False, 1: True}
        dataset_id = s.execute(select(Episode.dataset_id)).scalars().first()
        assert [e.episode_index for e in load_pool(s, dataset_id=dataset_id)] == [0]
        both = load_pool(s, dataset_id=dataset_id, include_interrupted=True)
        assert [e.episode_index for e in both] == [0, 1]
    index.close()
