"""DiT denoiser over state-only plans, in DV's form (adaLN-Zero, modulated stream before attention)."""

from __future__ import annotations

import torch
import torch.nn as nn

from mdd.models.layers import (FourierEmbedding, SelfAttention, heads_for, mlp, plain_norm, token_embedding,
                               xavier_init)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    """DV's block. Unlike the textbook DiT, the modulated norm *replaces* the residual stream
    before attention: x = mod(norm1(x)); x = x + g1 * attn(x); x = x + g2 * mlp(mod(norm2(x)))."""

    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.norm1 = plain_norm(d_model)
        self.attn = SelfAttention(d_model, heads)
        self.norm2 = plain_norm(d_model)
        self.mlp = mlp(d_model)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 6 * d_model))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.ada(c).chunk(6, dim=-1)
        x = _modulate(self.norm1(x), shift1, scale1)
        x = x + gate1[:, None] * self.attn(x)
        return x + gate2[:, None] * self.mlp(_modulate(self.norm2(x), shift2, scale2))


class DiTPlanner(nn.Module):
    """Predicts the noise added to a normalized plan (B, H, D) at noise level t (B,).

    The noise level goes through DV's Fourier embedding (width ``cond_dim``) and a map to
    d_model ending in Mish; that d_model-wide vector conditions every block's adaLN.
    """

    def __init__(self, state_dim: int, offsets: torch.Tensor, d_model: int = 256, depth: int = 2,
                 cond_dim: int = 128, time_embedding: str = "dv"):
        super().__init__()
        self.inp = nn.Linear(state_dim, d_model)
        self.register_buffer("pos", token_embedding(offsets, time_embedding, d_model))
        self.noise_emb = FourierEmbedding(cond_dim)
        self.cond_map = nn.Sequential(nn.Linear(cond_dim, d_model), nn.Mish(), nn.Linear(d_model, d_model), nn.Mish())
        self.blocks = nn.ModuleList(DiTBlock(d_model, heads_for(d_model)) for _ in range(depth))
        self.final_norm = plain_norm(d_model)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
        self.out = nn.Linear(d_model, state_dim)
        xavier_init(self)
        for layer in (self.cond_map[0], self.cond_map[2]):
            nn.init.normal_(layer.weight, std=0.02)
        for layer in [block.ada[-1] for block in self.blocks] + [self.final_ada[-1], self.out]:
            nn.init.zeros_(layer.weight)  # adaLN-Zero: every block starts as the identity, the output at 0
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        c = self.cond_map(self.noise_emb(t))
        h = self.inp(x) + self.pos[None]
        for block in self.blocks:
            h = block(h, c)
        shift, scale = self.final_ada(c).chunk(2, dim=-1)
        return self.out(_modulate(self.final_norm(h), shift, scale))
