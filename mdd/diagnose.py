"""Offline checks of a trained planner's two halves on its own data, for a run that scores low.

The policy is the inverse dynamics acting on the planner's first planned state, so a low score
has three usual causes, each measurable without an environment:

- the inverse dynamics does not map (s_t, s_{t+K_1}) to a_t: its sampled action's error given
  the data's true next state, beside the action variance (the error of always acting the mean);
- the planned first state misses: its distance to the data's s_{t+K_1}, beside the data's own
  first jump (a planner whose error is the size of the move plans mostly noise);
- consecutive plans disagree: replanning every step acts on the first planned move, so when the
  moves planned from s_t and s_{t+1} point different ways the agent dithers. The cosine between
  them, beside the data's own, says how much of the move survives replanning.

Distances are in the planner's state units (the task's state view, not normalized).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from mdd.data import loaders
from mdd.data.windows import WindowDataset
from mdd.errors import MddError
from mdd.planner import MCSSPlanner
from mdd.schedule import Schedule
from mdd.tasks import get_task


@dataclass
class Diagnosis:
    task: str
    schedule: str
    step: int
    samples: int
    invdyn_action_mse: float  # sampled a_t given the data's (s_t, s_{t+K_1})
    action_variance: float  # the same error for the mean action
    plan_first_error: float  # |planned s_{t+K_1} - data's s_{t+K_1}|, mean
    data_first_jump: float  # |s_{t+K_1} - s_t| in the data, mean
    plan_consistency: float  # cos(first planned move from s_t, from s_{t+1}), mean
    data_consistency: float  # the same cosine for the data's moves

    @property
    def invdyn_explained(self) -> float:
        """Share of the action variance the inverse dynamics explains (1 = exact, 0 = the mean action)."""
        return 1.0 - self.invdyn_action_mse / max(self.action_variance, 1e-12)

    @property
    def plan_error_ratio(self) -> float:
        return self.plan_first_error / max(self.data_first_jump, 1e-12)

    def to_markdown(self) -> str:
        rows = [
            ("inverse dynamics: action MSE given the true next state", f"{self.invdyn_action_mse:.4f}",
             f"action variance {self.action_variance:.4f} (explains {100 * self.invdyn_explained:.0f}%)"),
            ("planner: first planned state's error", f"{self.plan_first_error:.4f}",
             f"data's first jump {self.data_first_jump:.4f} (ratio {self.plan_error_ratio:.2f})"),
            ("planner: consecutive plans' cosine", f"{self.plan_consistency:.2f}",
             f"data's {self.data_consistency:.2f}"),
        ]
        head = (f"{self.task} {self.schedule}, step {self.step}, {self.samples} data states\n\n"
                "| check | run | reference |\n|---|---|---|\n")
        return head + "\n".join(f"| {a} | {b} | {c} |" for a, b, c in rows)

    def to_json(self) -> str:
        out = asdict(self)
        out.update(invdyn_explained=self.invdyn_explained, plan_error_ratio=self.plan_error_ratio)
        return json.dumps(out, indent=2)


@torch.no_grad()
def diagnose(planner: MCSSPlanner, windows: WindowDataset, samples: int = 128, seed: int = 0,
             task: str = "", step: int = 0) -> Diagnosis:
    """The three checks on ``samples`` data states drawn with ``seed`` (``task`` and ``step`` label the result)."""
    g = torch.Generator(device=windows.device).manual_seed(seed)
    jump = windows.schedule.first_jump

    policy = windows.sample_policy_starts(samples, g)
    cond_next = torch.minimum(policy + jump, windows.policy_last[policy])
    actions = windows.actions[policy]
    sampled = planner.actions_toward(windows.obs[policy], windows.obs[cond_next])
    invdyn_mse = float(F.mse_loss(sampled, actions))
    action_var = float(((actions - actions.mean(0)) ** 2).mean())

    # starts whose next step and both first jumps stay on the path
    starts = windows.sample_starts(4 * samples, g)
    starts = starts[windows.last_index[starts] >= starts + 1 + jump][:samples]
    if len(starts) == 0:
        raise MddError("no data window is long enough to diagnose the planner on")
    obs = windows.obs
    s0, s1 = obs[starts], obs[starts + 1]
    d0, d1 = obs[starts + jump] - s0, obs[starts + 1 + jump] - s1
    p0, p1 = planner.first_target(s0), planner.first_target(s1)
    return Diagnosis(
        task=task, schedule=str(windows.schedule), step=step, samples=len(starts),
        invdyn_action_mse=invdyn_mse, action_variance=action_var,
        plan_first_error=float((p0 - obs[starts + jump]).norm(dim=-1).mean()),
        data_first_jump=float(d0.norm(dim=-1).mean()),
        plan_consistency=float(F.cosine_similarity(p0 - s0, p1 - s1, dim=-1).mean()),
        data_consistency=float(F.cosine_similarity(d0, d1, dim=-1).mean()),
    )


def diagnose_run(run_dir: str | os.PathLike, dataset: str | None = None, samples: int = 128,
                 seed: int = 0, overrides: dict | None = None, device: str | None = None) -> Diagnosis:
    """Diagnose a planner run on its training data (``run.json``'s dataset) or on ``dataset``,
    with planning ``overrides`` (e.g. plan.temperature) as an evaluation would take them, on
    ``device`` (default: the device the run trained on)."""
    from mdd.evaluate import load_policy

    run_dir = Path(run_dir)
    planner, state, cfg = load_policy(run_dir, seed, {"plan.compile": False, **(overrides or {})}, device)
    if not isinstance(planner, MCSSPlanner):
        raise MddError(f"{run_dir} is a {state.get('method')} run: --diagnose checks a planner's halves")
    if dataset is None:
        info = run_dir / "run.json"
        dataset = json.loads(info.read_text()).get("dataset") if info.exists() else None
        if not dataset:
            raise MddError(f"{run_dir} does not name its dataset (run.json): pass --dataset")
    if not str(dataset).startswith(loaders.MINARI_PREFIX) and not Path(dataset).exists():
        raise MddError(f"dataset {dataset} not found: pass --dataset")
    task = get_task(state["task"])
    data = loaders.load_dataset(dataset, task).with_state(task.state_dims(cfg.data.state))
    windows = WindowDataset(data, Schedule.parse(state["schedule"]), task.value, task.rebase_dims,
                            target=cfg.planner.target,
                            device=str(planner.device))
    return diagnose(planner, windows, samples, seed, task.name, int(state["step"]))
