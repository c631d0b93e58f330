"""The results ledger: every evaluated run as one JSON line, committed with the code.

An MLflow store lives and dies with its machine; the ledger (``reports/runs.jsonl`` by
default) is plain text in the repository, so anyone can rebuild the report from a fresh clone.
One record per (run, evaluated step): what was trained (task, method, schedule, profile, the
full config and its hash, seed, data generator and version, commit), how far (steps, of how
many planned), and what it scored (every episode's normalized score, evaluation seed, wall times).

Records are appended by ``mdd-train --eval-at ... --ledger`` and ``mdd-eval --ledger`` as
they are measured, or copied from a store with ``mdd-report export``.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Iterable

from mdd import atomic, checkpoint, provenance
from mdd.config import Config, apply_overrides
from mdd.errors import MddError

DEFAULT = Path("reports") / "runs.jsonl"
FORMAT = 1
REQUIRED = ("id", "task", "method", "schedule", "profile", "seed", "steps", "planned_steps", "normalized")
# Settings that change how a run is executed or logged, not what it computes: left out of the
# hash, so the seeds of one setting share it.
_UNHASHED = {("train", "seed"), ("train", "threads"), ("train", "device"), ("train", "gpus"),
             ("train", "log_every"), ("train", "checkpoint_every"), ("eval", "episodes"),
             ("eval", "rung_episodes"), ("plan", "num_envs"), ("plan", "autotune"), ("plan", "gemm"),
             ("plan", "freeze"), ("plan", "keep_freed_memory"), ("train", "keep_freed_memory")}
# Keys added to the config after records existed, with the value that computes what the records
# without them computed: left out of the hash at that value, so an old record and a new one of the
# same setting hash alike. A key added later must be listed here (or in _UNHASHED); a test checks.
NEUTRAL = {("invdyn", "batch_size"): 0, ("invdyn", "updates_per_step"): 1, ("invdyn", "kind"): "diffusion",
           ("planner", "target"): "state", ("plan", "clip"): False}


def config_hash(config: dict[str, dict[str, Any]]) -> str:
    """A hash of what a config computes, from the record's own config (never today's defaults):
    execution settings and keys at their neutral value are left out."""
    kept = {s: {k: v for k, v in sec.items() if (s, k) not in _UNHASHED and NEUTRAL.get((s, k), object()) != v}
            for s, sec in config.items()}
    return hashlib.sha256(json.dumps(kept, sort_keys=True).encode()).hexdigest()[:12]


def _record(*, run_id: str, task: str, method: str, schedule: str, profile: str, config: dict, steps: int,
            dataset: str, generator: str, generator_version: str, dataset_steps: int | None, commit: str,
            normalized: list[float], eval_seed: int, train_seconds: float | None, eval_seconds: float | None,
            machine: str, recipe: int | None, eval_recipe: int | None, precision: str = "",
            eval_precision: str = "", commits: list[str] | None = None, sweep_trial: int | None = None) -> dict[str, Any]:
    from mdd.report.variants import variant_of
    from mdd.tasks import get_task

    cfg = Config.from_dict(config)
    full = cfg.to_dict()
    planned = cfg.bc.steps if method == "bc" else cfg.train.steps
    scores = [round(float(x), 4) for x in normalized]
    return {
        "format": FORMAT, "id": f"{run_id}@{steps}", "run_id": run_id, "task": task, "domain": get_task(task).domain,
        "method": method, "schedule": schedule, "profile": profile, "config_hash": config_hash(config),
        "variant": variant_of(full, profile, task, method),  # against the profile as it is today
        "seed": cfg.train.seed, "steps": int(steps), "planned_steps": int(planned),
        "dataset": Path(dataset).name if dataset else "", "dataset_steps": dataset_steps,
        "data_generator": generator, "data_generator_version": generator_version, "commit": commit,
        "recipe": recipe,  # mdd.provenance.RECIPE of the code that trained it; None: not recorded
        "eval_recipe": eval_recipe,  # and of the code that evaluated it; None: not recorded (the same)
        "commits": commits or [commit],  # every commit that trained a part of it (resumed runs), first first
        # How the networks computed: "bf16" or "fp32" in training ("bf16+fp32": resumed on another
        # machine) and in this evaluation; "" where not recorded (records before 2026-12-20).
        "precision": precision, "eval_precision": eval_precision,
        "episodes": len(scores), "eval_seed": int(eval_seed),
        # A sweep trial's run (the trial's number): chosen on these very runs, so never in a table cell
        "sweep_trial": sweep_trial,
        "normalized_mean": round(sum(scores) / len(scores), 4) if scores else None, "normalized": scores,
        "train_seconds": None if train_seconds is None else round(float(train_seconds), 1),
        "eval_seconds": None if eval_seconds is None else round(float(eval_seconds), 1),
        "machine": machine, "recorded": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": full,
    }


def record_from_run(run_dir: str | os.PathLike, result) -> dict[str, Any]:
    """The record of an evaluation (``mdd.evaluate.EvalResult``) of the run in ``run_dir``."""
    run_dir = Path(run_dir)
    info = json.loads((run_dir / "run.json").read_text())
    state = checkpoint.load(run_dir / checkpoint.NAME)
    return _record(
        run_id=info.get("mlflow_run_id") or f"local:{run_dir.resolve()}", task=result.task,
        method=info.get("method", "mdd"), schedule=info["schedule"] if info.get("method", "mdd") == "mdd" else "",
        profile=info.get("profile", "custom"), config=json.loads(state["config"]), steps=result.step,
        dataset=info.get("dataset", ""), generator=info.get("dataset_generator", "user"),
        generator_version=info.get("dataset_generator_version", ""), dataset_steps=info.get("dataset_steps"),
        commit=info.get("commit") or provenance.commit(), normalized=result.normalized, eval_seed=result.seed,
        train_seconds=state.get("train_seconds"), eval_seconds=result.seconds, machine=provenance.machine(),
        recipe=info.get("recipe"), eval_recipe=getattr(result, "recipe", None),
        precision=info.get("precision", ""), eval_precision=getattr(result, "precision", ""),
        commits=info.get("commits"))


def read(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Every record of a ledger file; a malformed line is named and refused."""
    path = Path(path)
    if not path.exists():
        raise MddError(f"no results ledger at {path}")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise MddError(f"{path}:{n}: not a JSON record ({exc.msg})") from None
        missing = [k for k in REQUIRED if k not in rec] if isinstance(rec, dict) else list(REQUIRED)
        if missing:
            raise MddError(f"{path}:{n}: ledger record lacks {', '.join(missing)}")
        out.append(rec)
    return out


