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


# A state dim that barely varies in the data (an object no demo touches, holding only sensor
# noise) would otherwise be divided by ~1e-6: the slightest nudge at evaluation time becomes a
# huge, out-of-distribution input. Dims that vary less than this are scaled as if they did.
MIN_STATE_STD = 1e-2


@dataclass
class Normalizer:
    """State standardization and the value range the critic's targets were scaled from."""

    state_mean: torch.Tensor
    state_std: torch.Tensor
    value_min: float
    value_max: float
    # per dim, the data's normalized range: what ``plan.clip`` keeps a plan's clean estimate inside
    # (None for checkpoints written before it was recorded)
    state_low: torch.Tensor | None = None
    state_high: torch.Tensor | None = None
    # ``planner.target=displacement``: token k > 0 of a plan is s_{t+o_k} - s_t standardized per
    # token and dim by these (H, D) stats (and bounded by plan_low/high); None: tokens are states
    plan_mean: torch.Tensor | None = None
    plan_std: torch.Tensor | None = None
    plan_low: torch.Tensor | None = None
    plan_high: torch.Tensor | None = None

    def normalize(self, states: torch.Tensor) -> torch.Tensor:
        return (states - self.state_mean) / self.state_std

    def denormalize(self, states: torch.Tensor) -> torch.Tensor:
        return states * self.state_std + self.state_mean

    def encode_plan(self, windows: torch.Tensor) -> torch.Tensor:
        """Raw state windows (B, H, D) in the planner's coordinates: standardized states, or token 0's
        standardized state followed by the standardized displacements from it."""
        if self.plan_std is None:
            return self.normalize(windows)
        out = (windows - windows[:, :1] - self.plan_mean) / self.plan_std
        out[:, 0] = self.normalize(windows[:, 0])
        return out

    def decode_plan(self, plans: torch.Tensor) -> torch.Tensor:
        """The planner's coordinates (B, H, D) back to states."""
        if self.plan_std is None:
            return self.denormalize(plans)
        first = self.denormalize(plans[:, 0])
        h = plans.shape[1]  # a plan's first h tokens decode alone
        out = first[:, None] + plans * self.plan_std[:h] + self.plan_mean[:h]
        out[:, 0] = first
        return out

    def plan_bounds(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Per token and dim (or per dim), the data's range in the planner's coordinates (None: unknown)."""
        if self.state_low is None:
            return None
        if self.plan_std is None:
            return self.state_low, self.state_high
        low, high = self.plan_low.clone(), self.plan_high.clone()
        low[0], high[0] = self.state_low, self.state_high
        return low, high

    def state_dict(self) -> dict:
        out = {"state_mean": self.state_mean, "state_std": self.state_std,
               "value_min": self.value_min, "value_max": self.value_max}
        for key in _OPTIONAL:
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out

    @classmethod
    def from_state(cls, state: dict) -> "Normalizer":
        optional = {k: state[k].float() for k in _OPTIONAL if k in state}
        return cls(state["state_mean"].float(), state["state_std"].float(),
                   float(state["value_min"]), float(state["value_max"]), **optional)

    def to(self, device) -> "Normalizer":
        moved = {k: getattr(self, k).to(device) for k in ("state_mean", "state_std", *_OPTIONAL)
                 if getattr(self, k) is not None}
        return Normalizer(value_min=self.value_min, value_max=self.value_max, **moved)


_OPTIONAL = ("state_low", "state_high", "plan_mean", "plan_std", "plan_low", "plan_high")
PLAN_TARGETS = ("state", "displacement")
STATS_WINDOWS = 100_000  # window starts the displacement statistics are estimated from (at most)


@dataclass(frozen=True)
class ValueSpec:
    """How a domain turns rewards into Monte-Carlo value targets.

    mode "goal" (Maze2D, AntMaze): a path starts at a step that is not a goal step (reward < 1)
    and ends at the first goal step after it (DV's segmentation), keeping at most its last
    ``max_path_length`` steps; the steps an agent dwells in the goal after arriving start no
    path, and steps that reach no goal before the next episode boundary belong to no path. Each
    step earns reward - 1, the steps past the end count as at the goal (0), discount 1.
    mode "episode" (Kitchen): a path is an episode (ends at terminals/timeouts); the value is the
    discounted return over ``max_path_length`` steps, the last reward repeating past the end.
    """

    mode: str
    discount: float = 1.0
    max_path_length: int = 1000
    # Which steps train the inverse dynamics (DV builds a separate policy dataset):
    # "paths": the planner's paths; "blocks": the whole stream cut into max_path_length blocks
    # (DV's Maze2D); "reached+failed-starts": each episode up to its first goal step, and for an
    # episode that never reaches the goal, the starts whose whole plan fits in it (DV's AntMaze).
    policy_data: str = "paths"


def path_bounds(ds: Dataset, spec: ValueSpec) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the paths that windows are drawn from."""
    if spec.mode not in ("goal", "episode"):
        raise DatasetError(f"unknown value mode {spec.mode!r}")
    goal = ds.rewards >= 1.0
    ends = ds.terminals | ds.timeouts
    if spec.mode == "goal":
        ends = ends | goal
    ends = ends.copy()
    ends[-1] = True
    stops = np.flatnonzero(ends) + 1
    starts = np.concatenate([[0], stops[:-1]])
    if spec.mode == "goal":
        # Every goal step ends a path, so a path that starts at a goal step is that one step: the
        # agent dwelling in the goal. DV starts paths only at steps outside the goal.
        keep = goal[stops - 1] & ~goal[starts]
        starts, stops = starts[keep], stops[keep]
        starts = np.maximum(starts, stops - spec.max_path_length)
        if len(starts) == 0:
            raise DatasetError("dataset never reaches the goal (no reward >= 1): no value targets can be built")
    return starts, stops


POLICY_DATA = ("paths", "blocks", "reached+failed-starts")


def policy_segments(ds: Dataset, spec: ValueSpec, span: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments that train the inverse dynamics: (starts, stops, start_limits), stops exclusive.

    A pair (s_t, s_{t+K_1}) takes t from [start, start_limit) and its second state from the
    same segment (the segment's last state repeats past its end).
    """
    if spec.policy_data not in POLICY_DATA:
        raise DatasetError(f"unknown policy data {spec.policy_data!r}: use one of {', '.join(POLICY_DATA)}")
    n = len(ds)
    if spec.policy_data == "paths":
        starts, stops = path_bounds(ds, spec)
        return starts, stops, stops
    if spec.policy_data == "blocks":
        starts = np.arange(0, n, spec.max_path_length)
        stops = np.minimum(starts + spec.max_path_length, n)
        return starts, stops, stops
    ends = (ds.terminals | ds.timeouts).copy()
    ends[-1] = True
    ep_stops = np.flatnonzero(ends) + 1
    ep_starts = np.concatenate([[0], ep_stops[:-1]])
    goal = ds.rewards >= 1.0
    starts, stops, limits = [], [], []
    for a, b in zip(ep_starts, ep_stops):
        reached = np.flatnonzero(goal[a:b])
        if len(reached):
            starts.append(a), stops.append(a + reached[0] + 1), limits.append(a + reached[0] + 1)
        elif b - a > span:
            starts.append(a), stops.append(b), limits.append(b - span)
    return np.asarray(starts, np.int64), np.asarray(stops, np.int64), np.asarray(limits, np.int64)


def monte_carlo_values(ds: Dataset, spec: ValueSpec, starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """Un-normalized value of every step on a path (0 elsewhere)."""
    rewards = ds.rewards.astype(np.float64)
    if spec.mode == "goal":
        rewards = rewards - 1.0
    values = np.zeros(len(ds), dtype=np.float64)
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
                 rebase_dims: tuple[int, ...] = (), device: str = "cpu", target: str = "state"):
        self.schedule = schedule
        self.spec = spec
        self.rebase_dims = tuple(rebase_dims)
        starts, stops = path_bounds(ds, spec)
        lengths = stops - starts
        self.num_paths = len(starts)
        valid = np.repeat(starts - np.cumsum(lengths) + lengths, lengths) + np.arange(lengths.sum())
        last = np.zeros(len(ds), dtype=np.int64)
        last[valid] = np.repeat(stops - 1, lengths)
        values = monte_carlo_values(ds, spec, starts, stops)
        self.value_min, self.value_max = float(values[valid].min()), float(values[valid].max())
        scale = max(self.value_max - self.value_min, 1e-8)
        on_path = np.zeros(len(ds), dtype=bool)
        on_path[valid] = True
        normalized = np.where(on_path, 2.0 * (values - self.value_min) / scale - 1.0, 0.0)

        obs = ds.observations.astype(np.float32)
        self.state_mean = obs.mean(0)
        self.state_std = np.maximum(obs.std(0), MIN_STATE_STD)
        self.device = torch.device(device)
        t = lambda a, dt=torch.float32: torch.as_tensor(a, dtype=dt, device=self.device)
        self.obs = t(obs)
        self.actions = t(ds.actions)
        self.last_index = t(last, torch.long)
        self.valid_starts = t(valid, torch.long)
        self.values = t(normalized)
        self.offsets = t(schedule.offsets, torch.long)
        p_starts, p_stops, p_limits = policy_segments(ds, spec, schedule.span)
        if len(p_starts) == 0:
            raise DatasetError("no steps to train the inverse dynamics on")
        policy_last = np.zeros(len(ds), dtype=np.int64)
        policy_steps = []
        for a, b, limit in zip(p_starts, p_stops, p_limits):
            policy_last[a:b] = b - 1
            policy_steps.append(np.arange(a, limit))
        self.policy_starts = t(np.concatenate(policy_steps), torch.long)
        self.policy_last = t(policy_last, torch.long)
        z = (obs - self.state_mean) / self.state_std
        plan_stats = {}
        if target == "displacement":
            plan_stats = _displacement_stats(obs, valid, last, np.asarray(schedule.offsets))
        elif target != "state":
            raise DatasetError(f"unknown planner target {target!r}: use one of {', '.join(PLAN_TARGETS)}")
        self.normalizer = Normalizer(t(self.state_mean), t(self.state_std), self.value_min, self.value_max,
                                     t(z.min(0)), t(z.max(0)), **{k: t(v) for k, v in plan_stats.items()})
        self.mean, self.std = self.normalizer.state_mean, self.normalizer.state_std

    def __len__(self) -> int:
        """Number of window starts (steps that lie on a path)."""
        return len(self.valid_starts)

    def window_indices(self, starts: torch.Tensor) -> torch.Tensor:
        """(B, H) step indices of the planned states for window starts (B,)."""
        idx = starts[:, None] + self.offsets[None, :]
        return torch.minimum(idx, self.last_index[starts][:, None])

    def windows(self, starts: torch.Tensor) -> torch.Tensor:
        """(B, H, obs_dim) raw states."""
        return self.obs[self.window_indices(starts)]

    def normalize(self, states: torch.Tensor) -> torch.Tensor:
        return self.normalizer.normalize(states)

    def denormalize(self, states: torch.Tensor) -> torch.Tensor:
        return self.normalizer.denormalize(states)

    def sample_starts(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        pick = torch.randint(len(self.valid_starts), (batch,), generator=generator, device=self.device)
        return self.valid_starts[pick]

    def planner_batch(self, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Windows (B, H, D) in the planner's coordinates and their normalized values (B,)."""
        return self.normalizer.encode_plan(self.windows(starts)), self.values[starts]

    def sample_policy_starts(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        """Steps t for inverse dynamics pairs, from the policy segments (``ValueSpec.policy_data``)."""
        pick = torch.randint(len(self.policy_starts), (batch,), generator=generator, device=self.device)
        return self.policy_starts[pick]

    def inverse_dynamics_batch(self, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Condition features from (s_t, s_{t+K_1}) and the action a_t, for policy steps t."""
        nxt = torch.minimum(starts + self.schedule.first_jump, self.policy_last[starts])
        cond = inverse_dynamics_features(self.obs[starts], self.obs[nxt], self.mean, self.std, self.rebase_dims)
        return cond, self.actions[starts]


def _displacement_stats(obs: np.ndarray, valid: np.ndarray, last: np.ndarray, offsets: np.ndarray) -> dict:
    """Per token and dim: mean, std (floored like the states') and range of s_{t+o_k} - s_t over
    window starts (at most STATS_WINDOWS of them, evenly spaced); token 0's rows are 0 and 1."""
    pick = valid[np.linspace(0, len(valid) - 1, min(len(valid), STATS_WINDOWS)).astype(np.int64)]
    idx = np.minimum(pick[:, None] + offsets[None, :], last[pick][:, None])
    disp = obs[idx] - obs[pick][:, None]
    mean = disp.mean(0)
    std = np.maximum(disp.std(0), MIN_STATE_STD * 0.1)
    z = (disp - mean) / std
    mean[0], std[0] = 0.0, 1.0
    return {"plan_mean": mean, "plan_std": std, "plan_low": z.min(0), "plan_high": z.max(0)}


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
