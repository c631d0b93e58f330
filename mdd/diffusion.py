"""Diffusion processes: the planner's continuous VP-SDE with its samplers, the inverse dynamics' DDPM, EMA.

Schedules are computed once as Python floats, so the sampling loops issue only tensor work
(no host syncs, nothing for torch.compile to guard on) and every model call has fixed shapes.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from mdd.config import SOLVERS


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

    def _scalar_alpha_sigma(self, t: float) -> tuple[float, float]:
        alpha = math.exp(-(t * t * (self.beta_max - self.beta_min) / 4 + t * self.beta_min / 2))
        return alpha, math.sqrt(max(1.0 - alpha * alpha, 1e-12))

    def time_grid(self, steps: int) -> list[float]:
        """DV's grid: ``steps`` uniform intervals from t=1 down to t_eps."""
        return [1.0 - (1.0 - self.t_eps) * i / steps for i in range(steps + 1)]

    def draw(self, x0: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A training batch's randomness: noise levels t (B,) and the noise (like x0)."""
        t = self.t_eps + (1 - self.t_eps) * torch.rand(x0.shape[0], generator=generator, device=x0.device)
        return t, torch.randn(x0.shape, generator=generator, device=x0.device)

    def denoising_loss(self, model: nn.Module, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        alpha, sigma = self.alpha_sigma(t)
        xt = alpha[:, None, None] * x0 + sigma[:, None, None] * noise
        xt[:, 0] = x0[:, 0]
        pred = model(xt, t)
        return F.mse_loss(pred[:, 1:].float(), noise[:, 1:])

    def loss(self, model: nn.Module, x0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.denoising_loss(model, x0, *self.draw(x0, generator))

    @torch.no_grad()
    def sample(self, model: nn.Module, first: torch.Tensor, horizon: int, steps: int,
               temperature: float = 1.0, generator: torch.Generator | None = None,
               solver: str = "ddim", bounds: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Reverse process from t=1 to t_eps; ``first`` (B, D) is clamped at token 0 throughout.

        ``ddim`` (eta = 0, DV's default) or ``dpm++2m`` (DPM-Solver++ second-order multistep in the
        data prediction, on the same time grid). The last step reports the clean estimate.
        ``bounds`` (low, high), each (D,): every step's noise estimate is clipped so that the clean
        estimate it implies stays inside them (CleanDiffuser's x_min/x_max; DV passes none). An eps
        error of 0.1 at t = 1 is a clean-estimate error of 15 (alpha = 0.0066), which an undertrained
        denoiser's few-step samples carry far off the data; the clip keeps them within its range.
        """
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver {solver!r}: use one of {', '.join(SOLVERS)}")
        b, d = first.shape
        x = temperature * torch.randn((b, horizon, d), generator=generator, device=first.device)
        x[:, 0] = first
        times = self.time_grid(steps)
        grid = [self._scalar_alpha_sigma(t) for t in times]
        lambdas = [math.log(a / s) for a, s in grid]
        # One noise level for the whole batch, as a (1,) tensor: the denoiser embeds it once and
        # broadcasts its adaLN modulation over the candidates (the same numbers as a (B,) copy).
        t_now = torch.empty(1, device=first.device)
        prev_x0, prev_h = None, None
        for i, t in enumerate(times[:-1]):
            (a_now, s_now), (a_next, s_next) = grid[i], grid[i + 1]
            eps = model(x, t_now.fill_(t))
            if bounds is not None:
                eps = torch.maximum(torch.minimum(eps, (x - a_now * bounds[0]) / s_now), (x - a_now * bounds[1]) / s_now)
            if i == steps - 1:  # the last step reports the clean estimate x0 = (x - s eps) / a
                x = torch.add(x, eps, alpha=-s_now).div_(a_now)
            elif solver == "ddim":
                # a_next x0 + s_next eps with x0 substituted: one scaled add instead of six passes
                x = torch.add(x * (a_next / a_now), eps, alpha=s_next - a_next * s_now / a_now)
            else:
                eps = eps.float()
                x0 = (x - s_now * eps) / a_now
                h = lambdas[i + 1] - lambdas[i]
                if prev_x0 is None:
                    d_est = x0  # first step: first order (DPM-Solver++ 1, i.e. DDIM)
                else:
                    r = prev_h / h
                    d_est = (1 + 1 / (2 * r)) * x0 - (1 / (2 * r)) * prev_x0
                x = (s_next / s_now) * x - a_next * math.expm1(-h) * d_est
                prev_x0, prev_h = x0, h
            x[:, 0] = first
        return x


class DDPM:
    """DV's discrete diffusion for the inverse dynamics' actions.

    ``steps`` noise levels at t = linspace(1e-3, 1, steps) of the cosine schedule (sigma from
    about 0.006 to 1; t clipped at 0.9946 as DV does). Sampling walks DV's index grid
    linspace(0, steps - 1, sampling_steps + 1) with the DDPM update; the temperature scales
    only the initial noise; each step's noise prediction is clipped so the implied clean action
    stays within the bounds, and the result is clipped to them.
    """

    def __init__(self, steps: int = 10, clip: float = 1.0, t_eps: float = 1e-3, s: float = 0.008):
        self.steps, self.clip = steps, clip
        t = torch.linspace(t_eps, 1.0, steps, dtype=torch.float64)
        alpha = torch.cos(math.pi / 2 * (t.clamp(0.0, 0.9946) + s) / (1 + s)) / math.cos(math.pi / 2 * s / (1 + s))
        self.alpha = alpha.float()
        self.sigma = (1 - alpha**2).sqrt().float()
        self._alpha, self._sigma = alpha.tolist(), (1 - alpha**2).sqrt().tolist()

    def draw(self, a0: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A training batch's randomness: DDPM steps k (B,) and the noise (like a0)."""
        if self.alpha.device != a0.device:  # moved once, not at every training step
            self.alpha, self.sigma = self.alpha.to(a0.device), self.sigma.to(a0.device)
        k = torch.randint(self.steps, (a0.shape[0],), generator=generator, device=a0.device)
        return k, torch.randn(a0.shape, generator=generator, device=a0.device)

    def denoising_loss(self, model: nn.Module, a0: torch.Tensor, cond: torch.Tensor, k: torch.Tensor,
                       noise: torch.Tensor) -> torch.Tensor:
        alpha, sigma = self.alpha[k][:, None], self.sigma[k][:, None]
        return F.mse_loss(model(alpha * a0 + sigma * noise, k, cond).float(), noise)

    def loss(self, model: nn.Module, a0: torch.Tensor, cond: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        return self.denoising_loss(model, a0, cond, *self.draw(a0, generator))

    def sample_grid(self, sampling_steps: int | None = None) -> list[int]:
        """DV's sampling indices, from the noisiest level down: index i of the update goes grid[i] -> grid[i-1]."""
        n = sampling_steps or self.steps
        return [int((self.steps - 1) * j / n) for j in range(n + 1)]

    @torch.no_grad()
    def sample(self, model: nn.Module, cond: torch.Tensor, act_dim: int, temperature: float = 0.5,
               generator: torch.Generator | None = None, sampling_steps: int | None = None) -> torch.Tensor:
        dev, b = cond.device, cond.shape[0]
        grid = self.sample_grid(sampling_steps)
        a = temperature * torch.randn((b, act_dim), generator=generator, device=dev)
        step = torch.empty(b, dtype=torch.long, device=dev)
        for i in range(len(grid) - 1, 0, -1):
            al, sg = self._alpha[grid[i]], self._sigma[grid[i]]
            al_prev, sg_prev = self._alpha[grid[i - 1]], self._sigma[grid[i - 1]]
            std = sg_prev / sg * math.sqrt(max(1 - (al / al_prev) ** 2, 0.0))
            eps = model(a, step.fill_(grid[i]), cond).float()
            eps = torch.clamp(eps, (a - al * self.clip) / sg, (a + al * self.clip) / sg)
            a = (al_prev / al) * (a - sg * eps) + math.sqrt(max(sg_prev**2 - std**2, 0.0) + 1e-8) * eps
            if i > 1:
                a = a + std * torch.randn(a.shape, generator=generator, device=dev)
        return a.clamp(-self.clip, self.clip)


class Regression:
    """The inverse dynamics without diffusion: the network maps the condition to the action, trained by
    MSE; the same calls as ``DDPM`` (no randomness drawn, sampling is one forward pass)."""

    def __init__(self, clip: float = 1.0):
        self.clip = clip

    def draw(self, a0: torch.Tensor, generator: torch.Generator | None = None) -> tuple:
        return ()

    def denoising_loss(self, model: nn.Module, a0: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return F.mse_loss(model(cond).float(), a0)

    def loss(self, model: nn.Module, a0: torch.Tensor, cond: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        return self.denoising_loss(model, a0, cond)

    @torch.no_grad()
    def sample(self, model: nn.Module, cond: torch.Tensor, act_dim: int, temperature: float = 0.5,
               generator: torch.Generator | None = None, sampling_steps: int | None = None) -> torch.Tensor:
        return model(cond).float().clamp(-self.clip, self.clip)


class EMA:
    """Exponential moving average of a model's parameters, with the usual warm-up.

    The decay ramps as min(decay, (1 + n) / (10 + n)) so short runs are not dominated by the
    random initialization; at paper scale (1M steps) it reaches DV's 0.9999 after ~100k steps.
    One foreach lerp updates every parameter at once.
    """

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).requires_grad_(False)
        self.updates = 0
        self._ema_params = list(self.model.parameters())

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        torch._foreach_lerp_(self._ema_params, [p.detach() for p in model.parameters()], 1 - d)

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.updates = int(state["updates"])
