"""What every task provides: its environment, data, evaluation protocol and reference scores."""

from __future__ import annotations

import json
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np
from tqdm.auto import tqdm

from mdd import atomic
from mdd.data.storage import Dataset
from mdd.data.windows import ValueSpec
from mdd.errors import ConfigError, DatasetError
from mdd.paths import data_dir
from mdd.schedule import Schedule


def robotics():
    """gymnasium_robotics with its environments registered, imported without the notice it prints
    to stderr on import (about Adroit reward changes; no Adroit env is used here)."""
    import contextlib
    import io
    import sys

    import gymnasium

    if "gymnasium_robotics" not in sys.modules:
        with contextlib.redirect_stderr(io.StringIO()):
            import gymnasium_robotics  # noqa: F401
    module = sys.modules["gymnasium_robotics"]
    gymnasium.register_envs(module)
    return module



def make_maze_env(env_id: str, **kwargs):
    """``gym.make(env_id, **kwargs)`` for a gymnasium-robotics maze (PointMaze, AntMaze), without
    the file it leaves behind: 1.4.2's mazes write their MuJoCo XML to the temp directory as
    ``ant_maze<time>.xml`` and never delete it (one per env: 50 per 50-episode evaluation). The
    model is loaded by the time ``make`` returns, so the file is removed then."""
    import gymnasium

    robotics()
    env = gymnasium.make(env_id, **kwargs)
    xml = getattr(env.unwrapped, "tmp_xml_file_path", None)
    if xml and os.path.basename(xml).startswith("ant_maze") and os.path.isfile(xml):
        try:
            os.remove(xml)
        except OSError:  # another process's, or already gone: only litter
            pass
    return env

# Environment seeds: data generation seeds its envs below 2**31 (Kitchen's demo i of seed s uses
# s * 1_000_003 + i, the mazes draw from [0, 2**31)); evaluation episodes start at
# EVAL_SEED_BASE, so no evaluation starts where a training demonstration started.
EVAL_SEED_BASE = 2**31
EPISODES_PER_SEED = 100_000
REFERENCE_SEED = 10_000  # the evaluation seed that reference-score episodes use


def episode_seed(seed: int, episode: int) -> int:
    """Environment seed of evaluation episode ``episode`` under evaluation seed ``seed``."""
    return EVAL_SEED_BASE + seed * EPISODES_PER_SEED + episode


# A policy maps a batch of observations (n, obs_dim) to actions (n, act_dim).
Policy = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ReferenceScores:
    """Raw scores that normalize to 0 (random policy) and 100 (expert)."""

    random: float
    expert: float
    episodes: int

    def normalize(self, raw: np.ndarray | float) -> np.ndarray | float:
        return 100.0 * (np.asarray(raw) - self.random) / (self.expert - self.random)


