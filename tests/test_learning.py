"""Training learns. Two checks that a defect on the path from data to action (the normalizer, the
planner's conditioning, the inverse dynamics' inputs) cannot pass:

- closed loop: a short maze2d-umaze run must beat the zero policy by a wide margin;
- conditioning: on a synthetic task whose future is a known function of the present (every state
  contracts toward the origin), the planner's first planned state must follow the observation it
  is given, and the inverse dynamics' action the pair of states it is given, each far closer to
  the truth than when it is handed another sample's observation.

At the quick budget the closed loop alone cannot see the planner's conditioning: maze2d-umaze scores
the same (51.7) whether the planner is conditioned on the real observation, the data's mean state,
the goal or the mirrored observation (10 episodes, AMD EPYC Zen 5), since its temperature-1 plans
all head the same way; the synthetic check measures the conditioning itself.
"""

import numpy as np
import pytest
import torch

from mdd.cli import train_main
from mdd.config import resolve
from mdd.data.storage import Dataset
from mdd.evaluate import load_planner
from mdd.planner import MCSSPlanner
from mdd.schedule import Schedule
from mdd.tasks import get_task
from mdd.train import Trainer

pytestmark = pytest.mark.slow

EPISODES = 10
# Measured at these settings (AMD EPYC Zen 5, bf16 autocast; 10 episodes at evaluation seed 0): the
# trained planner 51.7, the zero policy -10.1 (it never arrives).
MARGIN = 35.0


@pytest.fixture(scope="module")
def umaze_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("learning") / "umaze"
    code = train_main(["maze2d-umaze", "--profile", "quick", "--out", str(out), "--no-mlflow", "--quiet",
                       "--set", "train.compile=false", "--set", "train.seed=0"])
    assert code == 0
    return out


def _score(policy, task) -> float:
    raw = task.run_episodes(policy, EPISODES, seed=0, num_envs=EPISODES, progress=False)
    return float(np.mean(task.reference_scores().normalize(raw)))


@pytest.fixture(scope="module")
def scores(umaze_run):
    task = get_task("maze2d-umaze")
    planner, _ = load_planner(umaze_run, seed=0, overrides={"plan.compile": False})

    def zero(obs: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), task.act_dim))

    return {"trained": _score(planner, task), "zero": _score(zero, task)}


def test_a_short_training_beats_the_zero_policy_by_a_margin(scores):
    assert scores["trained"] >= scores["zero"] + MARGIN, scores


RATE, LENGTH = 0.9, 40  # the synthetic task: s_{t+1} = 0.9 s_t


def contraction(episodes: int, seed: int) -> Dataset:
    """Episodes of (position, velocity) in 2-D, each position shrinking by RATE a step from a random start
    at radius 0.5-1; the action is the step's velocity (x5); reward 1 within 0.03 of the origin."""
    rng = np.random.default_rng(seed)
    angle, radius = rng.uniform(0, 2 * np.pi, episodes), rng.uniform(0.5, 1.0, episodes)
    pos = np.stack([radius * np.cos(angle), radius * np.sin(angle)], 1)[:, None] * RATE ** np.arange(LENGTH)[:, None]
    vel = pos * (RATE - 1)
    timeouts = np.zeros((episodes, LENGTH), bool)
    timeouts[:, -1] = True
    return Dataset(observations=np.concatenate([pos, vel], -1).reshape(-1, 4).astype(np.float32),
                   actions=np.clip(vel.reshape(-1, 2) * 5, -1, 1).astype(np.float32),
                   rewards=(np.linalg.norm(pos, axis=-1) < 0.03).reshape(-1).astype(np.float32),
                   terminals=np.zeros(episodes * LENGTH, bool), timeouts=timeouts.reshape(-1))


@pytest.fixture(scope="module")
def contraction_planner():
    task = get_task("maze2d-umaze")  # its goal-reaching values and xy rebasing; the data are synthetic
    cfg = resolve("quick", overrides={"train.compile": False, "plan.compile": False, "train.threads": 1,
                                      "plan.candidates": 1, "plan.sampling_steps": 20, "plan.temperature": 0.0,
                                      # the diffusion inverse dynamics' sampled actions are still noise
                                      # at this budget (MSE 0.07 against the actions' variance 0.025;
                                      # reports/kitchen.md); the regression head shares its input path
                                      "invdyn.kind": "regression"})
    trainer = Trainer(task, Schedule.parse("2x31"), cfg, contraction(200, seed=0))
    for _ in range(cfg.train.steps):
        trainer.train_step()
    return MCSSPlanner(trainer.agent, trainer.normalizer, task.rebase_dims, seed=0)


@pytest.fixture(scope="module")
def held_out():
    steps = torch.as_tensor(contraction(64, seed=1).observations).view(64, LENGTH, 4)
    return steps[:, 5], steps[:, 7]  # s_t and the truth two steps on (the schedule's first jump)


def test_the_planner_plans_from_the_observation_it_is_given(contraction_planner, held_out):
    """Measured (AMD EPYC Zen 5): the first planned position 0.025 from the truth conditioned on s_t, 0.51
    conditioned on another sample's state (positions 0.35-0.9 from the origin, the true jump 0.08)."""
    obs, truth = held_out

    def error(cond):
        return float((contraction_planner.first_target(cond)[:, :2] - truth[:, :2]).norm(dim=-1).mean())

    right, wrong = error(obs), error(obs.roll(1, 0))
    assert right < 0.25 * wrong and right < 0.15, (right, wrong)


def test_the_inverse_dynamics_acts_on_the_states_it_is_given(contraction_planner, held_out):
    """Measured (AMD EPYC Zen 5): action MSE 5e-7 from (s_t, s_{t+2}), 0.052 from another sample's s_t,
    against 0.025 for the actions' variance."""
    obs, truth = held_out
    action = torch.clamp(obs[:, 2:] * 5, -1, 1)

    def error(s_t):
        return float(((contraction_planner.actions_toward(s_t, truth) - action) ** 2).mean())

    right, wrong = error(obs), error(obs.roll(1, 0))
    variance = float(((action - action.mean(0)) ** 2).mean())
    assert right < 0.05 * wrong and right < 0.05 * variance, (right, wrong, variance)
