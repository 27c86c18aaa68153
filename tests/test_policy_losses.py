"""ACT's masked L1 and KL, and the paper's gripper dynamics loss against hand-computed chunks."""

from __future__ import annotations

import math

import pytest
import torch

from policy.losses import act_loss, gripper_dynamics_loss, kl_divergence, masked_l1


def _chunk(gripper: list[float], other: float = 0.0) -> torch.Tensor:
    """(1, k, 7) with the given gripper channel (index 6) and a constant elsewhere."""
    x = torch.full((1, len(gripper), 7), other)
    x[0, :, 6] = torch.tensor(gripper)
    return x


def test_dynamics_loss_matches_hand_computation_without_padding() -> None:
    pred = _chunk([0.0, 1.0, 4.0, 9.0, 16.0])  # Δ² = 2, 2, 2
    target = _chunk([0.0, 1.0, 2.0, 3.0, 5.0])  # Δ² = 0, 0, 1
    pad = torch.zeros(1, 5, dtype=torch.bool)
    # paper: 1/(T-2) Σ_{t=2}^{T-1} |Δ²ĝ_t − Δ²g_t| = (2 + 2 + 1) / 3
    assert gripper_dynamics_loss(pred, target, pad).item() == pytest.approx(5 / 3)


def test_dynamics_loss_drops_every_triplet_that_touches_padding() -> None:
    pred = _chunk([0.0, 1.0, 4.0, 9.0, 100.0, -50.0])
    target = _chunk([0.0, 1.0, 2.0, 3.0, 0.0, 0.0])
    pad = torch.tensor([[False, False, False, False, True, True]])
    # valid triplets: (0,1,2) → |2 − 0| and (1,2,3) → |2 − 0|; (2,3,4) and (3,4,5) touch padding
    assert gripper_dynamics_loss(pred, target, pad).item() == pytest.approx(2.0)
    # a batch of two: mean over all valid triplets of the batch
    pred2 = torch.cat([pred, _chunk([0.0, 0.0, 3.0, 0.0, 0.0, 0.0])])
    target2 = torch.cat([target, _chunk([0.0] * 6)])
    pad2 = torch.cat([pad, torch.zeros(1, 6, dtype=torch.bool)])
    # second chunk: Δ² = 3, −6, 3, 0 against 0 → 3, 6, 3, 0
    assert gripper_dynamics_loss(pred2, target2, pad2).item() == pytest.approx((2 + 2 + 3 + 6 + 3 + 0) / 6)
    everything_padded = torch.tensor([[False, False, True, True, True, True]])
    assert gripper_dynamics_loss(pred, target, everything_padded).item() == 0.0


def test_dynamics_loss_gradient_reaches_only_the_gripper_outputs() -> None:
    torch.manual_seed(0)
    pred = torch.randn(3, 8, 7, requires_grad=True)
    target = torch.randn(3, 8, 7)
    pad = torch.zeros(3, 8, dtype=torch.bool)
    pad[1, 6:] = True
    gripper_dynamics_loss(pred, target, pad).backward()
    grad = pred.grad
    assert torch.count_nonzero(grad[..., :6]) == 0
    assert torch.count_nonzero(grad[..., 6]) > 0
    assert torch.count_nonzero(grad[1, 6:, 6]) == 0  # padded steps get nothing


def test_masked_l1_and_kl_by_hand() -> None:
    pred = torch.zeros(1, 3, 7)
    target = torch.ones(1, 3, 7)
    target[0, 2] = 50.0  # padded step: ignored
    pad = torch.tensor([[False, False, True]])
    assert masked_l1(pred, target, pad).item() == pytest.approx(1.0)
    mu = torch.tensor([[1.0, 0.0]])
    logvar = torch.tensor([[0.0, 1.0]])
    # KL = 0.5 Σ (μ² + σ² − 1 − log σ²) = 0.5 (1 + 0 + (e − 1 − 1))
    assert kl_divergence(mu, logvar).item() == pytest.approx(0.5 * (1 + math.e - 2))
    parts = act_loss(pred, target, pad, mu, logvar, kl_weight=10.0, dyn_weight=0.1)
    expected = 1.0 + 10 * parts.kl.item() + 0.1 * parts.dyn.item()
    assert parts.total.item() == pytest.approx(expected)
    assert act_loss(pred, target, pad, mu, logvar, 10.0, 0.0).dyn is None
