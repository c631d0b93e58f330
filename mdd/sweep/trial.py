"""One sweep trial: train a schedule on every task of a domain, evaluate, report to the pruner.

Training runs in rungs (``stop_after``); between rungs a short evaluation feeds the pruner,
so hopeless schedules stop early and the full budget goes to promising ones. Each (task, seed)
trains in its own run directory, so a retried or resumed trial continues from its checkpoints,
and in the MLflow run its first attempt opened (``trial.json``). Every attempt appends a line to
``attempts.log`` in the trial's directory: the node and process it ran in, and the step each
task's training continued from. ``spec.json`` holds the trial as the sweep specified it
(``TrialSpec.load``), to run it again elsewhere or alone.
"""

from __future__ import annotations

import json
import math
import os
import socket
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from mdd import atomic, checkpoint, tracking
from mdd.config import resolve
from mdd.data.defaults import DatasetRef
from mdd.errors import MddError
from mdd.evaluate import evaluate
from mdd.plots import schedule_diagram
from mdd.schedule import Schedule
from mdd.tasks import get_task
from mdd.train import train


class Reporter(Protocol):
    def report(self, number: int, value: float, step: int) -> bool:
        """Record an intermediate value; True when the trial should stop (pruned)."""

    def report_values(self, number: int, values: dict[int, float]) -> bool:
        """Record several intermediate values (step -> value) at once; True when the trial should stop."""


def episode_steps(rung: int, per_task: dict[str, list[float]]) -> dict[int, float]:
    """A rung's episodes as the paired pruner's instances: step ``rung * 100000 + task * 10000 + k``
    for the k-th episode of the task (seeds in order), the same step for the same episode seed in
    every trial of a sweep."""
    out = {}
    for i, name in enumerate(sorted(per_task)):
        if len(per_task[name]) >= 10_000:
            raise ValueError(f"{len(per_task[name])} rung episodes for {name}: at most 9999")
        for k, value in enumerate(per_task[name]):
            out[rung * 100_000 + i * 10_000 + k] = float(value)
    return out


@dataclass
class TrialSpec:
    number: int
    schedule: str
    tasks: list[str]
    datasets: dict[str, DatasetRef]
    profile: str
    overrides: dict = field(default_factory=dict)
    seeds: list[int] = field(default_factory=lambda: [0])
    rungs: int = 3
    rung_episodes: int = 5
    paired: bool = False  # report each rung episode (the Wilcoxon pruner), not the rung's mean
    episodes: int = 20
    work_dir: str = "."
    experiment: str = "mdd-sweep"
    parent_run_id: str | None = None
    track: bool = True
    sweep_id: str = ""  # with ``marker``: the file under the sweep's trial root that names its sweep
    marker: str = ""

    def save(self, path: Path) -> None:
        atomic.write_json(path, asdict(self), indent=1, sort_keys=True)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TrialSpec":
        """A trial as its sweep specified it (its ``spec.json``), to run again, e.g. alone."""
        data = json.loads(Path(path).read_text())
        data["datasets"] = {name: DatasetRef(**ref) for name, ref in data["datasets"].items()}
        return cls(**data)


@dataclass
class TrialResult:
    number: int
    schedule: str
    pruned: bool
    value: float  # mean normalized score over the domain's tasks (the last rung's, if pruned)
    se: float
    scores: dict[str, dict]  # task -> {"mean", "se", "episodes", "normalized" (per episode)}
    rung: int
    seconds: float
    run_id: str | None

    def to_dict(self) -> dict:
        return asdict(self)


def rung_steps(total: int, rungs: int) -> list[int]:
    return sorted({max(1, math.ceil(total * (r + 1) / rungs)) for r in range(rungs)})


def _summaries(per_task: dict[str, list[float]]) -> tuple[float, float, dict[str, dict[str, float]]]:
    scores = {}
    for name, values in per_task.items():
        x = np.asarray(values, float)
        se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0
        scores[name] = {"mean": float(x.mean()), "se": se, "episodes": len(x),
                        "normalized": [float(v) for v in x]}  # per episode: the ranking's intervals
    means = [s["mean"] for s in scores.values()]
    se = math.sqrt(sum(s["se"] ** 2 for s in scores.values())) / len(scores)
    return float(np.mean(means)), se, scores


TRIAL_FILE = "trial.json"
ATTEMPTS_FILE = "attempts.log"
SPEC_FILE = "spec.json"
RUNGS_FILE = "rungs.json"  # each rung's evaluation and the pruner's answer, so a retry does neither again


def _node() -> str:
    """The Ray node this process runs on (its id), else the host name."""
    try:
        import ray

        if ray.is_initialized():
            return ray.get_runtime_context().get_node_id()
    except Exception:
        pass
    return socket.gethostname()


