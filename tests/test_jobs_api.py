"""Jobs over REST with the local backend: every route and state transition, validation errors that
name the field, cancel of the whole process tree, the concurrency limit, progress (JSON and SSE),
logs, artifacts, roles and sign-in (always on: a bearer token or the session cookie, never
``?token=``; a loopback Host), and a server that dies with a running job (interrupted, then resumed).

The mechanism runs real children: the ``export`` kind (a real export through ``storage.curate``)
and ``pace`` (``tests/job_programs/pace.py``, a small program that counts steps, checkpoints and
starts a grandchild), used where a test needs a job that runs for a while.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from jobs_helpers import DATASET, index_dataset, test_kinds, wait_for, write_tiny_dataset

from server.app import ServerSettings, create_app
from server.auth import UserStore
from server.jobs.service import JobsConfig, JobService
from server.runtime import RuntimeConfig
from server.testing import loopback_client

ROOT = Path(__file__).resolve().parent.parent


@dataclass
class Station:
    client: Any  # a loopback TestClient (server.testing): the Host guard refuses ``testserver``
    service: JobService
    data: Path
    tokens: dict[str, str]

    def auth(self, user: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[user]}"}

    def submit(
        self, kind: str, params: dict[str, Any], user: str = "op", expect: int = 201
    ) -> dict[str, Any]:
        r = self.client.post("/api/jobs", json={"kind": kind, "params": params}, headers=self.auth(user))
        assert r.status_code == expect, r.text
        return r.json()

    def job(self, job_id: int) -> dict[str, Any]:
        r = self.client.get(f"/api/jobs/{job_id}", headers=self.auth("op"))
        assert r.status_code == 200, r.text
        return r.json()

    def wait_state(self, job_id: int, *states: str, timeout_s: float = 90) -> dict[str, Any]:
        return wait_for(
            lambda: (lambda j: j if j["state"] in states else None)(self.job(job_id)),
            timeout_s,
            what=f"job {job_id} to become {'/'.join(states)}",
        )


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("jobs-template") / DATASET)


def make_station(tmp_path: Path, template: Path, **config: Any) -> Station:
    import shutil

    data = tmp_path / "data"
    (data / "datasets").mkdir(parents=True, exist_ok=True)
    root = data / "datasets" / DATASET
    if not root.exists():
        shutil.copytree(template, root)
        index_dataset(data, root)
    store = UserStore(data / "users.json")
    tokens = {}
    for name, role in (("op", "operator"), ("chief", "admin"), ("ann", "annotator")):
        with contextlib.suppress(ValueError):  # a second station on the same data dir: users exist
            tokens[name] = store.add(name, role)
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    # The app's service, with the test kind beside the built-in ones (same index, same data dir).
    service = JobService(
        app.state.jobs.index_url, data, JobsConfig(poll_period_s=0.1, **config), kinds=test_kinds()
    )
    app.state.jobs = service
    return Station(loopback_client(app), service, data, tokens)


@pytest.fixture
def station(tmp_path: Path, template: Path) -> Iterator[Station]:
    st = make_station(tmp_path, template)
    yield st
    st.service.close()


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


# --------------------------------------------------------------------------------------- export kind


def test_export_job_runs_to_success_with_progress_log_and_artifact(station: Station) -> None:
    from storage.index.models import Dataset
    from storage.reader import DatasetReader

    job = station.submit(
        "export",
        {"dataset": DATASET, "episodes": [1, 0], "drop_tactile_video": True, "output_name": "lean-copy"},
    )
    assert job["state"] == "queued" and job["launched_by"] == "op" and job["kind"] == "export"
    assert job["params"]["episodes"] == [1, 0] and job["attempt"] == 1
    done = station.wait_state(job["id"], "succeeded", "failed")
    assert done["state"] == "succeeded", done
    assert done["started_at"] and done["finished_at"] and done["error"] is None
    assert done["progress"]["step"] == done["progress"]["total_steps"] == 24
    assert done["progress"]["fraction"] == 1.0 and done["progress"]["eta_s"] == 0.0
    (artifact,) = done["artifacts"]
    out = station.data / "datasets" / "lean-copy"
    assert artifact["kind"] == "dataset" and Path(artifact["path"]) == out and artifact["frames"] == 24
    reader = DatasetReader(out)
    assert not any("tactile" in k for k in reader.video_keys)
    assert not any(k.startswith("camera.tactile") for k in reader.features)
    assert [e.length for e in reader.episodes()] == [12, 12]
    with station.service.index.session() as s:  # the export is indexed, so it can be trained on
        assert s.query(Dataset).filter_by(name="lean-copy").count() == 1
    log = station.client.get(f"/api/jobs/{job['id']}/log", headers=station.auth("chief")).json()
    assert "exported 2 episodes (24 frames)" in log["text"] and log["size_bytes"] > 0
    points = station.client.get(f"/api/jobs/{job['id']}/progress", headers=station.auth("op")).json()[
        "points"
    ]
    assert [p["step"] for p in points] == [12, 24]
    listed = station.client.get("/api/jobs?state=succeeded", headers=station.auth("op")).json()
    assert listed["total"] == 1 and listed["jobs"][0]["id"] == job["id"]
    # A second export to the same name is refused on submit, naming the field.
    r = station.client.post(
        "/api/jobs",
        json={"kind": "export", "params": {"dataset": DATASET, "output_name": "lean-copy"}},
        headers=station.auth("op"),
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "params", "output_name"]


def test_export_of_a_screened_selection(station: Station) -> None:
    from storage.index.models import Episode
    from storage.outcomes import record_selection

    with station.service.index.session() as s:
        ids = [e.id for e in s.query(Episode).order_by(Episode.episode_index)]

    def work(session: Any) -> int:
        return record_selection(session, "visual", {"n": 1}, ids, [ids[1]]).id

    selection = station.service.index.run(work)
    job = station.submit("export", {"selection_id": selection})
    done = station.wait_state(job["id"], "succeeded", "failed")
    assert done["state"] == "succeeded", done
    record = json.loads((Path(done["artifacts"][0]["path"]) / "meta" / "curated_selection.json").read_text())
    assert [e["source_episode_index"] for e in record["episodes"]] == [1]


# ---------------------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kind", "params", "loc"),
    [
        ("train", {"dataset": DATASET, "steps": 0}, ["steps"]),
        ("train", {"dataset": DATASET, "seeds": [1, -3]}, ["seeds", 1]),
        ("train", {"dataset": DATASET, "seeds": [4, 4]}, ["seeds"]),
        ("train", {"dataset": DATASET, "variant": "rgb-only"}, ["variant"]),
        ("train", {"dataset": DATASET, "stpes": 10}, ["stpes"]),
        ("train", {"dataset": "no-such-dataset"}, ["dataset"]),
        ("train", {}, ["dataset"]),
        ("train", {"dataset": DATASET, "variant": "screened-manual"}, ["selection_id"]),
        ("train", {"selection_id": 999}, ["selection_id"]),
        ("lerobot-train", {"dataset": DATASET, "variant": "reflex+dyn"}, ["variant"]),
        ("lerobot-train", {"dataset": DATASET, "extra_args": ["; rm -rf /"]}, ["extra_args", 0]),
        ("export", {"dataset": DATASET, "episodes": [0, 7]}, ["episodes"]),
        ("export", {"dataset": DATASET, "output_name": "../escape"}, ["output_name"]),
        ("pace", {"steps": "many"}, ["steps"]),
    ],
)
def test_bad_parameters_get_422_naming_the_field_and_store_nothing(
    station: Station, kind: str, params: dict[str, Any], loc: list[Any]
) -> None:
    r = station.client.post("/api/jobs", json={"kind": kind, "params": params}, headers=station.auth("op"))
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert any(d["loc"] == ["body", "params", *loc] for d in detail), detail
    assert all(d["msg"] for d in detail)
    assert station.client.get("/api/jobs", headers=station.auth("op")).json()["total"] == 0


def test_unknown_kind_and_backend_and_body_errors(station: Station) -> None:
    c, h = station.client, station.auth("op")
    r = c.post("/api/jobs", json={"kind": "dance", "params": {}}, headers=h)
    assert r.status_code == 422 and "unknown job kind 'dance'" in r.json()["detail"][0]["msg"]
    r = c.post(
        "/api/jobs", json={"kind": "export", "params": {"dataset": DATASET}, "backend": "ray"}, headers=h
    )
    assert r.status_code == 409 and "--ray-address" in r.json()["detail"]
    assert c.post("/api/jobs", json={"kind": "export", "extra": 1}, headers=h).status_code == 422
    assert c.post("/api/jobs", json={"kind": "export", "params": [1]}, headers=h).status_code == 422
    assert c.get("/api/jobs/4242", headers=h).status_code == 404
    assert c.post("/api/jobs/4242/cancel", headers=h).status_code == 404
    assert c.get("/api/jobs/0", headers=h).status_code == 422
    assert c.get("/api/jobs?state=sleeping", headers=h).status_code == 422
    assert c.get("/api/jobs", headers=h).json()["total"] == 0
    kinds = c.get("/api/jobs/kinds", headers=h).json()
    specs = {k["kind"]: k for k in kinds["kind_specs"]}
    assert {"train", "lerobot-train", "export", "pace"} <= set(specs)
    assert specs["train"]["params_schema"]["properties"]["steps"]["minimum"] == 1
    assert kinds["local_concurrency"] == max(1, (os.cpu_count() or 2) // 2)


# ------------------------------------------------------------------------------------- roles, schema


def test_annotators_get_nothing_admins_and_operators_everything(station: Station) -> None:
    c = station.client
    job = station.submit("pace", {"steps": 2, "period_s": 0.01}, user="chief")
    assert job["launched_by"] == "chief"
    station.wait_state(job["id"], "succeeded")
    jid = job["id"]
    routes = [
        ("get", "/api/jobs"),
        ("post", "/api/jobs"),
        ("get", "/api/jobs/kinds"),
        ("get", f"/api/jobs/{jid}"),
        ("post", f"/api/jobs/{jid}/cancel"),
        ("post", f"/api/jobs/{jid}/resume"),
        ("get", f"/api/jobs/{jid}/log"),
        ("get", f"/api/jobs/{jid}/progress"),
        ("get", f"/api/jobs/{jid}/events"),
        ("get", f"/api/jobs/{jid}/files/progress.jsonl"),
    ]
    for method, path in routes:
        kwargs = {"json": {"kind": "pace", "params": {}}} if method == "post" and path == "/api/jobs" else {}
        r = getattr(c, method)(path, headers=station.auth("ann"), **kwargs)
        assert r.status_code == 403, (path, r.status_code)
        assert (
            getattr(c, method)(path, headers={"Authorization": "Bearer wrong"}, **kwargs).status_code == 401
        )
    assert c.get("/api/jobs", headers=station.auth("ann")).status_code == 403
    for user in ("op", "chief"):
        assert c.get(f"/api/jobs/{jid}", headers=station.auth(user)).status_code == 200
    schema = c.get("/openapi.json").json()["paths"]
    for path in (
        "/api/jobs",
        "/api/jobs/kinds",
        "/api/jobs/{job_id}",
        "/api/jobs/{job_id}/cancel",
        "/api/jobs/{job_id}/resume",
        "/api/jobs/{job_id}/log",
        "/api/jobs/{job_id}/progress",
        "/api/jobs/{job_id}/events",
        "/api/jobs/{job_id}/files/{path}",
    ):
        assert path in schema, path


def test_sign_in_is_always_required_and_never_by_query_token(station: Station) -> None:
    """Authentication is always on: no credential is 401 on every jobs route; ``?token=`` is no
    credential (it would end up in logs and history); the session cookie the sign-in page sets works
    for REST and the SSE stream; a foreign Host or a foreign Origin on a launch is refused."""
    c = station.client
    job = station.submit("pace", {"steps": 2, "period_s": 0.01})
    station.wait_state(job["id"], "succeeded")
    jid, token = job["id"], station.tokens["op"]
    paths = ["/api/jobs", "/api/jobs/kinds", "/api/jobs/sources", f"/api/jobs/{jid}", f"/api/jobs/{jid}/log",
             f"/api/jobs/{jid}/progress", f"/api/jobs/{jid}/events", f"/api/jobs/{jid}/files/progress.jsonl"]
    for path in paths:
        r = c.get(path)
        assert r.status_code == 401 and "sign in" in r.json()["detail"], (path, r.status_code, r.text)
        r = c.get(path + f"?token={token}")
        assert r.status_code == 401, (path, r.status_code)
    for path in ("/api/jobs", f"/api/jobs/{jid}/cancel", f"/api/jobs/{jid}/resume"):
        assert c.post(path, json={"kind": "pace", "params": {}}).status_code == 401, path
        assert c.post(path + f"?token={token}", json={"kind": "pace", "params": {}}).status_code == 401, path
    assert c.get("/api/jobs", headers=station.auth("op")).json()["total"] == 1  # nothing was launched
    assert c.get("/jobs").status_code == 200  # the page itself is public; it sends a 401 to /login

    r = c.post("/api/auth/login", json={"token": token})
    assert r.status_code == 200 and "httponly" in r.headers["set-cookie"].lower()
    try:
        assert c.get("/api/jobs").status_code == 200  # the cookie alone signs the request in
        with c.stream("GET", f"/api/jobs/{jid}/events") as events:
            assert events.status_code == 200
            assert any(line == "event: end" for line in events.iter_lines())
        r = c.post("/api/jobs", json={"kind": "pace", "params": {"steps": 1}},
                   headers={"Origin": "http://evil.example"})
        assert r.status_code == 403, r.text
        assert c.get("/api/jobs").json()["total"] == 1
    finally:
        c.cookies.clear()
    assert c.get("/api/jobs").status_code == 401
    foreign = c.get("http://testserver/api/jobs", headers=station.auth("op"))
    assert foreign.status_code == 421, foreign.text


# ------------------------------------------------------------------------------- cancel, queue, fail


def test_cancel_ends_the_whole_process_tree(station: Station) -> None:
    job = station.submit("pace", {"steps": 2000, "period_s": 0.05})
    wait_for(lambda: (station.job(job["id"])["progress"] or {}).get("step", 0) >= 3, 60, what="progress")
    running = station.job(job["id"])
    assert running["state"] == "running" and running["can_cancel"]
    assert running["progress"]["eta_s"] > 0 and running["progress"]["metrics"]["loss"] > 0
    pids = json.loads((Path(running["run_dir"]) / "pids.json").read_text())
    assert _alive(pids["child"]) and _alive(pids["grandchild"])
    nice = int(Path(f"/proc/{pids['child']}/stat").read_text().rsplit(")", 1)[1].split()[16])
    assert nice >= os.getpriority(os.PRIO_PROCESS, 0) + 10  # lower CPU priority than the server
    r = station.client.post(f"/api/jobs/{job['id']}/cancel", headers=station.auth("op"))
    assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
    assert not _alive(pids["child"]) and not _alive(pids["grandchild"])
    again = station.client.post(f"/api/jobs/{job['id']}/cancel", headers=station.auth("op"))
    assert again.status_code == 409 and "cancelled" in again.json()["detail"]
    steps = station.job(job["id"])["progress"]["step"]
    time.sleep(0.5)
    assert station.job(job["id"])["progress"]["step"] == steps  # nothing runs any more


def test_one_local_job_at_a_time_and_cancel_while_queued(tmp_path: Path, template: Path) -> None:
    st = make_station(tmp_path, template, max_concurrent=1)
    try:
        first = st.submit("pace", {"steps": 2000, "period_s": 0.05})
        second = st.submit("pace", {"steps": 3, "period_s": 0.01})
        third = st.submit("pace", {"steps": 3, "period_s": 0.01})
        st.wait_state(first["id"], "running")
        time.sleep(1.0)
        assert st.job(second["id"])["state"] == "queued" and st.job(third["id"])["state"] == "queued"
        r = st.client.post(f"/api/jobs/{third['id']}/cancel", headers=st.auth("op"))
        assert r.json()["state"] == "cancelled" and r.json()["started_at"] is None
        st.client.post(f"/api/jobs/{first['id']}/cancel", headers=st.auth("op"))
        assert st.wait_state(second["id"], "succeeded")["progress"]["step"] == 3
        assert st.job(third["id"])["state"] == "cancelled"
    finally:
        st.service.close()


def test_a_failing_child_fails_the_job_with_its_error_line_and_can_be_retried(station: Station) -> None:
    job = station.submit("pace", {"steps": 6, "period_s": 0.01, "fail_at": 4})
    failed = station.wait_state(job["id"], "failed", "succeeded")
    assert failed["state"] == "failed" and failed["can_resume"]
    assert "pace: error: failing at step 4" in failed["error"] and "exit code 1" in failed["error"]
    assert failed["progress"]["step"] == 3
    r = station.client.post(f"/api/jobs/{job['id']}/resume", headers=station.auth("op"))
    assert r.status_code == 200 and r.json()["attempt"] == 2 and r.json()["state"] == "queued"
    # Resumable: attempt 2 continues after checkpoint 3 (and fails again at 4: same params).
    again = station.wait_state(job["id"], "failed")
    assert again["attempt"] == 2
    log = station.client.get(f"/api/jobs/{job['id']}/log", headers=station.auth("op")).json()["text"]
    assert "--- attempt 1" in log and "--- attempt 2" in log and "pace: steps 4..6" in log
    bad = station.client.post(f"/api/jobs/{job['id']}/resume", headers=station.auth("op"))
    assert bad.status_code == 200
    station.client.post(f"/api/jobs/{job['id']}/cancel", headers=station.auth("op"))
    done = station.submit("pace", {"steps": 1, "period_s": 0.0})
    station.wait_state(done["id"], "succeeded")
    r = station.client.post(f"/api/jobs/{done['id']}/resume", headers=station.auth("op"))
    assert r.status_code == 409 and "succeeded" in r.json()["detail"]


# --------------------------------------------------------------------------------- progress stream


def test_progress_events_stream_until_the_job_ends(station: Station) -> None:
    job = station.submit("pace", {"steps": 15, "period_s": 0.05})
    events: list[tuple[str, Any]] = []
    with station.client.stream("GET", f"/api/jobs/{job['id']}/events", headers=station.auth("op")) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        name = None
        for line in r.iter_lines():
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: "):
                events.append((name, json.loads(line[6:])))
                if name == "end":
                    break
    states = [e["state"] for n, e in events if n == "job"]
    steps = [(e["progress"] or {}).get("step", 0) for n, e in events if n == "job"]
    assert events[-1][0] == "end" and states[-1] == "succeeded"
    assert steps == sorted(steps) and steps[-1] == 15 and len(set(steps)) >= 3  # watched live


def test_run_files_are_served_and_nothing_outside(station: Station) -> None:
    job = station.submit("pace", {"steps": 2, "period_s": 0.0})
    station.wait_state(job["id"], "succeeded")
    h = station.auth("op")
    r = station.client.get(f"/api/jobs/{job['id']}/files/checkpoint.json", headers=h)
    assert r.status_code == 200 and r.json() == {"step": 2}
    for bad in ("../../users.json", "%2e%2e/%2e%2e/users.json", "..%2f..%2fusers.json", "nope.txt"):
        r = station.client.get(f"/api/jobs/{job['id']}/files/{bad}", headers=h)
        assert r.status_code in (404, 422) and "token_sha256" not in r.text, bad  # 422: the URL's dots folded
    from server.jobs.service import JobRefused

    with pytest.raises(JobRefused, match="no file"):
        station.service.file(job["id"], "../../users.json")


# ---------------------------------------------------------------------------------------- restart


HOLDER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from jobs_helpers import test_kinds
    from server.jobs.service import JobService, JobsConfig
    service = JobService({url!r}, {data!r}, JobsConfig(poll_period_s=0.1), kinds=test_kinds())
    job = service.submit("pace", {{"steps": 120, "period_s": 0.05}}, "op")
    while (service.get(job["id"])["progress"] or {{}}).get("step", 0) < 5:
        time.sleep(0.05)
    print(job["id"], flush=True)
    time.sleep(600)
""")


