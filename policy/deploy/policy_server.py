"""A policy in its own process, served over a Unix socket (run as a script, also by the lerobot env).

    python policy_server.py --socket PATH --lerobot PRETRAINED_DIR [--device cpu] [--task TEXT]
    python policy_server.py --socket PATH --replay-npz FILE --fps 30 --step-s 0.05 --chunk 20

The model is lerobot's async-inference policy server (a process that owns the policy, receives
observations and returns action chunks), without its gRPC stack: one client, messages of
``remote_protocol``. Requests: ``{"op": "spec"}`` → the policy's spec; ``{"op": "predict"}`` with the
observation arrays → ``{"ok": true}`` and ``chunk`` (chunk_size, 7) float32; ``{"op": "close"}``.
A failing prediction answers ``{"ok": false, "error": ...}`` and the server keeps serving.

Imports only the standard library, numpy and (for ``--lerobot``) lerobot + torch: it must run in the
lerobot environment, where the station's packages are not installed.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from remote_protocol import ProtocolError, recv_message, send_message

STATE_KEY = "observation.state"


class ReplayServed:
    """The replay baseline (same rule as ``controller.policy_runtime.ReplayPolicy``), for tests of the
    transport in any environment."""

    def __init__(self, actions: np.ndarray, fps: float, step_s: float, chunk: int, name: str) -> None:
        self.actions, self.fps, self.step_s, self.chunk = actions.astype(np.float32), fps, step_s, chunk
        self.spec = {
            "camera_keys": [],
            "state_dim": 7,
            "action_dim": 7,
            "chunk_size": chunk,
            "uses_tactile": False,
            "checkpoint_id": name,
            "action_period_s": step_s,
        }

    def predict(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        t = float(obs["timestamp"])
        idx = np.clip(
            np.round((t + self.step_s * np.arange(self.chunk)) * self.fps).astype(int),
            0,
            len(self.actions) - 1,
        )
        return self.actions[idx]


def lerobot_action_period_s(path: str | Path) -> float | None:
    """Seconds between a lerobot policy's chunk entries: 1 / fps of the dataset it was trained on,
    which ``lerobot-train`` names in the ``train_config.json`` it saves beside the weights
    (``dataset.root``, whose ``meta/info.json`` has the fps). None when that is not recorded or the
    dataset is gone: the station then takes one entry per tick (``controller.policy_runtime``)."""
    try:
        config = json.loads((Path(path) / "train_config.json").read_text(encoding="utf-8"))
        root = (config.get("dataset") or {}).get("root")
        if not root:
            return None
        fps = float(json.loads((Path(root) / "meta" / "info.json").read_text(encoding="utf-8"))["fps"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return 1.0 / fps if fps > 0 and fps == fps and fps != float("inf") else None


class LerobotServed:
    """Any lerobot policy saved with ``save_pretrained`` (config, weights and its processors)."""

    def __init__(self, path: str, device: str, task: str) -> None:
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.configs.types import FeatureType
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        self.torch = torch
        cfg = PreTrainedConfig.from_pretrained(path)
        cfg.device = device
        self.policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=path)
        self.device = device
        self.task = task
        cams = [k for k, f in cfg.input_features.items() if f.type is FeatureType.VISUAL]
        self.image_hw = {k: tuple(int(v) for v in cfg.input_features[k].shape[-2:]) for k in cams}
        self.spec = {
            "camera_keys": cams,
            "state_dim": int(cfg.input_features[STATE_KEY].shape[0]),
            "action_dim": int(cfg.output_features["action"].shape[0]),
            "chunk_size": int(cfg.chunk_size),
            "uses_tactile": any("tactile" in k for k in cams),
            "checkpoint_id": f"lerobot:{cfg.type}:{Path(path).name}",
            "action_period_s": lerobot_action_period_s(path),
        }
        if self.spec["action_period_s"] is None:
            print(f"policy_server: {path} does not say its dataset's fps (train_config.json); "
                  "its chunk is taken as one entry per tick", file=sys.stderr)

    def predict(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        torch = self.torch
        batch: dict[str, Any] = {STATE_KEY: torch.from_numpy(np.asarray(obs[STATE_KEY], np.float32))[None]}
        for key in self.spec["camera_keys"]:
            image = torch.from_numpy(np.ascontiguousarray(obs[key])).permute(2, 0, 1).float()[None] / 255.0
            if tuple(image.shape[-2:]) != self.image_hw[key]:  # the station's cameras are 480x640
                image = torch.nn.functional.interpolate(
                    image, size=self.image_hw[key], mode="bilinear", align_corners=False, antialias=True
                )
            batch[key] = image
        batch["task"] = [self.task]
        with torch.inference_mode():
            batch = self.pre(batch)
            chunk = self.policy.predict_action_chunk(batch)  # (1, chunk, action_dim), normalized
            chunk = self.post(chunk)
        return np.asarray(chunk.detach().cpu().numpy()[0], dtype=np.float32)


def serve(sock_path: str, served: Any) -> None:
    if os.path.exists(sock_path):
        os.unlink(sock_path)
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(sock_path)
    server.listen(1)
    conn, _ = server.accept()
    with conn:
        while True:
            try:
                header, arrays = recv_message(conn)
            except ProtocolError:
                return  # the station went away
            op = header.get("op")
            if op == "spec":
                send_message(conn, {"ok": True, "spec": served.spec})
            elif op == "predict":
                try:
                    chunk = served.predict(arrays)
                except Exception as exc:  # reported to the station, which turns it into a fault
                    send_message(conn, {"ok": False, "error": f"{type(exc).__name__}: {exc}"})
                    continue
                send_message(conn, {"ok": True}, {"chunk": chunk})
            elif op == "close":
                send_message(conn, {"ok": True})
                return
            else:
                send_message(conn, {"ok": False, "error": f"unknown op {op!r}"})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="serve one policy over a Unix socket")
    parser.add_argument("--socket", required=True)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--lerobot", help="a lerobot pretrained policy directory")
    source.add_argument("--replay-npz", help="an .npz with 'actions' (n, 7) (transport tests)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--task", default="pick up the cup and place it on the target")
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--step-s", type=float, default=0.05)
    parser.add_argument("--chunk", type=int, default=20)
    args = parser.parse_args(argv)
    if args.lerobot:
        served: Any = LerobotServed(args.lerobot, args.device, args.task)
    else:
        with np.load(args.replay_npz, allow_pickle=False) as data:
            actions = data["actions"]
        served = ReplayServed(
            actions, args.fps, args.step_s, args.chunk, f"remote-replay:{Path(args.replay_npz).name}"
        )
    serve(args.socket, served)
    return 0


if __name__ == "__main__":
    sys.exit(main())
