"""AntMaze medium and large, play and diverse, on gymnasium-robotics AntMaze (-v4 observations).

Data (D4RL's recipe): episodes of up to 1000 steps (one ends early if the ant flips over) in
which the ant chases goal cells; the maze grid's
Q-iteration (shared with Maze2D) gives the path of cell centers, and the SAC goal-reaching
controller (``controller.py``, weights committed) follows a point a short way ahead of the ant
on that path (pure pursuit), with Gaussian action noise. ``diverse``
starts and goals are random open cells; ``play`` starts and goals are hand-picked cells spread
over the maze. Observations are D4RL's 29 values: the torso's x, y, then the env's 27
(height, orientation, joint angles and all velocities). ``rewards`` are the evaluation goal's
sparse reward (within 0.5 of D4RL's goal cell), so value targets describe the evaluated task;
``infos/goal`` holds the goal being chased and ``infos/fell`` marks the step after which the ant
lay flipped over.

Evaluation (D4RL): start at cell (1, 1), goal at D4RL's goal cell (medium (6, 6), large
(7, 9)), 1000 steps, success once the torso comes within 0.5 of the goal; normalized score =
100 x success rate.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from mdd.data.storage import Dataset
from mdd.data.windows import ValueSpec
from mdd.errors import DatasetError, MddError
from mdd.tasks import register
from mdd.tasks.base import Policy, ReferenceScores, Task, episode_seed, make_maze_env, robotics
from mdd.tasks.grid import MazeGrid
from mdd.tasks.antmaze.controller import FALLEN_Z, Controller

GOAL_RADIUS = 0.5
EPISODE_STEPS = 1000
ACTION_NOISE = 0.2
SCALING = 4.0  # maze cell size of gymnasium-robotics' AntMaze (and D4RL's)
START_CELL = (1, 1)
GENERATOR_VERSION = "4"  # 4: a small dataset starts its episodes near the evaluation goal
# A dataset smaller than this (the smoke profile's) is too short for random walks to reach the
# evaluation goal, and a dataset that never reaches it trains no critic: its episodes start
# within NEAR_GOAL_CELLS grid moves of the goal cell and chase the evaluation goal first.
SMALL_DATASET = 30_000
NEAR_GOAL_CELLS = 3
# How far ahead on the path the controller's waypoint sits. Short: the ant keeps to the
# corridors' center lines and falls less (measured: 1.0 beat 1.5 and 2.0 on both mazes), at some
# cost in speed.
LOOKAHEAD = 1.0
PLAY_CELLS = {
    "medium": [(1, 1), (1, 5), (1, 6), (2, 6), (4, 1), (4, 5), (5, 4), (6, 1), (6, 6)],
    "large": [(1, 1), (1, 6), (1, 10), (3, 4), (3, 9), (5, 1), (5, 7), (7, 1), (7, 5), (7, 9)],
}


def _maps():
    robotics()  # registers the AntMaze envs
    from gymnasium_robotics.envs.maze import maps

    return {"medium": maps.MEDIUM_MAZE, "large": maps.LARGE_MAZE}


def observation(env) -> np.ndarray:
    """D4RL's 29-dim AntMaze state: torso x, y, then the env's 27 proprioceptive values."""
    data = env.unwrapped.ant_env.data
    return np.concatenate([data.qpos[:2], data.qpos[2:], data.qvel]).astype(np.float32)


@dataclass(frozen=True)
class AntMazeTask(Task):
    maze: str = "medium"
    style: str = "diverse"  # "diverse" or "play"
    goal_cell: tuple[int, int] = (6, 6)
    env_id: str = "AntMaze_Medium-v4"

    @property
    def generator_version(self) -> str:
        return GENERATOR_VERSION

    @property
    def grid(self) -> MazeGrid:
        return MazeGrid(_maps()[self.maze], scaling=SCALING)

    def make_env(self) -> gym.Env:
        _maps()
        with warnings.catch_warnings():  # -v4 is chosen on purpose: its 27-dim observation is D4RL's
            warnings.simplefilter("ignore", DeprecationWarning)
            return make_maze_env(self.env_id, continuing_task=True, reset_target=False,
                                 max_episode_steps=EPISODE_STEPS + 1)

    def _cells(self, grid: MazeGrid) -> list[tuple[int, int]]:
        if self.style == "play":
            return PLAY_CELLS[self.maze]
        if self.style == "diverse":
            return grid.open_cells
        raise MddError(f"unknown AntMaze dataset style {self.style!r}: choose play or diverse")

    def navigator(self, grid: MazeGrid, controller):
        """Waypoint expert: pure pursuit of the maze grid's path by the goal-reaching controller."""
        import torch

        torch.set_num_threads(1)  # one small MLP per step: threads only add overhead

        def act(obs: np.ndarray, goal_cell, goal_xy) -> np.ndarray:
            waypoints = np.stack([grid.carrot(o[:2], goal_cell, goal_xy, LOOKAHEAD) for o in obs])
            return controller(obs[:, 2:], obs[:, :2], waypoints)

        return act

    # -- data -----------------------------------------------------------------------------
    def generate_dataset(self, size: int, seed: int = 0, progress: bool = True) -> Dataset:
        grid = self.grid
        cells = self._cells(grid)
        rng = np.random.default_rng(seed)
        controller = Controller()
        nav = self.navigator(grid, controller)
        env = self.make_env()
        eval_goal = grid.cell_to_xy(self.goal_cell)
        obs_dim = self.obs_dim
        observations = np.empty((size, obs_dim), np.float32)
        actions = np.empty((size, self.act_dim), np.float32)
        rewards = np.empty(size, np.float32)
        goals = np.empty((size, 2), np.float32)
        timeouts = np.zeros(size, bool)
        fell = np.zeros(size, bool)

        def new_goal(avoid):
            choices = [c for c in cells if c != avoid]
            cell = choices[rng.integers(len(choices))]
            return cell, grid.cell_to_xy(cell) + rng.uniform(-0.25, 0.25, 2) * SCALING

        near_goal = size < SMALL_DATASET
        pool = cells
        if near_goal:
            moves = {c: len(grid.path(grid.cell_to_xy(c), self.goal_cell, eval_goal)) - 1 for c in grid.open_cells}
            pool = [c for c, n in moves.items() if 1 <= n <= NEAR_GOAL_CELLS]
        t = 0
        bar = tqdm(total=size, desc=f"generate {self.name}", unit="step", disable=not progress, mininterval=1.0)
        while t < size:
            start = pool[rng.integers(len(pool))]
            env.reset(seed=int(rng.integers(2**31)), options={"reset_cell": np.array(start),
                                                               "goal_cell": np.array(self.goal_cell)})
            obs = observation(env)
            goal_cell, goal_xy = (self.goal_cell, eval_goal) if near_goal else new_goal(start)
            for _ in range(min(EPISODE_STEPS, size - t)):
                act = nav(obs[None], goal_cell, goal_xy)[0]
                act = np.clip(act + ACTION_NOISE * rng.standard_normal(self.act_dim), -1.0, 1.0)
                observations[t], actions[t], goals[t] = obs, act, goal_xy
                env.step(act)
                obs = observation(env)
                rewards[t] = float(np.linalg.norm(obs[:2] - eval_goal) <= GOAL_RADIUS)
                if np.linalg.norm(obs[:2] - goal_xy) <= GOAL_RADIUS:
                    goal_cell, goal_xy = new_goal(goal_cell)
                t += 1
                bar.update(1)
                if obs[2] < FALLEN_Z:  # flipped over: it will not get up again, start a new episode
                    fell[t - 1] = True
                    break
            timeouts[t - 1] = True
        bar.close()
        env.close()
        meta = {
            "task": self.name, "env_id": self.env_id,
            "env_kwargs": {"continuing_task": True, "reset_target": False},
            "seed": seed, "generator": "mdd.tasks.antmaze:pure-pursuit+sac-controller", "lookahead": LOOKAHEAD,
            "controller_steps": int(controller.meta["steps"]),
            "generator_version": GENERATOR_VERSION, "action_noise": ACTION_NOISE, "style": self.style,
            "eval_goal_cell": list(self.goal_cell), "ref_min_score": 0.0, "ref_max_score": 1.0,
            "observation": "x, y, then the env's 27 (D4RL's 29)",
            "near_goal_starts": bool(near_goal),
        }
        return Dataset(observations, actions, rewards, np.zeros(size, bool), timeouts,
                       infos={"goal": goals, "fell": fell}, meta=meta)

    # -- evaluation -----------------------------------------------------------------------
    def run_episodes(self, policy: Policy, episodes: int, seed: int = 0, num_envs: int = 1,
                     progress: bool = True) -> np.ndarray:
        grid = self.grid
        goal_xy = grid.cell_to_xy(self.goal_cell)
        success = np.zeros(episodes)
        for ids, envs, bar in self.episode_batches(episodes, num_envs, self.make_env, progress):
            for env, i in zip(envs, ids):
                env.reset(seed=episode_seed(seed, i), options={"reset_cell": np.array(START_CELL),
                                                  "goal_cell": np.array(self.goal_cell)})
            obs = np.stack([observation(env) for env in envs])
            reached = np.zeros(len(ids), bool)
            for _ in range(self.episode_steps):
                running = np.flatnonzero(~reached)  # a success is final: only the rest are planned for
                actions = np.asarray(policy(obs[running]), dtype=np.float64)
                for k, a in zip(running, actions):
                    envs[k].step(a)
                    obs[k] = observation(envs[k])
                reached |= np.linalg.norm(obs[:, :2] - goal_xy, axis=1) <= GOAL_RADIUS
                bar.update(len(ids))
                if reached.all():
                    break
            success[ids] = reached
        return success

    def expert_policy(self) -> Policy:
        grid = self.grid
        nav = self.navigator(grid, Controller())
        goal_xy = grid.cell_to_xy(self.goal_cell)
        return lambda obs: nav(obs, self.goal_cell, goal_xy)

    def minari_observations(self, observations) -> np.ndarray:
        """Minari keeps the torso x, y in ``achieved_goal``: put them in front, as D4RL's 29 values."""
        if not isinstance(observations, dict) or not {"observation", "achieved_goal"} <= set(observations):
            raise DatasetError(f"{self.name}: a Minari AntMaze episode has dict observations with "
                               "'observation' and 'achieved_goal'")
        return np.concatenate([np.asarray(observations["achieved_goal"])[:, :2],
                               np.asarray(observations["observation"])], axis=1)

    def minari_rewards(self, observations, rewards: np.ndarray) -> np.ndarray:
        return self.grid.relabel_minari_rewards(observations, rewards, self.goal_cell, GOAL_RADIUS)

    def compute_reference_scores(self, episodes: int) -> ReferenceScores:
        # D4RL's AntMaze normalization: raw score is success (0 or 1), normalized = 100 x success rate.
        return ReferenceScores(random=0.0, expert=1.0, episodes=0)


for _maze, _goal, _env in (("medium", (6, 6), "AntMaze_Medium-v4"), ("large", (7, 9), "AntMaze_Large-v4")):
    for _style in ("play", "diverse"):
        register(AntMazeTask(
            name=f"antmaze-{_maze}-{_style}", domain="antmaze", obs_dim=29, act_dim=8,
            horizon=40, dv_stride=25, episode_steps=EPISODE_STEPS, max_span=EPISODE_STEPS,
            value=ValueSpec(mode="goal", discount=1.0, max_path_length=EPISODE_STEPS,
                            policy_data="reached+failed-starts"),
            default_dataset_size=1_000_000, rebase_dims=(0, 1),
            profile_overrides={"paper": {"planner.depth": 8}, "smoke": {"data.size": 3000}},
            maze=_maze, style=_style, goal_cell=_goal, env_id=_env,
        ))
