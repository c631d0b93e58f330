"""Horizon critic in DV's "pre" form: a transformer over a planned state sequence, value read at token 0."""

from __future__ import annotations

import torch
import torch.nn as nn

from mdd.models.layers import SelfAttention, heads_for, mlp, plain_norm, token_embedding, xavier_init


class CriticBlock(nn.Module):
    """DV's pre-norm block, whose first norm replaces the stream:
    x = norm1(x); x = x + attn(x); x = x + mlp(norm2(x)), norms without affine parameters."""

    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.norm1 = plain_norm(d_model)
        self.attn = SelfAttention(d_model, heads)
        self.norm2 = plain_norm(d_model)
        self.mlp = mlp(d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x)
        x = x + self.attn(x)
        return x + self.mlp(self.norm2(x))


class HorizonCritic(nn.Module):
    """Maps a normalized plan (B, H, D) to its normalized Monte-Carlo value (B,): a linear read of token 0."""

    def __init__(self, state_dim: int, offsets: torch.Tensor, d_model: int = 256, depth: int = 2,
                 time_embedding: str = "dv"):
        super().__init__()
        self.inp = nn.Linear(state_dim, d_model)
        self.register_buffer("pos", token_embedding(offsets, time_embedding, d_model))
        self.blocks = nn.Sequential(*(CriticBlock(d_model, heads_for(d_model)) for _ in range(depth)))
        self.head = nn.Linear(d_model, 1)
        xavier_init(self)

    def forward(self, plan: torch.Tensor) -> torch.Tensor:
        h = self.blocks(self.inp(plan) + self.pos[None])
        return self.head(h[:, 0]).squeeze(-1)
