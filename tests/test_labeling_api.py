"""Labeling station API: blind annotator views, queues, concurrency, consensus, adjudication, agreement,
screened datasets, exports and episode video clips.

Datasets are written with the real ``DatasetWriter`` (small 48x64 camera images) and indexed with
``reindex`` into a file SQLite index; requests go through the FastAPI app (the station runtime is not
started: the labeling routes need only the index and the datasets).
"""

from __future__ import annotations

import json
import random
import shutil
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from test_storage_helpers import enums, frame

from server.app import ServerSettings, create_app
from server.auth import UserStore
from server.runtime import RuntimeConfig
from server.testing import loopback_client
from storage.clips import VideoClips, cut_clip
from storage.curate import read_selection_record
from storage.features import station_features
from storage.index import open_index, reindex
from storage.index.adjudication import CuratedSelection
from storage.index.models import Label, LabelEvent
from storage.index.reindex import reader_source
from storage.keyfile import load_or_create_key
from storage.labeling import LabelingConfig, LabelingService
from storage.metadata import CollectionMode, EpisodeMetadata
from storage.reader import DatasetReader
from storage.writer import DatasetWriter

IMAGE = (48, 64, 3)
ANNOTATORS = ("ana", "bob", "cem", "dia", "eli")
EXTRA_ANNOTATORS = ("fay", "gus")
POOL = "manual-blind-pool"
BULK = "bulk"
T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)


@dataclass(frozen=True, slots=True)
class Spec:
    """One recorded episode: collection mode, length, and how many leading frames are CQ-near."""

    mode: str = "manual"
    frames: int = 12
    near_frames: int | None = 0  # frames 0..k-1 CQ and teacher-near, the rest CQ but far; None: no CQ
    suggested: str = "drop"

    @property
    def task(self) -> str:
        return f"{self.mode} teleop: pick the paper cup"

    def fn_min(self, i: int) -> float:
        if self.near_frames is None:
            return 0.2  # below the CQ threshold: no contact-qualified frame
        return 2.4 if i < self.near_frames else 3.5  # band 2.41 +- 0.7; 3.5 is CQ but not near


POOL_SPECS = (
    Spec(near_frames=2), Spec(near_frames=10), Spec(near_frames=6), Spec(near_frames=None),
    Spec(near_frames=8), Spec(near_frames=4), Spec(mode="reflex", near_frames=12, suggested="stable"),
    Spec(mode="reflex", near_frames=1),  # soft-deleted below
)
POOL_DELETED = (7,)


def write_dataset(root: Path, specs: tuple[Spec, ...], deleted: tuple[int, ...] = (),
                  image_shape: tuple[int, int, int] = IMAGE) -> Path:
    features = station_features(tactile_video=False, image_shape=image_shape)
    with DatasetWriter(root, features, enums=enums()) as writer:
        for e, spec in enumerate(specs):
            meta = EpisodeMetadata(CollectionMode(spec.mode), operator=f"op-{spec.mode}",
                                   object_name="paper cup", condition="disturbance", seed=100 + e,
                                   extra={"suggested_outcome": spec.suggested, "suggested_deformation": True})
            writer.start_episode(spec.task, meta)
            for i in range(spec.frames):
                values = frame(e, i, writer.features)
                values["tactile.fn_min"] = np.array([spec.fn_min(i)], dtype=np.float32)
                while max(writer.recording_status().queue_depths.values(), default=0) >= 30:
                    time.sleep(0.002)  # offline writing: wait for the encoders instead of dropping frames
                assert writer.add_frame(values).accepted
            writer.save_episode()
        for e in deleted:
            writer.mark_deleted(e, reason="operator bumped the table")  # pending: still in the files
    return root


@pytest.fixture(scope="module")
def templates(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("templates")
    return {
        POOL: write_dataset(base / POOL, POOL_SPECS, POOL_DELETED),
        BULK: write_dataset(base / BULK, tuple(Spec(frames=3) for _ in range(14))),
    }


@dataclass
class Station:
    client: TestClient
    service: LabelingService
    data: Path
    roots: dict[str, Path]
    dataset_ids: dict[str, int]
    tokens: dict[str, str] = field(default_factory=dict)

    def auth(self, user: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[user]}"}

    def handle(self, user: str, episode_id: int) -> str:
        return self.service.handle(user, episode_id)

    def episode_ids(self, dataset: str = POOL) -> list[int]:
        from storage.index.models import Episode

        with self.service.index.session() as s:
            return list(s.execute(select(Episode.id).where(Episode.dataset_id == self.dataset_ids[dataset])
                                  .order_by(Episode.episode_index)).scalars())

    def label(self, user: str, episode_id: int, label: str, deformation: bool = False, note: str = "",
              expect: int = 200) -> dict[str, Any]:
        r = self.client.put(f"/api/label/episodes/{self.handle(user, episode_id)}/label",
                            headers=self.auth(user),
                            json={"label": label, "deformation": deformation, "note": note})
        assert r.status_code == expect, r.text
        return r.json()


def make_station(tmp_path: Path, templates: dict[str, Path], datasets: tuple[str, ...] = (POOL,),
                 required: int = 5, clock: Any = None) -> Station:
    data = tmp_path / "data"
    data.mkdir(parents=True)
    roots, ids = {}, {}
    db = open_index(f"sqlite:///{data}/index.sqlite")
    for name in datasets:
        roots[name] = data / "datasets" / name
        shutil.copytree(templates[name], roots[name])
        with db.transaction() as session:
            ids[name] = reindex(session, roots[name], reader_source(roots[name])).dataset_id
    db.close()
    store = UserStore(data / "users.json")
    tokens = {name: store.add(name, "annotator") for name in ANNOTATORS + EXTRA_ANNOTATORS}
    tokens["chief"] = store.add("chief", "admin")
    tokens["op"] = store.add("op", "operator")
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data),
                                    labeling=LabelingConfig(required_labels=required)))
    if clock is not None:
        app.state.labeling.now = clock
    return Station(loopback_client(app), app.state.labeling, data, roots, ids, tokens)


