"""Monte-Carlo sampling with selection (MCSS): sample N plans, let the critic pick one, act on it."""

from __future__ import annotations

import numpy as np
import torch

from mdd.agent import Agent
from mdd.data.windows import Normalizer
from mdd.data.windows import inverse_dynamics_features


def select_best(plans: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """plans (n, N, H, D), values (n, N) -> the critic's argmax plan of each environment (n, H, D)."""
    best = values.argmax(dim=1)
    return plans[torch.arange(plans.shape[0], device=plans.device), best]


class MCSSPlanner:
    """A batched policy: observations (n, obs_dim) -> actions (n, act_dim), replanning every call."""

    def __init__(self, agent: Agent, normalizer: Normalizer, rebase_dims: tuple[int, ...] = (),
                 seed: int = 0, device: str = "cpu"):
        self.agent, self.norm, self.rebase_dims = agent, normalizer, tuple(rebase_dims)
        self.device = torch.device(device)
        self.norm.state_mean = self.norm.state_mean.to(self.device)
        self.norm.state_std = self.norm.state_std.to(self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        for model in (agent.planner_ema.model, agent.critic, agent.invdyn_ema.model):
            model.eval()

    @torch.no_grad()
    def plan(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The chosen normalized plan (n, H, D) and every candidate's value (n, N)."""
        cfg = self.agent.cfg.plan
        n, d = obs.shape
        first = self.norm.normalize(obs).repeat_interleave(cfg.candidates, dim=0)
        plans = self.agent.sde.sample(self.agent.planner_ema.model, first, self.agent.schedule.horizon,
                                      cfg.sampling_steps, cfg.temperature, self.generator)
        values = self.agent.critic(plans).view(n, cfg.candidates)
        return select_best(plans.view(n, cfg.candidates, -1, d), values), values

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        chosen, _ = self.plan(obs)
        target = self.norm.denormalize(chosen[:, 1])
        cond = inverse_dynamics_features(obs, target, self.norm.state_mean, self.norm.state_std, self.rebase_dims)
        inv = self.agent.cfg.invdyn
        return self.agent.ddpm.sample(self.agent.invdyn_ema.model, cond, self.agent.act_dim,
                                      inv.temperature, self.generator)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.device)
        return self.act(obs_t).cpu().numpy()
