"""ACT: Action Chunking with Transformers (Zhao et al. 2023), following LeRobot's ``modeling_act.py``.

* One ResNet-18 trunk, applied to every camera (ACT shares ``backbones[0]`` across cameras; this is
  what gives the paper's 18M parameters), its layer4 map projected by a 1x1 conv to ``dim_model``,
  a 2-D sinusoidal position embedding, and every camera's pixels flattened into tokens.
* Encoder input: [latent z, robot state, image tokens...], learned 1-D positions for the first two;
  post-norm layers that add positions to queries and keys (not values).
* Decoder: ``chunk_size`` learned query positions over zero inputs, self- and cross-attention, a final
  LayerNorm and a linear head to the 7-D action.
* CVAE encoder (training only): [CLS, state, a_1..a_k] with a fixed sinusoid table and a key-padding
  mask for steps past the episode end; CLS → (mu, log sigma^2) of z. At inference z = 0.
All tensors here are normalized; de-normalization lives in ``policy.data.Normalization``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from policy.config import PolicyConfig
from policy.resnet import ResNet18Trunk, load_backbone_weights


def sinusoid_table(n_positions: int, dim: int) -> torch.Tensor:
    """(n, dim) fixed 1-D sinusoidal embedding (Vaswani et al.), as ACT's CVAE encoder uses."""
    pos = torch.arange(n_positions, dtype=torch.float32)[:, None]
    i = torch.arange(dim, dtype=torch.float32)[None, :]
    angle = pos / torch.pow(10000.0, 2 * torch.div(i, 2, rounding_mode="floor") / dim)
    table = torch.zeros(n_positions, dim)
    table[:, 0::2] = torch.sin(angle[:, 0::2])
    table[:, 1::2] = torch.cos(angle[:, 1::2])
    return table


def sine_position_2d(height: int, width: int, dim: int, device: torch.device) -> torch.Tensor:
    """(dim, H, W) DETR sine embedding (normalized coordinates, scale 2*pi, temperature 10000)."""
    half = dim // 2
    eps, scale = 1e-6, 2 * math.pi
    y = torch.arange(1, height + 1, dtype=torch.float32, device=device)[:, None].expand(height, width)
    x = torch.arange(1, width + 1, dtype=torch.float32, device=device)[None, :].expand(height, width)
    y = y / (height + eps) * scale
    x = x / (width + eps) * scale
    t = torch.arange(half, dtype=torch.float32, device=device)
    t = 10000.0 ** (2 * torch.div(t, 2, rounding_mode="floor") / half)
    px, py = x[..., None] / t, y[..., None] / t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=3).flatten(2)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=3).flatten(2)
    return torch.cat((py, px), dim=2).permute(2, 0, 1)