def test_a_server_that_dies_leaves_an_interrupted_job_that_resumes_from_its_checkpoint(
    tmp_path: Path, template: Path
) -> None:
    st = make_station(tmp_path, template)
    url = st.service.index_url
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER.format(tests=str(ROOT / "tests"), url=url, data=str(st.data))],
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    try:
        job_id = int(holder.stdout.readline())
        run_dir = st.data / "jobs" / f"job-{job_id:06d}"
        pids = json.loads((run_dir / "pids.json").read_text())
        holder.send_signal(signal.SIGKILL)  # the server dies; its child lives on in its own session
        holder.wait(10)
        assert _alive(pids["child"])
    finally:
        if holder.poll() is None:
            holder.kill()
    try:
        job = st.job(job_id)  # the first request starts the new server's service: recovery
        assert job["state"] == "interrupted" and job["can_resume"], job
        assert "server stopped" in job["result"]["reason"], job
        assert not _alive(pids["child"]) and not _alive(pids["grandchild"]), pids  # the orphan was ended
        checkpoint = json.loads((run_dir / "checkpoint.json").read_text())["step"]
        assert 5 <= checkpoint < 120, checkpoint
        resumed = st.client.post(f"/api/jobs/{job_id}/resume", headers=st.auth("op")).json()
        assert resumed["state"] == "queued" and resumed["attempt"] == 2
        done = st.wait_state(job_id, "succeeded", "failed")
        assert done["state"] == "succeeded" and done["progress"]["step"] == 120, done
        log = st.client.get(f"/api/jobs/{job_id}/log", headers=st.auth("op")).json()["text"]
        assert f"pace: steps {checkpoint + 1}..120" in log, log  # continued, not restarted
        records = [json.loads(x) for x in (run_dir / "progress.jsonl").read_text().splitlines()]
        assert sorted({r["step"] for r in records}) == list(range(1, 121))
    finally:
        st.service.close()


