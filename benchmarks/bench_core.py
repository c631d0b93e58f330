"""Speed of the core loop: one training iteration and one MCSS decision.

    python benchmarks/bench_core.py --profile paper --state-dim 4
    python benchmarks/bench_core.py --profile cpu --json out.json

Reports milliseconds with the machine named, and for the paper profile the ratio to DV's
reference implementation measured on this machine kind (../shared/REFERENCE.md: 629 ms per
iteration and 824 ms per 50-candidate decision at state dim 4, 702 / 861 ms at state dim 60).
Random data stands in for a dataset: speed does not depend on its content.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from mdd.config import parse_set_args, resolve
from mdd.data.storage import Dataset
from mdd.data.windows import ValueSpec
from mdd.planner import MCSSPlanner
from mdd.schedule import Schedule
from mdd.train import Trainer

DV_REFERENCE_MS = {4: {"iteration": 629, "decision": 824}, 60: {"iteration": 702, "decision": 861}}


class _BenchTask:
    """The few task attributes the trainer reads, without an environment."""

    name, domain = "bench", "bench"
    value = ValueSpec(mode="episode", discount=0.997, max_path_length=1000)
    rebase_dims: tuple[int, ...] = ()


def random_dataset(n: int, obs_dim: int, act_dim: int) -> Dataset:
    rng = np.random.default_rng(0)
    timeouts = np.zeros(n, bool)
    timeouts[999::1000] = True
    return Dataset(rng.normal(size=(n, obs_dim)).astype(np.float32),
                   rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                   rng.uniform(size=n).astype(np.float32), np.zeros(n, bool), timeouts)


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="paper")
    p.add_argument("--schedule", default="15x31")
    p.add_argument("--state-dim", type=int, default=4)
    p.add_argument("--act-dim", type=int, default=2)
    p.add_argument("--envs", type=int, default=1, help="environments per MCSS decision")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--json", default=None)
    args = p.parse_args()

    overrides = {"train.threads": 2, **parse_set_args(args.set)}
    cfg = resolve(args.profile, overrides=overrides)
    schedule = Schedule.parse(args.schedule)
    trainer = Trainer(_BenchTask(), schedule, cfg, random_dataset(20_000, args.state_dim, args.act_dim))
    iteration_ms = timed(trainer.train_step, args.repeats)
    planner = MCSSPlanner(trainer.agent, trainer.normalizer)
    obs = torch.randn(args.envs, args.state_dim)
    decision_ms = timed(lambda: planner.act(obs), args.repeats)

    device = torch.cuda.get_device_name() if cfg.train.device.startswith("cuda") else cpu_name()
    result = {"profile": args.profile, "schedule": str(schedule), "state_dim": args.state_dim,
              "batch_size": cfg.train.batch_size, "candidates": cfg.plan.candidates, "envs": args.envs,
              "iteration_ms": round(iteration_ms, 1), "decision_ms": round(decision_ms, 1),
              "device": device, "threads": torch.get_num_threads(), "torch": torch.__version__,
              "cpus": os.cpu_count()}
    ref = DV_REFERENCE_MS.get(args.state_dim)
    if args.profile == "paper" and args.envs == 1 and ref and not cfg.train.device.startswith("cuda"):
        result["iteration_vs_dv_reference"] = round(iteration_ms / ref["iteration"], 2)
        result["decision_vs_dv_reference"] = round(decision_ms / ref["decision"], 2)
    print(json.dumps(result, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
