"""Real-browser end-to-end test of the operator console (Playwright + Debian's chromium).

Opens the console served by a live uvicorn server on the simulated station, switches to reflex mode,
runs the scripted operator with recording on, checks that telemetry moves (controller state leaves
idle, F_n rises), and finds the saved episode in the list. Then: the safety state in the header and
the controls an e-stop refuses; health figures over stated windows; the saving state of Stop & save;
the 3D view loaded on demand, with the page's input latency measured while it is open. Screenshots
(1500×1000) and the latency figures go to ``test-artifacts/``.
Skipped when Playwright or /usr/bin/chromium is missing (``apt-get install -y chromium``).
"""

from __future__ import annotations

import json
import re
import socket
import statistics
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"

playwright_api = pytest.importorskip("playwright.sync_api")
if not CHROMIUM.exists():
    pytest.skip(
        "needs Debian's chromium at /usr/bin/chromium (apt-get install -y chromium)", allow_module_level=True
    )


NewCode = Callable[[], str]  # issues a fresh one-time login code (what `serve` prints)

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
    from server.viewer import ViewerConfig

    data = tmp_path_factory.mktemp("station")
    store = UserStore(data / "users.json")
    store.ensure_owner()  # what the first `serve` does
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data),
                                    viewer=ViewerConfig(port=_free_port())))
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
    yield f"http://127.0.0.1:{port}", lambda: store.issue_login_code(OWNER_NAME)
    server.should_exit = True
    thread.join(15)


def _fn_min(page) -> float:
    text = page.locator("#fn-values").inner_text()
    try:
        return float(text.split("/")[-1])
    except ValueError:
        return float("nan")


def _launch(pw):  # type: ignore[no-untyped-def]
    return pw.chromium.launch(
        executable_path=str(CHROMIUM),
        args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"],
    )


def _open_console(browser, server: tuple[str, NewCode]):  # type: ignore[no-untyped-def]
    """A signed-in console page: a fresh one-time login link (what `serve` prints) sets the cookie."""
    server_url, new_code = server
    page = browser.new_page(viewport={"width": 1500, "height": 1000})
    page.set_default_timeout(60_000)
    page.goto(server_url + "/login?next=/console#code=" + new_code(), wait_until="domcontentloaded",
              timeout=60_000)
    page.wait_for_url("**/console", timeout=60_000)
    playwright_api.expect(page.locator("#conn")).to_have_text("live", timeout=20_000)
    return page


def test_console_records_a_reflex_episode(server_url: tuple[str, NewCode]) -> None:
    server_url, new_code = server_url
    login_code = new_code()
    ARTIFACTS.mkdir(exist_ok=True)
    with playwright_api.sync_playwright() as pw:
        browser = _launch(pw)
        page = browser.new_page(viewport={"width": 1500, "height": 1000})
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
        expect(page.locator("#safety")).to_have_text("ARMED")  # the run armed the disarmed station
        expect(page.locator("#mode-badge")).to_have_text("REFLEX mode")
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


