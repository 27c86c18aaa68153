"""Real-browser test of the Jobs page (Playwright + Debian's chromium, never ``playwright install``).

A live uvicorn server (station runtime not started: lifespan off) with the jobs service. Not signed
in, the page sends the browser to ``/login?next=/jobs``; a one-time login link (what ``serve`` and
``users login`` print) signs it in with the session cookie and returns to the page, which keeps no
token in its storage or URLs. Signed in as an operator: a bad launch shows the field's error; an
export job is launched from the form and watched to the end (state, progress bar, artifact); a job
that reports a loss (``pace``, a real small program) draws the live loss curve over server-sent
events, shows its log and is cancelled from the table; a short training job (our ACT) is launched
and watched to the end with its checkpoint links. Skipped when Playwright or /usr/bin/chromium is
missing.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from jobs_helpers import DATASET, index_dataset, test_kinds, write_tiny_dataset

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"

playwright_api = pytest.importorskip("playwright.sync_api")
if not CHROMIUM.exists():
    pytest.skip(
        "needs Debian's chromium at /usr/bin/chromium (apt-get install -y chromium)", allow_module_level=True
    )


@dataclass
class Live:
    url: str
    app: object
    new_code: Callable[[], str]  # a fresh one-time login code for the operator


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    import uvicorn

    from server.app import ServerSettings, create_app
    from server.auth import UserStore
    from server.jobs.ray_head import free_port
    from server.jobs.service import JobsConfig, JobService
    from server.runtime import RuntimeConfig

    data = tmp_path_factory.mktemp("jobs-e2e")
    store = UserStore(data / "users.json")
    store.add("op-e2e", "operator")
    root = write_tiny_dataset(data / "datasets" / DATASET, episodes=4, frames=14)
    index_dataset(data, root)
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    app.state.jobs = JobService(
        app.state.jobs.index_url, data, JobsConfig(poll_period_s=0.2), kinds=test_kinds()
    )
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="off")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.1)
    yield Live(f"http://127.0.0.1:{port}", app, lambda: store.issue_login_code("op-e2e"))
    server.should_exit = True
    thread.join(15)
    app.state.jobs.close()


@pytest.fixture
def page(live: Live):  # type: ignore[no-untyped-def]
    with playwright_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        pg = browser.new_page(viewport={"width": 1400, "height": 1000})
        errors: list[str] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.goto(f"{live.url}/jobs")  # not signed in: on to the sign-in page, and back after it
        pg.wait_for_url("**/login?next=%2Fjobs", timeout=60_000)
        pg.goto(f"{live.url}/login?next=/jobs#code={live.new_code()}")  # the one-time link
        pg.wait_for_url("**/jobs", timeout=60_000)
        pg.wait_for_selector("#work:not([hidden])")
        assert pg.locator("#who").inner_text() == "op-e2e"
        yield pg
        assert pg.evaluate("() => localStorage.length + sessionStorage.length") == 0  # the cookie only
        assert not errors, errors
        browser.close()


def _row(page, job_id: int):  # type: ignore[no-untyped-def]
    return page.locator(f'#jobs-table tr[data-job-id="{job_id}"]')


def _launch(page) -> int:  # type: ignore[no-untyped-def]
    """Click Launch; the id of the job it queued (the table's newest row once it is newer than before:
    the earlier tests' jobs are in the table already)."""
    before = page.evaluate(
        "() => Math.max(0, ...[...document.querySelectorAll('#jobs-table tbody tr')]"
        ".map(r => Number(r.dataset.jobId)))"
    )
    page.click("#launch")
    page.wait_for_function(
        "(before) => { const r = document.querySelector('#jobs-table tbody tr');"
        " return r && Number(r.dataset.jobId) > before; }",
        arg=before,
        timeout=60_000,
    )
    return int(page.locator("#jobs-table tbody tr").first.get_attribute("data-job-id"))


def test_launch_an_export_and_watch_it_finish(page, live: Live) -> None:  # type: ignore[no-untyped-def]
    page.select_option("#kind", "train")
    page.fill("#steps", "0")
    page.click("#launch")
    page.wait_for_function("() => document.getElementById('launch-error').textContent !== ''")
    assert "params.steps" in page.locator("#launch-error").inner_text(), page.locator(
        "#launch-error"
    ).inner_text()
    assert page.locator("#jobs-table tbody tr").count() == 0  # nothing was stored

    page.select_option("#kind", "export")
    page.select_option("#source", f"d:{DATASET}")
    page.select_option("#variant", "reflex")  # tactile-free: the tactile videos are left out
    job_id = _launch(page)
    page.wait_for_selector(f'#jobs-table tr[data-job-id="{job_id}"][data-state="succeeded"]', timeout=120_000)
    row = _row(page, job_id)
    assert row.locator("progress").evaluate("b => b.value") == 1
    assert row.locator(".step").inner_text() == "56 / 56"
    page.wait_for_function("() => document.getElementById('artifacts').textContent.includes('export-job-')")
    assert "exported 4 episodes (56 frames)" in page.locator("#log").inner_text()
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "jobs-export.png"), full_page=True)