class EncoderLayer(nn.Module):
    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        d = cfg.dim_model
        self.self_attn = nn.MultiheadAttention(d, cfg.n_heads, dropout=cfg.dropout)
        self.linear1, self.linear2 = nn.Linear(d, cfg.dim_feedforward), nn.Linear(cfg.dim_feedforward, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout, self.dropout1, self.dropout2 = (nn.Dropout(cfg.dropout) for _ in range(3))
        self.activation = nn.ReLU()

    def forward(self, x: torch.Tensor, pos: torch.Tensor, key_padding_mask: torch.Tensor | None = None
                ) -> torch.Tensor:
        q = k = x + pos
        x = self.norm1(x + self.dropout1(self.self_attn(q, k, x, key_padding_mask=key_padding_mask,
                                                         need_weights=False)[0]))
        ff = self.linear2(self.dropout(self.activation(self.linear1(x))))
        return self.norm2(x + self.dropout2(ff))


class DecoderLayer(nn.Module):
    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        d = cfg.dim_model
        self.self_attn = nn.MultiheadAttention(d, cfg.n_heads, dropout=cfg.dropout)
        self.cross_attn = nn.MultiheadAttention(d, cfg.n_heads, dropout=cfg.dropout)
        self.linear1, self.linear2 = nn.Linear(d, cfg.dim_feedforward), nn.Linear(cfg.dim_feedforward, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        drops = [nn.Dropout(cfg.dropout) for _ in range(4)]
        self.dropout, self.dropout1, self.dropout2, self.dropout3 = drops
        self.activation = nn.ReLU()

    def forward(self, x: torch.Tensor, memory: torch.Tensor, query_pos: torch.Tensor, memory_pos: torch.Tensor
                ) -> torch.Tensor:
        q = k = x + query_pos
        x = self.norm1(x + self.dropout1(self.self_attn(q, k, x, need_weights=False)[0]))
        attn = self.cross_attn(x + query_pos, memory + memory_pos, memory, need_weights=False)[0]
        x = self.norm2(x + self.dropout2(attn))
        ff = self.linear2(self.dropout(self.activation(self.linear1(x))))
        return self.norm3(x + self.dropout3(ff))


class ACT(nn.Module):
    """``forward(state, images, actions=None, action_is_pad=None) -> (chunk, mu, log_sigma_x2)``.

    ``state`` (B, state_dim), ``images`` one (B, 3, H, W) tensor per ``cfg.camera_keys`` (normalized),
    ``actions`` (B, k, action_dim) normalized targets (training: the CVAE encodes them), returns the
    predicted (B, k, action_dim) chunk; mu/log_sigma_x2 are None when the CVAE is not used.
    """

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        d = cfg.dim_model
        self.backbone = ResNet18Trunk(cfg.backbone_width, cfg.resolved_backbone_norm)
        if cfg.backbone_weights:
            load_backbone_weights(self.backbone, cfg.backbone_weights)
        if cfg.use_vae:
            self.vae_encoder = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.n_vae_encoder_layers))
            self.vae_cls_embed = nn.Embedding(1, d)
            self.vae_state_proj = nn.Linear(cfg.state_dim, d)
            self.vae_action_proj = nn.Linear(cfg.action_dim, d)
            self.vae_latent_proj = nn.Linear(d, 2 * cfg.latent_dim)
            self.register_buffer("vae_pos", sinusoid_table(cfg.chunk_size + 2, d), persistent=False)
        self.encoder = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.n_encoder_layers))
        self.decoder = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.n_decoder_layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        self.image_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        self.encoder_1d_pos = nn.Embedding(2, d)
        self.decoder_pos = nn.Embedding(cfg.chunk_size, d)
        self.action_head = nn.Linear(d, cfg.action_dim)
        for module in (self.encoder, self.decoder):
            for p in module.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)

    def backbone_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.backbone.parameters() if p.requires_grad]

    def _latent(self, state: torch.Tensor, actions: torch.Tensor | None, action_is_pad: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        b = state.shape[0]
        if not (self.cfg.use_vae and self.training and actions is not None):
            return torch.zeros(b, self.cfg.latent_dim, device=state.device, dtype=state.dtype), None, None
        cls = self.vae_cls_embed.weight[None].expand(b, -1, -1)
        tokens = torch.cat([cls, self.vae_state_proj(state)[:, None], self.vae_action_proj(actions)], dim=1)
        x = tokens.transpose(0, 1)  # (S, B, D)
        pos = self.vae_pos[: x.shape[0], None, :]
        pad = torch.zeros(b, 2, dtype=torch.bool, device=state.device)
        mask = torch.cat([pad, action_is_pad if action_is_pad is not None else
                          torch.zeros(actions.shape[:2], dtype=torch.bool, device=state.device)], dim=1)
        for layer in self.vae_encoder:
            x = layer(x, pos, key_padding_mask=mask)
        params = self.vae_latent_proj(x[0])
        mu, log_sigma_x2 = params[:, : self.cfg.latent_dim], params[:, self.cfg.latent_dim:]
        z = mu + (log_sigma_x2 / 2).exp() * torch.randn_like(mu)
        return z, mu, log_sigma_x2

    def forward(self, state: torch.Tensor, images: list[torch.Tensor], actions: torch.Tensor | None = None,
                action_is_pad: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        if len(images) != len(self.cfg.camera_keys):
            raise ValueError(f"expected {len(self.cfg.camera_keys)} camera tensors, got {len(images)}")
        z, mu, log_sigma_x2 = self._latent(state, actions, action_is_pad)
        b = state.shape[0]
        tokens = [self.latent_proj(z)[None], self.state_proj(state)[None]]  # (1, B, D) each
        pos = [self.encoder_1d_pos.weight[:, None, :]]  # (2, 1, D)
        for img in images:
            fmap = self.image_proj(self.backbone(img))  # (B, D, h, w)
            _, dim, h, w = fmap.shape
            tokens.append(fmap.flatten(2).permute(2, 0, 1))  # (h*w, B, D)
            pos.append(sine_position_2d(h, w, dim, img.device).flatten(1).T[:, None, :].to(fmap.dtype))
        x = torch.cat(tokens, dim=0)
        p = torch.cat(pos, dim=0)
        for layer in self.encoder:
            x = layer(x, p)
        query_pos = self.decoder_pos.weight[:, None, :]
        y = torch.zeros(self.cfg.chunk_size, b, self.cfg.dim_model, device=state.device, dtype=x.dtype)
        for layer in self.decoder:
            y = layer(y, x, query_pos, p)
        y = self.decoder_norm(y).transpose(0, 1)  # (B, k, D)
        return self.action_head(y), mu, log_sigma_x2


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
