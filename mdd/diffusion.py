"""Diffusion processes: the planner's continuous VP-SDE with DDIM, the inverse dynamics' DDPM, EMA."""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F


class VPSDE:
    """Variance-preserving SDE with a linear beta(t) on t in [0, 1] (beta from 0.1 to 20).

    x_t = alpha(t) x_0 + sigma(t) eps, alpha(t) = exp(-(t^2 (b1 - b0) / 4 + t b0 / 2)).
    The model predicts eps. The first planned state is the current observation: it is clamped
    clean in the noisy input and excluded from the loss.
    """

    def __init__(self, beta_min: float = 0.1, beta_max: float = 20.0, t_eps: float = 1e-3):
        self.beta_min, self.beta_max, self.t_eps = beta_min, beta_max, t_eps

    def alpha_sigma(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        log_alpha = -(t**2 * (self.beta_max - self.beta_min) / 4 + t * self.beta_min / 2)
        alpha = log_alpha.exp()
        return alpha, (1 - alpha**2).clamp_min(1e-12).sqrt()

    def loss(self, model: nn.Module, x0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        b = x0.shape[0]
        t = self.t_eps + (1 - self.t_eps) * torch.rand(b, generator=generator, device=x0.device)
        noise = torch.randn(x0.shape, generator=generator, device=x0.device)
        alpha, sigma = self.alpha_sigma(t)
        xt = alpha[:, None, None] * x0 + sigma[:, None, None] * noise
        xt[:, 0] = x0[:, 0]
        pred = model(xt, t)
        return F.mse_loss(pred[:, 1:], noise[:, 1:])

    @torch.no_grad()
    def sample(self, model: nn.Module, first: torch.Tensor, horizon: int, steps: int,
               temperature: float = 1.0, generator: torch.Generator | None = None) -> torch.Tensor:
        """DDIM (eta = 0) from t=1 to t_eps; ``first`` (B, D) is clamped at token 0 throughout."""
        b, d = first.shape
        x = temperature * torch.randn((b, horizon, d), generator=generator, device=first.device)
        x[:, 0] = first
        ts = torch.linspace(1.0, self.t_eps, steps + 1, device=first.device)
        for i in range(steps):
            a_now, s_now = self.alpha_sigma(ts[i])
            eps = model(x, ts[i].expand(b))
            x0 = (x - s_now * eps) / a_now
            if i == steps - 1:
                x = x0  # the last step reports the clean estimate
            else:
                a_next, s_next = self.alpha_sigma(ts[i + 1])
                x = a_next * x0 + s_next * eps
            x[:, 0] = first
        return x


class DDPM:
    """Discrete DDPM with a cosine schedule over few steps, for the inverse dynamics' actions."""

    def __init__(self, steps: int = 10, clip: float = 1.0):
        self.steps, self.clip = steps, clip
        s = 0.008
        f = torch.cos((torch.arange(steps + 1) / steps + s) / (1 + s) * math.pi / 2) ** 2
        alpha_bar = (f / f[0]).clamp(1e-5, 1.0)
        self.betas = (1 - alpha_bar[1:] / alpha_bar[:-1]).clamp(1e-5, 0.999)
        self.alphas = 1 - self.betas
        self.alpha_bar = torch.cumprod(self.alphas, 0)

    def loss(self, model: nn.Module, a0: torch.Tensor, cond: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        k = torch.randint(self.steps, (a0.shape[0],), generator=generator, device=a0.device)
        noise = torch.randn(a0.shape, generator=generator, device=a0.device)
        ab = self.alpha_bar.to(a0.device)[k][:, None]
        ak = ab.sqrt() * a0 + (1 - ab).sqrt() * noise
        return F.mse_loss(model(ak, k, cond), noise)

    @torch.no_grad()
    def sample(self, model: nn.Module, cond: torch.Tensor, act_dim: int, temperature: float = 0.5,
               generator: torch.Generator | None = None) -> torch.Tensor:
        dev = cond.device
        betas, alphas, ab = self.betas.to(dev), self.alphas.to(dev), self.alpha_bar.to(dev)
        a = temperature * torch.randn((cond.shape[0], act_dim), generator=generator, device=dev)
        for k in reversed(range(self.steps)):
            step = torch.full((cond.shape[0],), k, device=dev, dtype=torch.long)
            eps = model(a, step, cond)
            a0 = ((a - (1 - ab[k]).sqrt() * eps) / ab[k].sqrt()).clamp(-self.clip, self.clip)
            if k == 0:
                a = a0
                break
            ab_prev = ab[k - 1]
            mean = (ab_prev.sqrt() * betas[k] * a0 + alphas[k].sqrt() * (1 - ab_prev) * a) / (1 - ab[k])
            var = betas[k] * (1 - ab_prev) / (1 - ab[k])
            a = mean + temperature * var.sqrt() * torch.randn(a.shape, generator=generator, device=dev)
        return a


class EMA:
    """Exponential moving average of a model's parameters, with the usual warm-up.

    The decay ramps as min(decay, (1 + n) / (10 + n)) so short runs are not dominated by the
    random initialization; at paper scale (1M steps) it reaches DV's 0.9999 after ~100k steps.
    """

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for ema_p, p in zip(self.model.parameters(), model.parameters()):
            ema_p.lerp_(p, 1 - d)

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.updates = int(state["updates"])
