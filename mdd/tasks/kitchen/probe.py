"""Probes of a Kitchen run, one number each, for finding why a planner scores low (reports/kitchen.md).

    python -m mdd.tasks.kitchen.probe demonstrator --episodes 20
    python -m mdd.tasks.kitchen.probe oracle RUN --episodes 20 [--mlp-steps 5000]
    python -m mdd.tasks.kitchen.probe invdyn RUN --heldout FILE [--bc BC_RUN] [--mlp-steps 5000]
    python -m mdd.tasks.kitchen.probe zscores RUN --episodes 20
    python -m mdd.tasks.kitchen.probe pick RUN --candidates 50 --pick random

- ``demonstrator``: the noise-free scripted demonstrator in the evaluation's loop (the protocol's ceiling);
- ``oracle``: the run's inverse dynamics acting toward the state the demonstrator reaches K_1 steps
  ahead (``oracle.OraclePlanPolicy``), and with ``--mlp-steps`` a plain MLP inverse dynamics trained
  on the run's own pairs in the same loop;
- ``invdyn``: action errors on held-out demonstrations: the run's inverse dynamics (sampled, as it
  acts), the MLP's and BC's, beside the action variance, per action dimension too;
- ``zscores``: the planner's evaluation with every observation it met recorded: each planned
  dimension's std in the data and the largest |z| the normalizer gave it;
- ``pick``: the planner's closed loop with ``--candidates`` plans per decision, the critic's pick or
  (``--pick random``) a uniformly random one: what MCSS's selection adds.

Each prints one JSON object (``--out FILE`` also writes it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from mdd.data import loaders
from mdd.data.windows import WindowDataset, inverse_dynamics_features
from mdd.errors import MddError
from mdd.schedule import Schedule
from mdd.tasks import get_task
from mdd.tasks.kitchen import TARGETS
from mdd.tasks.kitchen.oracle import DemonstratorPolicy, OraclePlanPolicy


def _scores(task, policy, episodes: int, seed: int, num_envs: int) -> dict:
    start = time.perf_counter()
    raw = task.run_episodes(policy, episodes, seed=seed, num_envs=num_envs, progress=False)
    norm = np.asarray(task.reference_scores().normalize(raw), float)
    se = float(norm.std(ddof=1) / np.sqrt(len(norm))) if len(norm) > 1 else 0.0
    return {"score": float(norm.mean()), "se": se, "episodes": episodes, "seed": seed,
            "targets_done": [int(x) for x in raw], "seconds": round(time.perf_counter() - start, 1)}


def _run_parts(run_dir: Path, overrides: dict | None = None):
    from mdd.evaluate import load_planner

    planner, state = load_planner(run_dir, 0, {"plan.compile": False, **(overrides or {})})
    task = get_task(state["task"])
    return planner, state, task


def _run_windows(run_dir: Path, state: dict, planner, dataset: str | None = None) -> WindowDataset:
    task = get_task(state["task"])
    cfg = planner.agent.cfg
    if dataset is None:
        dataset = json.loads((run_dir / "run.json").read_text())["dataset"]
    data = loaders.load_dataset(dataset, task).with_state(task.state_dims(cfg.data.state))
    windows = WindowDataset(data, Schedule.parse(state["schedule"]), task.value, task.rebase_dims,
                            target=cfg.planner.target)
    # the run's own normalizer, not the held-out data's
    windows.mean, windows.std = planner.norm.state_mean, planner.norm.state_std
    return windows


class MLPInverseDynamics(nn.Module):
    """A plain regression inverse dynamics: normalized (s_t, s_{t+K_1}) -> a_t in [-1, 1]."""

    def __init__(self, cond_dim: int, act_dim: int, hidden: int = 256, layers: int = 3):
        super().__init__()
        dims = [cond_dim] + [hidden] * layers
        body = []
        for a, b in zip(dims, dims[1:]):
            body += [nn.Linear(a, b), nn.Mish()]
        self.net = nn.Sequential(*body, nn.Linear(hidden, act_dim), nn.Tanh())

    def forward(self, cond: torch.Tensor) -> torch.Tensor:
        return self.net(cond)


@torch.enable_grad()
def train_mlp_invdyn(windows: WindowDataset, act_dim: int, steps: int, seed: int = 0,
                     batch: int = 256, lr: float = 1e-3) -> MLPInverseDynamics:
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    net = MLPInverseDynamics(windows.obs.shape[1] * 2, act_dim)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        cond, actions = windows.inverse_dynamics_batch(windows.sample_policy_starts(batch, g))
        loss = nn.functional.mse_loss(net(cond), actions)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return net.eval()


def _state_view(task, planner, obs: np.ndarray) -> torch.Tensor:
    x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
    return x if planner.state_dims is None else x[:, planner.state_dims]


def demonstrator(task, episodes: int, seed: int, num_envs: int) -> dict:
    return {"probe": "demonstrator", "task": task.name, **_scores(task, DemonstratorPolicy(TARGETS), episodes, seed,
                                                                    num_envs)}


def oracle(run_dir: Path, episodes: int, seed: int, num_envs: int, mlp_steps: int = 0, mlp_batch: int = 256) -> dict:
    planner, state, task = _run_parts(run_dir)
    k = Schedule.parse(state["schedule"]).first_jump

    def diffusion(obs, target):
        return planner.actions_toward(_state_view(task, planner, obs), _state_view(task, planner, target)).numpy()

    out = {"probe": "oracle", "run": str(run_dir), "task": task.name, "schedule": state["schedule"],
           "step": int(state["step"]), "k": k,
           "diffusion_invdyn": _scores(task, OraclePlanPolicy(diffusion, k, TARGETS), episodes, seed, num_envs)}
    if mlp_steps:
        windows = _run_windows(run_dir, state, planner)
        net = train_mlp_invdyn(windows, task.act_dim, mlp_steps, batch=mlp_batch)
        norm = planner.norm

        @torch.no_grad()
        def mlp(obs, target):
            s, t = _state_view(task, planner, obs), _state_view(task, planner, target)
            return net(inverse_dynamics_features(s, t, norm.state_mean, norm.state_std, task.rebase_dims)).numpy()

        out["mlp_invdyn"] = {"steps": mlp_steps, "batch": mlp_batch, **_scores(task, OraclePlanPolicy(mlp, k, TARGETS), episodes, seed,
                                                           num_envs)}
    planner.close()
    return out


@torch.no_grad()
def invdyn_errors(run_dir: Path, heldout: str, bc_run: Path | None, mlp_steps: int, mlp_batch: int = 256,
                  samples: int = 4096) -> dict:
    planner, state, task = _run_parts(run_dir)
    held = _run_windows(run_dir, state, planner, heldout)
    g = torch.Generator().manual_seed(0)
    starts = held.sample_policy_starts(samples, g)
    nxt = torch.minimum(starts + held.schedule.first_jump, held.policy_last[starts])
    s_t, s_next, actions = held.obs[starts], held.obs[nxt], held.actions[starts]
    variance = ((actions - actions.mean(0)) ** 2).mean(0)

    def row(pred: torch.Tensor) -> dict:
        mse = ((pred - actions) ** 2).mean(0)
        return {"mse": float(mse.mean()), "explained": float(1 - mse.mean() / variance.mean()),
                "explained_per_dim": [round(float(1 - m / v), 3) for m, v in zip(mse, variance)]}

    out = {"probe": "invdyn", "run": str(run_dir), "heldout": heldout, "samples": samples,
           "action_variance": float(variance.mean()),
           "action_variance_per_dim": [round(float(v), 4) for v in variance],
           "diffusion_invdyn_sampled": row(planner.actions_toward(s_t, s_next))}
    if mlp_steps:
        net = train_mlp_invdyn(_run_windows(run_dir, state, planner), task.act_dim, mlp_steps, batch=mlp_batch)
        cond = inverse_dynamics_features(s_t, s_next, planner.norm.state_mean, planner.norm.state_std, task.rebase_dims)
        out["mlp_invdyn"] = {"steps": mlp_steps, "batch": mlp_batch, **row(net(cond))}
    if bc_run is not None:
        from mdd.evaluate import load_policy

        bc, _, bc_cfg = load_policy(bc_run)
        full = loaders.load_dataset(heldout, task)  # BC maps its own state view of the stored observation
        obs = full.observations[starts.numpy()]
        out["bc"] = row(torch.as_tensor(bc(obs), dtype=torch.float32))
    planner.close()
    return out


def zscores(run_dir: Path, episodes: int, seed: int, num_envs: int) -> dict:
    planner, state, task = _run_parts(run_dir)
    seen: list[np.ndarray] = []

    def recording(obs):
        seen.append(np.asarray(obs)[:, planner.state_dims] if planner.state_dims else np.asarray(obs))
        return planner(obs)

    score = _scores(task, recording, episodes, seed, num_envs)
    mean, std = planner.norm.state_mean.numpy(), planner.norm.state_std.numpy()
    z = np.abs((np.concatenate(seen) - mean) / std)
    dims = planner.state_dims or list(range(len(mean)))
    worst = np.argsort(-z.max(0))[:8]
    planner.close()
    return {"probe": "zscores", "run": str(run_dir), "task": task.name, **score,
            "data_std": {str(dims[i]): round(float(std[i]), 4) for i in range(len(dims))},
            "max_abs_z": {str(dims[i]): round(float(z[:, i].max()), 2) for i in range(len(dims))},
            "largest": [(int(dims[i]), round(float(z[:, i].max()), 2), round(float(std[i]), 4)) for i in worst],
            "share_of_steps_with_z_over_5": round(float((z.max(1) > 5).mean()), 4)}


def pick(run_dir: Path, episodes: int, seed: int, num_envs: int, candidates: int, how: str) -> dict:
    planner, state, task = _run_parts(run_dir, {"plan.candidates": candidates})
    critic = planner.critic
    if how == "random":
        draws = torch.Generator().manual_seed(seed)
        # every candidate an independent uniform value: the argmax is a uniformly random candidate
        planner.critic = lambda plans: torch.rand(plans.shape[0], generator=draws)
    try:
        score = _scores(task, planner, episodes, seed, num_envs)
    finally:
        planner.critic = critic  # close() reads the compiled networks
        planner.close()
    return {"probe": "pick", "run": str(run_dir), "task": task.name, "candidates": candidates, "pick": how,
            "step": int(state["step"]), **score}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mdd.tasks.kitchen.probe", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="probe", required=True)
    for name in ("demonstrator", "oracle", "invdyn", "zscores", "pick"):
        q = sub.add_parser(name)
        if name == "demonstrator":
            q.add_argument("--task", default="kitchen-partial")
        else:
            q.add_argument("run_dir", type=Path)
        if name == "invdyn":
            q.add_argument("--heldout", required=True, help="an HDF5 of demonstrations the run never saw")
            q.add_argument("--bc", type=Path, default=None, help="a BC run of the same task, for its error")
        else:
            q.add_argument("--episodes", type=int, default=20)
            q.add_argument("--seed", type=int, default=0)
            q.add_argument("--num-envs", type=int, default=10)
        if name in ("oracle", "invdyn"):
            q.add_argument("--mlp-steps", type=int, default=0, help="also a plain MLP inverse dynamics, trained this long")
            q.add_argument("--mlp-batch", type=int, default=256)
        if name == "pick":
            q.add_argument("--candidates", type=int, default=16, help="plans sampled per decision")
            q.add_argument("--pick", choices=("critic", "random"), default="critic",
                           help="which candidate acts: the critic's best, or a random one")
        q.add_argument("--threads", type=int, default=2, help="torch threads")
        q.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        if args.probe == "demonstrator":
            result = demonstrator(get_task(args.task), args.episodes, args.seed, args.num_envs)
        elif args.probe == "oracle":
            result = oracle(args.run_dir, args.episodes, args.seed, args.num_envs, args.mlp_steps, args.mlp_batch)
        elif args.probe == "invdyn":
            result = invdyn_errors(args.run_dir, args.heldout, args.bc, args.mlp_steps, args.mlp_batch)
        elif args.probe == "pick":
            if args.candidates < 1:
                raise MddError(f"--candidates {args.candidates}: at least 1")
            result = pick(args.run_dir, args.episodes, args.seed, args.num_envs, args.candidates, args.pick)
        else:
            result = zscores(args.run_dir, args.episodes, args.seed, args.num_envs)
    except MddError as exc:
        print(f"probe: error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(result)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
