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

    def forward(self, x: torch.Tensor, first_only: bool = False) -> torch.Tensor:
        """(B, H, d) -> (B, H, d), or with ``first_only`` token 0's output alone (B, 1, d)."""
        x = self.norm1(x)
        if first_only:
            x = x[:, :1] + self.attn(x, queries=1)
        else:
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
        h = self.inp(plan) + self.pos[None]
        *inner, last = self.blocks
        for block in inner:
            h = block(h)
        # Only token 0 is read, so the last block computes token 0's output alone (its attention
        # still sees every token): the same value as the full stack, with a depth-2 critic's FLOPs down by ~40%.
        return self.head(last(h, first_only=True)[:, 0]).squeeze(-1)
