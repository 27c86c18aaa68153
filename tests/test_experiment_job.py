"""The ``experiment`` job kind and ``/reports/{id}/``: a tiny plan file run end to end as a job (one
variant, one trial), its progress read by the jobs service, and its report served by the station with
the trial videos it links to — to operators and admins only.

The plan is the smallest that exercises every step (2 + 2 demonstrations, 2 training steps, one
evaluation cell of one trial): about a minute of CPU on two cores.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from jobs_helpers import wait_for, write_tiny_dataset
from test_jobs_api import Station, make_station

from server.experiment_job import ExperimentParams, experiment_kind
from server.jobs.kinds import JobContext, ParamError, ParamErrors

TINY_PLAN = """
name = "tiny"
workers = 2
[collect]
reflex_episodes = 2
manual_episodes = 2
[pools]
visual_n = 2
contact_n = 2
[train]
variants = ["reflex"]
steps = 2
batch = 1
[evaluate]
trials = 1
conditions = ["id"]
arbiter = [true]
schedule = "pi05"
duration_s = 6.0
"""


def _ctx(tmp_path: Path) -> JobContext:
    return JobContext(job_id=3, attempt=1, run_dir=tmp_path / "jobs" / "3", data_dir=tmp_path,
                      index_url=f"sqlite:///{tmp_path}/index.sqlite", python="python")


def test_plans_are_checked_before_the_job_is_queued(tmp_path: Path) -> None:
    kind = experiment_kind()
    with pytest.raises(ParamErrors):
        kind.parse({"plan": "huge"})
    with pytest.raises(ParamErrors):
        kind.parse({"until": "lunch"})
    ctx = _ctx(tmp_path)
    for bad in ("../plan.toml", "/etc/passwd", "missing.toml"):
        with pytest.raises(ParamError, match="plan_file"):
            kind.check(ExperimentParams(plan_file=bad), ctx)
    (tmp_path / "broken.toml").write_text("[train]\nsteps = 0\n")
    with pytest.raises(ParamError, match="steps"):
        kind.check(ExperimentParams(plan_file="broken.toml"), ctx)
    (tmp_path / "human.toml").write_text('[label]\npanel = "human"\n')
    with pytest.raises(ParamError, match="humans"):
        kind.check(ExperimentParams(plan_file="human.toml"), ctx)
    with pytest.raises(ParamError, match="not both"):
        kind.check(ExperimentParams(plan="quick", plan_file="human.toml"), ctx)


def test_command_and_total_of_a_built_in_plan(tmp_path: Path) -> None:
    kind = experiment_kind()
    params = kind.parse({"plan": "quick", "until": "train"})
    argv = kind.command(params, _ctx(tmp_path))
    run = tmp_path / "jobs" / "3"
    assert argv[1:] == ["-m", "server.cli", "experiment", "--quick", "--out", str(run / "experiment"),
                        "--progress", str(run / "progress.jsonl"), "--until", "train"]
    # collect ×2, label, pools, 4 training runs, 4 variants × 2 gripper modes × 1 condition, report
    assert kind.total_steps(params) == 2 + 1 + 1 + 4 + 8 + 1
    assert kind.resumable


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Station, dict]]:
    tmp = tmp_path_factory.mktemp("experiment-job")
    st = make_station(tmp, write_tiny_dataset(tmp / "template" / "tiny-pool"))
    (st.data / "plans").mkdir()
    (st.data / "plans" / "tiny.toml").write_text(TINY_PLAN)
    try:
        job = st.submit("experiment", {"plan_file": "plans/tiny.toml"})
        done = wait_for(lambda: (j := st.client.get(f"/api/jobs/{job['id']}", headers=st.auth("op")).json())
                        ["state"] in ("succeeded", "failed", "cancelled") and j, timeout_s=900, period_s=1.0,
                        what="the experiment job to end")
        yield st, done
    finally:
        st.service.close()


def test_the_job_runs_every_step_and_reports_its_progress(finished: tuple[Station, dict]) -> None:
    st, job = finished
    log = st.client.get(f"/api/jobs/{job['id']}/log", headers=st.auth("op")).json()["text"]
    assert job["state"] == "succeeded", log
    assert job["progress"]["step"] == job["progress"]["total_steps"] == 7
    stages = [p["stage"] for p in st.client.get(f"/api/jobs/{job['id']}/progress",
                                                 headers=st.auth("op")).json()["points"]]
    assert stages == ["collect", "collect", "label", "pools", "train", "evaluate", "report"]
    assert {a["label"] for a in job["artifacts"]} >= {"report.html", "trials.jsonl"}
    # The experiment keeps to its own folder: nothing joined the station's own datasets.
    assert sorted(p.name for p in (st.data / "datasets").iterdir()) == ["tiny-pool"]


def test_the_station_serves_the_report_and_its_trial_videos(finished: tuple[Station, dict]) -> None:
    st, job = finished
    base = f"/reports/{job['id']}"
    r = st.client.get(base, headers=st.auth("op"), follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == base + "/"
    page = st.client.get(base + "/", headers=st.auth("chief"))
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "Experiment report: tiny" in page.text and "simulated" in page.text
    # It states the simulator's parameters and quotes the published sensitivity results.
    assert "Simulator parameters" in page.text and "| fn_gain |" in page.text
    links = re.findall(r'href="([^"#]+\.mp4)#t=', page.text)
    assert links, "every trial links to its episode's video"
    video = st.client.get(f"{base}/{links[0]}", headers=st.auth("op"))
    assert video.status_code == 200 and video.content[4:8] == b"ftyp"


def test_reports_are_for_staff_and_only_from_experiment_folders(finished: tuple[Station, dict]) -> None:
    st, job = finished
    base = f"/reports/{job['id']}/"
    assert st.client.get(base).status_code == 401
    assert st.client.get(base, headers=st.auth("ann")).status_code == 403  # labels stay blind
    assert st.client.get(f"{base}..%2F..%2Fusers.json", headers=st.auth("op")).status_code == 404
    assert st.client.get("/reports/999999/", headers=st.auth("op")).status_code == 404
    other = st.submit("pace", {"steps": 1, "period_s": 0.0})
    wait_for(lambda: st.client.get(f"/api/jobs/{other['id']}", headers=st.auth("op")).json()["state"]
             == "succeeded", what="the pace job")
    r = st.client.get(f"/reports/{other['id']}/", headers=st.auth("op"))
    assert r.status_code == 404 and "not an experiment" in r.json()["detail"]
