"""The Ray backend against a real Ray head that this module starts on loopback only (one CPU, an
80 MB object store, token authentication) and stops at the end: an export job runs on the cluster,
a running job's progress is watched and cancel ends its process tree, a failing job fails with its
exit code, and a server restart re-attaches to a Ray job that went on meanwhile.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from jobs_helpers import DATASET, wait_for
from test_jobs_api import Station, _alive, make_station
from test_jobs_api import template as template  # a fixture

pytest.importorskip("ray.job_submission")

from server.jobs.ray_head import LocalRayHead


@pytest.fixture(scope="module")
def head() -> Iterator[LocalRayHead]:
    ray_head = LocalRayHead(num_cpus=1).start()
    yield ray_head
    ray_head.stop()


def _station(tmp_path: Path, template: Path, head: LocalRayHead) -> Station:
    return make_station(
        tmp_path, template, backend="ray", ray_address=head.address, ray_token_file=head.temp_dir / "token"
    )


@pytest.fixture
def station(tmp_path: Path, template: Path, head: LocalRayHead) -> Iterator[Station]:
    st = _station(tmp_path, template, head)
    yield st
    st.service.close()



def test_a_submit_waits_for_the_heads_job_agent(tmp_path: Path) -> None:
    """A head that has just started answers "No available agent" for a while: the submit retries
    (any other error, or an agent that never comes, still fails the start)."""
    from server.jobs.backends import Launch, RayBackend

    class Client:
        def __init__(self, refusals: int, error: str = "No available agent to submit job") -> None:
            self.refusals, self.error, self.calls = refusals, error, 0

        def submit_job(self, **kw: object) -> str:
            self.calls += 1
            if self.calls <= self.refusals:
                raise RuntimeError(f"Request failed with status code 500: {self.error}, try again later.")
            return str(kw["submission_id"])

    backend = object.__new__(RayBackend)  # no cluster: the client is the fake below
    backend.address, backend.entrypoint_num_cpus, backend.agent_wait_s = "http://127.0.0.1:1", None, 60.0
    launch = Launch(1, 1, ["true"], tmp_path / "run")
    backend.client = Client(2)
    assert backend.start(launch).startswith("reflex-job-1-a1-") and backend.client.calls == 3
    backend.client = Client(1, error="entrypoint refused")
    with pytest.raises(RuntimeError, match="entrypoint refused"):
        backend.start(launch)
    backend.agent_wait_s, backend.client = 0.0, Client(5)
    with pytest.raises(RuntimeError, match="No available agent"):
        backend.start(launch)

def test_export_runs_on_the_cluster(station: Station) -> None:
    job = station.submit("export", {"dataset": DATASET, "drop_tactile_video": True})
    assert job["backend"] == "ray"
    done = station.wait_state(job["id"], "succeeded", "failed", timeout_s=240)
    assert done["state"] == "succeeded", (done, station.service.log_tail(job["id"]))
    assert done["progress"]["step"] == 24 and done["artifacts"][0]["frames"] == 24
    stored = station.service.get(job["id"])
    assert stored["result"]["returncode"] == 0
    with station.service.index.session() as s:
        from storage.index.models import Job

        assert s.get(Job, job["id"]).external_id.startswith(f"reflex-job-{job['id']}-a1-")
    log = station.client.get(f"/api/jobs/{job['id']}/log", headers=station.auth("op")).json()["text"]
    assert "exported 2 episodes (24 frames)" in log  # Ray's job log, mirrored into the run directory


def test_progress_and_cancel_of_a_ray_job(station: Station) -> None:
    job = station.submit("pace", {"steps": 3000, "period_s": 0.05})
    wait_for(lambda: (station.job(job["id"])["progress"] or {}).get("step", 0) >= 3, 240, what="progress")
    pids = json.loads((Path(station.job(job["id"])["run_dir"]) / "pids.json").read_text())
    assert _alive(pids["child"]) and _alive(pids["grandchild"])
    r = station.client.post(f"/api/jobs/{job['id']}/cancel", headers=station.auth("op"))
    assert r.status_code == 200, r.text
    done = station.wait_state(job["id"], "cancelled", "failed", timeout_s=120)
    assert done["state"] == "cancelled", done
    wait_for(lambda: not _alive(pids["child"]) and not _alive(pids["grandchild"]), 30, what="tree gone")


def test_a_failing_ray_job_fails_with_its_exit_code(station: Station) -> None:
    job = station.submit("pace", {"steps": 5, "period_s": 0.01, "fail_at": 2})
    done = station.wait_state(job["id"], "failed", "succeeded", timeout_s=240)
    assert done["state"] == "failed" and "failing at step 2" in done["error"], done


def test_a_restarted_server_watches_its_ray_job_again(
    tmp_path: Path, template: Path, head: LocalRayHead
) -> None:
    first = _station(tmp_path, template, head)
    job = first.submit("pace", {"steps": 100, "period_s": 0.05})
    wait_for(lambda: (first.job(job["id"])["progress"] or {}).get("step", 0) >= 2, 240, what="progress")
    first.service.close()  # the server stops; the job goes on on the cluster
    time.sleep(1.0)
    second = _station(tmp_path, template, head)
    second.tokens = first.tokens
    try:
        again = second.job(job["id"])
        assert again["state"] in ("running", "succeeded"), again  # not interrupted: Ray still runs it
        done = second.wait_state(job["id"], "succeeded", "failed", timeout_s=240)
        assert done["state"] == "succeeded" and done["progress"]["step"] == 100, done
        assert done["attempt"] == 1
    finally:
        second.service.close()
