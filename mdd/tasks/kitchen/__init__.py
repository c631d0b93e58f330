"""Franka Kitchen (kitchen-partial, kitchen-mixed; kitchen-complete for data) on FrankaKitchen-v1.

Data: D4RL's Kitchen demos are human teleoperation and cannot be had here, so a scripted
demonstrator (``expert.py``) stands in. Every demonstration executes a sequence of subtasks
in the kitchen's canonical order and ends when its script is done or after 280 steps:
    complete  microwave -> kettle -> light switch -> slide cabinet, every demo;
    partial   half the demos do those four targets, the others four subtasks that are not
              exactly the targets;
    mixed     four subtasks with one to three of the targets, never all four.
The full 59-dim observation is stored (robot joints and velocities, every object joint).
``rewards`` count the evaluation targets completed so far in the demo (0..4, as in D4RL);
``infos/completed`` (N, 7) flags every subtask completed so far, ``infos/subtask`` the index
(into ``SUBTASKS``) of the subtask being executed.

Evaluation (D4RL): FrankaKitchen-v1 with the four targets, 280 steps, 25 points per target
completed (the env's own completion test), so random = 0 and expert = 4 targets = 100.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from mdd.data.storage import Dataset
from mdd.data.windows import ValueSpec
from mdd.errors import MddError
from mdd.tasks import register
from mdd.tasks.base import Policy, ReferenceScores, Task, episode_seed, robotics
from mdd.tasks.kitchen.expert import SUBTASKS, ScriptedExpert

ENV_ID = "FrankaKitchen-v1"
EPISODE_STEPS = 280
OBS_DIM = 59
TARGETS = ("microwave", "kettle", "light switch", "slide cabinet")
COMPOSITIONS = ("complete", "partial", "mixed")
# Later subtasks are approached from where earlier ones leave the arm; this order keeps the
# open doors out of the way (the hinge door swings toward the robot, so it comes last).
CANONICAL_ORDER = ("microwave", "kettle", "bottom burner", "top burner", "light switch",
                   "slide cabinet", "hinge cabinet")
SUBTASKS_PER_DEMO = 4
ACTION_NOISE = 0.1
GENERATOR_VERSION = "1"


def make_env(tasks: tuple[str, ...] = TARGETS, **kwargs) -> gym.Env:
    robotics()
    unknown = [t for t in tasks if t not in SUBTASKS]
    if unknown:
        raise MddError(f"unknown kitchen subtask {unknown[0]!r}: choose from {', '.join(SUBTASKS)}")
    return gym.make(ENV_ID, tasks_to_complete=list(tasks), max_episode_steps=EPISODE_STEPS, **kwargs)


def in_order(subtasks) -> list[str]:
    return sorted(subtasks, key=CANONICAL_ORDER.index)


def demo_sequence(composition: str, rng: np.random.Generator) -> list[str]:
    """The subtasks one demonstration performs, under a D4RL-like composition."""
    if composition not in COMPOSITIONS:
        raise MddError(f"unknown kitchen composition {composition!r}: choose one of {', '.join(COMPOSITIONS)}")
    if composition == "complete" or (composition == "partial" and rng.random() < 0.5):
        return list(TARGETS)
    while True:
        pick = set(rng.choice(SUBTASKS, SUBTASKS_PER_DEMO, replace=False).tolist())
        hits = len(pick & set(TARGETS))
        if composition == "partial" and pick != set(TARGETS):
            return in_order(pick)
        if composition == "mixed" and 1 <= hits < len(TARGETS):
            return in_order(pick)


def run_demo(env: gym.Env, sequence: list[str], seed: int, rng: np.random.Generator,
             action_noise: float = ACTION_NOISE) -> dict[str, np.ndarray]:
    """One scripted demonstration; per-step arrays (obs before the step, action, results after)."""
    obs = env.reset(seed=seed)[0]["observation"]
    expert = ScriptedExpert(env, sequence, rng, action_noise=action_noise)
    rows: dict[str, list] = {"observations": [], "actions": [], "rewards": [], "completed": [], "subtask": []}
    done: set[str] = set()
    for _ in range(EPISODE_STEPS):
        step = expert.subtask
        act = expert.act()
        if act is None:
            break
        current = SUBTASKS.index(sequence[step]) if step < len(sequence) else -1
        rows["observations"].append(obs.copy())
        rows["actions"].append(act)
        out, _, _, _, info = env.step(act)
        obs = out["observation"]
        done.update(info["episode_task_completions"])
        rows["rewards"].append(len(done & set(TARGETS)))
        rows["completed"].append([s in done for s in SUBTASKS])
        rows["subtask"].append(current)
    return {k: np.asarray(v) for k, v in rows.items()}


@dataclass(frozen=True)
class KitchenTask(Task):
    composition: str = "partial"

    @property
    def generator_version(self) -> str:
        return GENERATOR_VERSION

    # -- data -----------------------------------------------------------------------------
    def generate_dataset(self, size: int, seed: int = 0, progress: bool = True) -> Dataset:
        env = make_env(tuple(SUBTASKS), terminate_on_tasks_completed=False)
        demos = []
        for i in tqdm(range(size), desc=f"generate {self.name}", unit="demo", disable=not progress, mininterval=1.0):
            rng = np.random.default_rng([seed, i])
            demos.append(run_demo(env, demo_sequence(self.composition, rng), seed=seed * 1_000_003 + i, rng=rng))
        env.close()
        lengths = np.array([len(d["actions"]) for d in demos])
        cat = {k: np.concatenate([d[k] for d in demos]) for k in demos[0]}
        timeouts = np.zeros(lengths.sum(), bool)
        timeouts[np.cumsum(lengths) - 1] = True
        ref = self.reference_scores()
        solved = np.array([d["rewards"][-1] for d in demos])
        meta = {
            "task": self.name, "env_id": ENV_ID, "env_kwargs": {"tasks_to_complete": list(TARGETS)},
            "seed": seed, "generator": "mdd.tasks.kitchen:scripted-expert",
            "generator_version": GENERATOR_VERSION, "composition": self.composition,
            "action_noise": ACTION_NOISE, "demos": int(size), "subtasks": list(SUBTASKS),
            "targets": list(TARGETS), "demos_with_all_targets": int((solved == len(TARGETS)).sum()),
            "ref_min_score": ref.random, "ref_max_score": ref.expert,
        }
        return Dataset(cat["observations"].astype(np.float32), cat["actions"].astype(np.float32),
                       cat["rewards"].astype(np.float32), np.zeros(len(timeouts), bool), timeouts,
                       infos={"completed": cat["completed"], "subtask": cat["subtask"].astype(np.int8)},
                       meta=meta)

    # -- evaluation -----------------------------------------------------------------------
    def run_episodes(self, policy: Policy, episodes: int, seed: int = 0, num_envs: int = 1,
                     progress: bool = True) -> np.ndarray:
        scores = np.zeros(episodes)
        for ids, envs, bar in self.episode_batches(episodes, num_envs, make_env, progress):
            obs = np.stack([env.reset(seed=episode_seed(seed, i))[0]["observation"] for env, i in zip(envs, ids)])
            if hasattr(policy, "start"):  # an oracle (oracle.py) that looks into the environments
                policy.start(envs)
            active = np.ones(len(ids), bool)
            done: list[set[str]] = [set() for _ in ids]
            for _ in range(self.episode_steps):
                actions = np.asarray(policy(obs), dtype=np.float64)
                for k in np.flatnonzero(active):
                    out, _, terminated, truncated, info = envs[k].step(actions[k])
                    obs[k] = out["observation"]
                    done[k].update(info["episode_task_completions"])
                    active[k] = not (terminated or truncated)
                bar.update(len(ids))
                if not active.any():
                    break
            scores[ids] = [len(d & set(TARGETS)) for d in done]
        return scores

    def minari_rewards(self, observations, rewards: np.ndarray) -> np.ndarray:
        """The evaluation targets completed so far (D4RL's and the generated data's reward), by the
        env's own test on the recorded goals: a target is done from the first step after which its
        achieved goal lies within BONUS_THRESH of the desired one. Minari's files hold
        FrankaKitchen's own reward instead (the tasks completed at that step)."""
        achieved, desired = (observations.get(k) if isinstance(observations, dict) else None
                             for k in ("achieved_goal", "desired_goal"))
        if not isinstance(achieved, dict) or not isinstance(desired, dict):
            return np.cumsum(rewards)  # per-step completions of the env's tasks, counted so far
        robotics()
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH

        done = np.zeros(len(rewards))
        for target in TARGETS:
            if target in achieved and target in desired:
                gap = np.linalg.norm(np.asarray(achieved[target])[1:] - np.asarray(desired[target])[1:], axis=1)
                done += np.maximum.accumulate(gap < BONUS_THRESH)
        return done

    def compute_reference_scores(self, episodes: int) -> ReferenceScores:
        # D4RL's Kitchen normalization: no target done = 0, all four targets = 100.
        return ReferenceScores(random=0.0, expert=float(len(TARGETS)), episodes=0)


