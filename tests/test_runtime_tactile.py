"""The live station's reflex gets fresh tactile metrics even when the sensor worker threads stall."""

from __future__ import annotations

import time
from pathlib import Path

from server.runtime import RuntimeConfig, StationRuntime


def test_a_scripted_grasp_with_stalled_tactile_workers_never_faults_on_a_stale_frame(tmp_path: Path) -> None:
    """Both worker threads are stopped (a worker descheduled for good): the loop processes the
    arrived frames itself, so the reflex still closes, holds and never sees a stale frame."""
    runtime = StationRuntime(RuntimeConfig(data_dir=tmp_path))
    runtime.start()
    try:
        rig = runtime._rig
        assert rig is not None
        assert rig.pipeline.stop()  # no worker processes frames from here on
        processed = rig.pipeline.left.processed_count
        runtime.run_scripted(record=False, task="stalled workers")
        deadline = time.monotonic() + 120.0
        states: set[str] = set()
        events: set[str] = set()
        while runtime.session_state()["scripted"] is not None:
            assert time.monotonic() < deadline, "the scripted episode did not finish"
            for record in runtime.loop_history(25):
                states.add(record.state)
                events.update(record.events)
            time.sleep(0.2)
        assert "holding" in states, states
        assert not any(e.startswith("fault") for e in events), events
        assert rig.pipeline.left.caught_up_count > 100 and rig.pipeline.right.caught_up_count > 100
        assert rig.pipeline.left.processed_count == processed  # the stopped worker did nothing
    finally:
        runtime.stop()
