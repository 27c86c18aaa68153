"""Real-browser test of the labeling page (Playwright + Debian's chromium, never ``playwright install``).

A live uvicorn server (the station runtime is not started: lifespan off) serves a dataset written by
the real ``DatasetWriter``. An annotator signs in on the page, plays, pauses, steps and scrubs the
synchronized front/wrist videos with the keyboard — the decoded pixels of both videos are compared
with the frame the transport shows — labels an episode with keys only, and the label (then a change
of it) reaches the index with its audit trail. Screenshots and the measured time to first frame go to
``test-artifacts/``. Skipped when Playwright or /usr/bin/chromium is missing.
"""

from __future__ import annotations

import json
import re
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from test_labeling_api import Spec, write_dataset
from test_storage_helpers import image

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
SHAPE = (240, 320, 3)
FRAMES = 60
DATASET = "manual-e2e-pool"

playwright_api = pytest.importorskip("playwright.sync_api")
if not CHROMIUM.exists():
    pytest.skip("needs Debian's chromium at /usr/bin/chromium (apt-get install -y chromium)",
                allow_module_level=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Live:
    url: str
    app: object
    tokens: dict[str, str]

    @property
    def service(self):  # type: ignore[no-untyped-def]
        return self.app.state.labeling  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    import uvicorn

    from server.app import ServerSettings, create_app
    from server.auth import UserStore
    from server.runtime import RuntimeConfig
    from storage.index import open_index, reindex
    from storage.index.reindex import reader_source

    data = tmp_path_factory.mktemp("label-e2e")
    root = write_dataset(data / "datasets" / DATASET, (Spec(frames=FRAMES), Spec(frames=FRAMES)),
                         image_shape=SHAPE)
    with open_index(f"sqlite:///{data}/index.sqlite") as db, db.transaction() as session:
        reindex(session, root, reader_source(root))
    store = UserStore(data / "users.json")
    tokens = {"annotator": store.add("ann-e2e", "annotator"), "admin": store.add("chief", "admin")}
    for k in range(4):  # four more annotators, so an episode can reach the five labels of a consensus
        tokens[f"other{k}"] = store.add(f"ann-other{k}", "annotator")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.1)
    yield Live(f"http://127.0.0.1:{port}", app, tokens)
    server.should_exit = True
    thread.join(15)
    app.state.labeling.close()


SAMPLE_JS = """(id) => {
  const v = document.getElementById(id);
  const c = document.createElement('canvas'); c.width = v.videoWidth; c.height = v.videoHeight;
  const g = c.getContext('2d'); g.drawImage(v, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data, out = [];
  for (let y = 8; y < c.height; y += 20) for (let x = 8; x < c.width; x += 20) {
    const i = (y * c.width + x) * 4; out.push(d[i], d[i + 1], d[i + 2]); }
  return out; }"""


def _shown_frame(page, video_id: str, episode_index: int) -> int:  # type: ignore[no-untyped-def]
    """Which recorded frame the <video> shows, by its decoded pixels (closest synthetic frame)."""
    pixels = np.asarray(page.evaluate(SAMPLE_JS, video_id), dtype=float).reshape(-1, 3)
    ys, xs = np.mgrid[8:SHAPE[0]:20, 8:SHAPE[1]:20]
    errors = [np.abs(image(SHAPE, episode_index, k)[ys, xs].reshape(-1, 3) - pixels).mean()
              for k in range(FRAMES)]
    best = int(np.argmin(errors))
    assert errors[best] < 12, f"{video_id} shows no recorded frame (error {errors[best]:.1f})"
    return best


def _transport_frame(page) -> int:  # type: ignore[no-untyped-def]
    text = page.locator("#frame-info").inner_text()
    return int(re.match(r"frame (\d+) /", text).group(1)) - 1


def _settled(page) -> None:  # type: ignore[no-untyped-def]
    page.wait_for_function(
        "() => [...document.querySelectorAll('video')].every(v => !v.seeking && v.readyState >= 2)")


def _label(live: Live, episode_id: int):  # type: ignore[no-untyped-def]
    from storage.index.models import Annotator, Label, LabelEvent

    with live.service.index.session() as s:
        row = s.execute(select(Label).join(Annotator, Annotator.id == Label.annotator_id).where(
            Label.episode_id == episode_id, Annotator.name == "ann-e2e")).scalar_one_or_none()
        events = s.execute(select(LabelEvent).where(LabelEvent.episode_id == episode_id)
                           .order_by(LabelEvent.revision)).scalars().all()
        return row, [(e.revision, e.label, e.deformation, e.note) for e in events]