_COMMON = dict(
    domain="kitchen", obs_dim=OBS_DIM, act_dim=9, horizon=32, dv_stride=4,
    episode_steps=EPISODE_STEPS, max_span=EPISODE_STEPS,
    value=ValueSpec(mode="episode", discount=0.997, max_path_length=EPISODE_STEPS),
    default_dataset_size=400, dataset_unit="demos", paper_schedule="4x10,6x21",
    # DV plans over D4RL's Kitchen observation: 9 robot and 21 object joint positions (its 30 goal
    # values are constant and normalize to zero). FrankaKitchen-v1's 59 values also hold 29
    # velocities (robot 9..17, objects 39..58): "full" keeps them.
    state_views={"positions": tuple(range(0, 9)) + tuple(range(18, 39)), "full": None},
    default_state="positions",
    profile_overrides={
        "paper": {"plan.candidates": 150},
        # 50,000 steps: where DV's 4x31 learns kitchen-partial at the cpu networks, 3 seeds 62.1
        # [53.8, 67.5] against BC's 59.6. A run of 30,000 steps does not (a sweep's DV trial 15.0:
        # its learning rate decays to 0 by then; the 67.5 at step 30,000 was a 50,000-step run's).
        "cpu": {"data.size": 200, "train.steps": 50000},
        "smoke": {"data.size": 4},
    },
)
for _composition in COMPOSITIONS:
    register(KitchenTask(name=f"kitchen-{_composition}", composition=_composition,
                         benchmark=_composition != "complete", **_COMMON))