def test_safety_state_and_refused_controls(server_url: tuple[str, NewCode]) -> None:
    """ARMED / DISARMED / E-STOP are unmistakable; an e-stop disables what it would refuse, and only
    Re-arm clears it (a scripted run requested behind the page's back is refused too)."""
    expect = playwright_api.expect
    with playwright_api.sync_playwright() as pw:
        browser = _launch(pw)
        page = _open_console(browser, server_url)
        page.wait_for_function("() => !document.getElementById('scripted').disabled")  # a previous run ended
        if page.locator("#disarm").is_enabled():
            page.click("#disarm", no_wait_after=True)
        expect(page.locator("#safety")).to_have_text("DISARMED")
        expect(page.locator("#disarm")).to_be_disabled()
        page.click("#arm", no_wait_after=True)
        expect(page.locator("#safety")).to_have_text("ARMED")
        expect(page.locator("#safety")).to_have_class(re.compile(r"safety-armed"))
        expect(page.locator("#arm")).to_be_disabled()
        expect(page.locator("#arm")).to_have_text("Armed")
        expect(page.locator("#disarm")).to_be_enabled()
        page.click("#estop", no_wait_after=True)
        expect(page.locator("#safety")).to_have_text("E-STOP")
        expect(page.locator("#safety-reason")).to_contain_text("re-arm")
        expect(page.locator("#arm")).to_have_text("Re-arm (clears E-STOP)")
        expect(page.locator("#arm")).to_be_enabled()
        for refused in ("#scripted", "#rec-start", "#reset", "#grip-close", "#grip-open"):
            expect(page.locator(refused)).to_be_disabled()
            assert "emergency stop" in (page.locator(refused).get_attribute("title") or ""), refused
        assert page.locator("#leader-sliders input").first.is_disabled()
        # Behind the page's back: the server refuses, and the page still shows E-STOP.
        status = page.evaluate("""async () => (await fetch('/api/sim/scripted', {method: 'POST',
            headers: {'Content-Type': 'application/json'}, body: '{"record": true}'})).status""")
        assert status == 409
        page.wait_for_timeout(500)
        expect(page.locator("#safety")).to_have_text("E-STOP")
        expect(page.locator("#rec-state")).to_have_text("not recording")
        page.screenshot(path=str(ARTIFACTS / "console-estop.png"))
        page.click("#arm", no_wait_after=True)
        expect(page.locator("#safety")).to_have_text("ARMED")
        expect(page.locator("#scripted")).to_be_enabled()
        expect(page.locator("#rec-start")).to_be_enabled()
        page.click("#disarm", no_wait_after=True)
        expect(page.locator("#safety")).to_have_text("DISARMED")
        browser.close()


def test_health_figures_and_the_saving_state(server_url: tuple[str, NewCode]) -> None:
    """Rates over stated windows ("—" without data, never NaN), the simulator's real-time factor, two
    named clocks on the REC line, and a visible saving state between Stop & save and its reply."""
    expect = playwright_api.expect
    with playwright_api.sync_playwright() as pw:
        browser = _launch(pw)
        page = _open_console(browser, server_url)
        heads = page.locator(".health th").all_inner_texts()
        assert any("last 5 s, wall clock" in h for h in heads) and any("simulated clock" in h for h in heads)
        assert any("last 10 s, wall clock" in h for h in heads)
        page.wait_for_function(
            "() => /front \\d+ fps/.test(document.getElementById('video-stats').textContent)", timeout=30_000)
        video = page.locator("#video-stats").inner_text()
        assert "NaN" not in video and "Infinity" not in video
        for part in video.split(", "):
            value = part.split(" ")[1]
            if value != "—":
                assert 0 <= int(value) <= 40, video  # the sources are 30 fps: nothing above is real
        expect(page.locator("#sim-rtf")).to_contain_text("× real time", timeout=15_000)
        rtf = float(page.locator("#sim-rtf").inner_text().split("×")[0])
        assert 0.05 < rtf <= 1.2
        latency = page.locator("#telemetry-latency").inner_text()
        m = re.match(r"p50 ([\d.]+) ms, p95 ([\d.]+) ms \((\d+) samples\)", latency)
        assert m and float(m.group(1)) <= float(m.group(2)) < 10_000, latency
        page.locator(".health").scroll_into_view_if_needed()
        page.screenshot(path=str(ARTIFACTS / "console-health.png"))
        page.evaluate("() => window.scrollTo(0, 0)")

        # Record by hand: the REC line names both clocks; Stop & save shows "saving…" until the reply.
        page.evaluate("""() => { window.recStates = []; const el = document.getElementById('rec-state');
            new MutationObserver(() => window.recStates.push(el.textContent))
              .observe(el, {childList: true, characterData: true, subtree: true}); }""")
        page.click("#rec-start", no_wait_after=True)
        page.wait_for_function("""() => { const m = document.getElementById('rec-state').textContent
            .match(/(\\d+) frames/); return m && parseInt(m[1]) > 20; }""", timeout=30_000)
        rec = page.locator("#rec-state").inner_text()
        assert re.search(r"\d+ frames = [\d.]+ s recorded \(dataset clock\) · [\d.]+ s wall", rec), rec
        page.screenshot(path=str(ARTIFACTS / "console-recording.png"))
        page.click("#rec-stop", no_wait_after=True)
        expect(page.locator("#rec-state")).to_have_text("not recording", timeout=60_000)
        seen = page.evaluate("() => window.recStates")
        assert any(t.startswith("saving episode") for t in seen), seen
        # While saving nothing that would be refused is offered.
        expect(page.locator("#toast")).to_contain_text("s recorded (dataset clock)", timeout=10_000)
        row = page.locator("#episode-table tbody tr").first
        expect(row).to_contain_text(" s")
        browser.close()


