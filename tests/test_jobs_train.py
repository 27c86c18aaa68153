"""The ``train`` job kind: the contract's ``reflex-station train`` (``policy``, issue #10) launched as
a job, its RUN/progress.jsonl read into the job (two seeds: one run directory each), checkpoints
and summaries as artifacts, and an interrupted job resumed from its last checkpoint to the end.

A tiny ACT (``--set`` overrides) keeps it short.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from jobs_helpers import index_dataset, wait_for, write_tiny_dataset
from test_jobs_api import Station, make_station

TINY = [
    "image_height=32",
    "image_width=32",
    "chunk_size=5",
    "backbone_width=4",
    "dim_model=16",
    "n_heads=2",
    "dim_feedforward=32",
    "n_encoder_layers=1",
    "n_decoder_layers=1",
    "n_vae_encoder_layers=1",
    "latent_dim=4",
    "val_fraction=0.25",
    "threads=1",
]
POOL = "train-pool"


@pytest.fixture(scope="module")
def pool(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("train-template") / POOL, episodes=4, frames=14)


@pytest.fixture
def station(tmp_path: Path, pool: Path) -> Iterator[Station]:
    import shutil

    st = make_station(tmp_path, pool)
    root = st.data / "datasets" / POOL
    shutil.copytree(pool, root)
    index_dataset(st.data, root)
    yield st
    st.service.close()


def _params(**kw) -> dict:
    return {
        "dataset": POOL,
        "steps": 10,
        "val_every": 5,
        "ckpt_every": 5,
        "device": "cpu",
        "overrides": TINY,
        **kw,
    }


def test_a_two_seed_training_job_with_the_dynamics_loss(station: Station) -> None:
    job = station.submit("train", _params(variant="reflex+dyn", seeds=[3, 4]))
    done = station.wait_state(job["id"], "succeeded", "failed", timeout_s=900)
    log = station.client.get(f"/api/jobs/{job['id']}/log", headers=station.auth("op")).json()["text"]
    assert done["state"] == "succeeded", (done, log[-3000:])
    assert "--dyn-loss 0.1" in log and "--seeds 3,4" in log
    assert done["progress"]["step"] == done["progress"]["total_steps"] == 20
    run = Path(done["run_dir"]) / "train"
    for seed in (3, 4):
        lines = [json.loads(x) for x in (run / f"seed-{seed}" / "progress.jsonl").read_text().splitlines()]
        assert lines[-1]["step"] == 10 and lines[-1]["seed"] == seed and lines[-1]["dyn"] is not None
    ckpts = sorted((a["seed"], a["step"]) for a in done["artifacts"] if a["kind"] == "checkpoint")
    assert ckpts == [(3, 5), (3, 10), (4, 5), (4, 10)]
    assert sorted(a["seed"] for a in done["artifacts"] if a["kind"] == "summary") == [3, 4]
    points = station.client.get(f"/api/jobs/{job['id']}/progress", headers=station.auth("op")).json()[
        "points"
    ]
    assert {p["seed"] for p in points} == {3, 4} and all("loss" in p for p in points)
    weights = next(a for a in done["artifacts"] if a["kind"] == "checkpoint")["run_path"]
    r = station.client.get(
        f"/api/jobs/{job['id']}/files/{weights}/model.safetensors", headers=station.auth("op")
    )
    assert r.status_code == 200 and len(r.content) > 1000


def test_an_interrupted_training_job_resumes_from_its_last_checkpoint(station: Station) -> None:
    job = station.submit("train", _params(steps=40, seeds=[5], ckpt_every=5, val_every=5))
    run = Path(job["run_dir"]) / "train"
    wait_for(lambda: (run / "checkpoints" / "latest").is_file(), 600, what="a first checkpoint")
    station.service.close()  # a server shutdown interrupts the local job
    interrupted = make_station(station.data.parent, station.data)  # same data dir: a restarted server
    interrupted.tokens = station.tokens
    station.service = interrupted.service
    assert interrupted.job(job["id"])["state"] == "interrupted"
    latest = (run / "checkpoints" / "latest").read_text().strip()
    r = interrupted.client.post(f"/api/jobs/{job['id']}/resume", headers=interrupted.auth("op"))
    assert r.status_code == 200 and r.json()["attempt"] == 2
    done = interrupted.wait_state(job["id"], "succeeded", "failed", timeout_s=900)
    log = interrupted.client.get(f"/api/jobs/{job['id']}/log", headers=interrupted.auth("op")).json()["text"]
    assert done["state"] == "succeeded", (done, log[-3000:])
    assert "--resume" in log.split("--- attempt 2")[1].splitlines()[0]
    steps = [json.loads(x)["step"] for x in (run / "progress.jsonl").read_text().splitlines()]
    assert steps[-1] == 40 and done["progress"]["step"] == 40
    resumed_at = int(Path(latest).name.split("-")[1])
    assert 5 <= resumed_at < 40 and steps.count(resumed_at + 5) == 1  # continued, not started over
