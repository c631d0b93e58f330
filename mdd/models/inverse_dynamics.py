"""Inverse dynamics networks: DV's DDPM denoiser over (noisy action, step, condition), and a plain regressor."""

from __future__ import annotations

import torch
import torch.nn as nn

from mdd.models.layers import sinusoidal


class InverseDynamicsMLP(nn.Module):
    """Predicts the noise in a noisy action given the DDPM step and (s_t, s_{t+K_1}) features."""

    def __init__(self, act_dim: int, cond_dim: int, hidden: int = 256, layers: int = 3, emb_dim: int = 64):
        super().__init__()
        self.emb_dim = emb_dim
        self.step_mlp = nn.Sequential(nn.Linear(emb_dim, emb_dim * 2), nn.Mish(), nn.Linear(emb_dim * 2, emb_dim))
        dims = [act_dim + emb_dim + cond_dim] + [hidden] * layers
        body: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            body += [nn.Linear(a, b), nn.Mish()]
        self.body = nn.Sequential(*body, nn.Linear(hidden, act_dim))

    def forward(self, noisy_action: torch.Tensor, step: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        emb = self.step_mlp(sinusoidal(step, self.emb_dim, integer_frequencies=True))  # as DV's code computes it
        return self.body(torch.cat([noisy_action, emb, cond], dim=-1))


class InverseDynamicsRegressor(nn.Module):
    """a_t in [-1, 1] straight from (s_t, s_{t+K_1}) features: the MLP of the diffusion model's body,
    without the noisy action and step, ending in tanh."""

    def __init__(self, act_dim: int, cond_dim: int, hidden: int = 256, layers: int = 3):
        super().__init__()
        dims = [cond_dim] + [hidden] * layers
        body: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            body += [nn.Linear(a, b), nn.Mish()]
        self.body = nn.Sequential(*body, nn.Linear(hidden, act_dim), nn.Tanh())

    def forward(self, cond: torch.Tensor) -> torch.Tensor:
        return self.body(cond)