def _input_latency(page, seconds: float) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """Key presses through the browser's input pipeline: how long each takes to be handled (CDP round
    trip, wall clock) and how late the page's handler ran (``performance.now() - event.timeStamp``),
    plus the worst main-thread stall seen by a 50 ms timer."""
    page.evaluate("""() => { window.keyDelays = []; window.maxLagMs = 0; let last = performance.now();
        window.lagTimer = setInterval(() => { const now = performance.now();
            window.maxLagMs = Math.max(window.maxLagMs, now - last - 50); last = now; }, 50);
        window.keyHandler = (ev) => {
            if (ev.key === 'x') window.keyDelays.push(performance.now() - ev.timeStamp); };
        document.addEventListener('keydown', window.keyHandler); }""")
    round_trips: list[float] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        t0 = time.perf_counter()
        page.keyboard.press("x")  # no console shortcut: only the measurement sees it
        round_trips.append(1e3 * (time.perf_counter() - t0))
        time.sleep(0.2)
    handler = page.evaluate("""() => { clearInterval(window.lagTimer);
        document.removeEventListener('keydown', window.keyHandler);
        return {delays: window.keyDelays, maxLag: window.maxLagMs}; }""")
    delays = sorted(handler["delays"])
    round_trips.sort()
    return {
        "presses": len(round_trips),
        "round_trip_p50_ms": statistics.median(round_trips),
        "round_trip_p95_ms": round_trips[int(0.95 * (len(round_trips) - 1))],
        "round_trip_max_ms": round_trips[-1],
        "handler_delay_p95_ms": delays[int(0.95 * (len(delays) - 1))] if delays else float("nan"),
        "main_thread_max_stall_ms": handler["maxLag"],
    }


def _renderer_targets(page) -> bool:  # type: ignore[no-untyped-def]
    """Whether the 3D view's iframe is an out-of-process frame (its own renderer, site isolation)."""
    cdp = page.context.new_cdp_session(page)
    targets = cdp.send("Target.getTargets")["targetInfos"]
    return any(t["type"] == "iframe" and t["url"].startswith("http://localhost:") for t in targets)


