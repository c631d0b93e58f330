"""Speed of the core: one training iteration and one MCSS decision, against the machine's peak and DV.

    python benchmarks/bench_core.py                      # DV's paper config, state dims 4 and 60
    python benchmarks/bench_core.py --vs-dv --dv-src ../dvscratch --dv-python ../dvvenv/bin/python
    python benchmarks/bench_core.py --profile cpu --state-dims 60 --set plan.solver=dpm++2m
    python benchmarks/bench_core.py --device cuda --set plan.num_envs=50

For each figure: the milliseconds after warm-up (and compilation), the FLOPs of one call
counted from the shapes (torch.utils.flop_counter on an eager fp32 copy of the same call), the
achieved GFLOP/s and its fraction of this machine's fp32 and bf16 matmul peaks (2048^2
matmuls, measured in the same run; 512^2 for bf16 on a CPU without bf16 units, where it is
slow). ``--vs-dv`` also runs DV's own code at the same config in a separate interpreter
(../shared/peers/dv_bench.py; its README says how to lay DV out outside
this repository) and reports the speed-up. The timing comes in ``--rounds``, each timing mdd
and then DV: these machines are shared, and a slow spell skews a single pair of timings (DV's
decision has measured anywhere from 600 to 970 ms here on one day), so a figure is the median
over rounds and a speed-up the median of the rounds' ratios, with their range. Output: a
Markdown table on stdout and, with ``--json``, the numbers (every round's among them). Random
data stands in for a dataset: speed does not depend on its content.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode
from tqdm.auto import tqdm

from mdd import accel, device as devices
from mdd.config import parse_set_args, resolve
from mdd.data.storage import Dataset
from mdd.data.windows import ValueSpec
from mdd.planner import MCSSPlanner
from mdd.schedule import Schedule
from mdd.train import Trainer

DV_BENCH = Path(__file__).resolve().parents[2] / "shared" / "peers" / "dv_bench.py"
# The configs DV's bench measures: (name, state dim, action dim, schedule).
CONFIGS = {4: ("maze2d", 2, "15x31"), 60: ("kitchen", 9, "4x31")}


class _BenchTask:
    """The few task attributes the trainer reads, without an environment."""

    name, domain = "bench", "bench"
    value = ValueSpec(mode="episode", discount=0.997, max_path_length=1000)
    rebase_dims: tuple[int, ...] = ()

    def state_dims(self, view: str = "") -> None:
        return None  # plan over every dim of the random data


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


def median_ms(fn, repeats: int, warmup: int = 3, sync=lambda: None) -> float:
    for _ in range(warmup):  # the first calls compile
        fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - start) * 1000)
    return statistics.median(times)


def peak_size(dtype: torch.dtype, device: str) -> int:
    """2048, except bf16 on a CPU without bf16 units: there a 2048^2 bf16 matmul took 58 s (0.3
    GFLOP/s, Zen 3 EPYC, 2 threads), so its peak is read at 512^2 (0.23 s)."""
    slow = dtype == torch.bfloat16 and not device.startswith("cuda") and not accel.cpu_has_bf16_units()
    return 512 if slow else 2048


def matmul_peak(dtype: torch.dtype, device: str, n: int) -> float:
    """GFLOP/s of an n x n matmul in ``dtype``."""
    a, b = (torch.randn(n, n, device=device).to(dtype) for _ in range(2))
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    ms = median_ms(lambda: a @ b, repeats=10, sync=sync)
    return 2 * n**3 / ms / 1e6


def count_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def build(profile: str, overrides: dict, state_dim: int, act_dim: int, schedule: str) -> tuple[Trainer, MCSSPlanner]:
    cfg = resolve(profile, overrides=overrides)
    trainer = Trainer(_BenchTask(), Schedule.parse(schedule), cfg, random_dataset(20_000, state_dim, act_dim))
    return trainer, MCSSPlanner(trainer.agent, trainer.normalizer, device=trainer.cfg.train.device)


class Bench:
    """One config's trainer and planner, built and compiled once, timed in rounds."""

    def __init__(self, profile: str, overrides: dict, state_dim: int, envs: int):
        _, act_dim, schedule = CONFIGS.get(state_dim, ("custom", 2, "4x31"))
        self.state_dim, self.schedule = state_dim, schedule
        self.trainer, self.planner = build(profile, overrides, state_dim, act_dim, schedule)
        dev = self.trainer.cfg.train.device
        self.sync = torch.cuda.synchronize if dev.startswith("cuda") else (lambda: None)
        self.obs = torch.randn(envs, state_dim, device=dev)
        # FLOPs from an eager fp32 twin: the same shapes, with every op visible to the counter.
        eager = {**overrides, "train.compile": False, "plan.compile": False,
                 "train.precision": "fp32", "plan.precision": "fp32"}
        twin_trainer, twin_planner = build(profile, eager, state_dim, act_dim, schedule)
        self.train_flops = count_flops(twin_trainer.train_step)
        self.decide_flops = count_flops(lambda: twin_planner.act(self.obs))

    def time_round(self, repeats: int) -> dict[str, float]:
        trainer, planner = self.trainer, self.planner
        train_ms = median_ms(trainer.train_step, repeats, sync=self.sync)
        budget = trainer.critic_steps
        trainer.critic_steps = 0  # past critic.steps (DV scores with its 200k-step critic): planner + inverse dynamics
        late_ms = median_ms(trainer.train_step, repeats, sync=self.sync)
        trainer.critic_steps = budget
        decide_ms = median_ms(lambda: planner.act(self.obs), repeats, sync=self.sync)
        return {"iteration_ms": train_ms, "iteration_without_critic_ms": late_ms, "decision_ms": decide_ms}

    def row(self, rounds: list[dict[str, float]]) -> dict:
        cfg, planner = self.trainer.cfg, self.planner
        med = {k: round(statistics.median(r[k] for r in rounds), 1) for k in rounds[0]}
        return {"state_dim": self.state_dim, "schedule": self.schedule, "batch_size": cfg.train.batch_size,
                "candidates": cfg.plan.candidates, "sampling_steps": cfg.plan.sampling_steps,
                "solver": cfg.plan.solver, "envs": len(self.obs),
                "train_precision": str(self.trainer.dtype or torch.float32).replace("torch.", ""),
                "plan_precision": str(planner.dtype or torch.float32).replace("torch.", ""),
                "compiled": planner.denoiser.is_compiled, **med,
                "iteration_gflop": round(self.train_flops / 1e9, 1), "decision_gflop": round(self.decide_flops / 1e9, 1),
                "critic_steps": self.trainer.critic_steps, "train_steps": cfg.train.steps,
                "rounds": [{k: round(v, 1) for k, v in r.items()} for r in rounds]}