def test_a_running_job_draws_its_loss_curve_and_is_cancelled(page, live: Live) -> None:  # type: ignore[no-untyped-def]
    page.select_option("#kind", "pace")
    page.fill("#steps", "3000")
    job_id = _launch(page)
    page.wait_for_selector(f'#jobs-table tr[data-job-id="{job_id}"][data-state="running"]', timeout=60_000)
    page.wait_for_function(
        "() => Number(document.getElementById('loss-plot').dataset.points) >= 5", timeout=60_000
    )  # live points over server-sent events
    eta = _row(page, job_id).locator(".eta").inner_text()
    assert eta.endswith(("s", "min", "h")), eta
    page.wait_for_function("() => document.getElementById('log').textContent.includes('pace: steps 1..3000')")
    _row(page, job_id).locator('button[data-action="cancel"]').click()
    page.wait_for_selector(f'#jobs-table tr[data-job-id="{job_id}"][data-state="cancelled"]', timeout=30_000)
    assert _row(page, job_id).locator('button[data-action="resume"]').count() == 1
    page.screenshot(path=str(ARTIFACTS / "jobs-loss-curve.png"), full_page=True)


def test_launch_a_short_training_job_and_watch_it_finish(page, live: Live) -> None:  # type: ignore[no-untyped-def]
    from test_jobs_train import TINY

    page.select_option("#kind", "train")
    page.select_option("#source", f"d:{DATASET}")
    page.select_option("#variant", "reflex+dyn")
    page.fill("#seeds", "7")
    page.fill("#steps", "10")
    page.fill("#overrides", " ".join([*TINY, "val_every=5", "ckpt_every=5"]))
    job_id = _launch(page)
    page.wait_for_selector(f'#jobs-table tr[data-job-id="{job_id}"][data-state="succeeded"]', timeout=600_000)
    assert _row(page, job_id).locator(".step").inner_text() == "10 / 10"
    page.wait_for_function("() => Number(document.getElementById('loss-plot').dataset.points) >= 2")
    links = page.locator("#artifacts a")
    href = links.first.get_attribute("href")
    assert links.count() >= 2 and "model.safetensors" in href and "token" not in href
    # The link works with the session cookie alone (what a click sends).
    res = page.request.get(live.url + href)
    assert res.status == 200 and len(res.body()) > 1000
    page.screenshot(path=str(ARTIFACTS / "jobs-train.png"), full_page=True)


def test_an_experiment_is_launched_by_its_plan_alone(page, live: Live) -> None:  # type: ignore[no-untyped-def]
    page.select_option("#kind", "experiment")
    assert page.locator("#plan").is_visible()
    for hidden in ("#source", "#variant", "#seeds", "#steps"):  # the plan names data, sizes and seeds
        assert not page.locator(hidden).is_visible(), hidden
    page.select_option("#plan", "quick")
    job_id = _launch(page)
    row = _row(page, job_id)
    assert "experiment" in row.inner_text()
    page.wait_for_selector(f'#jobs-table tr[data-job-id="{job_id}"][data-state="running"]', timeout=60_000)
    job = live.app.state.jobs.get(job_id)
    assert job["kind"] == "experiment" and job["params"]["plan"] == "quick", job
    row.locator('button[data-action="cancel"]').click()  # the quick chain itself is tested elsewhere
    page.wait_for_selector(f'#jobs-table tr[data-job-id="{job_id}"][data-state="cancelled"]', timeout=60_000)


def test_sign_out_returns_to_the_sign_in_page(page, live: Live) -> None:  # type: ignore[no-untyped-def]
    page.click("#sign-out")
    page.wait_for_url("**/login?next=%2Fjobs", timeout=60_000)
    assert page.request.get(live.url + "/api/jobs").status == 401  # the session cookie is gone
