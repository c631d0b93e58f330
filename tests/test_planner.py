import numpy as np
import torch

from mdd.agent import Agent
from mdd.data.windows import Normalizer
from mdd.config import resolve
from mdd.planner import MCSSPlanner, select_best
from mdd.schedule import Schedule


def test_select_best_takes_the_critics_argmax_per_environment():
    plans = torch.arange(2 * 3 * 2 * 1, dtype=torch.float32).view(2, 3, 2, 1)
    values = torch.tensor([[0.1, 0.9, 0.2], [0.5, -1.0, 0.7]])
    chosen = select_best(plans, values)
    assert torch.equal(chosen[0], plans[0, 1])
    assert torch.equal(chosen[1], plans[1, 2])


class NextStateCritic(torch.nn.Module):
    """Values a plan by the first coordinate of its second planned state."""

    def forward(self, plan):
        return plan[:, 1, 0]


def smoke_agent(obs_dim=3, act_dim=2, schedule="2x4"):
    cfg = resolve("smoke", overrides={"plan.candidates": 8})
    return Agent(cfg, Schedule.parse(schedule), obs_dim, act_dim)


def test_mcss_plans_are_batched_and_the_best_candidate_is_chosen():
    agent = smoke_agent()
    agent.critic = NextStateCritic()
    norm = Normalizer(torch.zeros(3), torch.ones(3), -1.0, 0.0)
    planner = MCSSPlanner(agent, norm, seed=0)
    obs = torch.randn(4, 3)
    chosen, values = planner.plan(obs)
    assert chosen.shape == (4, 5, 3) and values.shape == (4, 8)
    torch.testing.assert_close(chosen[:, 1, 0], values.max(dim=1).values)
    torch.testing.assert_close(chosen[:, 0], obs)  # the plan starts at the observation


def test_policy_returns_bounded_actions_for_every_environment():
    planner = MCSSPlanner(smoke_agent(), Normalizer(torch.zeros(3), torch.ones(3), -1.0, 0.0), rebase_dims=(0, 1))
    actions = planner(np.random.default_rng(0).normal(size=(5, 3)))
    assert actions.shape == (5, 2) and np.abs(actions).max() <= 1.0


def test_a_smaller_batch_is_padded_to_the_largest_seen_and_answered_in_order():
    planner = MCSSPlanner(smoke_agent(), Normalizer(torch.zeros(3), torch.ones(3), -1.0, 0.0))
    shapes = []
    plan = planner.plan
    planner.plan = lambda obs: (shapes.append(tuple(obs.shape)), plan(obs))[1]
    planner(np.zeros((4, 3)))
    actions = planner(np.zeros((2, 3)))  # the last, partial batch of an evaluation
    assert shapes == [(4, 3), (4, 3)] and actions.shape == (2, 2)


def test_planning_precision_and_solver_come_from_the_config():
    agent = Agent(resolve("smoke", overrides={"plan.precision": "bf16", "plan.solver": "dpm++2m",
                                              "plan.candidates": 3}), Schedule.parse("2x4"), 3, 2)
    planner = MCSSPlanner(agent, Normalizer(torch.zeros(3), torch.ones(3), -1.0, 0.0))
    assert planner.dtype is torch.bfloat16
    chosen, values = planner.plan(torch.randn(2, 3))
    assert chosen.dtype == torch.float32 and values.shape == (2, 3) and torch.isfinite(chosen).all()
