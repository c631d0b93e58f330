"""Memory of training: resident set size over the steps of a run, to show it stays flat.

    python benchmarks/bench_memory.py                        # cpu profile, state dim 60, 2,000 steps
    python benchmarks/bench_memory.py --profile paper --steps 500 --figure rss.png

Trains on random data of the benchmark configs (bench_core.py) and reads the process's RSS
(/proc/self/status) every ``--every`` steps. Reports the peak, the RSS after warm-up (the
first ``--warmup`` steps compile the graphs and fill the allocator's caches) and at the end, and
the growth per 1,000 steps fitted after warm-up: a leak shows there as a steady climb. Output: a
Markdown table, with ``--json`` the samples, with ``--figure`` a plot of RSS against steps.
"""

from __future__ import annotations

import argparse
import json
import resource
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from bench_core import CONFIGS, build, cpu_name
from mdd.config import parse_set_args


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="cpu")
    p.add_argument("--state-dim", type=int, default=60, choices=sorted(CONFIGS))
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--every", type=int, default=50)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--json", default=None)
    p.add_argument("--figure", default=None)
    args = p.parse_args()
    if not 0 < args.warmup < args.steps:
        p.error("--warmup must lie between 0 and --steps")

    torch.set_num_threads(args.threads)
    _, act_dim, schedule = CONFIGS[args.state_dim]
    overrides = {"train.threads": args.threads, "train.steps": args.steps, **parse_set_args(args.set)}
    trainer, _ = build(args.profile, overrides, args.state_dim, act_dim, schedule)
    samples = [(0, rss_mb())]
    for step in tqdm(range(1, args.steps + 1), desc="train", mininterval=1.0):
        losses = trainer.train_step()
        if step % args.every == 0:
            float(losses["loss/planner"])  # let the step finish before reading memory
            samples.append((step, rss_mb()))
    steps, rss = np.array(samples).T
    late = steps >= args.warmup
    slope = np.polyfit(steps[late], rss[late], 1)[0] * 1000
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    machine = f"{cpu_name()}, {args.threads} threads, torch {torch.__version__}"
    print(f"Machine: {machine}. Profile {args.profile}, state dim {args.state_dim}, {args.steps} steps.\n")
    print("| peak RSS | RSS at step 0 | after warm-up (step %d) | at the end | growth after warm-up |" % steps[late][0])
    print("|---|---|---|---|---|")
    print(f"| {peak:.0f} MB | {rss[0]:.0f} MB | {rss[late][0]:.0f} MB | {rss[-1]:.0f} MB | "
          f"{slope:+.1f} MB per 1,000 steps |")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine, "profile": args.profile, "state_dim": args.state_dim,
                                               "peak_mb": peak, "growth_mb_per_1000_steps": slope,
                                               "samples": [[int(s), round(r, 1)] for s, r in samples]}, indent=2))
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(steps, rss, marker=".")
        ax.axvline(args.warmup, color="grey", linestyle=":", label="end of warm-up")
        ax.set(xlabel="training step", ylabel="RSS (MB)", title=f"{args.profile} profile, state dim {args.state_dim}")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.figure, dpi=120)


if __name__ == "__main__":
    main()