class _Attempt:
    """This attempt's line-per-event log in the trial's directory (appended, never rewritten)."""

    def __init__(self, work: Path, number: int):
        work.mkdir(parents=True, exist_ok=True)
        self.path = work / ATTEMPTS_FILE
        previous = self.path.read_text().count("attempt ") if self.path.exists() else 0
        self.n = previous + 1
        self.log(f"attempt {self.n} trial {number} node {_node()} host {socket.gethostname()} pid {os.getpid()}")

    def log(self, line: str) -> None:
        with open(self.path, "a") as f:
            f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {line}\n")
            f.flush()
            os.fsync(f.fileno())


def _trial_run_id(work: Path) -> str | None:
    path = work / TRIAL_FILE
    return json.loads(path.read_text()).get("mlflow_run_id") if path.exists() else None


def _save_trial_run_id(work: Path, run_id: str | None) -> None:
    if run_id:
        atomic.write_json(work / TRIAL_FILE, {"mlflow_run_id": run_id})


def _checkpoint_step(run_dir: Path) -> int | None:
    path = run_dir / checkpoint.NAME
    return int(checkpoint.load(path)["step"]) if path.exists() else None


class NodeUnfit(MddError):
    """The node a trial landed on cannot serve its sweep (checked before the trial writes anything)."""

    def __init__(self, node: str, why: str):
        super().__init__(f"node {node} ({socket.gethostname()}): {why}")
        self.node, self.why = node, why

    def __reduce__(self):  # crosses Ray's process boundary intact
        return NodeUnfit, (self.node, self.why)


def check_node(spec: TrialSpec) -> None:
    """On the node that runs the trial, before it writes anything: the trial root is the one the driver
    wrote its marker into (the shared --storage-path, mounted at the same path) and the MLflow store is
    the one that holds the sweep's run. A node that joined later without them fails loudly."""
    node = _node()
    if spec.marker:
        marker = Path(spec.marker)
        try:
            seen = marker.read_text().strip()
        except OSError:
            seen = None
        if seen != spec.sweep_id:
            what = "no sweep marker" if seen is None else "another sweep's marker"
            raise NodeUnfit(node, f"{marker.parent} is not this sweep's trial root here ({what}): mount "
                                  "--storage-path at the same path on every node")
    if spec.track and spec.parent_run_id:
        from mdd.paths import default_tracking_uri
        from mdd.redact import redact

        uri = default_tracking_uri()
        if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).exists():
            raise NodeUnfit(node, f"the MLflow store {uri} does not exist here: a sweep across nodes logs to an "
                                  "MLflow server (MLFLOW_TRACKING_URI=http://HOST:PORT)")
        try:
            tracking.client().get_run(spec.parent_run_id)
        except Exception as exc:  # noqa: BLE001 (any failure means this node does not see the sweep's store)
            raise NodeUnfit(node, f"the MLflow store {redact(uri)} has no run {spec.parent_run_id} "
                                  f"({exc.__class__.__name__}): this node does not log to the sweep's store") from None


