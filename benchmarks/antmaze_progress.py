"""How far a trained planner's ant gets toward the AntMaze goal, for runs that score 0.

A success rate of 0 says nothing about how close a planner came; this replays an evaluation
(same seeds as mdd-eval's, so the same episodes) and reports, per episode, how many cells of
the maze grid's path from the start were still left at the end, whether the ant flipped over,
and how far it walked.

    python benchmarks/antmaze_progress.py runs/antmaze-medium-diverse/25x39 [--episodes 10]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from bench_core import cpu_name  # same folder: the machine named the same way
from mdd.evaluate import load_planner
from mdd.tasks import get_task
from mdd.tasks.antmaze import START_CELL
from mdd.tasks.antmaze.controller import FALLEN_Z


def progress(run_dir: str, episodes: int, seed: int = 0, threads: int = 1) -> dict:
    planner, state = load_planner(run_dir, seed=seed, overrides={"train.threads": threads})
    task = get_task(state["task"])
    grid, goal = task.grid, task.grid.cell_to_xy(task.goal_cell)

    def cells_left(xy) -> int:
        return len(grid.path(xy, task.goal_cell, goal)) - 1

    trace = []

    def policy(obs):
        trace.append(obs[:, :3].copy())  # torso x, y, height
        return planner(obs)

    success = task.run_episodes(policy, episodes, seed=seed, num_envs=episodes, progress=True)
    tr = np.stack(trace)  # (steps, episodes, 3)
    left = np.array([cells_left(xy) for xy in tr[-1, :, :2]])
    path_cells = cells_left(grid.cell_to_xy(START_CELL))
    walked = np.linalg.norm(np.diff(tr[:, :, :2], axis=0), axis=2).sum(0)
    return {"run": run_dir, "task": task.name, "schedule": state["schedule"], "step": int(state["step"]),
            "machine": cpu_name(), "episodes": episodes, "seed": seed,
            "success": success.tolist(), "path_cells": path_cells,
            "cells_left": left.tolist(), "mean_cells_covered": float(path_cells - left.mean()),
            "flipped": (tr[:, :, 2] < FALLEN_Z).any(0).tolist(), "mean_walked": float(walked.mean())}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print(json.dumps(progress(args.run_dir, args.episodes, args.seed)))


if __name__ == "__main__":
    main()