def test_a_clean_shutdown_interrupts_running_local_jobs(tmp_path: Path, template: Path) -> None:
    st = make_station(tmp_path, template)
    job = st.submit("pace", {"steps": 2000, "period_s": 0.05})
    st.wait_state(job["id"], "running")
    pids = wait_for(
        lambda: (
            (p := Path(st.job(job["id"])["run_dir"]) / "pids.json").exists() and json.loads(p.read_text())
        ),
        30,
    )
    st.service.close()
    assert not _alive(pids["child"])
    again = make_station(tmp_path, template)
    again.tokens = st.tokens  # same users file
    try:
        after = again.job(job["id"])
        assert after["state"] == "interrupted" and after["result"]["reason"] == "the server stopped"
        r = again.client.post(f"/api/jobs/{job['id']}/cancel", headers=again.auth("op"))
        assert r.json()["state"] == "cancelled"
    finally:
        again.service.close()


# ---------------------------------------------------------------------------------------- migration


def test_jobs_written_before_the_jobs_service_survive_the_upgrade(tmp_path: Path) -> None:
    from datetime import UTC, datetime

    from sqlalchemy import text

    from storage.index.db import create_index_engine
    from storage.index.models import Job
    from storage.index.schema import open_index, upgrade

    url = f"sqlite:///{tmp_path / 'index.sqlite'}"
    engine = create_index_engine(url)
    upgrade(engine, "0003")
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO jobs (kind, status, params, created_at, finished_at, error) VALUES "
                "('train', 'failed', '{\"steps\": 5}', '2026-05-01 12:00:00.000000', "
                "'2026-05-01 13:00:00.000000', 'out of memory')"
            )
        )
    engine.dispose()
    with open_index(url) as db, db.session() as s:
        (job,) = s.query(Job).all()
        assert (job.kind, job.status, job.params, job.error) == (
            "train",
            "failed",
            {"steps": 5},
            "out of memory",
        )
        assert job.finished_at == datetime(2026, 5, 1, 13, tzinfo=UTC)
        assert (job.backend, job.attempt, job.launched_by) == ("local", 1, "")


