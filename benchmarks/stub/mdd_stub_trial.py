"""Stub trials for the scale benchmarks: the trial's training and evaluation replaced by work of
known length, everything around them real.

``install(module)`` swaps ``train`` and ``evaluate`` in ``mdd.sweep.trial`` for stubs that sleep
``MDD_STUB_SECONDS`` per trial (spread over its steps, tasks and seeds) and write what the real ones
write: the training run in MLflow with the real params and tags, its losses every
``train.log_every`` steps, its checkpoints every ``train.checkpoint_every`` steps (so a retried
trial resumes), each evaluation's metrics and its two artifacts. The score of a schedule is a
fixed function of its jumps plus per-episode noise, so a sampler has something to find and a
median pruner stops about half the trials at their first rung.

Every piece of stub work appends one JSON line to ``MDD_STUB_LOG`` (the benchmark sums them into
the work done and reads the last trial's end from them).
"""

from __future__ import annotations

import json
import math
import os
import time
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np

SECONDS_ENV, LOG_ENV = "MDD_STUB_SECONDS", "MDD_STUB_LOG"


def _takes_unique() -> bool:  # a baseline checkout's tracking.run may predate ``unique``
    import inspect

    from mdd import tracking

    return "unique" in inspect.signature(tracking.run.__wrapped__).parameters


_UNIQUE = None


def stub_seconds() -> float:
    return float(os.environ.get(SECONDS_ENV, "5"))


def score(jumps: list[int], episode: int, seed: int) -> float:
    """A schedule's normalized score: best near a mean jump of 15, with noise of sd 5 per episode."""
    mean = float(np.mean(jumps))
    noise = np.random.default_rng([zlib.crc32(json.dumps(jumps).encode()), seed, episode]).normal(0, 5)
    return float(100 * math.exp(-((mean - 15) / 8) ** 2) + noise)


def _record(kind: str, run_dir: Path, start: float, seconds: float, **extra) -> None:
    path = os.environ.get(LOG_ENV)
    if not path:
        return
    line = json.dumps({"kind": kind, "dir": str(run_dir), "start": start, "end": time.time(),
                       "seconds": seconds, "pid": os.getpid(), **extra}) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line.encode())  # one write of a short line: appends never interleave
    finally:
        os.close(fd)


