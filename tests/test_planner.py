import numpy as np
import pytest
import torch

from mdd.agent import Agent
from mdd.data.windows import Normalizer
from mdd.config import resolve
from mdd.planner import MCSSPlanner, padded_size, select_best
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


def test_padded_sizes_are_the_largest_batch_and_its_halvings():
    assert [padded_size(n, 50) for n in (50, 26, 25, 14, 13, 8, 7, 5, 4, 3, 2, 1)] == [50, 50, 25, 25, 13, 13, 7,
                                                                                     7, 4, 4, 2, 1]
    assert [padded_size(n, 20) for n in (20, 11, 10, 6, 5, 3, 2, 1)] == [20, 20, 10, 10, 5, 3, 2, 1]
    assert padded_size(1, 1) == 1
    assert len({padded_size(n, 50) for n in range(1, 51)}) == 7  # compiled shapes for a whole evaluation


def test_a_smaller_batch_is_padded_to_its_halving_of_the_largest_and_answered_in_order():
    planner = MCSSPlanner(smoke_agent(), Normalizer(torch.zeros(3), torch.ones(3), -1.0, 0.0))
    planned, answered = [], []
    plan, actions_toward = planner.plan, planner.actions_toward
    planner.plan = lambda obs: (planned.append(obs.clone()), plan(obs))[1]
    planner.actions_toward = lambda obs, target: (answered.append(actions_toward(obs, target)), answered[-1])[1]
    rng = np.random.default_rng(0)
    planner(rng.normal(size=(8, 3)))
    last = rng.normal(size=(3, 3)).astype(np.float32)  # the episodes still running
    actions = planner(last)
    planner(rng.normal(size=(1, 3)))
    assert [tuple(o.shape) for o in planned] == [(8, 3), (4, 3), (1, 3)]
    # environment i is row i of the padded batch, and its answer is that row's action
    torch.testing.assert_close(planned[1][:3], torch.from_numpy(last), atol=0, rtol=0)
    torch.testing.assert_close(planned[1][3:], torch.from_numpy(last[:1]), atol=0, rtol=0)
    np.testing.assert_array_equal(actions, answered[1][:3].numpy())


def _plans(agent, **plan):
    """The chosen plans for fixed observations, with the agent's networks and these plan.* settings."""
    agent.cfg = resolve("smoke", overrides={"plan.candidates": 3, **{f"plan.{k}": v for k, v in plan.items()}})
    planner = MCSSPlanner(agent, Normalizer(torch.zeros(3), torch.ones(3), -1.0, 0.0), seed=0)
    chosen, values = planner.plan(torch.linspace(-1, 1, 6).view(2, 3))
    return planner, chosen, values


def test_planning_precision_and_solver_come_from_the_config():
    agent = Agent(resolve("smoke", overrides={"plan.candidates": 3}), Schedule.parse("2x4"), 3, 2)
    torch.manual_seed(0)
    with torch.no_grad():  # adaLN-Zero starts at eps = 0, where every solver gives the same plan
        for p in agent.planner_ema.model.parameters():
            p.normal_(0, 0.2)
    _, ddim, _ = _plans(agent, precision="fp32", solver="ddim")
    _, ddim_again, _ = _plans(agent, precision="fp32", solver="ddim")
    _, dpm, _ = _plans(agent, precision="fp32", solver="dpm++2m")
    planner, bf16, values = _plans(agent, precision="bf16", solver="dpm++2m")
    # fp32 plans are deterministic, so a difference below is the setting's (measured: 7.9 at
    # plans up to 530 for the solver; 1.7 for bf16 against fp32)
    torch.testing.assert_close(ddim_again, ddim, atol=0, rtol=0)
    assert (dpm - ddim).abs().max() > 1.0, "plan.solver=dpm++2m gave DDIM's plans"
    assert planner.dtype is torch.bfloat16 and 0 < (bf16 - dpm).abs().max() < 0.05 * dpm.abs().max(), \
        "plan.precision=bf16 not used (or not the same plans to bf16's precision)"
    assert bf16.dtype == torch.float32 and values.shape == (2, 3) and torch.isfinite(bf16).all()


