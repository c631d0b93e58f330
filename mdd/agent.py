"""The three networks of a run, built from its config and schedule."""

from __future__ import annotations

import torch

from mdd.config import Config
from mdd.diffusion import DDPM, EMA, VPSDE, Regression
from mdd.models import DiTPlanner, HorizonCritic, InverseDynamicsMLP, InverseDynamicsRegressor
from mdd.schedule import Schedule


class Agent:
    def __init__(self, cfg: Config, schedule: Schedule, obs_dim: int, act_dim: int, device: str = "cpu"):
        self.cfg, self.schedule = cfg, schedule
        self.obs_dim, self.act_dim = obs_dim, act_dim
        p, c, i = cfg.planner, cfg.critic, cfg.invdyn
        with torch.device(device):  # every parameter and buffer is made where it runs
            offsets = torch.as_tensor(schedule.offsets)
            self.planner = DiTPlanner(obs_dim, offsets, p.d_model, p.depth, p.cond_dim, p.time_embedding)
            self.critic = HorizonCritic(obs_dim, offsets, c.d_model, c.depth, p.time_embedding)
            if i.kind == "regression":
                self.invdyn = InverseDynamicsRegressor(act_dim, 2 * obs_dim, i.hidden, i.layers)
            else:
                self.invdyn = InverseDynamicsMLP(act_dim, 2 * obs_dim, i.hidden, i.layers, i.emb_dim)
            self.planner_ema = EMA(self.planner, p.ema)
            self.invdyn_ema = EMA(self.invdyn, i.ema)
            self.sde = VPSDE()
            # how the inverse dynamics is trained and sampled (``invdyn.kind``)
            self.action_process = Regression() if i.kind == "regression" else DDPM(i.steps)

    def parameter_counts(self) -> dict[str, int]:
        count = lambda m: sum(x.numel() for x in m.parameters())
        return {"params/planner": count(self.planner), "params/critic": count(self.critic),
                "params/invdyn": count(self.invdyn)}

    def state_dict(self) -> dict:
        return {"planner": self.planner.state_dict(), "planner_ema": self.planner_ema.state_dict(),
                "critic": self.critic.state_dict(), "invdyn": self.invdyn.state_dict(),
                "invdyn_ema": self.invdyn_ema.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.planner.load_state_dict(state["planner"])
        self.planner_ema.load_state_dict(state["planner_ema"])
        self.critic.load_state_dict(state["critic"])
        self.invdyn.load_state_dict(state["invdyn"])
        self.invdyn_ema.load_state_dict(state["invdyn_ema"])
