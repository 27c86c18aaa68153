"""Real-browser end-to-end test of the operator console (Playwright + Debian's chromium).

Opens the console served by a live uvicorn server on the simulated station, switches to reflex mode,
runs the scripted operator with recording on, checks that telemetry moves (controller state leaves
idle, F_n rises), and finds the saved episode in the list. Screenshots go to ``test-artifacts/``.
Skipped when Playwright or /usr/bin/chromium is missing (``apt-get install -y chromium``).
"""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"

playwright_api = pytest.importorskip("playwright.sync_api")
if not CHROMIUM.exists():
    pytest.skip(
        "needs Debian's chromium at /usr/bin/chromium (apt-get install -y chromium)", allow_module_level=True
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server_url(tmp_path_factory: pytest.TempPathFactory):
    import uvicorn

    from server.app import ServerSettings, create_app
    from server.auth import OWNER_NAME, UserStore
    from server.runtime import RuntimeConfig

    data = tmp_path_factory.mktemp("station")
    store = UserStore(data / "users.json")
    store.ensure_owner()  # what the first `serve` does
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    app.state.login_code = store.issue_login_code(OWNER_NAME)
    port = _free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", ws="websockets-sansio")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.1)
    yield f"http://127.0.0.1:{port}", app.state.login_code
    server.should_exit = True
    thread.join(15)


def _fn_min(page) -> float:
    text = page.locator("#fn-values").inner_text()
    try:
        return float(text.split("/")[-1])
    except ValueError:
        return float("nan")


def test_console_records_a_reflex_episode(server_url: tuple[str, str]) -> None:
    server_url, login_code = server_url
    ARTIFACTS.mkdir(exist_ok=True)
    with playwright_api.sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM),
            args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"],
        )
        page = browser.new_page(viewport={"width": 1500, "height": 1100})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        # Not signed in: the console sends the browser to /login; the one-time link `serve` prints
        # (code in the fragment) signs it in with a session cookie and returns to the console.
        page.goto(server_url + "/console", wait_until="domcontentloaded", timeout=60_000)
        page.wait_for_url("**/login?next=%2Fconsole", timeout=60_000)
        page.goto(server_url + "/login?next=/console#code=" + login_code, wait_until="domcontentloaded")
        page.wait_for_url("**/console", timeout=60_000)
        page.set_default_timeout(60_000)
        expect = playwright_api.expect
        expect(page.locator("#conn")).to_have_text("live", timeout=20_000)
        expect(page.locator("#loop-hz")).to_contain_text("Hz", timeout=10_000)
        # Switch modes through the page: manual first, then reflex.
        page.click("#mode-manual", no_wait_after=True)
        expect(page.locator("#mode-manual")).to_have_class("on", timeout=5_000)
        page.click("#mode-reflex", no_wait_after=True)
        expect(page.locator("#mode-reflex")).to_have_class("on", timeout=5_000)
        expect(page.locator("#ctrl-state")).to_have_text("idle", timeout=5_000)
        # Camera frames arrive (a drawn canvas is not uniformly blank).
        page.wait_for_function(
            """() => { const c = document.getElementById('cam-front');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let s = 0; for (let i = 0; i < d.length; i += 997) s += d[i]; return s > 0; }""",
            timeout=15_000,
        )
        page.screenshot(path=str(ARTIFACTS / "console-start.png"))

        # Every controller state the console shows from here on, to check the grasp never faulted.
        page.evaluate(
            """() => { const el = document.getElementById('ctrl-state'); window.seenStates = new Set();
            new MutationObserver(() => window.seenStates.add(el.textContent === 'fault'
                ? 'fault: ' + document.getElementById('events').textContent : el.textContent))
            .observe(el, {childList: true, characterData: true, subtree: true}); }"""
        )
        page.check("#scripted-record")
        page.click("#scripted", no_wait_after=True)
        expect(page.locator("#rec-state")).to_contain_text("REC", timeout=10_000)
        # Telemetry moves: the reflex leaves idle (arms and closes)...
        page.wait_for_function(
            """() => ['closing','holding','slip_correction','relief','protection']
            .includes(document.getElementById('ctrl-state').textContent)""",
            timeout=30_000,
        )
        # ...and the tactile trace moves: F_n,min leaves zero (contact) while the gripper closes.
        page.wait_for_function(
            """() => { const t = document.getElementById('fn-values').textContent.split('/');
            return parseFloat(t[t.length - 1]) > 0.3; }""",
            timeout=60_000,
        )
        assert _fn_min(page) > 0.3
        page.screenshot(path=str(ARTIFACTS / "console-grasping.png"))

        # The scripted operator finishes, the episode is saved and appears in the list.
        expect(page.locator("#ep-count")).to_have_text("1", timeout=90_000)
        row = page.locator("#episode-table tbody tr")
        expect(row).to_have_count(1, timeout=10_000)
        expect(row.first).to_contain_text("reflex")
        expect(row.first).to_contain_text("pick up the cup")
        expect(page.locator("#rec-state")).to_have_text("not recording")
        page.screenshot(path=str(ARTIFACTS / "console-episode-saved.png"))
        seen = set(page.evaluate("() => [...window.seenStates]"))
        assert "holding" in seen and not any(state.startswith("fault") for state in seen), seen
        browser.close()
    assert not errors, errors
