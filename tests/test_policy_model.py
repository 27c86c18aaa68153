"""ACT model shapes (both presets), the CVAE path, ResNet-18 naming and weight loading."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from policy_helpers import tiny_policy
from safetensors.torch import save_file

from controller.config_loader import ConfigError
from policy.config import TACTILE_CAMERAS, apply_overrides, preset
from policy.model import ACT, count_parameters
from policy.resnet import ResNet18Trunk, load_backbone_weights


def _inputs(cfg, batch: int):
    g = torch.Generator().manual_seed(0)
    state = torch.randn(batch, cfg.state_dim, generator=g)
    images = [torch.randn(batch, 3, cfg.image_height, cfg.image_width, generator=g) for _ in cfg.camera_keys]
    actions = torch.randn(batch, cfg.chunk_size, cfg.action_dim, generator=g)
    return state, images, actions


def test_paper_preset_is_the_papers_18m_act_and_runs() -> None:
    cfg, optim, batch = preset("paper")
    model = ACT(cfg)
    n = count_parameters(model)
    assert 17.5e6 < n < 19.5e6, n  # "ACT (18M)" in the paper's Table of policy variants
    assert count_parameters(model.backbone) == 11_176_512  # torchvision resnet18 without fc
    assert (cfg.image_height, cfg.image_width, cfg.chunk_size, cfg.dim_model) == (480, 640, 100, 256)
    assert (optim.lr, batch) == (1e-5, 8)
    small = dataclasses.replace(cfg, image_height=64, image_width=96)  # same weights, cheaper pixels
    model = ACT(small).eval()
    torch.manual_seed(0)
    state, images, _ = _inputs(small, 1)
    with torch.no_grad():
        chunk, mu, logvar = model(state, images)
    assert chunk.shape == (1, 100, 7) and mu is None and logvar is None


def test_cpu_preset_shapes_and_cvae_training_path() -> None:
    cfg, _, _ = preset("cpu")
    model = ACT(cfg)
    assert count_parameters(model) < 3e6
    state, images, actions = _inputs(cfg, 2)
    pad = torch.zeros(2, cfg.chunk_size, dtype=torch.bool)
    chunk, mu, logvar = model(state, images, actions, pad)
    assert chunk.shape == (2, cfg.chunk_size, 7)
    assert mu.shape == (2, cfg.latent_dim) and logvar.shape == (2, cfg.latent_dim)
    tactile, _, _ = preset("cpu", "rgb+tactile")
    assert tactile.camera_keys[-2:] == TACTILE_CAMERAS and tactile.uses_tactile and not cfg.uses_tactile
    with pytest.raises(ValueError, match="camera tensors"):
        model(state, images[:1])
    four = tiny_policy("rgb+tactile")
    st, imgs, _ = _inputs(four, 2)
    assert len(imgs) == 4 and ACT(four).eval()(st, imgs)[0].shape == (2, four.chunk_size, 7)


def test_cvae_ignores_padded_actions() -> None:
    cfg = tiny_policy(dropout=0.0)
    model = ACT(cfg).train()
    state, images, actions = _inputs(cfg, 2)
    pad = torch.zeros(2, cfg.chunk_size, dtype=torch.bool)
    pad[:, 3:] = True
    other = actions.clone()
    other[:, 3:] += 100.0  # only padded steps change
    torch.manual_seed(1)
    _, mu_a, lv_a = model(state, images, actions, pad)
    torch.manual_seed(1)
    _, mu_b, lv_b = model(state, images, other, pad)
    torch.testing.assert_close(mu_a, mu_b)
    torch.testing.assert_close(lv_a, lv_b)
    _, mu_c, _ = model(state, images, other, torch.zeros_like(pad))
    assert not torch.allclose(mu_a, mu_c)


def test_resnet_uses_torchvision_names_and_loads_local_safetensors(tmp_path) -> None:
    trunk = ResNet18Trunk(64, "frozen_batchnorm")
    keys = set(trunk.state_dict())
    for k in ("conv1.weight", "bn1.running_mean", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
              "layer2.0.downsample.1.running_var", "layer4.1.bn2.bias"):
        assert k in keys, k
    assert not any(k.startswith("layer1.0.downsample") for k in keys)
    torch.manual_seed(5)
    source = {k: torch.randn_like(v) for k, v in ResNet18Trunk(64, "frozen_batchnorm").state_dict().items()}
    source["fc.weight"] = torch.zeros(1000, 512)  # torchvision's head: ignored
    source["bn1.num_batches_tracked"] = torch.tensor(3)
    path = tmp_path / "resnet18.safetensors"
    save_file(source, str(path))
    load_backbone_weights(trunk, path)
    torch.testing.assert_close(trunk.state_dict()["layer3.1.conv2.weight"], source["layer3.1.conv2.weight"])
    cfg = dataclasses.replace(preset("paper")[0], backbone_weights=str(path))
    model = ACT(cfg)
    assert cfg.resolved_backbone_norm == "frozen_batchnorm"
    torch.testing.assert_close(model.backbone.state_dict()["conv1.weight"], source["conv1.weight"])
    bad = tmp_path / "bad.safetensors"
    save_file({"conv1.weight": torch.zeros(64, 3, 7, 7)}, str(bad))
    with pytest.raises(ValueError, match="missing"):
        load_backbone_weights(ResNet18Trunk(64, "frozen_batchnorm"), bad)
    with pytest.raises(ConfigError, match="backbone_width"):
        dataclasses.replace(preset("cpu")[0], backbone_weights=str(path)).validate()


def test_every_field_can_be_overridden() -> None:
    from policy.config import TrainConfig

    cfg = TrainConfig(dataset="d", out="o", steps=1)
    cfg = apply_overrides(cfg, ["dim_model=64", "policy.chunk_size=12", "lr=3e-4", "val_every=7",
                                "inputs=rgb+tactile", "use_vae=false"])
    assert (cfg.policy.dim_model, cfg.policy.chunk_size, cfg.optim.lr, cfg.val_every) == (64, 12, 3e-4, 7)
    assert cfg.policy.uses_tactile and cfg.policy.use_vae is False
    for bad in ("dim_model", "nope=1", "dim_model=abc", "policy.nope=2"):
        with pytest.raises(ConfigError):
            apply_overrides(cfg, [bad])