def append(path: str | os.PathLike, records: Iterable[dict[str, Any]]) -> int:
    """Add the records whose id the ledger lacks; returns how many were added. The file is
    rewritten through a temporary file and a rename, so a crash never leaves half a line."""
    path = Path(path)
    old = read(path) if path.exists() else []
    have = {r["id"] for r in old}
    new = []
    for rec in records:
        if rec["id"] not in have:
            have.add(rec["id"])
            new.append(rec)
    if not new:
        return 0
    path.parent.mkdir(parents=True, exist_ok=True)
    from filelock import FileLock

    with FileLock(str(path) + ".lock"):
        text = path.read_text() if path.exists() else ""
        if text and not text.endswith("\n"):
            text += "\n"
        _replace(path, text + "".join(json.dumps(r) + "\n" for r in new))  # field order as written: config last
    return len(new)


def _replace(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (callers hold the lock)."""
    atomic.write_text(path, text)


def retire(path: str | os.PathLike, ids: Iterable[str], why: str) -> int:
    """Mark records as retired (``"retired": why``): they stay in the ledger, the tables leave
    them out. Every id must be in the ledger; returns how many were newly marked."""
    path = Path(path)
    ids = list(dict.fromkeys(ids))
    if not why.strip():
        raise MddError("retiring records needs a reason (--why)")
    from filelock import FileLock

    with FileLock(str(path) + ".lock"):
        records = read(path)
        unknown = sorted(set(ids) - {r["id"] for r in records})
        if unknown:
            raise MddError(f"{path} has no record {unknown[0]!r}" + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else ""))
        marked = 0
        for rec in records:
            if rec["id"] in ids and not rec.get("retired"):
                rec["retired"], marked = why, marked + 1
        _replace(path, "".join(json.dumps(r) + "\n" for r in records))
    return marked


# -- from an MLflow store -------------------------------------------------------------------
def _config_from_params(params: dict[str, str]) -> dict:
    cfg = Config()
    sections = set(cfg.to_dict())
    apply_overrides(cfg, {k: v for k, v in params.items() if k.partition(".")[0] in sections and "." in k})
    return cfg.to_dict()


def from_store(uri: str, progress: bool = False) -> list[dict[str, Any]]:
    """A record for every evaluated step of every training run in the store."""
    from tqdm.auto import tqdm

    from mdd import tracking

    client = tracking.client(uri)
    try:
        ids = [e.experiment_id for e in client.search_experiments()]
    except Exception as exc:
        raise MddError(f"cannot read the MLflow store {uri}: {exc}") from None
    if not ids:
        return []
    runs = [r for r in client.search_runs(ids, filter_string="metrics.`eval/normalized_mean` > -1e30",
                                          max_results=50_000) if "mdd.task" in r.data.tags]
    out = []
    for run in tqdm(runs, desc="export", disable=not progress):
        out += _records_of_run(client, run)
    return out


def _records_of_run(client, run) -> list[dict[str, Any]]:
    rid, tags, params = run.info.run_id, run.data.tags, run.data.params
    config = _config_from_params(params)
    method = tags.get("mdd.method", "mdd")
    history = client.get_metric_history(rid, "eval/normalized_mean")
    seconds = sorted((h.step, h.value) for h in client.get_metric_history(rid, "time/train_seconds"))
    cumulative = "mdd.commit" in tags  # runs older than the ledger logged each resumed piece on its own
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for step in sorted({h.step for h in history}):
            result = _download_eval(client, rid, step, tmp)
            if result is None:
                continue  # evaluated before evaluations attached their episodes
            upto = [v for s, v in seconds if s <= step]
            train_seconds = (upto[-1] if cumulative else sum(upto)) if upto else None
            out.append(_record(
                run_id=rid, task=tags["mdd.task"], method=method,
                schedule=tags.get("mdd.schedule", "") if method == "mdd" else "",
                profile=tags.get("mdd.profile", "custom"), config=config, steps=step,
                dataset=params.get("dataset", ""), generator=tags.get("mdd.dataset_generator", "user"),
                generator_version=tags.get("mdd.dataset_generator_version", ""), dataset_steps=None,
                commit=tags.get("mdd.commit", ""), normalized=result["normalized"], eval_seed=result.get("seed", 0),
                train_seconds=train_seconds, eval_seconds=result.get("seconds"), machine=tags.get("mdd.machine", ""),
                recipe=int(tags["mdd.recipe"]) if tags.get("mdd.recipe", "").isdigit() else None,
                eval_recipe=result.get("recipe"), precision=tags.get("mdd.precision", ""),
                eval_precision=result.get("precision", ""), commits=tags.get("mdd.commits", "").split() or None,
                sweep_trial=int(tags["mdd.trial"]) if tags.get("mdd.trial", "").isdigit() else None))
    return out


def _download_eval(client, run_id: str, step: int, tmp: str) -> dict | None:
    for artifact in (f"evals/eval-step{step}.json", "eval.json"):
        try:
            data = json.loads(Path(client.download_artifacts(run_id, artifact, tmp)).read_text())
        except Exception:
            continue
        if int(data.get("step", -1)) == step and data.get("normalized"):
            return data
    return None
