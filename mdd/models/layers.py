"""Shared building blocks: embeddings and self-attention."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def sinusoidal(positions: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding of (possibly fractional) positions: (...,) -> (..., dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=positions.device) / half)
    angles = positions.float()[..., None] * freqs
    emb = torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)
    return F.pad(emb, (0, dim % 2))


class FourierEmbedding(nn.Module):
    """Random Fourier features of the continuous noise level t in [0, 1], then an MLP."""

    def __init__(self, dim: int, scale: float = 16.0):
        super().__init__()
        self.register_buffer("freqs", torch.randn(dim // 2) * scale)
        self.mlp = nn.Sequential(nn.Linear(2 * (dim // 2), dim * 4), nn.Mish(), nn.Linear(dim * 4, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = 2 * math.pi * t[:, None] * self.freqs[None]
        return self.mlp(torch.cat([angles.cos(), angles.sin()], dim=-1))


class SelfAttention(nn.Module):
    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


def mlp(d_model: int, ratio: int = 4) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_model, ratio * d_model), nn.GELU(approximate="tanh"),
                         nn.Linear(ratio * d_model, d_model))


def heads_for(d_model: int) -> int:
    """DV uses d_model/64 heads; narrow CPU models keep at least one."""
    return max(1, d_model // 64)


def token_positions(offsets: torch.Tensor, mode: str) -> torch.Tensor:
    """Positions to embed per token: the index (DV) or the real time offset (cumulative jump)."""
    if mode == "offset":
        return offsets.float()
    return torch.arange(len(offsets), device=offsets.device).float()
