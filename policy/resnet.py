"""ResNet-18 (He et al. 2016) in plain torch: torchvision does not import beside torch 2.13 here.

Module and parameter names match ``torchvision.models.resnet18`` (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer2.0.downsample.0`` ...), so torchvision's ImageNet checkpoint, converted once to safetensors
elsewhere, loads with ``load_backbone_weights``. ``width`` scales every stage (64 is the published
network); ``norm`` is frozen batch norm (ACT's choice with pretrained weights) or GroupNorm (training
from scratch). Only the trunk up to ``layer4`` is built: ACT uses the layer4 feature map, not ``fc``.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn


class FrozenBatchNorm2d(nn.Module):
    """Batch norm with fixed statistics and affine parameters (buffers, never trained), as DETR/ACT."""

    def __init__(self, channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(channels))
        self.register_buffer("bias", torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # type: ignore[no-untyped-def]
        state_dict.pop(prefix + "num_batches_tracked", None)  # torchvision BN has it; frozen BN does not
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def make_norm(kind: str, channels: int) -> nn.Module:
    if kind == "frozen_batchnorm":
        return FrozenBatchNorm2d(channels)
    if kind == "group_norm":
        return nn.GroupNorm(max(1, channels // 16), channels)  # diffusion policy's groups: C // 16
    raise ValueError(f"unknown norm {kind!r}")


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, norm: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = make_norm(norm, c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = make_norm(norm, c_out)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False),
                                            make_norm(norm, c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Trunk(nn.Module):
    """conv1 → maxpool → layer1..layer4; output (B, 8·width, H/32, W/32)."""

    def __init__(self, width: int = 64, norm: str = "group_norm") -> None:
        super().__init__()
        self.out_channels = 8 * width
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = make_norm(norm, width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        layers = []
        c_in = width
        for i, mult in enumerate((1, 2, 4, 8)):
            c_out = width * mult
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(BasicBlock(c_in, c_out, stride, norm),
                                        BasicBlock(c_out, c_out, 1, norm)))
            c_in = c_out
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")  # torchvision's init

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def load_backbone_weights(trunk: ResNet18Trunk, path: str | Path) -> None:
    """Load torchvision-named ResNet-18 weights from a local safetensors file (``fc.*`` ignored).

    Raises ``ValueError`` naming the missing/unexpected keys or the first shape mismatch.
    """
    from safetensors.torch import load_file

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"backbone weights {p} not found")
    state = {k: v for k, v in load_file(str(p)).items() if not k.startswith("fc.")}
    own = trunk.state_dict()
    missing = sorted(set(own) - set(state) - {k for k in own if k.endswith("num_batches_tracked")})
    unexpected = sorted(k for k in set(state) - set(own) if not k.endswith("num_batches_tracked"))
    if missing or unexpected:
        raise ValueError(f"backbone weights {p}: missing {missing[:5]}, unexpected {unexpected[:5]}")
    for key, value in own.items():
        if key in state and tuple(state[key].shape) != tuple(value.shape):
            raise ValueError(f"backbone weights {p}: {key} has shape {tuple(state[key].shape)}, "
                             f"expected {tuple(value.shape)}")
    trunk.load_state_dict(state, strict=False)