def test_plan_freeze_decides_which_eval_graphs_fold_their_weights():
    """auto: frozen where GEMM autotuning is on (its templates need frozen weights), else weights as
    inputs, which the next planner of the same shapes reuses; on and off force it."""
    from mdd.planner import frozen_graphs

    cases = {("auto", True): True, ("auto", False): False, ("on", False): True, ("off", True): False}
    for (freeze, autotune), frozen in cases.items():
        cfg = resolve("smoke", overrides={"plan.freeze": freeze, "plan.autotune": autotune, "plan.compile": True})
        assert frozen_graphs(cfg.plan) is frozen, (freeze, autotune)
        agent = Agent(cfg, Schedule.parse("2x4"), 3, 2)
        planner = MCSSPlanner(agent, Normalizer(torch.zeros(3), torch.ones(3), -1.0, 0.0))
        nets = (planner.denoiser, planner.critic, planner.invdyn)
        assert all(bool(n.config.get("freezing")) is frozen for n in nets), (freeze, autotune)
        assert all(bool(n.config.get("max_autotune")) is (frozen and autotune) for n in nets), (freeze, autotune)


@pytest.mark.slow
@pytest.mark.parametrize("freeze", ["on", "off"])
def test_nine_evaluations_in_one_process_stay_compiled(freeze):
    """A sweep worker evaluates again and again. Frozen graphs are dropped when their evaluation
    closes (each holds its weights and counts against dynamo's recompile limit of 8, past which it
    decides eagerly); unfrozen ones are compiled once and reused. Either way every one of nine
    planners decides as the eager network does, and the recompile limit is never hit."""
    import logging

    class Records(logging.Handler):
        def __init__(self):
            super().__init__(logging.WARNING)
            self.messages = []

        def emit(self, record):
            self.messages.append(record.getMessage())

    records, dynamo_log = Records(), logging.getLogger("torch._dynamo")  # it does not propagate to the root
    dynamo_log.addHandler(records)
    obs = torch.linspace(-1, 1, 12).view(4, 3)
    try:
        for n in range(9):
            torch.manual_seed(n)
            agent = smoke_agent()
            with torch.no_grad():
                for p in agent.planner_ema.model.parameters():
                    p.normal_(0, 0.2)
            agent.cfg = resolve("smoke", overrides={"plan.candidates": 8, "plan.compile": True, "plan.freeze": freeze,
                                                    "plan.autotune": False, "plan.precision": "fp32"})
            norm = Normalizer(torch.zeros(3), torch.ones(3), -1.0, 0.0)
            compiled = MCSSPlanner(agent, norm, seed=n)
            assert compiled.denoiser.is_compiled and compiled.denoiser.frozen is (freeze == "on")
            agent.cfg = resolve("smoke", overrides={"plan.candidates": 8, "plan.compile": False, "plan.precision": "fp32"})
            eager = MCSSPlanner(agent, norm, seed=n)
            torch.testing.assert_close(compiled.act(obs), eager.act(obs), atol=1e-5, rtol=0)
            for net in (compiled.denoiser, compiled.critic, compiled.invdyn):  # each answered by its graph
                assert net.is_compiled and net.compiled_calls > 0, type(net.module).__name__
            compiled.close()
    finally:
        dynamo_log.removeHandler(records)
    assert not [m for m in records.messages if "recompile_limit" in m]


def test_a_planner_works_in_normalized_units_and_answers_in_state_units():
    """With a normalizer that is not the identity: the plan starts at the normalized observation,
    the critic ranks normalized plans, the first target comes back in state units, and the inverse
    dynamics is conditioned on both states normalized (maze xy rebased on the current state)."""
    agent = smoke_agent()
    agent.critic = NextStateCritic()
    mean, std = torch.tensor([1.0, -2.0, 3.0]), torch.tensor([2.0, 0.5, 4.0])
    planner = MCSSPlanner(agent, Normalizer(mean, std, -1.0, 0.0), rebase_dims=(0, 1), seed=0)
    obs = torch.randn(4, 3) * std + mean
    chosen, values = planner.plan(obs)
    torch.testing.assert_close(chosen[:, 0], (obs - mean) / std)
    torch.testing.assert_close(chosen[:, 1, 0], values.max(dim=1).values)
    planner.generator.manual_seed(0)
    target = planner.first_target(obs)
    torch.testing.assert_close(target, chosen[:, 1] * std + mean)
    seen = []
    sample = planner.agent.action_process.sample
    planner.agent.action_process.sample = lambda net, cond, *a: (seen.append(cond), sample(net, cond, *a))[1]
    planner.actions_toward(obs, target)
    (cond,) = seen
    expected_now = torch.cat([torch.zeros(4, 2), ((obs - mean) / std)[:, 2:]], dim=1)
    expected_next = torch.cat([(target - obs)[:, :2] / std[:2], ((target - mean) / std)[:, 2:]], dim=1)
    torch.testing.assert_close(cond, torch.cat([expected_now, expected_next], dim=1))