def run_trial(spec: TrialSpec, reporter: Reporter | None = None) -> TrialResult:
    start = time.perf_counter()
    check_node(spec)
    schedule = Schedule.parse(spec.schedule)
    tasks = [get_task(name) for name in spec.tasks]
    for task in tasks:
        task.validate_schedule(schedule)
    work = Path(spec.work_dir)
    attempt = _Attempt(work, spec.number)
    spec.save(work / SPEC_FILE)
    datasets = {t.name: spec.datasets[t.name].open(t) for t in tasks}
    cfgs = {(t.name, seed): resolve(spec.profile, t.overrides_for(spec.profile), {**spec.overrides, "train.seed": seed})
            for t in tasks for seed in spec.seeds}
    total = next(iter(cfgs.values())).train.steps
    stops = rung_steps(total, spec.rungs)
    params = {"trial": spec.number, "schedule": str(schedule), "jumps": json.dumps(list(schedule.jumps)),
              "horizon": schedule.horizon, "span": schedule.span, "profile": spec.profile,
              "seeds": json.dumps(spec.seeds), "tasks": ",".join(spec.tasks), "rungs": len(stops),
              **{f"override.{k}": v for k, v in spec.overrides.items()}}
    tags = {"mdd.schedule": str(schedule), "mdd.profile": spec.profile, "mdd.kind": "trial",
            "mdd.trial": str(spec.number), "mdd.work_dir": str(work.resolve())}

    def evaluate_all(episodes: int) -> dict[str, list[float]]:
        per_task: dict[str, list[float]] = {t.name: [] for t in tasks}
        for t in tasks:
            for seed in spec.seeds:
                res = evaluate(work / t.name / f"seed{seed}", episodes, seed=1000 + seed, progress=False,
                               track=spec.track, device=spec.overrides.get("train.device"), once=True)
                per_task[t.name].extend(res.normalized)
        return per_task

    run_id = _trial_run_id(work)  # a retried attempt continues the run its first attempt opened
    rungs = json.loads((work / RUNGS_FILE).read_text()) if (work / RUNGS_FILE).exists() else {}
    with tracking.run(spec.experiment, run_name=f"trial {spec.number} {schedule}", params=params, tags=tags,
                      parent_run_id=spec.parent_run_id, enabled=spec.track, run_id=run_id,
                      unique=("mdd.kind", "mdd.work_dir")) as trial_run:
        _save_trial_run_id(work, trial_run.run_id)
        if run_id is None:
            with tempfile.TemporaryDirectory() as tmp:
                # PNG only: the dashboard shows it, and a PDF per trial doubles the figure's cost
                for fig in schedule_diagram({str(schedule): schedule}, Path(tmp) / "schedule", formats=(".png",)):
                    trial_run.artifact(str(fig))
        for rung, stop in enumerate(stops):
            for t in tasks:
                for seed in spec.seeds:
                    run_dir = work / t.name / f"seed{seed}"
                    resumed = _checkpoint_step(run_dir)
                    if resumed is not None and resumed >= stop:
                        continue  # this rung's training was done by an earlier attempt
                    attempt.log(f"train {t.name} seed{seed}: " +
                                (f"resumed from step {resumed}" if resumed is not None else "from step 0") +
                                f" to step {stop}")
                    train(t, schedule, cfgs[(t.name, seed)], datasets[t.name], run_dir,
                          resume=resumed is not None, profile=spec.profile,
                          dataset_source=spec.datasets[t.name].path, progress=False, track=spec.track,
                          stop_after=stop, experiment=spec.experiment, parent_run_id=trial_run.run_id,
                          extra_tags={"mdd.trial": str(spec.number), "mdd.seed": str(seed)},
                          # a resumed trial runs where the sweep runs now, not where its checkpoint did
                          device_override=spec.overrides.get("train.device"))
            if rung == len(stops) - 1:
                break
            done = rungs.get(str(rung))
            if done is not None and done["step"] == stop:  # an earlier attempt evaluated and reported it
                per_task, prune = done["per_task"], done["pruned"]
                value, se, scores = _summaries(per_task)
                attempt.log(f"rung {rung + 1} at step {stop}: {value:.2f}, recorded by an earlier attempt")
            else:
                per_task = evaluate_all(spec.rung_episodes)
                value, se, scores = _summaries(per_task)
                attempt.log(f"rung {rung + 1} at step {stop}: {value:.2f}")
                if trial_run.last_step("rung/score") < stop:  # an attempt that died at the report logged it
                    trial_run.metrics({"rung/score": value}, step=stop)
                prune = reporter is not None and bool(
                    reporter.report_values(spec.number, episode_steps(rung, per_task)) if spec.paired
                    else reporter.report(spec.number, value, rung))
                rungs[str(rung)] = {"step": stop, "per_task": per_task, "pruned": prune}
                atomic.write_json(work / RUNGS_FILE, rungs)
            if prune:
                seconds = time.perf_counter() - start
                # the dashboard's runs table shows names: the outcome goes into it
                trial_run.tags({"mdd.state": "pruned",
                                "mlflow.runName": f"trial {spec.number} {schedule}: pruned at rung {rung + 1} ({value:.1f})"})
                if trial_run.last_step("time/seconds") < 0:  # a retry of an attempt that died after logging it
                    trial_run.metrics({"time/seconds": seconds})
                return TrialResult(spec.number, str(schedule), True, value, se, scores, rung, seconds, trial_run.run_id)
        value, se, scores = _summaries(evaluate_all(spec.episodes))
        seconds = time.perf_counter() - start
        metrics = {"score/mean": value, "score/se": se, "time/seconds": seconds}
        for name, s in scores.items():
            metrics[f"score/{name}"] = s["mean"]
            metrics[f"score_se/{name}"] = s["se"]
        if trial_run.last_step("score/mean") < total:  # not when an attempt that died had logged them
            trial_run.metrics(metrics, step=total)
        trial_run.tags({"mdd.state": "complete", "mlflow.runName": f"trial {spec.number} {schedule}: {value:.1f} ± {se:.1f}"})
        attempt.log(f"complete: {value:.2f} ± {se:.2f} ({seconds:.0f} s)")
        return TrialResult(spec.number, str(schedule), False, value, se, scores, len(stops) - 1, seconds,
                           trial_run.run_id)