def test_3d_view_loads_on_demand_and_the_page_stays_responsive(server_url: tuple[str, NewCode]) -> None:
    expect = playwright_api.expect
    with playwright_api.sync_playwright() as pw:
        browser = _launch(pw)
        page = _open_console(browser, server_url)
        # Software WebGL here (no GPU): the view is offered, not loaded.
        expect(page.locator("#view3d-show")).to_be_visible(timeout=15_000)
        expect(page.locator("#view3d-note")).to_contain_text("software")
        assert page.locator("#view3d iframe").count() == 0
        page.screenshot(path=str(ARTIFACTS / "console-start-1500x1000.png"))
        baseline = _input_latency(page, 6.0)
        page.click("#view3d-show", no_wait_after=True)
        frame = page.frame_locator("#view3d-frame")
        frame.locator("canvas").first.wait_for(state="attached", timeout=90_000)
        src = page.locator("#view3d-frame").get_attribute("src")
        assert src.startswith("http://localhost:")  # another site: its own renderer process
        page.wait_for_timeout(3_000)  # let the scene build and render
        with_view = _input_latency(page, 10.0)
        (ARTIFACTS / "console-input-latency.json").write_text(json.dumps(
            {"without_view": baseline, "with_view_open": with_view}, indent=2))
        processes = _renderer_targets(page)
        page.screenshot(path=str(ARTIFACTS / "console-3d-view-open.png"))
        # The page still reacts to the controls while the view renders.
        page.click("#view3d-hide", no_wait_after=True, timeout=30_000)
        expect(page.locator("#view3d-show")).to_be_visible(timeout=10_000)
        assert page.locator("#view3d iframe").count() == 0
        browser.close()
    ratio = with_view["round_trip_p95_ms"] / max(baseline["round_trip_p95_ms"], 1.0)
    figures = {"without_view": baseline, "with_view_open": with_view, "ratio_round_trip_p95": ratio,
               "viewer_iframe_out_of_process": processes}
    (ARTIFACTS / "console-input-latency.json").write_text(json.dumps(figures, indent=2))
    print(json.dumps(figures, indent=2))
    # Before: with the view embedded in the page's own process the main thread stalled up to 55 s and
    # clicks timed out at 30 s. Bounds loose enough for a loaded 2-core machine, far below that.
    # The page's own main thread (what stalled): its worst stall and how late its key handler ran.
    assert with_view["main_thread_max_stall_ms"] < 5_000, figures
    assert with_view["handler_delay_p95_ms"] < 1_000, figures
    # The whole input path (browser process → renderer → ack), which also waits for a busy CPU.
    assert with_view["round_trip_p95_ms"] < 5_000, figures
    assert with_view["round_trip_max_ms"] < 15_000, figures
    assert processes, "the 3D view's iframe should run in its own renderer process"


def test_delete_trash_restore_and_empty_trash_from_the_console(server_url: tuple[str, NewCode]) -> None:
    """The Episodes panel's delete button moves an episode to the Trash view; Restore brings it back;
    Empty trash (the owner is an admin) deletes it for good after a confirmation."""
    expect = playwright_api.expect
    with playwright_api.sync_playwright() as pw:
        browser = _launch(pw)
        page = _open_console(browser, server_url)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.evaluate("""async () => {
            const post = (p, b) => fetch('/api' + p, {method: 'POST', credentials: 'same-origin',
                headers: {'Content-Type': 'application/json'}, body: JSON.stringify(b || {})});
            await post('/recording/start', {task: 'to be deleted'});
            await new Promise((r) => setTimeout(r, 700));
            await post('/recording/stop'); }""")
        page.click("#refresh-episodes")
        rows = page.locator("#episode-table tbody tr", has_text="to be deleted")
        expect(rows).to_have_count(1, timeout=20_000)
        rows.first.locator("button[data-delete]").click()
        expect(rows).to_have_count(0, timeout=30_000)
        page.click("#refresh-trash")
        trashed = page.locator("#trash-table tbody tr", has_text="to be deleted")
        expect(trashed).to_have_count(1, timeout=20_000)
        expect(trashed.first).to_contain_text("in trash")
        trashed.first.locator("button[data-restore]").click()
        expect(rows).to_have_count(1, timeout=30_000)
        expect(trashed).to_have_count(0, timeout=20_000)
        rows.first.locator("button[data-delete]").click()
        expect(trashed).to_have_count(1, timeout=30_000)
        page.once("dialog", lambda d: d.accept())
        page.click("#empty-trash")
        expect(page.locator("#trash-count")).to_have_text("the trash is empty", timeout=30_000)
        expect(rows).to_have_count(0)
        browser.close()
    assert not errors, errors
