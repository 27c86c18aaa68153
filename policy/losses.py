"""ACT's training loss and the paper's gripper dynamics loss (all in normalized action units).

* ``masked_l1``: mean |a_hat - a| over the chunk entries before the episode end (LeRobot's
  normalization by the valid entries; the original ACT also averaged over padded zeros).
* ``kl_divergence``: KL(q(z|s, a) || N(0, I)), summed over the latent, averaged over the batch.
* ``gripper_dynamics_loss``: the paper's L_dyn = mean over t = 2..T-1 of |Δ²ĝ_t − Δ²g_t| on the
  gripper channel, Δ²g_t = g_{t+1} − 2g_t + g_{t−1}; a triplet that touches a padded step is left
  out, and the mean runs over the valid triplets of the whole batch (the paper's 1/(T−2) sum when
  nothing is padded). It depends on the gripper channel only, so its gradient reaches nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from policy.config import GRIPPER_INDEX


def masked_l1(pred: torch.Tensor, target: torch.Tensor, action_is_pad: torch.Tensor) -> torch.Tensor:
    valid = (~action_is_pad).to(pred.dtype)[..., None]  # (B, k, 1)
    denom = (valid.sum() * pred.shape[-1]).clamp_min(1.0)
    return ((pred - target).abs() * valid).sum() / denom


def kl_divergence(mu: torch.Tensor, log_sigma_x2: torch.Tensor) -> torch.Tensor:
    return (-0.5 * (1 + log_sigma_x2 - mu.pow(2) - log_sigma_x2.exp())).sum(-1).mean()


def second_difference(g: torch.Tensor) -> torch.Tensor:
    """Δ²g over the chunk axis: (B, k) → (B, k-2), entry j is g[j+2] − 2 g[j+1] + g[j]."""
    return g[:, 2:] - 2 * g[:, 1:-1] + g[:, :-2]


def gripper_dynamics_loss(pred: torch.Tensor, target: torch.Tensor, action_is_pad: torch.Tensor,
                          gripper_index: int = GRIPPER_INDEX) -> torch.Tensor:
    g_hat, g = pred[..., gripper_index], target[..., gripper_index]
    valid = ~action_is_pad
    triplet_ok = (valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]).to(pred.dtype)
    diff = (second_difference(g_hat) - second_difference(g)).abs()
    n = triplet_ok.sum()
    if n.item() == 0:
        return (diff * 0).sum()  # no complete triplet: zero, but still part of the graph
    return (diff * triplet_ok).sum() / n


@dataclass(frozen=True)
class LossParts:
    total: torch.Tensor
    l1: torch.Tensor
    kl: torch.Tensor
    dyn: torch.Tensor | None


def act_loss(pred: torch.Tensor, target: torch.Tensor, action_is_pad: torch.Tensor, mu: torch.Tensor | None,
             log_sigma_x2: torch.Tensor | None, kl_weight: float, dyn_weight: float) -> LossParts:
    """L_main = L1 + β·KL; with ``dyn_weight`` > 0, L_total = L_main + λ_dyn·L_dyn."""
    l1 = masked_l1(pred, target, action_is_pad)
    kl = kl_divergence(mu, log_sigma_x2) if mu is not None and log_sigma_x2 is not None else l1.new_zeros(())
    total = l1 + kl_weight * kl
    dyn = None
    if dyn_weight > 0:
        dyn = gripper_dynamics_loss(pred, target, action_is_pad)
        total = total + dyn_weight * dyn
    return LossParts(total, l1, kl, dyn)
