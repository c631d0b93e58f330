"""Monte-Carlo sampling with selection (MCSS): sample N plans, let the critic pick one, act on it."""

from __future__ import annotations

import numpy as np
import torch

from mdd import accel
from mdd.agent import Agent
from mdd.data.windows import Normalizer, inverse_dynamics_features


def frozen_graphs(cfg) -> bool:
    """Whether ``plan`` config ``cfg`` folds the weights into its CPU graphs (``plan.freeze``)."""
    return cfg.freeze == "on" or (cfg.freeze == "auto" and cfg.autotune)


def padded_size(n: int, largest: int) -> int:
    """The batch ``n`` environments are planned in: the smallest of ``largest``, ``ceil(largest/2)``,
    ``ceil(largest/4)``, ... that is at least ``n`` (at most twice the work, log2 shapes)."""
    size = largest
    while size > 1 and (half := -(-size // 2)) >= n:
        size = half
    return size


def select_best(plans: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """plans (n, N, H, D), values (n, N) -> the critic's argmax plan of each environment (n, H, D)."""
    best = values.argmax(dim=1)
    return plans[torch.arange(plans.shape[0], device=plans.device), best]


class MCSSPlanner:
    """A batched policy: observations (n, obs_dim) -> actions (n, act_dim), replanning every call.

    The networks run in ``plan.precision`` and, with ``plan.compile``, through torch.compile,
    with frozen weights where ``plan.freeze`` says (``frozen_graphs``). A batch is padded to the
    smallest of the largest batch seen so far and its halvings (``padded_size``) that holds it:
    an evaluation that plans only for its unfinished episodes shrinks its work with them, in a
    handful of compiled shapes (one per halving) instead of one per batch size.
    """

    def __init__(self, agent: Agent, normalizer: Normalizer, rebase_dims: tuple[int, ...] = (),
                 seed: int = 0, device: str = "cpu", state_dims: tuple[int, ...] | None = None):
        self.agent, self.rebase_dims = agent, tuple(rebase_dims)
        self.state_dims = None if state_dims is None else list(state_dims)  # the task's view of an observation
        self.device = torch.device(device)
        self.norm = normalizer.to(self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        cfg = agent.cfg.plan
        self.dtype = accel.compute_dtype(cfg.precision, self.device)
        accel.configure_backends(self.device, keep_memory=cfg.keep_freed_memory)
        nets = (agent.planner_ema.model, agent.critic, agent.invdyn_ema.model)
        for model in nets:
            model.eval()
        freeze = frozen_graphs(cfg)
        self.denoiser, self.critic, self.invdyn = (
            accel.Compiled(m, cfg.compile, self.device, inference=True, autotune=cfg.autotune and freeze,
                           gemm=cfg.gemm, freeze=freeze)
            for m in nets)
        self.batch = 0
        self.bounds = None
        if cfg.clip:
            self.bounds = self.norm.plan_bounds()
            if self.bounds is None:
                from mdd.errors import MddError

                raise MddError("plan.clip needs the data's range, which this checkpoint predates: train it again")

    @property
    def compiled(self) -> bool:
        """Whether every network has answered through its compiled graph (none fell back to eager)."""
        return all(net.is_compiled and net.compiled_calls > 0 for net in (self.denoiser, self.critic, self.invdyn))

    def close(self) -> None:
        """Drop this planner's frozen graphs from torch.compile's caches. Each holds these weights as
        constants, no later planner can use it, and every one counts against dynamo's recompile limit
        (8 per network): past it a long-lived process (a sweep worker) would decide eagerly, 1.5x
        slower at the quick profile. Unfrozen graphs stay, for the next planner of the same shapes."""
        if any(net.frozen for net in (self.denoiser, self.critic, self.invdyn)):
            torch.compiler.reset()

    @torch.no_grad()
    def plan(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The chosen normalized plan (n, H, D) and every candidate's value (n, N)."""
        cfg = self.agent.cfg.plan
        n, d = obs.shape
        first = self.norm.normalize(obs).repeat_interleave(cfg.candidates, dim=0)
        with accel.autocast(self.dtype, self.device):
            plans = self.agent.sde.sample(self.denoiser, first, self.agent.schedule.horizon,
                                          cfg.sampling_steps, cfg.temperature, self.generator, cfg.solver,
                                          self.bounds)
            values = self.critic(plans).float().view(n, cfg.candidates)
        return select_best(plans.view(n, cfg.candidates, -1, d), values), values

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        n = obs.shape[0]
        self.batch = max(self.batch, n)
        size = padded_size(n, self.batch)
        if n < size:
            obs = torch.cat([obs, obs[:1].expand(size - n, -1)])
        return self.actions_toward(obs, self.first_target(obs))[:n]

    @torch.no_grad()
    def first_target(self, obs: torch.Tensor) -> torch.Tensor:
        """The chosen plan's first planned state s_{t+K_1}, in state units."""
        chosen, _ = self.plan(obs)
        return self.norm.decode_plan(chosen[:, :2])[:, 1]

    @torch.no_grad()
    def actions_toward(self, obs: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The inverse dynamics' sampled actions from ``obs`` toward ``target`` (state units)."""
        cond = inverse_dynamics_features(obs, target, self.norm.state_mean, self.norm.state_std, self.rebase_dims)
        inv = self.agent.cfg.invdyn
        with accel.autocast(self.dtype, self.device):
            return self.agent.action_process.sample(self.invdyn, cond, self.agent.act_dim, inv.temperature,
                                          self.generator, inv.sampling_steps)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.device)
        if self.state_dims is not None:
            obs_t = obs_t[:, self.state_dims]
        return self.act(obs_t).cpu().numpy()
