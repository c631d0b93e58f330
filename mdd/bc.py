"""Behaviour cloning: the floor every planner cell is read against.

An MLP from the task's state view (standardized) to the action, trained with MSE on the same
dataset as the planner and evaluated under the same protocol. ``BCTrainer`` has the planner
trainer's interface, so ``mdd.train.train`` drives both (checkpoints, resume, MLflow).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from mdd.config import Config
from mdd.data.storage import Dataset
from mdd.data.windows import Normalizer
from mdd.tasks.base import Task

METHOD = "bc"


class BCPolicyNet(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int, layers: int):
        super().__init__()
        dims = [obs_dim] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(dims, dims[1:]):
            blocks += [nn.Linear(a, b), nn.ReLU()]
        self.body = nn.Sequential(*blocks, nn.Linear(dims[-1], act_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.body(obs))  # every task's actions lie in [-1, 1]


def _normalizer(obs: torch.Tensor) -> Normalizer:
    return Normalizer(obs.mean(0), obs.std(0).clamp_min(1e-6), 0.0, 0.0)


class BCTrainer:
    method = METHOD

    def __init__(self, task: Task, schedule, cfg: Config, dataset: Dataset):
        cfg = cfg.on_device()
        self.task, self.schedule, self.cfg = task, None, cfg
        if cfg.train.threads > 0:
            torch.set_num_threads(cfg.train.threads)
        torch.manual_seed(cfg.train.seed)
        dev = cfg.train.device
        dataset = dataset.with_state(task.state_dims(cfg.data.state))
        self.obs = torch.as_tensor(np.asarray(dataset.observations), dtype=torch.float32, device=dev)
        self.actions = torch.as_tensor(np.asarray(dataset.actions), dtype=torch.float32, device=dev).clamp(-1, 1)
        self.normalizer = _normalizer(self.obs)
        self.obs = self.normalizer.normalize(self.obs)
        b = cfg.bc
        with torch.device(dev):
            self.net = BCPolicyNet(self.obs.shape[1], self.actions.shape[1], b.hidden, b.layers)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=b.lr)
        self.generator = torch.Generator(device=dev).manual_seed(cfg.train.seed)
        self.step = 0

    @property
    def total_steps(self) -> int:
        return self.cfg.bc.steps

    def train_step(self) -> dict[str, torch.Tensor]:
        idx = torch.randint(len(self.obs), (self.cfg.bc.batch_size,), generator=self.generator,
                            device=self.obs.device)
        loss = F.mse_loss(self.net(self.obs[idx]), self.actions[idx])
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        return {"loss/bc": loss.detach()}

    def lr(self) -> float:
        return self.opt.param_groups[0]["lr"]

    def parameter_counts(self) -> dict[str, int]:
        return {"params/bc": sum(p.numel() for p in self.net.parameters())}

    def state_dict(self, extra: dict) -> dict:
        return {"task": self.task.name, "schedule": "", "method": METHOD, "config": self.cfg.to_json(),
                "step": self.step, "policy": self.net.state_dict(),
                "normalizer": {k: (v.cpu() if torch.is_tensor(v) else v) for k, v in self.normalizer.state_dict().items()},
                "optim": self.opt.state_dict(), "rng": self.generator.get_state(), **extra}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["policy"])
        self.opt.load_state_dict(state["optim"])
        self.generator.set_state(state["rng"])
        self.step = int(state["step"])


class BCPolicy:
    """A batched policy (n, obs_dim) -> (n, act_dim) from a BC checkpoint."""

    def __init__(self, state: dict, cfg: Config, task: Task, device: str = "cpu"):
        self.state_dims = task.state_dims(cfg.data.state)
        norm = Normalizer.from_state(state["normalizer"])
        self.norm = Normalizer(norm.state_mean.to(device), norm.state_std.to(device), norm.value_min, norm.value_max)
        obs_dim = len(self.norm.state_mean)
        with torch.device(device):  # built where it runs, never on the default device first
            self.net = BCPolicyNet(obs_dim, task.act_dim, cfg.bc.hidden, cfg.bc.layers)
        self.net.load_state_dict(state["policy"])
        self.net.eval()
        self.device = device

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.device)
        if self.state_dims is not None:
            x = x[:, list(self.state_dims)]
        return self.net(self.norm.normalize(x)).cpu().numpy()

    def close(self) -> None:
        """Nothing to release (an eager network); the planner's ``close`` drops frozen graphs."""