@dataclass(frozen=True)
class Task(ABC):
    name: str
    domain: str
    obs_dim: int
    act_dim: int
    horizon: int  # DV's H for the domain
    dv_stride: int  # DV's uniform jump for the domain
    episode_steps: int  # evaluation episode length
    max_span: int  # longest planning span a schedule may have
    value: ValueSpec
    default_dataset_size: int
    dataset_unit: str = "steps"  # what default_dataset_size counts (Kitchen: demonstrations)
    rebase_dims: tuple[int, ...] = ()
    paper_schedule: str | None = None  # the paper's MDD schedule for the domain, if it gives one
    benchmark: bool = True  # part of the domain's sweeps and tables (False: a dataset-only task)
    # Per-profile config overrides (e.g. {"paper": {"plan.candidates": 150}}).
    profile_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    # What the planner sees of a stored observation: named views (observation indices; None =
    # every dim), chosen by ``data.state`` ("" = ``default_state``). Stored data keep every dim.
    state_views: dict[str, tuple[int, ...] | None] = field(default_factory=lambda: {"full": None})
    default_state: str = "full"

    def state_dims(self, view: str = "") -> tuple[int, ...] | None:
        name = view or self.default_state
        if name not in self.state_views:
            raise ConfigError(f"task {self.name} has no state view {name!r}: use one of {', '.join(self.state_views)}")
        return self.state_views[name]

    def check_config(self, cfg) -> None:
        """Config values that only this task can judge (before any data is generated or loaded)."""
        self.state_dims(cfg.data.state)

    def state_dim(self, view: str = "") -> int:
        dims = self.state_dims(view)
        return self.obs_dim if dims is None else len(dims)

    @property
    def dv_schedule(self) -> Schedule:
        return Schedule.uniform(self.dv_stride, self.horizon)

    def validate_schedule(self, schedule: Schedule | str) -> Schedule:
        return Schedule.parse(schedule).validate(horizon=self.horizon, max_span=self.max_span)

    def overrides_for(self, profile: str) -> dict[str, Any]:
        return dict(self.profile_overrides.get(profile, {}))

    def check_trainable(self, ds: Dataset, schedule: Schedule) -> None:
        """Reject, naming the task, a dataset that ``schedule`` cannot be trained on."""
        from mdd.data.windows import path_bounds, policy_segments

        if ds.obs_dim != self.obs_dim:
            raise DatasetError(f"{self.name}: dataset observations have {ds.obs_dim} dims, the task has {self.obs_dim}")
        if len(ds) <= schedule.span:
            raise DatasetError(f"{self.name}: dataset has {len(ds)} steps, no more than the schedule's span "
                               f"{schedule.span}")
        try:
            path_bounds(ds, self.value)
            if len(policy_segments(ds, self.value, schedule.span)[0]) == 0:
                raise DatasetError("no steps to train the inverse dynamics on")
        except DatasetError as exc:
            raise DatasetError(f"{self.name}: {exc}") from None

    def minari_observations(self, observations) -> np.ndarray:
        """A Minari episode's observations (n + 1 rows; a dict for goal-conditioned envs) in this
        task's stored layout. By default the dict's "observation" entry."""
        from mdd.data.loaders import flat_observation

        return flat_observation(observations)

    def minari_rewards(self, observations, rewards: np.ndarray) -> np.ndarray:
        """One Minari episode's rewards (n,) in this task's convention; by default the file's."""
        return rewards

    @abstractmethod
    def generate_dataset(self, size: int, seed: int = 0, progress: bool = True) -> Dataset:
        """Make a D4RL-like dataset of ``size`` units (steps or episodes, as the domain counts)."""

    def episode_batches(self, episodes: int, num_envs: int, make_env: Callable[[], Any],
                        progress: bool = True) -> Iterator[tuple[list[int], list[Any], Any]]:
        """Episode indices in batches of ``num_envs``, a fresh env for each (closed afterwards),
        and one progress bar counting environment steps across all batches."""
        with tqdm(total=episodes * self.episode_steps, desc=f"evaluate {self.name}", unit="step",
                  disable=not progress, mininterval=1.0) as bar:
            for first in range(0, episodes, num_envs):
                ids = list(range(first, min(first + num_envs, episodes)))
                envs = [make_env() for _ in ids]
                try:
                    yield ids, envs, bar
                finally:
                    for env in envs:
                        env.close()

    @abstractmethod
    def run_episodes(self, policy: Policy, episodes: int, seed: int = 0, num_envs: int = 1,
                     progress: bool = True) -> np.ndarray:
        """Raw evaluation score of each episode under the task's protocol."""

    @abstractmethod
    def compute_reference_scores(self, episodes: int) -> ReferenceScores:
        """Random-policy and expert raw scores on this task's own protocol."""

    @property
    def generator_version(self) -> str:
        return "1"

    def reference_scores(self, episodes: int = 100) -> ReferenceScores:
        """Computed once per task and generator version, then cached in the data directory."""
        path = data_dir() / "reference_scores.json"
        key = f"{self.name}@{self.generator_version}/{episodes}/eval-seeds-2"
        cache = json.loads(path.read_text()) if path.exists() else {}
        if key not in cache:
            ref = self.compute_reference_scores(episodes)
            cache[key] = {"random": ref.random, "expert": ref.expert, "episodes": ref.episodes}
            atomic.write_json(path, cache, indent=1, sort_keys=True)  # workers may race here
        return ReferenceScores(**cache[key])