def _call(live: Live, who: str, method: str, path: str, body: dict | None = None) -> dict:
    import urllib.request

    req = urllib.request.Request(live.url + path, method=method,
                                 data=None if body is None else json.dumps(body).encode(),
                                 headers={"Authorization": "Bearer " + live.tokens[who],
                                          "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as res:
        return json.load(res)


def _episode(live: Live, handle: str) -> tuple[int, int]:
    from storage.index.models import Episode

    episode_id = live.service.resolve("ann-e2e", handle)
    with live.service.index.session() as s:
        return episode_id, s.get(Episode, episode_id).episode_index


def test_annotator_labels_an_episode_with_the_keyboard(live: Live) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    expect = playwright_api.expect
    with playwright_api.sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM),
            args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"],
        )
        page = browser.new_page(viewport={"width": 1500, "height": 1000})
        page.set_default_timeout(30_000)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(live.url + "/label", wait_until="domcontentloaded")

        # A wrong token is refused in the page's words, not the API's.
        expect(page.locator("#signin")).to_be_visible()
        page.fill("#token-input", "not-a-real-token")
        page.press("#token-input", "Enter")
        expect(page.locator("#signin-error")).to_contain_text("this token is not valid")
        assert "Authorization" not in page.locator("#signin-error").inner_text()
        # Sign in on the page with the annotator's token.
        page.fill("#token-input", live.tokens["annotator"])
        page.press("#token-input", "Enter")
        expect(page.locator("#who")).to_have_text("annotator: ann-e2e")
        expect(page.locator("#remaining")).to_have_text("2 to label")
        page.wait_for_function("""() => { const t = window.labelStats.timing;
            return t.front && t.front.first_frame_ms !== undefined
                && t.wrist && t.wrist.first_frame_ms !== undefined; }""")
        first_timing = page.evaluate("() => window.labelStats.timing")
        handle = first_timing["front"]["episode"]
        episode_id, episode_index = _episode(live, handle)
        _settled(page)
        assert _shown_frame(page, "video-front", episode_index) == 0
        assert _shown_frame(page, "video-wrist", episode_index) == 0
        assert page.evaluate("() => document.getElementById('video-front').videoWidth") == SHAPE[1]

        # Blind: nothing on the page names the mode, the dataset, the task or the simulation's guess.
        text = page.locator("main").inner_text().lower()
        for leak in ("manual", DATASET, "teleop", "paper cup", "suggest", "consensus"):
            assert leak not in text, leak

        # Play, pause: both cameras stop on the frame the transport shows.
        page.keyboard.press("Space")
        page.wait_for_function(
            "() => parseInt(document.getElementById('frame-info').textContent.slice(6)) > 8")
        page.keyboard.press("Space")
        _settled(page)
        k = _transport_frame(page)
        assert 8 <= k < FRAMES
        assert _shown_frame(page, "video-front", episode_index) == k
        assert _shown_frame(page, "video-wrist", episode_index) == k
        # Step and jump with the keys, frame-accurately in both videos.
        page.keyboard.press("Home")
        page.keyboard.press("ArrowRight")
        page.keyboard.press("ArrowRight")
        page.keyboard.press("Shift+ArrowRight")
        page.keyboard.press(".")
        _settled(page)
        assert _transport_frame(page) == 13
        assert _shown_frame(page, "video-front", episode_index) == 13
        assert _shown_frame(page, "video-wrist", episode_index) == 13
        page.keyboard.press("ArrowLeft")
        _settled(page)
        assert _transport_frame(page) == 12 and _shown_frame(page, "video-wrist", episode_index) == 12
        # Scrub with the slider.
        page.locator("#scrub").fill("40")
        _settled(page)
        assert _transport_frame(page) == 40 and _shown_frame(page, "video-front", episode_index) == 40
        # Speed 0.25x-4x and loop.
        for _ in range(6):
            page.keyboard.press("[")
        assert page.locator("#speed").input_value() == "0.25"
        for _ in range(8):
            page.keyboard.press("]")
        assert page.locator("#speed").input_value() == "4"
        page.keyboard.press("r")
        assert not page.locator("#loop").is_checked()
        page.keyboard.press("r")
        assert page.locator("#loop").is_checked()
        page.keyboard.press("Space")  # 2 s episode at 4x: wraps around several times
        page.wait_for_timeout(2_500)
        assert page.evaluate("() => document.getElementById('video-front').playbackRate") == 4
        page.keyboard.press("Space")
        _settled(page)
        k = _transport_frame(page)
        assert _shown_frame(page, "video-front", episode_index) == k == _shown_frame(page, "video-wrist",
                                                                                      episode_index)
        for _ in range(3):  # back to 1x
            page.keyboard.press("[")
        assert page.locator("#speed").input_value() == "1"

        # Label with keys only: drop, then loose; deformation; a note; Enter submits.
        page.keyboard.press("3")
        expect(page.locator("#label-drop")).to_have_class(re.compile(r"\bon\b"))
        page.keyboard.press("l")
        expect(page.locator("#label-loose")).to_have_class(re.compile(r"\bon\b"))
        expect(page.locator("#label-drop")).not_to_have_class(re.compile(r"\bon\b"))
        page.keyboard.press("f")
        assert page.locator("#deformation").is_checked()
        page.click("#note")
        page.keyboard.type("rim dented")
        page.keyboard.press("Escape")
        page.screenshot(path=str(ARTIFACTS / "label-before-submit.png"))
        assert _label(live, episode_id) == (None, [])
        page.keyboard.press("Enter")
        expect(page.locator("#status")).to_have_text(
            "previous episode: saved loose + deformation (revision 1)")
        row, history = _label(live, episode_id)
        assert (row.label, row.deformation, row.note, row.revision) == ("loose", True, "rim dented", 1)
        assert history == [(1, "loose", True, "rim dented")]
        expect(page.locator("#remaining")).to_have_text("1 to label")
        expect(page.locator("#mine tbody tr")).to_have_count(1)

        # Change one's own label: Up opens the latest one, 1 = stable, Enter; the audit keeps both.
        page.keyboard.press("ArrowUp")
        expect(page.locator("#episode-tag")).to_contain_text("your label (rev. 1)")
        assert page.locator("#note").input_value() == "rim dented"
        page.keyboard.press("f")
        page.keyboard.press("s")
        page.keyboard.press("Enter")
        expect(page.locator("#status")).to_have_text("previous episode: changed to stable (revision 2)")
        row, history = _label(live, episode_id)
        assert (row.label, row.deformation, row.revision) == ("stable", False, 2)
        assert history == [(1, "loose", True, "rim dented"), (2, "stable", False, "rim dented")]

        # The other episode, then the queue is empty.
        page.wait_for_function("""(h) => { const t = window.labelStats.timing;
            return t.front && t.front.episode !== h && t.front.first_frame_ms !== undefined; }""", arg=handle)
        second = page.evaluate("() => window.labelStats")
        page.keyboard.press("2")
        page.keyboard.press("f")
        page.click("#note")
        page.keyboard.type("second episode note")
        page.keyboard.press("Escape")
        page.keyboard.press("Enter")
        expect(page.locator("#done")).to_be_visible()
        expect(page.locator("#remaining")).to_have_text("0 to label")
        # Nothing of the last episode stays on screen once the queue is empty.
        assert page.locator("#note").input_value() == ""
        assert not page.locator("#deformation").is_checked()
        assert not page.locator("#label-loose").get_attribute("class")
        # The per-annotator episode ids are explained.
        expect(page.locator("#handle-note")).to_contain_text("every annotator sees different ids")
        page.screenshot(path=str(ARTIFACTS / "label-queue-done.png"))
        assert errors == []

        # Four more annotators label both episodes over the API (loose, drop, stable, stable): five
        # labels each, so κ has two episodes, too few for a reliable value, which the page says.
        for k in range(4):
            while (nxt := _call(live, f"other{k}", "GET", "/api/label/next"))["done"] is False:
                _call(live, f"other{k}", "PUT", f"/api/label/episodes/{nxt['episode']['handle']}/label",
                      {"label": ("loose", "drop", "stable", "stable")[k], "deformation": False, "note": ""})

        # The admin page shows both labels (not blind) and the audit trail.
        admin = browser.new_page(viewport={"width": 1500, "height": 1000})
        admin.on("pageerror", lambda e: errors.append(str(e)))
        admin.goto(live.url + "/admin", wait_until="domcontentloaded")
        admin.fill("#token-input", live.tokens["admin"])
        admin.press("#token-input", "Enter")
        expect(admin.locator("#episode-table tbody tr")).to_have_count(2)
        expect(admin.locator("#agreement-table tbody tr").first).to_contain_text("overall")
        admin.locator(f"#episode-table tbody tr[data-episode='{episode_id}']").click()
        expect(admin.locator("#detail-history tbody tr")).to_have_count(6)  # 2 revisions + 4 others
        expect(admin.locator("#detail-title")).to_contain_text("manual")
        expect(admin.locator("#agreement-table tbody tr").first.locator(".kappa")).to_contain_text(
            "only 2 episodes: too few for a reliable κ")
        admin.screenshot(path=str(ARTIFACTS / "label-admin.png"))
        # The screening refusal names the page's own option, which the page offers.
        admin.select_option("#screen-kind", "visual")
        admin.locator("#screen-export").uncheck()
        admin.click("#screen-submit")
        expect(admin.locator("#screen-result")).to_contain_text("refused", timeout=30_000)
        result = admin.locator("#screen-result").inner_text()
        # The second episode has 2 loose, 2 stable, 1 drop: no 3-of-5 majority, it awaits adjudication.
        assert "no final outcome" in result and "only when every pool episode is resolved" in result
        assert "require_resolved=False" not in result
        admin.locator("#screen-resolved").uncheck()
        admin.click("#screen-submit")
        expect(admin.locator("#screen-result")).not_to_contain_text("no final outcome", timeout=30_000)
        admin.screenshot(path=str(ARTIFACTS / "label-admin-screening.png"))
        assert errors == []
        browser.close()

    timing = {"first_episode": first_timing, "second_episode": second["timing"],
              "max_drift_frames": second["maxDriftFrames"], "resyncs": second["resyncs"]}
    (ARTIFACTS / "label-timing.json").write_text(json.dumps(timing, indent=2))
    for cam in ("front", "wrist"):
        assert 0 < first_timing[cam]["first_frame_ms"] < 20_000
