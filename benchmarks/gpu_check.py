"""GPU check, one prepared script (under 5 minutes on one GPU): does everything run on CUDA, and how fast.

    python benchmarks/gpu_check.py [--device cuda:0] [--rounds 3] [--json gpu_check.json]

1. The smoke profile's train + evaluate on maze2d-umaze through mdd's own entry points
   (``train``, ``evaluate``), with ``--device``; then every parameter and buffer of the trained
   networks (a Trainer after one step, and the checkpoint's run) and of the evaluating networks
   (the policy ``evaluate`` loads) is asserted to be on that CUDA device.
   Then three compiled planners in one process, as a sweep worker evaluates: each values its
   candidates as the eager network does, and the first plan's time of each says whether it recompiled.
   Then: precision auto takes bf16 only where the GPU computes it natively; a trial interrupted on
   the CPU and resumed with --device cuda trains on CUDA; three compiled trials in one worker,
   released between (accel.release_after_trial), hold no more memory after the third than the first.
2. ``bench_core.py`` at the paper profile (bf16, compiled) on the same device: a training
   iteration and an MCSS decision at state dims 4 and 60.

Prints one table (check, result); exit 1 if a check fails, 2 where there is no CUDA device.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent


def _on(nets, want: torch.device) -> list[str]:
    from mdd.device import of_module

    return [f"{type(n).__name__} on {sorted(of_module(n))}" for n in nets
            if any(torch.device(d) != want for d in of_module(n))]


def _agent_nets(agent) -> list:
    return [agent.planner, agent.critic, agent.invdyn, agent.planner_ema.model, agent.invdyn_ema.model]


def device_checks(spec: str, work: Path) -> list[tuple[str, str, bool]]:
    from mdd.config import resolve
    from mdd.evaluate import evaluate, load_policy
    from mdd.tasks import get_task
    from mdd.train import Trainer, train

    want = torch.device(spec)
    if want.type == "cuda" and want.index is None:
        want = torch.device("cuda", torch.cuda.current_device())
    task = get_task("maze2d-umaze")
    ds = task.generate_dataset(3000, seed=1, progress=False)
    cfg = resolve("smoke", task.overrides_for("smoke"), {"train.device": spec})
    rows = []
    trainer = Trainer(task, task.dv_schedule, cfg, ds)
    trainer.train_step()
    off = _on(_agent_nets(trainer.agent), want) + [f"window tensors on {trainer.windows.obs.device}"] * (
        trainer.windows.obs.device != want)
    rows.append(("training networks and data on " + str(want), "; ".join(off) or "all", not off))
    start = time.perf_counter()
    run = work / "run"
    train(task, task.dv_schedule, cfg, ds, run, track=False, progress=False)
    result = evaluate(run, 4, num_envs=4, progress=False, track=False)
    rows.append(("smoke train + evaluate", f"{result.summary()} in {time.perf_counter() - start:.0f} s", True))
    policy, state, run_cfg = load_policy(run)
    off = _on(_agent_nets(policy.agent), want)
    rows.append(("evaluating networks on " + str(want), "; ".join(off) or "all", not off))
    rows.append(("checkpoint's train.device", run_cfg.train.device, run_cfg.train.device == spec))
    rows.append(repeated_evaluations(run))
    rows.append(auto_precision(spec))
    rows.append(resumed_on_current_device(spec, work))
    rows.append(worker_releases_memory(spec, work))
    return rows


def auto_precision(spec: str) -> tuple[str, str, bool]:
    """precision=auto takes bf16 only where this GPU computes it natively (compute capability 8+)."""
    from mdd.accel import compute_dtype

    major, minor = torch.cuda.get_device_capability(torch.device(spec))
    dtype = compute_dtype("auto", spec)
    want = torch.bfloat16 if major >= 8 else None
    return ("precision auto on this GPU", f"compute capability {major}.{minor}: {dtype or 'fp32'} "
            f"(torch.cuda.is_bf16_supported() says {torch.cuda.is_bf16_supported()})", dtype == want)


def _trial(number: int, work: Path, device: str, steps: int = 20):
    from mdd.data import storage
    from mdd.data.defaults import DatasetRef
    from mdd.sweep.trial import TrialSpec
    from mdd.tasks import get_task

    task = get_task("maze2d-umaze")
    path = work / "umaze.hdf5"
    if not path.exists():
        storage.save(task.generate_dataset(3000, seed=1, progress=False), path)
    ref = DatasetRef.of(task, storage.load(path), str(path))
    return TrialSpec(number=number, schedule="15x31", tasks=[task.name], datasets={task.name: ref}, profile="smoke",
                     overrides={"train.steps": steps, "train.checkpoint_every": 10, "train.device": device,
                                "plan.compile": True}, rungs=2, rung_episodes=1, episodes=2,
                     work_dir=str(work / f"trial{number}"), track=False)


def resumed_on_current_device(spec: str, work: Path) -> tuple[str, str, bool]:
    """A trial interrupted on the CPU and resumed by a sweep now on CUDA trains on, and records, CUDA."""
    from mdd import checkpoint
    from mdd.sweep.trial import run_trial

    class Dies:
        def report(self, number, value, step):
            raise SystemExit("interrupted")

    cpu = _trial(90, work, "cpu")
    try:
        run_trial(cpu, Dies())
    except SystemExit:
        pass
    run_trial(_trial(90, work, spec), None)
    state = checkpoint.load(work / "trial90" / "maze2d-umaze" / "seed0")
    device = json.loads(state["config"])["train"]["device"]
    return ("a trial resumed after --device changed", f"started on cpu, resumed and recorded on {device}",
            device.startswith("cuda"))


def worker_releases_memory(spec: str, work: Path) -> tuple[str, str, bool]:
    """Three compiled trials in one process, as a long-lived sweep worker runs them, releasing after
    each: the memory held between trials does not grow with the trials."""
    from mdd.accel import release_after_trial
    from mdd.sweep.trial import run_trial

    held = []
    for n in range(3):
        run_trial(_trial(100 + n, work, spec), None)
        release_after_trial(spec)
        torch.cuda.synchronize()
        held.append(torch.cuda.memory_reserved() / 2**20)
    ok = held[-1] <= held[0] * 1.1 + 8
    return ("3 trials in one worker, released between", "reserved after each: " + ", ".join(f"{m:.0f}" for m in held)
            + " MiB", ok)


def repeated_evaluations(run: Path, n: int = 3) -> tuple[str, str, bool]:
    """What a sweep worker does: ``n`` compiled planners in one process (CUDA graphs), each valuing
    its candidate plans as an eager one does (the same noise; values, not the argmax, which a
    barely trained critic's near-ties could flip); the first decision's time of each (the 2nd on
    should not compile)."""
    from mdd.evaluate import load_policy

    firsts, worst = [], 0.0
    for i in range(n):
        compiled = load_policy(run, seed=i, overrides={"plan.compile": True})[0]
        obs = torch.linspace(-1, 1, 4 * compiled.norm.state_mean.numel(), device=compiled.device).view(4, -1)
        start = time.perf_counter()
        _, got = compiled.plan(obs)
        if compiled.device.type == "cuda":
            torch.cuda.synchronize()
        firsts.append(time.perf_counter() - start)
        _, want = load_policy(run, seed=i, overrides={"plan.compile": False})[0].plan(obs)
        worst = max(worst, float((got - want).abs().max()))
        compiled.close()
    ok = worst < 0.05  # bf16 autocast on CUDA, both ways
    return (f"{n} compiled evaluations in one process", "first plan " + ", ".join(f"{t:.1f}" for t in firsts) +
            f" s; candidate values within {worst:.1e} of eager", ok)


def bench(spec: str, rounds: int, work: Path) -> tuple[str, bool]:
    out = work / "bench_core.json"
    cmd = [sys.executable, str(HERE / "bench_core.py"), "--profile", "paper", "--device", spec, "--rounds", str(rounds),
           "--repeats", "10", "--set", "train.precision=bf16", "--set", "plan.precision=bf16", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    if proc.returncode != 0:
        return f"bench_core failed: {proc.stderr.strip().splitlines()[-1:]}", False
    data = json.loads(out.read_text())
    cells = [f"{r['state_dim']}-dim: iteration {r['iteration_ms']:.1f} ms, decision {r['decision_ms']:.1f} ms"
             for r in data["rows"]]
    return f"{data['machine']}; " + "; ".join(cells), True


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    from mdd import device
    from mdd.errors import MddError

    try:
        spec = device.resolve(args.device)
    except MddError as exc:
        print(f"gpu_check: {exc}", file=sys.stderr)
        return 2
    if not spec.startswith("cuda"):
        print(f"gpu_check: device {args.device!r} is not a CUDA device here", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        os.environ["MDD_DATA_DIR"] = str(work / "data")
        rows = device_checks(spec, work)
        text, ok = bench(spec, args.rounds, work)
        rows.append(("bench_core, paper profile, bf16, compiled", text, ok))
    print("| check | result | pass |\n|---|---|---|")
    for name, result, ok in rows:
        print(f"| {name} | {result} | {'yes' if ok else 'NO'} |")
    if args.json:
        args.json.write_text(json.dumps([{"check": n, "result": r, "pass": ok} for n, r, ok in rows], indent=2))
    return 0 if all(ok for *_, ok in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