def run_dv(dv_src: str, python: str, threads: int) -> dict[int, dict]:
    """DV's figures from its own code, measured now by ../shared/peers/dv_bench.py."""
    env = {**os.environ, "DV_SRC": dv_src, "THREADS": str(threads)}
    out = subprocess.run([python, str(DV_BENCH)], env=env, capture_output=True, text=True, check=True).stdout
    by_task = {json.loads(line)["task"]: json.loads(line) for line in out.splitlines() if line.startswith("{")}
    return {dim: {"iteration_ms": by_task[name]["train_iter_ms"], "decision_ms": by_task[name]["plan_1env_50cand_ms"]}
            for dim, (name, _, _) in CONFIGS.items() if name in by_task}


def speedups(r: dict, fig: str) -> list[float]:
    """DV's time over mdd's, round by round (each round times both, one after the other)."""
    return [d[f"{fig}_ms"] / m[f"{fig}_ms"] for m, d in zip(r["rounds"], r.get("dv_rounds", []))]


def table(rows: list[dict], peaks: dict[str, float], machine: str, sizes: dict[str, int]) -> str:
    n = len(rows[0]["rounds"])
    no_units = "" if sizes["bf16"] == 2048 else ", no bf16 units"
    lines = [f"Machine: {machine}. Matmul peak (median of {n} rounds): fp32 {peaks['fp32']:.0f} GFLOP/s "
             f"({sizes['fp32']}^2), bf16 {peaks['bf16']:.1f} GFLOP/s ({sizes['bf16']}^2{no_units}). "
             f"Times: medians over {n} rounds (each the median of its repeats); "
             "speed-up: the median of the rounds' DV/mdd ratios [lowest, highest].", "",
             "| figure | state dim | precision | ms | GFLOP | GFLOP/s | % fp32 peak | % bf16 peak | DV ms | speed-up vs DV |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for fig, prec in (("iteration", r["train_precision"]), ("decision", r["plan_precision"])):
            ms, gflop = r[f"{fig}_ms"], r[f"{fig}_gflop"]
            rate = gflop / ms * 1000
            dv, ratios = r.get(f"dv_{fig}_ms"), speedups(r, fig)
            speed = f"{statistics.median(ratios):.1f}x [{min(ratios):.1f}, {max(ratios):.1f}]" if ratios else "-"
            lines.append(f"| {'training iteration' if fig == 'iteration' else 'MCSS decision'} | {r['state_dim']} | "
                         f"{prec} | {ms:.1f} | {gflop:.1f} | {rate:.0f} | {100 * rate / peaks['fp32']:.0f}% | "
                         f"{100 * rate / peaks['bf16']:.0f}% | {dv if dv else '-'} | {speed} |")
    for r in rows:
        share = r["critic_steps"] / r["train_steps"]
        mean = share * r["iteration_ms"] + (1 - share) * r["iteration_without_critic_ms"]
        dv = r.get("dv_iteration_ms")
        lines.append(f"\nState dim {r['state_dim']}: past the critic's {r['critic_steps']} of {r['train_steps']} steps an "
                     f"iteration takes {r['iteration_without_critic_ms']:.1f} ms, so a whole run averages {mean:.1f} ms "
                     f"per iteration" + (f" ({dv / mean:.1f}x DV's, whose code trains its critic every step)" if dv else "")
                     + ".")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="paper")
    p.add_argument("--state-dims", type=int, nargs="+", default=[4, 60])
    p.add_argument("--envs", type=int, default=1, help="environments per MCSS decision")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--rounds", type=int, default=5, help="rounds of timing, mdd and DV interleaved")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (auto: CUDA when torch sees a GPU)")
    p.add_argument("--vs-dv", action="store_true", help="also time DV's own code (needs --dv-src)")
    p.add_argument("--dv-src", default=os.environ.get("DV_SRC"), help="scratch folder holding DV's cleandiffuser/")
    p.add_argument("--dv-python", default=sys.executable, help="interpreter of the venv DV runs in")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.vs_dv and not args.dv_src:
        p.error("--vs-dv needs --dv-src (or DV_SRC): see ../shared/peers/README.md")

    torch.set_num_threads(args.threads)
    overrides = {"train.threads": args.threads, "train.device": args.device, **parse_set_args(args.set)}
    device = devices.resolve(resolve(args.profile, overrides=overrides).train.device)
    benches = [Bench(args.profile, overrides, dim, args.envs) for dim in args.state_dims]
    for bench in benches:  # compile and warm up before the first round
        bench.time_round(repeats=2)
    # Rounds interleave mdd and DV, so a slow spell of this shared machine hits both alike.
    timings: list[list[dict]] = [[] for _ in benches]
    dv_timings: list[dict[int, dict]] = []
    peak_rounds: list[dict[str, float]] = []
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    sizes = {name: peak_size(dtype, device) for name, dtype in dtypes.items()}
    for _ in tqdm(range(args.rounds), desc="rounds", disable=args.rounds == 1):
        peak_rounds.append({name: matmul_peak(dtype, device, sizes[name]) for name, dtype in dtypes.items()})
        for bench, rounds in zip(benches, timings):
            rounds.append(bench.time_round(args.repeats))
        if args.vs_dv:
            dv_timings.append(run_dv(args.dv_src, args.dv_python, args.threads))
    peaks = {k: statistics.median(p[k] for p in peak_rounds) for k in ("fp32", "bf16")}
    rows = [bench.row(rounds) for bench, rounds in zip(benches, timings)]
    for r in rows:
        dim = r["state_dim"]
        if dv_timings and dim in dv_timings[0]:
            r["dv_rounds"] = [d[dim] for d in dv_timings]
            for fig in ("iteration", "decision"):
                r[f"dv_{fig}_ms"] = round(statistics.median(d[f"{fig}_ms"] for d in r["dv_rounds"]), 1)
    machine = (torch.cuda.get_device_name() if device.startswith("cuda") else
               f"{cpu_name()}, {args.threads} threads") + f", torch {torch.__version__}"
    print(table(rows, peaks, machine, sizes))
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine, "profile": args.profile, "peaks_gflops": peaks,
                                               "peak_sizes": sizes, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