def test_a_ray_job_waits_on_a_server_without_a_cluster(station: Station) -> None:
    from storage.index.repo import create_job

    job_id = station.service.index.run(
        lambda s: create_job(s, "pace", {"steps": 1}, backend="ray", launched_by="other-server").id
    )
    station.service.start()
    station.service.tick()
    time.sleep(0.5)
    job = station.job(job_id)
    assert job["state"] == "queued" and job["backend"] == "ray"  # not failed: another server may run it
    r = station.client.post(f"/api/jobs/{job_id}/cancel", headers=station.auth("op"))
    assert r.status_code == 200 and r.json()["state"] == "cancelled"


def test_lerobot_log_lines_become_progress_records() -> None:
    from server.jobs.progress import parse_lerobot_line

    line = ("INFO 2026-12-17 15:28:01 ot_train.py:641 step:2 smpl:4 ep:0 epch:0.07 loss:80.789 grdn:1446.621 "
            "lr:1.0e-05 updt_s:18.105 data_s:0.135")
    assert parse_lerobot_line(line) == {"step": 2, "samples": 4.0, "episodes": 0.0, "epoch": 0.07,
                                        "loss": 80.789, "grad_norm": 1446.621, "lr": 1e-05,
                                        "update_s": 18.105, "data_s": 0.135}
    assert parse_lerobot_line("INFO ... step:12K smpl:96K ep:1K epch:3.1 loss:0.5")["step"] == 12_000
    assert parse_lerobot_line("INFO Creating dataset") is None
