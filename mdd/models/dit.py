"""DiT denoiser over state-only plans, with adaLN-Zero conditioning on the noise level."""

from __future__ import annotations

import torch
import torch.nn as nn

from mdd.models.layers import FourierEmbedding, SelfAttention, heads_for, mlp, sinusoidal, token_positions


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    def __init__(self, d_model: int, heads: int, cond_dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(d_model, heads)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.mlp = mlp(d_model)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 6 * d_model))
        nn.init.zeros_(self.ada[-1].weight)  # adaLN-Zero: every block starts as the identity
        nn.init.zeros_(self.ada[-1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.ada(c).chunk(6, dim=-1)
        x = x + gate1[:, None] * self.attn(_modulate(self.norm1(x), shift1, scale1))
        return x + gate2[:, None] * self.mlp(_modulate(self.norm2(x), shift2, scale2))


class DiTPlanner(nn.Module):
    """Predicts the noise added to a normalized plan (B, H, D) at noise level t (B,)."""

    def __init__(self, state_dim: int, offsets: torch.Tensor, d_model: int = 256, depth: int = 2,
                 cond_dim: int = 128, time_embedding: str = "index"):
        super().__init__()
        self.inp = nn.Linear(state_dim, d_model)
        self.register_buffer("pos", sinusoidal(token_positions(offsets, time_embedding), d_model))
        self.noise_emb = FourierEmbedding(cond_dim)
        self.blocks = nn.ModuleList(DiTBlock(d_model, heads_for(d_model), cond_dim) for _ in range(depth))
        self.final_norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 2 * d_model))
        self.out = nn.Linear(d_model, state_dim)
        for layer in (self.final_ada[-1], self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        c = self.noise_emb(t)
        h = self.inp(x) + self.pos[None]
        for block in self.blocks:
            h = block(h, c)
        shift, scale = self.final_ada(c).chunk(2, dim=-1)
        return self.out(_modulate(self.final_norm(h), shift, scale))
