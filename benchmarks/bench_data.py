"""Dataset generation: speed of each domain's generator and success of its demonstrator.

    python benchmarks/bench_data.py kitchen --episodes 50          # per-subtask and full-sequence success
    python benchmarks/bench_data.py generate kitchen-partial --size 50
    python benchmarks/bench_data.py generate antmaze-medium-diverse --size 20000
    python benchmarks/bench_data.py antmaze --episodes 100         # controller waypoint success, navigator success per maze

Prints JSON with the machine named. Success is measured on seeds that data generation never
uses (10_000 + i), so it says how good the demonstrator is, not how the datasets were drawn.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from bench_core import cpu_name  # same folder: the machine named the same way


def kitchen(episodes: int) -> dict:
    from mdd.tasks.kitchen import SUBTASKS, TARGETS, make_env, run_demo

    env = make_env(tuple(SUBTASKS), terminate_on_tasks_completed=False)
    out = {}
    for label, seq in [("complete sequence", list(TARGETS))] + [(s, [s]) for s in SUBTASKS]:
        ok = {s: 0 for s in seq}
        full, lengths, start = 0, [], time.perf_counter()
        for i in range(episodes):
            demo = run_demo(env, seq, seed=10_000 + i, rng=np.random.default_rng(i))
            done = {s for s, flag in zip(SUBTASKS, demo["completed"][-1]) if flag}
            for s in seq:
                ok[s] += s in done
            full += set(seq) <= done
            lengths.append(len(demo["actions"]))
        out[label] = {"success": full / episodes, "per_subtask": {s: v / episodes for s, v in ok.items()},
                      "mean_steps": float(np.mean(lengths)), "max_steps": int(max(lengths)),
                      "steps_per_s": float(sum(lengths) / (time.perf_counter() - start))}
    return out


def antmaze(episodes: int) -> dict:
    from mdd.tasks import get_task
    from mdd.tasks.antmaze.controller import EVAL_BUDGET, waypoint_success

    out = {"controller_waypoint_success": waypoint_success(episodes), "budget_steps": EVAL_BUDGET}
    for name in ("antmaze-medium-diverse", "antmaze-large-diverse"):
        task = get_task(name)
        start = time.perf_counter()
        success = task.run_episodes(task.expert_policy(), episodes=min(episodes, 40), seed=10_000,
                                    num_envs=min(episodes, 40), progress=False)
        out[f"{name} navigator success"] = float(success.mean())
        out[f"{name} navigator seconds"] = time.perf_counter() - start
    return out


def generate(task_name: str, size: int) -> dict:
    from mdd.tasks import get_task

    task = get_task(task_name)
    start = time.perf_counter()
    ds = task.generate_dataset(size, seed=0, progress=False)
    seconds = time.perf_counter() - start
    return {"task": task_name, "size": size, "steps": len(ds), "seconds": seconds,
            "steps_per_s": len(ds) / seconds}


def main() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="what", required=True)
    for name in ("kitchen", "antmaze"):
        s = sub.add_parser(name)
        s.add_argument("--episodes", type=int, default=50)
    g = sub.add_parser("generate")
    g.add_argument("task")
    g.add_argument("--size", type=int, required=True)
    args = p.parse_args()
    result = {"kitchen": lambda: kitchen(args.episodes), "antmaze": lambda: antmaze(args.episodes),
              "generate": lambda: generate(args.task, args.size)}[args.what]()
    print(json.dumps({"machine": cpu_name(), **result}, indent=1))


if __name__ == "__main__":
    main()
