"""Horizon critic: a pre-norm transformer over a planned state sequence, value read at token 0."""

from __future__ import annotations

import torch
import torch.nn as nn

from mdd.models.layers import SelfAttention, heads_for, mlp, sinusoidal, token_positions


class PreNormBlock(nn.Module):
    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.attn = SelfAttention(d_model, heads)
        self.norm2 = nn.LayerNorm(d_model)
        self.mlp = mlp(d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class HorizonCritic(nn.Module):
    """Maps a normalized plan (B, H, D) to its normalized Monte-Carlo value (B,)."""

    def __init__(self, state_dim: int, offsets: torch.Tensor, d_model: int = 256, depth: int = 2,
                 time_embedding: str = "index"):
        super().__init__()
        self.inp = nn.Linear(state_dim, d_model)
        self.register_buffer("pos", sinusoidal(token_positions(offsets, time_embedding), d_model))
        self.blocks = nn.Sequential(*(PreNormBlock(d_model, heads_for(d_model)) for _ in range(depth)))
        self.head = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, 1))

    def forward(self, plan: torch.Tensor) -> torch.Tensor:
        h = self.blocks(self.inp(plan) + self.pos[None])
        return self.head(h[:, 0]).squeeze(-1)
