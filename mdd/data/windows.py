"""Training windows: planned-state sequences at t + offsets, value targets and inverse dynamics pairs.

The flat step stream is cut into paths (DV's segmentation, see ``ValueSpec``). A window that
starts at step i of a path gathers the states at i + offsets, repeating the path's last state
past its end. Nothing is materialized per window: every sample is index arithmetic,
``min(i + offsets, last_index[i])``, on tensors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mdd.data.storage import Dataset
from mdd.errors import DatasetError
from mdd.schedule import Schedule


@dataclass(frozen=True)
class ValueSpec:
    """How a domain turns rewards into Monte-Carlo value targets.

    mode "goal" (Maze2D, AntMaze): a path ends at a goal-reaching step (reward >= 1), at an
    episode boundary, or after ``max_path_length`` steps; each step earns reward - 1, the steps
    past the end count as at the goal (0), discount 1.
    mode "episode" (Kitchen): a path is an episode (ends at terminals/timeouts); the value is the
    discounted return over ``max_path_length`` steps, the last reward repeating past the end.
    """

    mode: str
    discount: float = 1.0
    max_path_length: int = 1000


def path_bounds(ds: Dataset, spec: ValueSpec) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the paths the stream is cut into."""
    n = len(ds)
    ends = ds.terminals | ds.timeouts
    if spec.mode == "goal":
        ends = ends | (ds.rewards >= 1.0)
    elif spec.mode != "episode":
        raise DatasetError(f"unknown value mode {spec.mode!r}")
    ends = ends.copy()
    ends[-1] = True
    stops = np.flatnonzero(ends) + 1
    starts = np.concatenate([[0], stops[:-1]])
    if spec.mode == "goal":
        # Split every natural segment into chunks of at most max_path_length steps.
        lengths = stops - starts
        chunks = -(-lengths // spec.max_path_length)
        seg = np.repeat(np.arange(len(starts)), chunks)
        within = np.arange(len(seg)) - np.repeat(np.cumsum(chunks) - chunks, chunks)
        starts = starts[seg] + within * spec.max_path_length
        stops = np.minimum(starts + spec.max_path_length, stops[seg])
    assert stops[-1] == n
    return starts, stops


def monte_carlo_values(ds: Dataset, spec: ValueSpec, starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """Un-normalized value of every step."""
    rewards = ds.rewards.astype(np.float64)
    if spec.mode == "goal":
        rewards = rewards - 1.0
    values = np.empty(len(ds), dtype=np.float64)
    gamma = spec.discount
    for a, b in zip(starts, stops):
        r = rewards[a:b]
        length = b - a
        if gamma == 1.0:
            g = np.cumsum(r[::-1])[::-1]
            tail = 0.0 if spec.mode == "goal" else r[-1] * max(spec.max_path_length - length, 0)
            values[a:b] = g + tail
        else:
            w = gamma ** np.arange(length)
            g = np.cumsum((r * w)[::-1])[::-1] / w
            pad = max(spec.max_path_length - length, 0)
            tail = 0.0 if spec.mode == "goal" else r[-1] * (1 - gamma**pad) / (1 - gamma)
            values[a:b] = g + tail * gamma ** (length - np.arange(length))
    return values


class WindowDataset:
    """Tensors and index arithmetic for sampling planner, critic and inverse dynamics batches."""

    def __init__(self, ds: Dataset, schedule: Schedule, spec: ValueSpec,
                 rebase_dims: tuple[int, ...] = (), device: str = "cpu"):
        self.schedule = schedule
        self.spec = spec
        self.rebase_dims = tuple(rebase_dims)
        starts, stops = path_bounds(ds, spec)
        lengths = stops - starts
        self.num_paths = len(starts)
        last = np.repeat(stops - 1, lengths)
        values = monte_carlo_values(ds, spec, starts, stops)
        self.value_min, self.value_max = float(values.min()), float(values.max())
        scale = max(self.value_max - self.value_min, 1e-8)
        normalized = 2.0 * (values - self.value_min) / scale - 1.0

        obs = ds.observations.astype(np.float32)
        self.state_mean = obs.mean(0)
        self.state_std = obs.std(0) + 1e-6
        self.device = torch.device(device)
        t = lambda a, dt=torch.float32: torch.as_tensor(a, dtype=dt, device=self.device)
        self.obs = t(obs)
        self.actions = t(ds.actions)
        self.last_index = t(last, torch.long)
        self.values = t(normalized)
        self.offsets = t(schedule.offsets, torch.long)
        self.mean = t(self.state_mean)
        self.std = t(self.state_std)

    def __len__(self) -> int:
        return len(self.obs)

    def window_indices(self, starts: torch.Tensor) -> torch.Tensor:
        """(B, H) step indices of the planned states for window starts (B,)."""
        idx = starts[:, None] + self.offsets[None, :]
        return torch.minimum(idx, self.last_index[starts][:, None])

    def windows(self, starts: torch.Tensor) -> torch.Tensor:
        """(B, H, obs_dim) raw states."""
        return self.obs[self.window_indices(starts)]

    def normalize(self, states: torch.Tensor) -> torch.Tensor:
        return (states - self.mean) / self.std

    def denormalize(self, states: torch.Tensor) -> torch.Tensor:
        return states * self.std + self.mean

    def sample_starts(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        return torch.randint(len(self.obs), (batch,), generator=generator, device=self.device)

    def planner_batch(self, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalized windows (B, H, D) and their normalized values (B,)."""
        return self.normalize(self.windows(starts)), self.values[starts]

    def inverse_dynamics_batch(self, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Condition features from (s_t, s_{t+K_1}) and the action a_t."""
        nxt = torch.minimum(starts + self.schedule.first_jump, self.last_index[starts])
        cond = inverse_dynamics_features(self.obs[starts], self.obs[nxt], self.mean, self.std, self.rebase_dims)
        return cond, self.actions[starts]

    def normalizer_state(self) -> dict[str, torch.Tensor | float]:
        return {"state_mean": self.mean.cpu(), "state_std": self.std.cpu(),
                "value_min": self.value_min, "value_max": self.value_max}


def inverse_dynamics_features(s_t: torch.Tensor, s_next: torch.Tensor, mean: torch.Tensor,
                              std: torch.Tensor, rebase_dims: tuple[int, ...]) -> torch.Tensor:
    """Normalized (s_t, s_next); the rebase dims (maze xy) are taken relative to s_t's."""
    a = (s_t - mean) / std
    b = (s_next - mean) / std
    if rebase_dims:
        dims = list(rebase_dims)
        b = b.clone()
        b[..., dims] = (s_next[..., dims] - s_t[..., dims]) / std[dims]
        a = a.clone()
        a[..., dims] = 0.0
    return torch.cat([a, b], dim=-1)
