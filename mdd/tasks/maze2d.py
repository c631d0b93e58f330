"""Maze2D on gymnasium-robotics PointMaze (UMaze, Medium, Large), following D4RL's recipe.

Data: one continuing stream per maze. A waypoint expert (Q-iteration over the maze grid gives
the next cell; a PD controller drives the ball to it) chases random goal cells, with Gaussian
action noise, drawing a new goal on arrival. ``rewards`` are the evaluation task's sparse
reward (1 within 0.5 of the evaluation goal), so the value targets describe the task that is
evaluated; the stream's own goals are kept in ``infos/goal``.

Evaluation (D4RL Maze2D as DV scores it): a random start cell, the goal fixed at D4RL's goal
cell, 300/600/800 steps; the raw score counts every step from the first arrival at the goal
on. Normalized with this project's own references on the same protocol: a uniformly random
policy scores 0, the noise-free waypoint expert 100.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from mdd.data.storage import Dataset
from mdd.data.windows import ValueSpec
from mdd.tasks import register
from mdd.tasks.base import REFERENCE_SEED, Policy, ReferenceScores, Task, episode_seed, make_maze_env, robotics
from mdd.tasks.grid import MazeGrid

GOAL_RADIUS = 0.5
P_GAIN, D_GAIN = 10.0, 1.0
ACTION_NOISE = 0.5
GENERATOR_VERSION = "1"


def _maps():
    robotics()  # registers the PointMaze envs
    from gymnasium_robotics.envs.maze import maps

    return {"umaze": maps.U_MAZE, "medium": maps.MEDIUM_MAZE, "large": maps.LARGE_MAZE}


def pd_action(obs: np.ndarray, waypoint: np.ndarray) -> np.ndarray:
    return np.clip(P_GAIN * (waypoint - obs[:2]) - D_GAIN * obs[2:4], -1.0, 1.0)


@dataclass(frozen=True)
class Maze2DTask(Task):
    maze: str = "umaze"
    goal_cell: tuple[int, int] = (1, 1)
    env_id: str = "PointMaze_UMaze-v3"
    env_kwargs: dict = field(default_factory=dict)

    @property
    def generator_version(self) -> str:
        return GENERATOR_VERSION

    @property
    def grid(self) -> MazeGrid:
        return MazeGrid(_maps()[self.maze])

    def make_env(self, max_episode_steps: int | None = None) -> gym.Env:
        _maps()
        return make_maze_env(self.env_id, continuing_task=True, reset_target=False,
                             max_episode_steps=max_episode_steps or self.episode_steps, **self.env_kwargs)

    # -- data -----------------------------------------------------------------------------
    def generate_dataset(self, size: int, seed: int = 0, progress: bool = True) -> Dataset:
        grid = self.grid
        rng = np.random.default_rng(seed)
        env = self.make_env(max_episode_steps=size + 1)
        eval_goal = grid.cell_to_xy(self.goal_cell)
        obs = env.reset(seed=seed)[0]["observation"]

        def new_goal(current):
            cells = [c for c in grid.open_cells if c != current]
            cell = cells[rng.integers(len(cells))]
            return cell, grid.cell_to_xy(cell) + rng.uniform(-0.25, 0.25, 2) * grid.scaling

        goal_cell, goal_xy = new_goal(grid.xy_to_cell(obs[:2]))
        observations = np.empty((size, 4), np.float32)
        actions = np.empty((size, 2), np.float32)
        rewards = np.empty(size, np.float32)
        goals = np.empty((size, 2), np.float32)
        for t in tqdm(range(size), desc=f"generate {self.name}", disable=not progress, mininterval=1.0):
            act = pd_action(obs, grid.waypoint(obs[:2], goal_cell, goal_xy))
            act = np.clip(act + ACTION_NOISE * rng.standard_normal(2), -1.0, 1.0)
            observations[t], actions[t], goals[t] = obs, act, goal_xy
            obs = env.step(act)[0]["observation"]
            rewards[t] = float(np.linalg.norm(obs[:2] - eval_goal) <= GOAL_RADIUS)
            if np.linalg.norm(obs[:2] - goal_xy) <= GOAL_RADIUS:
                goal_cell, goal_xy = new_goal(goal_cell)
        env.close()
        timeouts = np.zeros(size, bool)
        timeouts[-1] = True
        ref = self.reference_scores()
        meta = {
            "task": self.name, "env_id": self.env_id,
            "env_kwargs": {"continuing_task": True, "reset_target": False, **self.env_kwargs},
            "seed": seed, "generator": "mdd.tasks.maze2d:waypoint-expert",
            "generator_version": GENERATOR_VERSION, "action_noise": ACTION_NOISE,
            "eval_goal_cell": list(self.goal_cell), "ref_min_score": ref.random, "ref_max_score": ref.expert,
        }
        return Dataset(observations, actions, rewards, np.zeros(size, bool), timeouts,
                       infos={"goal": goals}, meta=meta)

    # -- evaluation -----------------------------------------------------------------------
    def run_episodes(self, policy: Policy, episodes: int, seed: int = 0, num_envs: int = 1,
                     progress: bool = True, only_running: bool = True) -> np.ndarray:
        """Raw scores. An episode's score is fixed at its first arrival, so from then on neither
        its policy nor its environment runs (``only_running``; off for the reference policies,
        whose random draws would otherwise shift with the batch)."""
        grid = self.grid
        goal_xy = grid.cell_to_xy(self.goal_cell)
        scores = np.zeros(episodes)
        for ids, envs, bar in self.episode_batches(episodes, num_envs, self.make_env, progress):
            obs = np.stack([env.reset(seed=episode_seed(seed, i), options={"goal_cell": np.array(self.goal_cell)})[0]["observation"]
                            for env, i in zip(envs, ids)])
            arrival = np.full(len(ids), -1)
            for t in range(self.episode_steps):
                running = np.flatnonzero(arrival < 0) if only_running else np.arange(len(ids))
                actions = np.asarray(policy(obs[running]), dtype=np.float64)
                for k, a in zip(running, actions):
                    obs[k] = envs[k].step(a)[0]["observation"]
                reached = np.linalg.norm(obs[:, :2] - goal_xy, axis=1) <= GOAL_RADIUS
                arrival[(arrival < 0) & reached] = t
                bar.update(len(ids))
                if (arrival >= 0).all():  # every score is fixed at arrival: the rest cannot change it
                    bar.update(len(ids) * (self.episode_steps - 1 - t))
                    break
            scores[ids] = np.where(arrival >= 0, self.episode_steps - arrival, 0)
        return scores

    def expert_policy(self) -> Policy:
        grid, goal_xy = self.grid, self.grid.cell_to_xy(self.goal_cell)

        def act(obs: np.ndarray) -> np.ndarray:
            return np.stack([pd_action(o, grid.waypoint(o[:2], self.goal_cell, goal_xy)) for o in obs])

        return act

    def minari_rewards(self, observations, rewards: np.ndarray) -> np.ndarray:
        return self.grid.relabel_minari_rewards(observations, rewards, self.goal_cell, GOAL_RADIUS)

    def compute_reference_scores(self, episodes: int) -> ReferenceScores:
        rng = np.random.default_rng(12345)

        def random_policy(obs: np.ndarray) -> np.ndarray:
            return rng.uniform(-1.0, 1.0, (len(obs), self.act_dim))

        base = REFERENCE_SEED  # other starts than the evaluations' (and than the data's)
        expert = self.run_episodes(self.expert_policy(), episodes, seed=base, num_envs=episodes, progress=False,
                                   only_running=False)
        rand = self.run_episodes(random_policy, episodes, seed=base, num_envs=episodes, progress=False,
                                 only_running=False)
        return ReferenceScores(random=float(rand.mean()), expert=float(expert.mean()), episodes=episodes)


for _maze, _goal, _env, _steps in (
    ("umaze", (1, 1), "PointMaze_UMaze-v3", 300),
    ("medium", (6, 6), "PointMaze_Medium-v3", 600),
    ("large", (7, 9), "PointMaze_Large-v3", 800),
):
    register(Maze2DTask(
        name=f"maze2d-{_maze}", domain="maze2d", obs_dim=4, act_dim=2,
        horizon=32, dv_stride=15, episode_steps=_steps,
        # The stream is continuing, so a plan may reach past the evaluation episode (DV's
        # 15x31 spans 465 steps on the 300-step UMaze); the longest maze episode bounds it.
        max_span=800,
        value=ValueSpec(mode="goal", discount=1.0, max_path_length=_steps, policy_data="blocks"),
        default_dataset_size=1_000_000, rebase_dims=(0, 1),
        maze=_maze, goal_cell=_goal, env_id=_env,
    ))
