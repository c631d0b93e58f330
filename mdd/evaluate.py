"""Evaluate a trained run under its task's protocol and report normalized scores."""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from mdd import accel, atomic, checkpoint, device as devices, provenance, tracking
from mdd.agent import Agent
from mdd.data.windows import Normalizer
from mdd.config import Config
from mdd.planner import MCSSPlanner
from mdd.schedule import Schedule
from mdd.tasks import get_task
from mdd.tasks.base import episode_seed

EVAL_FILE = "eval.json"


@dataclass
class EvalResult:
    task: str
    schedule: str
    episodes: int
    normalized_mean: float
    normalized_se: float
    raw_mean: float
    raw_se: float
    ref_random: float
    ref_expert: float
    seconds: float
    seed: int
    step: int
    normalized: list[float]
    episode_seeds: list[int]  # first and last environment seed of the episodes (disjoint from the data's)
    method: str = "mdd"  # "mdd" (the planner, under ``schedule``) or "bc"
    recipe: int | None = None  # the evaluating code's computation version (the run's own may be older)
    precision: str = ""  # how the policy's networks computed here ("bf16", "fp32"); "" before it was recorded
    compiled: bool | None = None  # every planner network answered by its compiled graph (None: BC, or unknown)

    def summary(self) -> str:
        return (f"{self.task} {self.schedule or self.method}: normalized {self.normalized_mean:.1f} ± {self.normalized_se:.1f} "
                f"(raw {self.raw_mean:.1f} ± {self.raw_se:.1f}; {self.episodes} episodes, "
                f"step {self.step}, {self.seconds:.0f} s)")


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0


def _run_config(state: dict, overrides: dict | None) -> Config:
    """A checkpoint's config with ``overrides`` applied, torch's threads set from it."""
    cfg = Config.from_dict(json.loads(state["config"]))
    if overrides:
        from mdd.config import apply_overrides

        apply_overrides(cfg, overrides)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    return cfg


def _planner(state: dict, cfg: Config, seed: int, device: str) -> MCSSPlanner:
    task = get_task(state["task"])
    agent = Agent(cfg, Schedule.parse(state["schedule"]), task.state_dim(cfg.data.state), task.act_dim, device=device)
    agent.load_state_dict(state["agent"])
    return MCSSPlanner(agent, Normalizer.from_state(state["normalizer"]), task.rebase_dims, seed, device,
                       state_dims=task.state_dims(cfg.data.state))


def load_planner(run_dir: str | os.PathLike, seed: int = 0, overrides: dict | None = None,
                 device: str | None = None) -> tuple[MCSSPlanner, dict]:
    """The run's MCSS planner on ``device`` (default: the device the run trained on)."""
    state = checkpoint.load(Path(run_dir) / checkpoint.NAME)
    cfg = _run_config(state, overrides)
    return _planner(state, cfg, seed, devices.resolve(device or cfg.train.device)), state


def load_policy(run_dir: str | os.PathLike, seed: int = 0, overrides: dict | None = None,
                device: str | None = None) -> tuple[object, dict, Config]:
    """The run's batched policy (the MCSS planner, or a BC network), its checkpoint and config,
    on ``device`` (default: the device the run trained on, its config's ``train.device``)."""
    state = checkpoint.load(Path(run_dir) / checkpoint.NAME)
    cfg = _run_config(state, overrides)
    device = devices.resolve(device or cfg.train.device)
    if state.get("method", "mdd") == "bc":
        from mdd.bc import BCPolicy

        return BCPolicy(state, cfg, get_task(state["task"]), device), state, cfg
    return _planner(state, cfg, seed, device), state, cfg


def evaluate(run_dir: str | os.PathLike, episodes: int | None = None, seed: int = 0, num_envs: int | None = None,
             overrides: dict | None = None, progress: bool = True, track: bool = True,
             device: str | None = None, once: bool = False) -> EvalResult:
    """Evaluate the run in ``run_dir`` and log the result to its MLflow run; with ``once``, not when
    that run already holds an evaluation at this step (a sweep trial retried after it logged one)."""
    planner, state, cfg = load_policy(run_dir, seed, overrides, device)
    task = get_task(state["task"])
    episodes = episodes or cfg.eval.episodes
    ref = task.reference_scores()
    start = time.perf_counter()
    try:
        raw = task.run_episodes(planner, episodes, seed=seed, num_envs=num_envs or cfg.plan.num_envs,
                                progress=progress)
    finally:
        planner.close()
    normalized = np.asarray(ref.normalize(raw), dtype=float)
    result = EvalResult(
        task=task.name, schedule=state["schedule"], episodes=episodes,
        normalized_mean=float(normalized.mean()), normalized_se=_se(normalized),
        raw_mean=float(raw.mean()), raw_se=_se(raw), ref_random=ref.random, ref_expert=ref.expert,
        seconds=time.perf_counter() - start, seed=seed, step=int(state["step"]),
        normalized=[float(x) for x in normalized],
        episode_seeds=[episode_seed(seed, 0), episode_seed(seed, episodes - 1)],
        method=state.get("method", "mdd"), recipe=provenance.RECIPE,
        precision=accel.precision_name(getattr(planner, "dtype", None)),
        compiled=getattr(planner, "compiled", None),
    )
    path = atomic.write_json(Path(run_dir) / EVAL_FILE, asdict(result), indent=2)
    # one copy per evaluated step too: a learning curve's earlier points keep their episodes
    step_path = path.with_name(f"eval-step{result.step}.json")
    shutil.copyfile(path, step_path)
    run_id = state.get("mlflow_run_id")
    if track and run_id and once and tracking.Tracker(run_id).last_step("eval/normalized_mean") >= result.step:
        track = False
    if track and run_id:
        tracking.log_to_run(run_id, {"eval/normalized_mean": result.normalized_mean,
                                     "eval/normalized_se": result.normalized_se,
                                     "eval/raw_mean": result.raw_mean, "eval/episodes": episodes,
                                     "eval/seconds": result.seconds}, step=result.step,
                             artifacts=[str(path)])  # per-episode scores, for the report's bootstrap figures
        tracking.log_to_run(run_id, {}, step=result.step, artifacts=[str(step_path)], artifact_dir="evals")
    return result
