"""Turn a ``--checkpoint`` argument into a policy object with the training contract's interface.

* ``replay:DATASET_DIR[#EPISODE]`` — ``controller.policy_runtime.ReplayPolicy`` playing back the
  recorded (realized) actions of one episode of a LeRobot dataset (default: its first active
  episode): the open-loop baseline, and the policy the tests use before a trained one exists;
* ``lerobot:PRETRAINED_DIR`` — any lerobot policy saved with ``save_pretrained`` (e.g. from the
  ``lerobot-train`` job kind), run by ``policy.deploy.policy_server`` in a separate process in the
  lerobot environment (``REFLEX_LEROBOT_PYTHON``, else the cached venv) over a Unix socket;
* anything else — a checkpoint or run directory of the built-in trainer, loaded in-process with
  ``policy.inference.load_policy`` (a clear error when that module is not available).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

REPLAY_PREFIX = "replay:"
LEROBOT_PREFIX = "lerobot:"
REPLAY_CHUNK = 20
"""Chunk length the replay policy predicts (covers the π0.5 schedule's 10 executed steps)."""


class CheckpointError(ValueError):
    """The checkpoint argument cannot be loaded; the message says why."""


def load_checkpoint(spec: str, step_s: float, device: str = "cpu") -> Any:
    """The policy named by ``spec``; ``step_s`` is the schedule's period (the replay's chunk spacing)."""
    if spec.startswith(REPLAY_PREFIX):
        return _replay(spec[len(REPLAY_PREFIX) :], step_s)
    if spec.startswith(LEROBOT_PREFIX):
        return _lerobot(spec[len(LEROBOT_PREFIX) :], device)
    path = Path(spec)
    if not path.exists():
        raise CheckpointError(f"checkpoint {spec} does not exist")
    try:
        from policy.inference import load_policy
    except ImportError as exc:
        raise CheckpointError(f"cannot load {spec}: policy.inference is not available ({exc})") from None
    try:
        return load_policy(path, device=device)
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(f"cannot load checkpoint {spec}: {exc}") from None


def _replay(text: str, step_s: float) -> Any:
    from controller.policy_runtime import ReplayPolicy
    from storage.errors import DatasetError
    from storage.reader import DatasetReader

    root_text, _, episode_text = text.partition("#")
    root = Path(root_text)
    if not root.is_dir():
        raise CheckpointError(f"replay dataset {root} is not a directory")
    try:
        reader = DatasetReader(root)
        active = reader.active_episode_indices()
        if episode_text:
            try:
                episode = int(episode_text)
            except ValueError:
                raise CheckpointError(f"replay episode {episode_text!r} is not a whole number") from None
        elif active:
            episode = active[0]
        else:
            raise CheckpointError(f"replay dataset {root} has no active episode")
        actions = reader.frames(episode)["action"]
        fps = reader.fps
    except DatasetError as exc:
        raise CheckpointError(f"replay dataset {root}: {exc}") from None
    return ReplayPolicy(
        actions,
        fps=fps,
        step_s=step_s,
        chunk_size=REPLAY_CHUNK,
        checkpoint_id=f"replay:{root.name}#{episode}",
    )


def _lerobot(path_text: str, device: str) -> Any:
    from policy.deploy.remote import RemotePolicy, RemotePolicyError, default_lerobot_python

    path = Path(path_text)
    if not (path / "config.json").is_file():
        raise CheckpointError(f"lerobot checkpoint {path} has no config.json (a save_pretrained directory)")
    python = default_lerobot_python()
    if python is None:
        raise CheckpointError("no lerobot environment: set REFLEX_LEROBOT_PYTHON or run "
                              "tests/lerobot_compat/build_venv.sh")
    try:
        return RemotePolicy.spawn(python, ["--lerobot", str(path), "--device", device])
    except RemotePolicyError as exc:
        raise CheckpointError(f"cannot serve {path}: {exc}") from None