@pytest.fixture
def station(tmp_path: Path, templates: dict[str, Path]) -> Iterator[Station]:
    st = make_station(tmp_path, templates)
    yield st
    st.service.close()


def walk(value: Any) -> Iterator[tuple[str | None, Any]]:
    """Every (key, value) pair at any depth of a JSON document (key None for list items/scalars)."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield k, v
            yield from walk(v)
    elif isinstance(value, list):
        for v in value:
            yield None, v
            yield from walk(v)


# ----------------------------------------------------------------------------------------- auth, roles


def test_label_routes_need_a_named_annotator_and_admin_routes_an_admin(station: Station) -> None:
    c = station.client
    for path in ("/api/label/me", "/api/label/next", "/api/admin/agreement", "/api/admin/labels.csv"):
        r = c.get(path)  # no credential: authentication is always on
        assert r.status_code == 401 and "users add" in r.json()["detail"], path
    assert c.get("/api/label/me", headers=station.auth("op")).status_code == 403
    r = c.get("/api/label/next", headers=station.auth("chief"))
    assert r.status_code == 403 and "annotators only" in r.json()["detail"]
    r = c.get("/api/admin/episodes", headers=station.auth("ana"))
    assert r.status_code == 403 and "admins only" in r.json()["detail"]
    assert c.get("/api/label/me", headers={"Authorization": "Bearer not-a-token"}).status_code == 401
    me = c.get("/api/label/me", headers=station.auth("ana")).json()
    assert me["annotator"] == "ana" and me["required_labels"] == 5
    assert [d["label"] for d in me["definitions"]["labels"]] == ["stable", "loose", "drop"]
    assert "secure retention" in me["definitions"]["labels"][0]["definition"]
    assert c.get("/label").status_code == 200 and "label.js" in c.get("/label").text
    assert c.get("/admin").status_code == 200 and "admin.js" in c.get("/admin").text


def test_annotators_cannot_see_episode_or_session_details(station: Station) -> None:
    c = station.client
    for path in ("/api/episodes", f"/api/episodes/{station.episode_ids()[0]}", "/api/status"):
        r = c.get(path, headers=station.auth("ana"))
        assert r.status_code == 403 and "annotator" in r.json()["detail"], path
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect) as info, \
            c.websocket_connect("/ws/telemetry", headers=station.auth("ana")) as ws:
        ws.receive_text()
    assert info.value.code == 4403


# ------------------------------------------------------------------------------------------------ blind

LEAKY_KEYS = {
    "mode", "collection_mode", "task", "tasks", "dataset", "dataset_id", "dataset_name", "root", "operator",
    "object", "condition", "seed", "suggested_outcome", "suggested_deformation", "labels", "consensus",
    "counts", "majority_label", "status", "decision", "annotator", "episode_index", "episode_id", "id",
    "extra", "cq_frames", "cq_near_frames", "created_at",
}


def _leaks(document: Any, forbidden_values: list[str], token: str) -> list[str]:
    found = [f"key {k!r}" for k, _ in walk(document) if k in LEAKY_KEYS]
    # The annotator's own token rides in the video URLs; random text could contain a short name.
    text = json.dumps(document).replace(token, "<token>").lower()
    found += [f"value {v!r}" for v in forbidden_values if v.lower() in text]
    return found


def test_annotator_responses_are_blind(station: Station) -> None:
    c, ids = station.client, station.episode_ids()
    target = ids[0]
    for user, label in zip(ANNOTATORS[:4], ("drop", "drop", "drop", "loose"), strict=True):
        station.label(user, target, label, note=f"{user} saw the cup fall")  # others label first
    forbidden = ["manual", "reflex", "policy", POOL, "teleop", "paper cup", "op-manual", "disturbance",
                 "stable", "loose", "drop", *ANNOTATORS[:4], "fall"]
    h = station.auth("eli")
    responses = {
        "queue": c.get("/api/label/queue", headers=h),
        "next": c.get("/api/label/next", headers=h),
        "episode": c.get(f"/api/label/episodes/{station.handle('eli', target)}", headers=h),
        "mine": c.get("/api/label/mine", headers=h),
    }
    for name, r in responses.items():
        assert r.status_code == 200, name
        assert _leaks(r.json(), forbidden, station.tokens["eli"]) == [], name
    view = responses["episode"].json()
    assert set(view) == {"handle", "fps", "length_frames", "duration_s", "videos", "mine", "editable"}
    assert view["mine"] is None and set(view["videos"]) == {"front", "wrist"}
    assert view["handle"] != station.handle("ana", target)  # per-annotator handles: nothing to compare
    video = c.get(view["videos"]["front"]["url"], headers=h)
    assert video.status_code == 200 and video.content[4:8] == b"ftyp"
    headers = " ".join(f"{k}: {v}" for k, v in video.headers.items()).lower()
    assert video.headers["last-modified"] == "Thu, 01 Jan 1970 00:00:00 GMT"  # not the recording time
    assert not any(v in headers for v in forbidden)

    # After submitting, still only the annotator's own label: not the others', nor the consensus.
    done = station.label("eli", target, "stable", note="looked fine")
    assert set(done) == {"handle", "label", "deformation", "note", "revision", "updated_at", "created"}
    after = [done, c.get(f"/api/label/episodes/{done['handle']}", headers=h).json(),
             c.get("/api/label/mine", headers=h).json()]
    others = ["manual", "reflex", POOL, "teleop", "drop", "loose", *ANNOTATORS[:4], "fall"]
    for document in after:
        assert _leaks(document, others, station.tokens["eli"]) == []


# ----------------------------------------------------------------------------------------------- queues


def test_queue_is_a_fixed_random_order_per_annotator(tmp_path: Path, templates: dict[str, Path]) -> None:
    st = make_station(tmp_path, templates, datasets=(POOL, BULK))
    c = st.client
    active = len(st.episode_ids(POOL)) - len(POOL_DELETED) + len(st.episode_ids(BULK))
    orders = {}
    for user in ("ana", "bob"):
        q = c.get("/api/label/queue", params={"limit": 1000}, headers=st.auth(user)).json()
        assert q["remaining"] == active == len(q["handles"])
        orders[user] = [st.service.resolve(user, h) for h in q["handles"]]
        assert c.get("/api/label/queue", params={"limit": 1000}, headers=st.auth(user)).json() == q
    assert orders["ana"] != orders["bob"] and sorted(orders["ana"]) == sorted(orders["bob"])
    assert orders["ana"] != sorted(orders["ana"])  # not the recording order
    deleted = st.episode_ids(POOL)[POOL_DELETED[0]]
    assert deleted not in orders["ana"]

    # The order survives a restart (the key lives in the data dir) and /next follows it.
    st.service.close()
    again = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=st.data)))
    c2 = loopback_client(again)
    q2 = c2.get("/api/label/queue", params={"limit": 1000}, headers=st.auth("ana")).json()
    assert [again.state.labeling.resolve("ana", h) for h in q2["handles"]] == orders["ana"]
    first = c2.get("/api/label/next", headers=st.auth("ana")).json()
    assert first["episode"]["handle"] == q2["handles"][0] and first["remaining"] == active

    # Labeling removes an episode from my queue only; skipping moves it to the end.
    c2.put(f"/api/label/episodes/{q2['handles'][0]}/label", headers=st.auth("ana"), json={"label": "stable"})
    q3 = c2.get("/api/label/queue", params={"limit": 1000}, headers=st.auth("ana")).json()
    assert q3["handles"] == q2["handles"][1:]
    assert c2.get("/api/label/queue", headers=st.auth("bob")).json()["remaining"] == active
    skipped = q3["handles"][0]
    assert c2.post(f"/api/label/episodes/{skipped}/skip", headers=st.auth("ana")).status_code == 200
    q4 = c2.get("/api/label/queue", params={"limit": 1000}, headers=st.auth("ana")).json()
    assert q4["handles"] == [*q3["handles"][1:], skipped]
    r = c2.post(f"/api/label/episodes/{q2['handles'][0]}/skip", headers=st.auth("ana"))
    assert r.status_code == 409  # already labeled: nothing to skip
    again.state.labeling.close()


def test_an_episode_takes_exactly_the_required_labels(tmp_path: Path, templates: dict[str, Path]) -> None:
    st = make_station(tmp_path, templates, required=3)
    target = st.episode_ids()[2]
    for user in ("ana", "bob", "cem"):
        assert st.label(user, target, "loose")["created"]
    for user in ("dia", "eli"):
        queue = st.client.get("/api/label/queue", params={"limit": 100}, headers=st.auth(user)).json()
        assert st.handle(user, target) not in queue["handles"]
        r = st.client.get(f"/api/label/episodes/{st.handle(user, target)}", headers=st.auth(user))
        assert r.status_code == 409 and "3 labels" in r.json()["detail"]
        refused = st.label(user, target, "stable", expect=409)
        assert "already has its 3 labels" in refused["detail"]
    assert st.label("bob", target, "drop")["revision"] == 2  # changing one's own label stays allowed
    with st.service.index.session() as s:
        assert s.execute(select(func.count()).select_from(Label).where(Label.episode_id == target)
                         ).scalar_one() == 3
    st.service.close()


def test_own_label_changes_until_locked_with_audit_trail(station: Station) -> None:
    c, ids = station.client, station.episode_ids()
    target = ids[1]
    first = station.label("ana", target, "loose", deformation=True, note="slid a bit")
    assert (first["created"], first["revision"]) == (True, 1)
    assert station.label("ana", target, "stable")["revision"] == 2
    third = station.label("ana", target, "drop", note="fell at the end")
    assert (third["created"], third["revision"], third["label"]) == (False, 3, "drop")
    mine = c.get("/api/label/mine", headers=station.auth("ana")).json()
    assert [(m["label"], m["revision"], m["editable"]) for m in mine["own_labels"]] == [("drop", 3, True)]
    view = c.get(f"/api/label/episodes/{first['handle']}", headers=station.auth("ana")).json()
    assert view["mine"]["label"] == "drop" and view["editable"]

    with station.service.index.session() as s:
        events = s.execute(select(LabelEvent).where(LabelEvent.episode_id == target)
                           .order_by(LabelEvent.revision)).scalars().all()
    assert [(e.revision, e.action, e.label, e.deformation, e.note) for e in events] == [
        (1, "create", "loose", True, "slid a bit"), (2, "update", "stable", False, ""),
        (3, "update", "drop", False, "fell at the end")]

    for user in ANNOTATORS[1:]:
        station.label(user, target, "drop")
    admin = station.auth("chief")
    locked = c.post(f"/api/admin/episodes/{target}/lock", headers=admin).json()
    assert locked["locked"] and locked["consensus"]["status"] == "consensus"
    refused = station.label("ana", target, "stable", expect=409)
    assert "locked" in refused["detail"]
    assert c.get("/api/label/mine", headers=station.auth("ana")).json()["own_labels"][0]["editable"] is False
    assert c.post(f"/api/admin/episodes/{target}/unlock", headers=admin).json()["locked"] is False
    assert station.label("ana", target, "stable")["revision"] == 4
    history = c.get(f"/api/admin/episodes/{target}", headers=admin).json()["history"]
    assert [h["revision"] for h in history if h["annotator"] == "ana"] == [1, 2, 3, 4]
    assert c.post(f"/api/admin/episodes/{target}/unlock", headers=admin).status_code == 409


# -------------------------------------------------------------------------------------------- malformed


@pytest.mark.parametrize(("method", "path", "body", "status"), [
    ("get", "/api/label/episodes/NOT-A-HANDLE", None, 422),
    ("get", "/api/label/episodes/0123456789abcdef", None, 404),
    ("put", "/api/label/episodes/0123456789abcdef/label", {"label": "stable"}, 404),
    ("put", "/api/label/episodes/{h}/label", {"label": "fine"}, 422),
    ("put", "/api/label/episodes/{h}/label", {"label": "stable", "deformation": "yes"}, 422),
    ("put", "/api/label/episodes/{h}/label", {"label": "stable", "mode": "manual"}, 422),
    ("put", "/api/label/episodes/{h}/label", {"label": "stable", "note": "x" * 2001}, 422),
    ("put", "/api/label/episodes/{h}/label", {}, 422),
    ("put", "/api/label/episodes/{h}/label", "[1, 2", 422),
    ("get", "/api/label/episodes/{h}/video/tactile_left", None, 404),
    ("get", "/api/label/queue?limit=-1", None, 422),
    ("post", "/api/label/episodes/0123456789abcdef/skip", None, 404),
    ("post", "/api/admin/episodes/999999/adjudicate", {"label": "stable", "reason": "x"}, 404),
    ("post", "/api/admin/episodes/{id}/adjudicate", {"label": "stable", "reason": "   "}, 422),
    ("post", "/api/admin/episodes/{id}/adjudicate", {"label": "stable", "reason": "pending"}, 409),
    ("post", "/api/admin/episodes/{id}/lock", None, 409),
    ("post", "/api/admin/episodes/0/lock", None, 422),
    ("get", "/api/admin/episodes?status=unsure", None, 422),
    ("get", "/api/admin/agreement?dataset_id=abc", None, 422),
    ("post", "/api/admin/screening/visual", {"dataset_id": 999, "n": 3}, 404),
    ("post", "/api/admin/screening/visual", {"dataset_id": 1, "n": 0}, 422),
    ("post", "/api/admin/screening/visual", {"dataset_id": 1, "n": 3, "output_name": "../escape"}, 422),
    ("post", "/api/admin/screening/visual", {"dataset_id": 1, "n": 3, "method": "best"}, 422),
    ("post", "/api/admin/screening/visual", {"dataset_id": 1, "n": 3}, 409),  # pool not labeled yet
    ("post", "/api/admin/screening/contact", {"dataset_id": 1, "n": 99}, 409),
    ("post", "/api/admin/screening/contact", {"dataset_id": 1, "episode_indices": [0, 42], "n": 1}, 409),
])
def test_malformed_or_premature_requests_get_4xx_with_a_reason(station: Station, method: str, path: str,
                                                               body: Any, status: int) -> None:
    target = station.episode_ids()[0]
    user = "chief" if "/admin/" in path else "ana"
    path = path.replace("{h}", station.handle("ana", target)).replace("{id}", str(target))
    kwargs: dict[str, Any] = {"headers": station.auth(user)}
    if isinstance(body, str):
        kwargs["content"], kwargs["headers"] = body, {**kwargs["headers"], "Content-Type": "application/json"}
    elif body is not None:
        kwargs["json"] = body
    r = getattr(station.client, method)(path, **kwargs)
    assert r.status_code == status, r.text
    assert r.json()["detail"]


# ------------------------------------------------------------------------------------------ concurrency


def _annotate_all(st: Station, user: str, seed: int, served: dict[str, list[int]],
                  submitted: dict[str, dict[int, str]], errors: list[str], statuses: Counter[int]) -> None:
    client = loopback_client(st.client.app)
    rng = random.Random(seed)
    for _ in range(200):
        r = client.get("/api/label/next", headers=st.auth(user))
        if r.status_code != 200:
            if r.status_code == 409:  # the episode filled up between the queue read and the view
                statuses[409] += 1
                continue
            errors.append(f"{user} next: {r.status_code} {r.text}")
            return
        body = r.json()
        if body["done"]:
            return
        handle = body["episode"]["handle"]
        episode_id = st.service.resolve(user, handle)
        served[user].append(episode_id)
        label = rng.choice(("stable", "loose", "drop"))
        w = client.put(f"/api/label/episodes/{handle}/label", headers=st.auth(user),
                       json={"label": label, "deformation": rng.random() < 0.2})
        statuses[w.status_code] += 1
        if w.status_code == 200:
            submitted[user][episode_id] = label
        elif w.status_code != 409:
            errors.append(f"{user} put: {w.status_code} {w.text}")
            return
    errors.append(f"{user}: never reached the end of the queue")


def _run_annotators(st: Station, users: tuple[str, ...]) -> tuple[dict, dict, Counter[int]]:
    served: dict[str, list[int]] = {u: [] for u in users}
    submitted: dict[str, dict[int, str]] = {u: {} for u in users}
    errors: list[str] = []
    statuses: Counter[int] = Counter()
    threads = [threading.Thread(target=_annotate_all, args=(st, u, n, served, submitted, errors, statuses))
               for n, u in enumerate(users)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    assert not any(t.is_alive() for t in threads)
    assert errors == []
    return served, submitted, statuses


def _stored(st: Station) -> tuple[dict[tuple[int, str], str], int]:
    from storage.index.models import Annotator

    with st.service.index.session() as s:
        rows = s.execute(select(Label.episode_id, Annotator.name, Label.label)
                         .join(Annotator, Annotator.id == Label.annotator_id)).all()
        events = s.execute(select(func.count()).select_from(LabelEvent)).scalar_one()
    return {(e, a): lb for e, a, lb in rows}, events


def test_five_annotators_in_parallel_lose_nothing_and_see_nothing_twice(
        tmp_path: Path, templates: dict[str, Path]) -> None:
    st = make_station(tmp_path, templates, datasets=(BULK,))
    episodes = st.episode_ids(BULK)
    served, submitted, statuses = _run_annotators(st, ANNOTATORS)
    stored, events = _stored(st)
    for user in ANNOTATORS:
        assert len(served[user]) == len(set(served[user])), f"{user} was served an episode twice"
        assert sorted(served[user]) == sorted(episodes)  # every episode, once each
    assert statuses == Counter({200: len(episodes) * 5})
    assert stored == {(e, u): lb for u, labels in submitted.items() for e, lb in labels.items()}
    assert len(stored) == events == len(episodes) * 5  # one label and one audit row per submission
    st.service.close()


def test_seven_annotators_fill_each_episode_to_exactly_five(tmp_path: Path,
                                                            templates: dict[str, Path]) -> None:
    st = make_station(tmp_path, templates, datasets=(BULK,))
    episodes = st.episode_ids(BULK)
    users = ANNOTATORS + EXTRA_ANNOTATORS
    served, submitted, statuses = _run_annotators(st, users)
    stored, events = _stored(st)
    per_episode = Counter(e for e, _ in stored)
    assert per_episode == dict.fromkeys(episodes, 5)
    assert stored == {(e, u): lb for u, labels in submitted.items() for e, lb in labels.items()}
    assert events == len(stored) and set(statuses) <= {200, 409} and statuses[200] == len(episodes) * 5
    for user in users:
        assert len(served[user]) == len(set(served[user]))
    st.service.close()


# ------------------------------------------------------------------------------ consensus and agreement

VOTES = {  # pool episode index -> labels by ana, bob, cem, dia, eli (None: not labeled)
    0: ("stable", "stable", "stable", "stable", "stable"),
    1: ("stable", "stable", "stable", "loose", "loose"),
    2: ("stable", "stable", "loose", "loose", "drop"),  # 2-2-1: needs adjudication
    3: ("drop", "drop", "drop", "drop", "stable"),
    4: ("stable", "stable", "stable", "stable", None),  # 4 of 5: pending
}


def _label_votes(st: Station) -> list[int]:
    ids = st.episode_ids()
    for index, votes in VOTES.items():
        for user, label in zip(ANNOTATORS, votes, strict=True):
            if label is not None:
                st.label(user, ids[index], label)
    return ids


def test_consensus_ties_adjudication_and_agreement(station: Station) -> None:
    c, admin = station.client, station.auth("chief")
    ids = _label_votes(station)
    listing = c.get("/api/admin/episodes", headers=admin).json()
    by_id = {e["id"]: e for e in listing["episodes"]}
    assert set(by_id) == {i for n, i in enumerate(ids) if n not in POOL_DELETED}
    expected = {0: ("consensus", "stable"), 1: ("consensus", "stable"), 2: ("needs_adjudication", None),
                3: ("consensus", "drop"), 4: ("pending", None), 5: ("pending", None), 6: ("pending", None)}
    for index, (status, label) in expected.items():
        got = by_id[ids[index]]["consensus"]
        assert (got["status"], got["label"]) == (status, label), index
    assert listing["statuses"] == {"pending": 3, "consensus": 3, "needs_adjudication": 1, "adjudicated": 0}
    assert by_id[ids[2]]["consensus"]["counts"] == {"stable": 2, "loose": 2, "drop": 1}
    assert by_id[ids[0]]["mode"] == "manual" and by_id[ids[6]]["mode"] == "reflex"  # admins are not blind
    ties = c.get("/api/admin/episodes", params={"status": "needs_adjudication"}, headers=admin).json()
    assert [e["id"] for e in ties["episodes"]] == [ids[2]]

    # Fleiss' kappa over the 4 fully labeled episodes, by hand: rows (5,0,0) (3,2,0) (2,2,1) (1,0,4).
    p_bar = (1.0 + 0.4 + 0.2 + 0.6) / 4
    shares = {"stable": 11 / 20, "loose": 4 / 20, "drop": 5 / 20}
    p_e = sum(p * p for p in shares.values())
    kappa = (p_bar - p_e) / (1 - p_e)
    statsmodels = pytest.importorskip("statsmodels.stats.inter_rater")
    table = np.array([[5, 0, 0], [3, 2, 0], [2, 2, 1], [1, 0, 4]])
    assert statsmodels.fleiss_kappa(table, method="fleiss") == pytest.approx(kappa)
    agreement = c.get("/api/admin/agreement", headers=admin).json()
    for scope in (agreement["overall"], agreement["datasets"][0]):
        assert scope["kappa"] == pytest.approx(kappa)
        assert scope["raw_agreement"] == pytest.approx(p_bar)
        assert scope["fleiss"]["expected"] == pytest.approx(p_e)
        assert scope["class_shares"] == pytest.approx(shares)
        assert (scope["episodes"], scope["rated_episodes"]) == (7, 4)
    assert agreement["datasets"][0]["scope"] == POOL
    fractions = {a["annotator"]: (a["agreed"], a["compared"]) for a in agreement["overall"]["annotators"]}
    assert fractions == {"ana": (3, 3), "bob": (3, 3), "cem": (3, 3), "dia": (2, 3), "eli": (1, 3)}

    # Adjudication: only the tie, with a reason; it locks the episode.
    assert c.post(f"/api/admin/episodes/{ids[1]}/adjudicate", headers=admin,
                  json={"label": "loose", "reason": "re-watched"}).status_code == 409
    assert c.post(f"/api/admin/episodes/{ids[4]}/adjudicate", headers=admin,
                  json={"label": "loose", "reason": "re-watched"}).status_code == 409
    decided = c.post(f"/api/admin/episodes/{ids[2]}/adjudicate", headers=admin,
                     json={"label": "loose", "deformation": True, "reason": "cup slides in the wrist view"})
    assert decided.status_code == 200
    d = decided.json()
    assert (d["consensus"]["status"], d["consensus"]["label"], d["consensus"]["deformation"]) == (
        "adjudicated", "loose", True)
    assert d["locked"] and d["decision"]["admin"] == "chief" and d["decision"]["reason"].startswith("cup")
    assert [a["label"] for a in d["adjudications"]] == ["loose"]
    assert "locked" in station.label("eli", ids[2], "loose", expect=409)["detail"]
    agreement = c.get("/api/admin/agreement", headers=admin).json()["overall"]
    assert agreement["statuses"]["adjudicated"] == 1 and agreement["kappa"] == pytest.approx(kappa)
    fractions = {a["annotator"]: (a["agreed"], a["compared"]) for a in agreement["annotators"]}
    assert fractions == {"ana": (3, 4), "bob": (3, 4), "cem": (4, 4), "dia": (3, 4), "eli": (1, 4)}
    # A correction is a new decision; the latest counts, both stay on record.
    again = c.post(f"/api/admin/episodes/{ids[2]}/adjudicate", headers=admin,
                   json={"label": "stable", "reason": "second look: it settles"}).json()
    assert again["consensus"]["label"] == "stable" and len(again["adjudications"]) == 2


def test_label_exports_csv_and_json(tmp_path: Path, templates: dict[str, Path]) -> None:
    clock = iter(T0 + timedelta(seconds=n) for n in range(10_000))
    st = make_station(tmp_path, templates, clock=lambda: next(clock))
    ids = _label_votes(st)
    admin = st.auth("chief")
    csv_r = st.client.get("/api/admin/labels.csv", headers=admin)
    assert csv_r.status_code == 200 and csv_r.headers["content-type"].startswith("text/csv")
    lines = csv_r.text.strip().split("\n")
    header = lines[0].split(",")
    assert header[:6] == ["dataset", "dataset_id", "episode_id", "episode_index", "annotator", "label"]
    assert {"created_at", "updated_at", "consensus_status", "consensus_label"} <= set(header)
    n_labels = sum(1 for votes in VOTES.values() for v in votes if v is not None)
    assert len(lines) == 1 + n_labels
    first = dict(zip(header, lines[1].split(","), strict=True))
    assert (first["episode_id"], first["annotator"], first["label"]) == (str(ids[0]), "ana", "stable")
    assert (first["consensus_status"], first["consensus_label"]) == ("consensus", "stable")
    assert first["created_at"].startswith("2026-05-01T12:")

    doc = st.client.get("/api/admin/labels.json", headers=admin).json()
    assert doc["format"] == "reflex-station-labels" and len(doc["labels"]) == n_labels
    tie = [r for r in doc["labels"] if r["episode_id"] == ids[2]]
    assert {r["consensus_status"] for r in tie} == {"needs_adjudication"} and len(tie) == 5
    assert doc["consensus_rule"] == {"required_labels": 5, "agreement_threshold": 3}
    other = st.client.get("/api/admin/labels.json", params={"dataset_id": 999}, headers=admin).json()
    assert other["labels"] == []
    st.service.close()


# --------------------------------------------------------------------------------------- screening


def test_visual_and_contact_screening_export_curated_datasets(station: Station) -> None:
    c, admin = station.client, station.auth("chief")
    ids = station.episode_ids()
    outcomes = {0: ("stable", 0), 1: ("stable", 0), 2: ("stable", 3), 3: ("loose", 0), 4: ("stable", 1),
                5: ("stable", 0), 6: ("stable", 0)}  # index -> (label by all five, how many flag deformation)
    for index, (label, deformed) in outcomes.items():
        for n, user in enumerate(ANNOTATORS):
            station.label(user, ids[index], label, deformation=n < deformed)
    dataset_id = station.dataset_ids[POOL]

    too_many = c.post("/api/admin/screening/visual", headers=admin,
                      json={"dataset_id": dataset_id, "mode": "manual", "n": 5})
    assert too_many.status_code == 409 and "only 4 of 6" in too_many.json()["detail"]

    manual = {"dataset_id": dataset_id, "mode": "manual"}
    r = c.post("/api/admin/screening/visual", headers=admin,
               json={**manual, "n": 3, "seed": 11, "output_name": "visual-3"})
    assert r.status_code == 200, r.text
    visual = r.json()
    eligible = {ids[i] for i in (0, 1, 4, 5)}  # stable; 2 is deformed by majority, 3 loose, 6 reflex
    assert set(visual["eligible_episode_ids"]) == eligible
    picked = [e["episode_index"] for e in visual["selected_episodes"]]
    assert len(picked) == 3 and {ids[i] for i in picked} <= eligible
    assert visual["rule"]["seed"] == 11 and visual["rule"]["method"] == "seeded"
    assert visual["rule"]["source_episode_indices"] == [0, 1, 2, 3, 4, 5]
    root = Path(visual["export"]["root"])
    assert root == (station.data / "datasets" / "visual-3").resolve()
    out = DatasetReader(root)
    assert out.total_episodes == 3
    assert [out.episode(n).metadata.extra["curated_from"]["episode_index"] for n in range(3)] == picked
    record = read_selection_record(root)
    assert record["rule"]["kind"] == "visual" and record["rule"]["n"] == 3
    assert record["rule"]["selected_source_episode_indices"] == picked
    assert [e["source_episode_index"] for e in record["episodes"]] == picked
    # Same seed, same selection; the destination must be new.
    again = c.post("/api/admin/screening/visual", headers=admin,
                   json={**manual, "n": 3, "seed": 11, "export": False}).json()
    assert [e["episode_index"] for e in again["selected_episodes"]] == picked and again["export"] is None
    clash = c.post("/api/admin/screening/visual", headers=admin,
                   json={"dataset_id": dataset_id, "mode": "manual", "n": 3, "output_name": "visual-3"})
    assert clash.status_code == 409 and "exists" in clash.json()["detail"]
    first_n = c.post("/api/admin/screening/visual", headers=admin, json={
        "dataset_id": dataset_id, "mode": "manual", "n": 3, "method": "first", "export": False}).json()
    assert [e["episode_index"] for e in first_n["selected_episodes"]] == [0, 1, 4]

    contact = c.post("/api/admin/screening/contact", headers=admin,
                     json={**manual, "n": 2, "output_name": "contact-2"}).json()
    # CQ-near occupancy = near frames / 12: episode 1 (10/12) and 4 (8/12) lead; 3 has no CQ frame.
    assert [e["episode_index"] for e in contact["selected_episodes"]] == [1, 4]
    assert [e["episode_index"] for e in contact["ranking"]] == [1, 4, 2, 5, 0, 3]
    assert contact["ranking"][0]["cq_near_occupancy"] == pytest.approx(10 / 12)
    assert DatasetReader(contact["export"]["root"]).total_episodes == 2

    with station.service.index.session() as s:
        rows = s.execute(select(CuratedSelection).order_by(CuratedSelection.id)).scalars().all()
    assert [(r.kind, r.output_root is not None) for r in rows] == [
        ("visual", True), ("visual", False), ("visual", False), ("contact", True)]
    assert rows[0].selected_episode_ids == [ids[i] for i in picked]
    assert rows[0].source_episode_ids == ids[:6]
    listed = c.get("/api/admin/selections", headers=admin).json()["selections"]
    assert [s["id"] for s in listed] == [r.id for r in rows]

    # A curated copy, even if indexed, is not offered for labeling again.
    before = c.get("/api/label/queue", headers=station.auth("fay")).json()["remaining"]
    with station.service.index.transaction() as s:
        reindex(s, root, reader_source(root))
    assert c.get("/api/label/queue", headers=station.auth("fay")).json()["remaining"] == before


# ------------------------------------------------------------------------------------------------- video


def _numbered_video(path: Path, frames: int, codec: str = "libx264", fps: int = 30, gop: int = 10) -> None:
    """A video whose frame n has brightness 4 * n (so a decoded frame tells its index)."""
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        s.time_base = Fraction(1, fps)
        # No scene-cut keyframes: keyframes exactly every ``gop`` frames.
        s.options = {"libx264": {"g": str(gop), "bf": "0", "sc_threshold": "0"},
                     "libsvtav1": {"g": str(gop), "preset": "12", "crf": "20"}}.get(codec, {"g": str(gop)})
        for n in range(frames):
            f = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 4 * n, np.uint8), format="rgb24")
            f.pts = n
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _frame_numbers(path: Path, from_s: float, to_s: float) -> list[int]:
    from storage.video import decode_rgb

    return [round(float(img.mean()) / 4) for _, img in decode_rgb(path, from_s, to_s)]


def test_shared_video_files_are_cut_and_other_codecs_transcoded(tmp_path: Path) -> None:
    shared, mpeg4 = tmp_path / "shared.mp4", tmp_path / "old.mp4"
    _numbered_video(shared, 60)  # three 20-frame "episodes" in one file, keyframes every 10 frames
    _numbered_video(mpeg4, 20, codec="mpeg4")
    start, end = cut_clip(shared, 25 / 30, 45 / 30, tmp_path / "clip.mp4")
    assert start == pytest.approx(5 / 30) and end == pytest.approx(25 / 30)  # from the keyframe at 20
    assert _frame_numbers(tmp_path / "clip.mp4", start, end) == list(range(25, 45))

    places = {("ds", 0, "front"): (shared, 0.0, 20 / 30), ("ds", 1, "front"): (shared, 20 / 30, 40 / 30),
              ("ds", 0, "wrist"): (mpeg4, 0.0, 20 / 30)}
    built: list[tuple[str, int, str]] = []

    def locate(root: Path, index: int, camera: str) -> tuple[Path, float, float]:
        built.append((str(root), index, camera))
        return places[(str(root), index, camera)]

    clips = VideoClips(tmp_path / "cache", locate)
    middle = clips.playable(Path("ds"), 1, "front")
    assert (middle.prepared, middle.codec) == ("cut", "h264") and middle.path.parent == tmp_path / "cache"
    assert _frame_numbers(middle.path, middle.from_s, middle.to_s) == list(range(20, 40))
    first = clips.playable(Path("ds"), 0, "front")
    assert first.prepared == "cut"  # the file holds more than this episode
    old = clips.playable(Path("ds"), 0, "wrist")
    assert (old.prepared, old.codec, old.from_s) == ("transcoded", "h264", 0.0)
    with av.open(str(old.path)) as c:
        assert c.streams.video[0].codec_context.codec.canonical_name == "h264"
    assert len(_frame_numbers(old.path, old.from_s, old.to_s)) == 20
    # Cached: a second service finds the clip on disk and builds nothing.
    mtime = middle.path.stat().st_mtime_ns
    again = VideoClips(tmp_path / "cache", locate).playable(Path("ds"), 1, "front")
    assert again == middle and middle.path.stat().st_mtime_ns == mtime
    assert clips.playable(Path("ds"), 1, "front") == middle and built.count(("ds", 1, "front")) == 2

    # lerobot's default: AV1 in a shared file (decoded by dav1d, which has no encoder to copy from).
    av1 = tmp_path / "av1.mp4"
    _numbered_video(av1, 40, codec="libsvtav1")
    cut = VideoClips(tmp_path / "cache", lambda *_: (av1, 20 / 30, 40 / 30)).playable(Path("y"), 0, "front")
    assert (cut.prepared, cut.codec) == ("cut", "av1")
    assert _frame_numbers(cut.path, cut.from_s, cut.to_s) == list(range(20, 40))

    whole = tmp_path / "whole.mp4"
    _numbered_video(whole, 20)
    direct = VideoClips(tmp_path / "cache", lambda *_: (whole, 0.0, 20 / 30)).playable(Path("x"), 0, "front")
    assert (direct.prepared, direct.path) == ("direct", whole)


def test_video_endpoint_serves_ranges_and_cut_clips(station: Station, tmp_path: Path) -> None:
    c, h = station.client, station.auth("ana")
    target = station.episode_ids()[0]
    view = c.get(f"/api/label/episodes/{station.handle('ana', target)}", headers=h).json()
    url = view["videos"]["wrist"]["url"]
    full = c.get(url, headers=h)
    assert full.status_code == 200 and full.headers["accept-ranges"] == "bytes"
    part = c.get(url, headers={**h, "Range": "bytes=0-99"})
    assert part.status_code == 206 and part.content == full.content[:100]
    assert part.headers["content-range"] == f"bytes 0-99/{len(full.content)}"
    for validator in (full.headers["etag"], full.headers["last-modified"]):  # Chromium sends If-Range
        resumed = c.get(url, headers={**h, "Range": "bytes=100-", "If-Range": validator})
        assert resumed.status_code == 206 and resumed.content == full.content[100:]
    assert view["videos"]["wrist"]["from_s"] == 0.0
    assert view["videos"]["wrist"]["to_s"] == pytest.approx(POOL_SPECS[0].frames / 30)
    assert "token" not in url and "?" not in url  # no credential in a URL (access logs, history)
    assert c.get(url, params={"token": station.tokens["ana"]}).status_code == 401
    # <video src> sends no header: the browser's session cookie signs it in.
    c.post("/api/auth/login", json={"token": station.tokens["ana"]})
    by_cookie = c.get(url)
    c.cookies.clear()
    assert by_cookie.status_code == 200 and by_cookie.content == full.content

    shared = tmp_path / "shared.mp4"
    _numbered_video(shared, 60)
    station.service.videos = VideoClips(tmp_path / "cache", lambda *_: (shared, 20 / 30, 40 / 30))
    view = c.get(f"/api/label/episodes/{station.handle('ana', target)}", headers=h).json()
    front = view["videos"]["front"]
    assert front["from_s"] == pytest.approx(0.0) and front["to_s"] == pytest.approx(20 / 30)
    clip = c.get(front["url"], headers=h)
    assert clip.status_code == 200 and float(clip.headers["x-episode-to-s"]) == pytest.approx(20 / 30)
    (tmp_path / "got.mp4").write_bytes(clip.content)
    assert _frame_numbers(tmp_path / "got.mp4", 0.0, 20 / 30) == list(range(20, 40))

    # A broken video does not block the queue: /next offers the next episode.
    first = c.get("/api/label/next", headers=h).json()["episode"]["handle"]
    broken = station.service.resolve("ana", first)

    def locate(root: Path, index: int, camera: str) -> tuple[Path, float, float]:
        if Path(root).resolve() == station.roots[POOL].resolve() and station.episode_ids()[index] == broken:
            return tmp_path / "missing.mp4", 0.0, 1.0
        return shared, 20 / 30, 40 / 30

    station.service.videos = VideoClips(tmp_path / "cache", locate)
    r = c.get(f"/api/label/episodes/{first}", headers=h)
    assert r.status_code == 409 and "missing on disk" in r.json()["detail"]
    assert c.get("/api/label/next", headers=h).json()["episode"]["handle"] != first

    # Another annotator's episode that is already full is not served to me.
    other = station.episode_ids()[3]
    for user in ANNOTATORS:
        if user != "ana":
            station.label(user, other, "drop")
    station.label("fay", other, "drop")
    r = c.get(f"/api/label/episodes/{station.handle('ana', other)}/video/front", headers=h)
    assert r.status_code == 409


def test_labeling_key_is_created_once_and_kept(tmp_path: Path) -> None:
    key = load_or_create_key(tmp_path / "k" / "labeling.key")
    assert len(key) == 32 and load_or_create_key(tmp_path / "k" / "labeling.key") == key
    assert (tmp_path / "k" / "labeling.key").stat().st_mode & 0o777 == 0o600
    a = LabelingService("sqlite://", tmp_path, key=b"a" * 32)
    b = LabelingService("sqlite://", tmp_path, key=b"b" * 32)
    assert a.handle("ana", 7) != b.handle("ana", 7) != a.handle("bob", 7)
    assert a.handle("ana", 7) == LabelingService("sqlite://", tmp_path, key=b"a" * 32).handle("ana", 7)
    with pytest.raises(ValueError, match="required_labels"):
        LabelingService("sqlite://", tmp_path, LabelingConfig(required_labels=0))
