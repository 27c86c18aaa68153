"""Real-browser test of the console's deploy panel (Playwright + Debian's chromium).

A scripted reflex episode is recorded through the REST API first; its replay is the checkpoint the
panel offers. The test chooses it in the page, starts a policy + arbiter rollout, watches the panel's
telemetry (policy rate, inference time, the arbiter handing the gripper to the reflex), stops it, and
finds the rollout's episode (mode ``policy_arbiter``) in the episode list. Screenshots go to
``test-artifacts/``. Skipped when Playwright or /usr/bin/chromium is missing.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest

from experiment.rollouts import hold_opening_mm
from storage.reader import DatasetReader

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"

playwright_api = pytest.importorskip("playwright.sync_api")
if not CHROMIUM.exists():
    pytest.skip("needs Debian's chromium at /usr/bin/chromium (apt-get install -y chromium)",
                allow_module_level=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def server_url(tmp_path_factory: pytest.TempPathFactory):
    import uvicorn

    from server.app import ServerSettings, create_app
    from server.auth import OWNER_NAME, UserStore
    from server.runtime import RuntimeConfig

    data = tmp_path_factory.mktemp("station")
    store = UserStore(data / "users.json")
    token = store.ensure_owner()  # what the first `serve` does
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           ws="websockets-sansio"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.1)
    url = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url + "/api", timeout=30, headers=headers) as api:
        seed = api.get("/status").json()["scene"]["seed"]
        assert api.post("/sim/scripted", json={"record": True}).status_code == 200
        _wait(lambda: api.get("/status").json()["episodes_saved"] == 1)
        # The demonstration's own scene again, armed: the replayed arm finds the cup where it was.
        demo = DatasetReader(data / "datasets" / "station")
        hold_mm = hold_opening_mm(demo, [0])  # where the demonstration held the cup (varies per scene)
        assert hold_mm is not None
        assert api.post("/sim/reset", json={"seed": seed}).status_code == 200
        assert api.post("/session/arm").status_code == 200
    yield url, lambda: store.issue_login_code(OWNER_NAME), hold_mm
    server.should_exit = True
    thread.join(15)


def test_deploy_panel_runs_a_policy_arbiter_rollout(server_url: tuple[str, Callable[[], str], float]) -> None:
    server_url, new_code, hold_mm = server_url
    ARTIFACTS.mkdir(exist_ok=True)
    with playwright_api.sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM),
            args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"],
        )
        page = browser.new_page(viewport={"width": 1500, "height": 1400})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        # Signed in by a one-time login link (what `serve` prints), which sets the session cookie.
        page.goto(server_url + "/login?next=/console#code=" + new_code(), wait_until="domcontentloaded",
                  timeout=60_000)
        page.wait_for_url("**/console", timeout=60_000)
        page.set_default_timeout(60_000)
        expect = playwright_api.expect
        expect(page.locator("#conn")).to_have_text("live", timeout=20_000)
        expect(page.locator("#deploy-state")).to_have_text("idle", timeout=10_000)
        expect(page.locator("#deploy-stop")).to_be_disabled()
        page.select_option("#deploy-checkpoint", "replay:station#0")
        page.click("#deploy-policy-only")
        expect(page.locator("#deploy-policy-only")).to_have_class("on")
        expect(page.locator("#deploy-g-close")).to_be_disabled()
        page.click("#deploy-with-arbiter")
        expect(page.locator("#deploy-with-arbiter")).to_have_class("on")
        # Close intent above the opening the demonstration held the cup at, open intent well above it
        # (the margins the experiment plan uses, experiment.plan.EvaluateStep).
        page.fill("#deploy-g-close", f"{hold_mm + 4.0:.1f}")
        page.fill("#deploy-g-open", f"{hold_mm + 10.0:.1f}")
        page.click("#deploy-start", no_wait_after=True)
        expect(page.locator("#deploy-state")).to_contain_text("policy_arbiter", timeout=10_000)
        expect(page.locator("#deploy-state")).to_contain_text("running", timeout=10_000)
        expect(page.locator("#rec-state")).to_contain_text("REC", timeout=10_000)
        page.wait_for_function(
            """() => parseFloat(document.getElementById('deploy-rate').textContent) > 3""", timeout=20_000)
        expect(page.locator("#deploy-inference")).to_contain_text("ms")
        page.screenshot(path=str(ARTIFACTS / "deploy-running.png"))
        # The replayed demonstration closes on the cup: the arbiter hands the gripper to the reflex.
        expect(page.locator("#deploy-arbiter")).to_contain_text("reflex has the gripper", timeout=30_000)
        page.screenshot(path=str(ARTIFACTS / "deploy-arbiter.png"))
        page.click("#deploy-stop", no_wait_after=True)
        expect(page.locator("#deploy-state")).to_contain_text("idle (last: replay:station#0", timeout=15_000)
        expect(page.locator("#ep-count")).to_have_text("2", timeout=20_000)
        row = page.locator("#episode-table tbody tr", has_text="policy_arbiter")
        expect(row).to_have_count(1, timeout=10_000)
        page.screenshot(path=str(ARTIFACTS / "deploy-stopped.png"))
        browser.close()
    assert not errors, errors