def train(task, schedule, cfg, dataset, run_dir, resume=False, profile="", dataset_source="", progress=False,
          track=True, stop_after=None, experiment=None, parent_run_id=None, extra_tags=None, device_override=None,
          **_ignored):
    from mdd import atomic, checkpoint, tracking

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = run_dir / checkpoint.NAME
    state = checkpoint.load(ckpt) if resume and ckpt.exists() else None
    step = int(state["step"]) if state else 0
    total = cfg.train.steps
    last = min(total, stop_after) if stop_after is not None else total
    per_step = stub_seconds() / total  # MDD_STUB_SECONDS per task and seed
    params = {"task": task.name, "domain": task.domain, "schedule": str(schedule), "method": "mdd",
              "profile": profile, "dataset": dataset_source, **cfg.flat(),
              "jumps": json.dumps(list(schedule.jumps)), "horizon": schedule.horizon, "span": schedule.span}
    tags = {"mdd.task": task.name, "mdd.schedule": str(schedule), "mdd.profile": profile, "mdd.stub": "1",
            **(extra_tags or {})}
    global _UNIQUE
    if _UNIQUE is None:
        _UNIQUE = _takes_unique()
    start, slept = time.time(), 0.0
    # as train does: a start that died before its first checkpoint is continued in the run it opened
    info = run_dir / "run.json"
    started = json.loads(info.read_text()).get("mlflow_run_id") if info.exists() else None
    run_id = state["mlflow_run_id"] if state else started
    with tracking.run(experiment or f"mdd/{task.name}", run_name=f"{task.name} {schedule}",
                      run_id=run_id, params=params, tags=tags, parent_run_id=parent_run_id,
                      enabled=track, **({"unique": ("mdd.task", "mdd.seed")} if _UNIQUE else {})) as tracker:
        atomic.write_json(info, {"mlflow_run_id": tracker.run_id})
        reopened = state is not None or (run_id is not None and tracker.run_id == run_id)
        logged = tracker.last_step("lr") if reopened else -1
        if not reopened or tracker.last_step("params/planner") < 0:
            tracker.metrics({"params/planner": 1.0e6, "params/critic": 2.0e5, "params/invdyn": 3.0e5}, step=0)
        every = sorted({cfg.train.log_every, cfg.train.checkpoint_every})
        # as train logs its losses: gathered and sent before each checkpoint where the checkout can
        # (tracking.MetricBuffer), one call a log step in a baseline checkout that predates it
        buffer = tracking.MetricBuffer(tracker) if hasattr(tracking, "MetricBuffer") else None
        while step < last:
            nxt = min([last] + [(step // e + 1) * e for e in every])
            time.sleep((nxt - step) * per_step)
            slept += (nxt - step) * per_step
            step = nxt
            if (step % cfg.train.log_every == 0 or step == last) and step > logged:
                decay = 1.0 / (1.0 + step / 1000)
                losses = {"loss/planner": 0.5 * decay, "loss/critic": 0.2 * decay,
                          "loss/invdyn": 0.3 * decay, "lr": cfg.planner.lr}
                (buffer.add if buffer else tracker.metrics)(losses, step=step)
            if step % cfg.train.checkpoint_every == 0 or step == last:
                if buffer:
                    buffer.flush()
                checkpoint.save({"step": step, "mlflow_run_id": tracker.run_id or "", "task": task.name,
                                 "schedule": str(schedule), "jumps": list(schedule.jumps)}, ckpt)
        tracker.metrics({"time/train_seconds": slept}, step=step)
    _record("train", run_dir, start, slept, step=step)
    return SimpleNamespace(run_dir=run_dir, step=step, losses={}, seconds=slept, mlflow_run_id=tracker.run_id)


def evaluate(run_dir, episodes=None, seed=0, num_envs=None, overrides=None, progress=False, track=True,
             device=None, once=False, **_ignored):
    from mdd import atomic, checkpoint, tracking

    run_dir = Path(run_dir)
    state = checkpoint.load(run_dir / checkpoint.NAME)
    episodes = episodes or 5
    normalized = [score(state["jumps"], k, seed) for k in range(episodes)]
    mean = float(np.mean(normalized))
    se = float(np.std(normalized, ddof=1) / math.sqrt(episodes)) if episodes > 1 else 0.0
    result = {"task": state["task"], "schedule": state["schedule"], "episodes": episodes, "normalized_mean": mean,
              "normalized_se": se, "normalized": normalized, "step": int(state["step"]), "seed": seed}
    path = atomic.write_json(run_dir / "eval.json", result, indent=2)
    step_path = atomic.write_json(run_dir / f"eval-step{result['step']}.json", result, indent=2)
    run_id = state.get("mlflow_run_id")
    if track and run_id and once and tracking.Tracker(run_id).last_step("eval/normalized_mean") >= result["step"]:
        track = False
    if track and run_id:
        tracking.log_to_run(run_id, {"eval/normalized_mean": mean, "eval/normalized_se": se, "eval/raw_mean": mean,
                                     "eval/episodes": episodes, "eval/seconds": 0.0}, step=result["step"],
                            artifacts=[str(path)])
        tracking.log_to_run(run_id, {}, step=result["step"], artifacts=[str(step_path)], artifact_dir="evals")
    return SimpleNamespace(normalized=normalized, normalized_mean=mean, normalized_se=se)


def install(module) -> None:
    """Swap the stubs into ``mdd.sweep.trial`` (the names its ``run_trial`` calls)."""
    module.train, module.evaluate = train, evaluate
