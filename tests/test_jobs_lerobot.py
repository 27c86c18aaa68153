"""The ``lerobot-train`` job kind with the real lerobot 0.6.1 (the compatibility venv of
``tests/lerobot_compat/build_venv.sh``): a tiny export without the tactile videos (a tactile-free
variant), a few CPU steps of ACT with ``--policy.pretrained_backbone_weights=null`` (nothing can be
downloaded), lerobot's log parsed into the job's progress, and its checkpoint as an artifact."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from jobs_helpers import DATASET
from test_jobs_api import make_station, template  # noqa: F401 (template: a fixture)

sys.path.insert(0, str(Path(__file__).resolve().parent / "lerobot_compat"))
from venv_helper import venv_python

NO_NETWORK = (
    "Network is unreachable",
    "Temporary failure in name resolution",
    "No matching distribution",
    "Could not find a version",
    "Connection refused",
    "Max retries exceeded",
    "timed out",
)


@pytest.fixture(scope="module")
def lerobot_python() -> Path:
    try:
        return venv_python(build=True)
    except RuntimeError as exc:
        if any(s in str(exc) for s in NO_NETWORK):
            pytest.skip(f"cannot build the lerobot 0.6.1 venv without network access: {str(exc)[-300:]}")
        raise


def test_lerobot_train_job_trains_act_on_a_tactile_free_export(
    tmp_path: Path,
    template: Path,  # noqa: F811
    lerobot_python: Path,
) -> None:
    st = make_station(tmp_path, template, lerobot_python=str(lerobot_python))
    try:
        job = st.submit(
            "lerobot-train",
            {
                "dataset": DATASET,
                "variant": "reflex",
                "steps": 3,
                "batch": 2,
                "chunk_size": 5,
                "log_freq": 1,
                "device": "cpu",
            },
        )
        done = st.wait_state(job["id"], "succeeded", "failed", timeout_s=900)
        log = st.client.get(f"/api/jobs/{job['id']}/log", headers=st.auth("op")).json()["text"]
        assert done["state"] == "succeeded", (done, log[-3000:])
        run = Path(done["run_dir"])
        info = json.loads((run / "dataset" / "meta" / "info.json").read_text())
        cameras = sorted(k for k, v in info["features"].items() if v["dtype"] == "video")
        assert cameras == ["observation.images.front", "observation.images.wrist"]  # tactile videos dropped
        assert "--policy.pretrained_backbone_weights=null" in log and "--policy.type=act" in log
        points = st.client.get(f"/api/jobs/{job['id']}/progress", headers=st.auth("op")).json()["points"]
        parsed = [p for p in points if "loss" in p]
        assert [p["step"] for p in parsed] == [1, 2, 3], points  # one lerobot log line per step
        assert all(p["loss"] > 0 and p["lr"] > 0 for p in parsed)
        assert done["progress"]["step"] == done["progress"]["total_steps"] == 3
        checkpoints = [a for a in done["artifacts"] if a["kind"] == "checkpoint"]
        assert [a["step"] for a in checkpoints] == [3]
        assert (Path(checkpoints[0]["path"]) / "model.safetensors").is_file()
        assert (Path(checkpoints[0]["path"]) / "config.json").is_file()
    finally:
        st.service.close()


def test_the_tactile_images_variant_keeps_the_tactile_videos(
    tmp_path: Path,
    template: Path,  # noqa: F811
    lerobot_python: Path,
) -> None:
    """Only the export: the command is what lerobot would get (training is the test above)."""
    from server.jobs.builtin import LEROBOT_TRAIN

    st = make_station(tmp_path, template, lerobot_python=str(lerobot_python))
    try:
        params = LEROBOT_TRAIN.parse({"dataset": DATASET, "variant": "tactile-images", "steps": 1})
        LEROBOT_TRAIN.check(params, st.service.context(0))
        argv = LEROBOT_TRAIN.command(params, st.service.context(7))
        assert "--drop-video" not in argv
        lean = LEROBOT_TRAIN.command(
            LEROBOT_TRAIN.parse({"dataset": DATASET, "steps": 1}), st.service.context(8)
        )
        dropped = [lean[i + 1] for i, a in enumerate(lean) if a == "--drop-video"]
        assert dropped == ["observation.images.tactile_left", "observation.images.tactile_right"]
    finally:
        st.service.close()
