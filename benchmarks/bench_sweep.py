"""Sweep throughput: trials per hour of one mdd-sweep command under two commits, cold and warm caches.

Each commit is checked out into a scratch worktree (outside this repository) and runs the same
sweep in its own folder, unpruned and with the random sampler unless ``--pruning`` (a pruned trial
does less work, and which trials are pruned, or which schedules TPE proposes next, depends on each
commit's scores; a commit whose Ray reporter ignored the space's pruner, as every one before the
fix did, is patched in its scratch worktree to honour it), in this order: baseline cold, change cold,
baseline warm, change warm; with ``--rounds N`` each cache state N times, the order of the two
commits reversed in every other round (ABBA), so a machine that drifts slower or faster over the
run does not favour the commit that runs last, and each cache state's ratio is pooled over rounds
(``--change-first`` starts with the change, to complete an earlier run's round in the other order).
"Cold" starts from empty compile caches (inductor's with its precompiled headers, and the one mdd's
CPU kernels are built into, as on a fresh machine); "warm" reuses the caches its own cold run left.
Both commits read one dataset, generated before any timing. Each arm records the share of the
machine's CPU time the hypervisor stole meanwhile (``steal``): on a shared cloud VM it moves a wall
time by itself, so a round whose arms were stolen from unequally says so. With ``--quickstart`` the
README's main job also runs under each commit, cold. With ``--breakdown`` a probe measures, in one
process per commit, what a trial pays beyond its steady work: the training graph's compilation (a
first and a second trainer in the process), an evaluation's first decision (the 1st, 2nd and 9th
evaluation in the process: dynamo's recompile limit is 8) and the steady step and decision.

    python benchmarks/bench_sweep.py --baseline 12f9cde --change HEAD --json sweep.json
    python benchmarks/bench_sweep.py --preset full --quickstart      # the issue's command as it is
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SWEEP = ["maze2d", "--profile", "quick", "--tasks", "maze2d-umaze", "--trials", "8", "--workers", "2"]
PRESETS = {
    # the quick profile as it is: about 45 minutes per arm on 2 cores
    "full": [],
    # the same sweep, compiling the same graphs, with less steady work per trial: 300 training
    # steps, 8 candidates and 5 DDIM steps per decision, 2 episodes per evaluation (3 per trial)
    "short": ["--set", "train.steps=300", "--set", "plan.candidates=8", "--set", "plan.sampling_steps=5",
              "--set", "eval.rung_episodes=2", "--episodes", "2"],
}
QUICKSTART = ["maze2d", "--profile", "quick", "--tasks", "maze2d-umaze", "--trials", "2", "--workers", "2",
              "--rungs", "1"]

PROBE = r"""
import json, sys, tempfile, time
from pathlib import Path
import torch
from mdd import checkpoint
from mdd.cli import resolve_dataset
from mdd.config import resolve
from mdd.evaluate import load_policy
from mdd.schedule import Schedule
from mdd.tasks import get_task
from mdd.train import Trainer

task = get_task("maze2d-umaze")
ds, _ = resolve_dataset(task, None, 100_000, progress=False)
out = {}
for label in ("first", "second"):
    cfg = resolve("quick", task.overrides_for("quick"), {"train.seed": 0})
    trainer = Trainer(task, Schedule.parse("15x31" if label == "first" else "5x10,20x21"), cfg, ds)
    t0 = time.perf_counter(); trainer.train_step(); t1 = time.perf_counter()
    for _ in range(3): trainer.train_step()
    t2 = time.perf_counter()
    for _ in range(20): trainer.train_step()
    out[f"train_first_step_s/{label} trainer"] = t1 - t0
    out[f"train_step_ms/{label} trainer"] = (time.perf_counter() - t2) / 20 * 1000
run = Path(tempfile.mkdtemp())
obs = torch.randn(10, 4)
for n in range(1, 10):
    trainer.train_step()
    checkpoint.save(trainer.state_dict({}), run / checkpoint.NAME)
    policy = load_policy(run)[0]
    t0 = time.perf_counter(); policy.act(obs); t1 = time.perf_counter()
    for _ in range(5): policy.act(obs)
    if n in (1, 2, 9):
        out[f"eval_first_decision_s/evaluation {n}"] = t1 - t0
        out[f"decision_ms/evaluation {n}"] = (time.perf_counter() - t1) / 5 * 1000
    if hasattr(policy, "close"):
        policy.close()
print(json.dumps(out))
"""


def sh(*args: str, cwd: Path | None = None) -> str:
    return subprocess.run(args, cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def checkout(rev: str, where: Path) -> tuple[Path, str]:
    commit = sh("git", "rev-parse", "--short", rev, cwd=REPO)
    path = where / f"src-{commit}"
    if not path.exists():
        sh("git", "worktree", "prune", cwd=REPO)  # entries of scratch folders deleted since
        sh("git", "worktree", "add", "--detach", str(path), commit, cwd=REPO)
    return path, commit


REPORTER_BUG = "optuna.load_study(study_name=study_name, storage=storage_url)"


def honour_no_pruner(src: Path) -> bool:
    """Before the fix the Ray reporter loaded the study without its pruner, so optuna's median
    pruner pruned trials of a ``pruner: none`` space. Patch that worktree; True if it was patched."""
    runner = src / "mdd" / "sweep" / "runner.py"
    text = runner.read_text()
    if REPORTER_BUG not in text:
        return False
    runner.write_text(text.replace(REPORTER_BUG, REPORTER_BUG[:-1] + ", pruner=optuna.pruners.NopPruner())"))
    return True


def env_for(src: Path, cache: Path, data: Path, home: Path) -> dict[str, str]:
    # Inductor keeps its precompiled headers under the temp directory, not TORCHINDUCTOR_CACHE_DIR:
    # TMPDIR makes them part of this cache (Ray's session folder stays in /tmp).
    (cache / "tmp").mkdir(parents=True, exist_ok=True)
    return {**os.environ, "PYTHONPATH": str(src), "TORCHINDUCTOR_CACHE_DIR": str(cache / "inductor"),
            "TMPDIR": str(cache / "tmp"), "RAY_TMPDIR": "/tmp",
            "TORCH_EXTENSIONS_DIR": str(cache / "extensions"), "MDD_DATA_DIR": str(data),
            "MLFLOW_TRACKING_URI": f"sqlite:///{home / 'mlflow.db'}", "PYTHONWARNINGS": "ignore",
            "RAY_ADDRESS": "", "TQDM_DISABLE": "1"}


def cpu_times() -> list[int] | None:
    """The machine's CPU time so far, in clock ticks, by kind (/proc/stat's first line: user, nice,
    system, idle, iowait, irq, softirq, steal, ...); None where there is no /proc/stat."""
    try:
        with open("/proc/stat") as f:
            return [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def steal_percent(before: list[int] | None, after: list[int] | None) -> float | None:
    """The share of the machine's CPU time between two ``cpu_times`` that the hypervisor gave to
    other guests (steal): on a shared cloud VM it moves a run's wall time by itself."""
    if not before or not after or len(before) < 8:
        return None
    delta = [b - a for a, b in zip(before, after)]
    busy_and_idle = sum(delta[:8])  # guest times are already counted in user and nice
    return round(100.0 * delta[7] / busy_and_idle, 1) if busy_and_idle else None


def steal_text(r: dict) -> str:
    return "" if r.get("steal_pct") is None else f"{r['steal_pct']:.1f}%"


def run_sweep(src: Path, args: list[str], cache: Path, data: Path, home: Path, log: Path) -> dict:
    """One mdd-sweep in a fresh folder ``home``: its wall time, the CPU time stolen from the machine
    meanwhile, and what its study recorded."""
    home.mkdir(parents=True)
    out = home / "sweep"
    code = "import sys; from mdd.cli import sweep_main; sys.exit(sweep_main(sys.argv[1:]))"
    ticks = cpu_times()
    start = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.run([sys.executable, "-c", code, *args, "--out", str(out)], cwd=home, stdout=f,
                              stderr=subprocess.STDOUT, env=env_for(src, cache, data, home))
    wall = time.perf_counter() - start
    steal = steal_percent(ticks, cpu_times())
    if proc.returncode:
        raise SystemExit(f"mdd-sweep failed under {src.name} (exit {proc.returncode}): see {log}")
    import optuna

    meta = json.loads((out / "sweep.json").read_text())
    study = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
    trained = [t for t in study.trials if "seconds" in t.user_attrs and "duplicate_of" not in t.user_attrs]
    return {"schedules": sorted(t.user_attrs["schedule"] for t in trained),
            "pruned": sorted(t.user_attrs["schedule"] for t in trained if t.state == optuna.trial.TrialState.PRUNED),
            "wall_s": wall, "steal_pct": steal, "trained": len(trained), "trials_per_hour": 3600 * len(trained) / wall,
            "trial_s": sorted(round(t.user_attrs["seconds"], 1) for t in trained),
            "split_s": split(Path(t.user_attrs["work_dir"]) for t in trained),
            "scores": {t.user_attrs["schedule"]: round(t.value, 2) for t in trained if t.value is not None}}


def split(works) -> dict[str, float]:
    """Where the trials' time went, summed over them: training (its checkpoints' train_seconds,
    first-step compilation included) and evaluation (every eval-step*.json, first-decision
    compilation included)."""
    import torch

    train = evaluate = 0.0
    for work in works:
        for ckpt in work.glob("*/seed*/checkpoint.pt"):
            train += float(torch.load(ckpt, weights_only=True, map_location="cpu").get("train_seconds", 0.0))
        for ev in work.glob("*/seed*/eval-step*.json"):
            evaluate += float(json.loads(ev.read_text())["seconds"])
    return {"train": round(train, 1), "evaluate": round(evaluate, 1)}


def probe(src: Path, cache: Path, data: Path, home: Path) -> dict:
    home.mkdir(parents=True, exist_ok=True)
    env = {**env_for(src, cache, data, home), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", PROBE], cwd=home, capture_output=True, text=True, env=env)
    if proc.returncode:
        raise SystemExit(f"the probe failed under {src.name}: {proc.stderr[-1500:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def machine() -> str:
    sys.path.insert(0, str(REPO))
    from mdd.provenance import machine as described  # with the CPU's family, model and bf16 units

    return described()


def arm_order(revs: dict, round_: int, change_first: bool = False) -> list:
    """The (label, source) pairs of one round in the order they run: ABBA over rounds, starting with
    the baseline unless ``change_first``."""
    items = list(revs.items())
    return items if (round_ + change_first) % 2 == 0 else items[::-1]


def pooled(runs: dict, caches: list[str]) -> dict:
    """Per cache state: both commits' walls summed over rounds (the same trials in each), their ratio,
    and each round's own ratio."""
    out = {}
    for state in caches:
        pairs = {}
        for name, r in runs.items():
            label, rest = name.split(" ", 1)
            if rest.split(" #")[0] == state and label in ("baseline", "change"):
                pairs.setdefault(r.get("round", 1), {})[label] = r["wall_s"]
        full = [p for _, p in sorted(pairs.items()) if len(p) == 2]
        if full:
            base, change = sum(p["baseline"] for p in full), sum(p["change"] for p in full)
            out[state] = {"baseline_s": base, "change_s": change, "speedup": base / change,
                          "rounds": [p["baseline"] / p["change"] for p in full]}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--baseline", default="12f9cde", help="the commit to measure against")
    p.add_argument("--change", default="HEAD", help="the commit with the change")
    p.add_argument("--preset", choices=sorted(PRESETS), default="short", help="the sweep's settings beyond SWEEP")
    p.add_argument("--caches", default="cold,warm", help="which cache states to run the sweep in, in order (none: skip it)")
    p.add_argument("--rounds", type=int, default=1,
                   help="runs of each cache state per commit, the commits' order reversed every other round")
    p.add_argument("--change-first", action="store_true",
                   help="start every cache state with the change (to reverse an earlier run's order)")
    p.add_argument("--pruning", action="store_true",
                   help="keep the space's pruner (then the commits' trials may do different work)")
    p.add_argument("--quickstart", action="store_true", help="also time the README's main job, cold, under each")
    p.add_argument("--breakdown", action="store_true", help="also probe compile and steady costs under each")
    p.add_argument("--work", type=Path, default=None, help="scratch folder (default: a new temporary one)")
    p.add_argument("--json", type=Path, default=None, help="write every figure here")
    p.add_argument("--keep-sources", action="store_true", help="keep the commits' worktrees in --work")
    args = p.parse_args(argv)
    caches = [c for c in args.caches.split(",") if c and c != "none"]
    if not set(caches) <= {"cold", "warm"}:
        p.error(f"--caches {args.caches!r}: a comma-separated choice of cold, warm (or none)")
    if args.rounds < 1:
        p.error(f"--rounds {args.rounds}: at least 1")
    work = args.work or Path(tempfile.mkdtemp(prefix="mdd-bench-sweep-"))
    work.mkdir(parents=True, exist_ok=True)
    revs = {label: checkout(rev, work) for label, rev in (("baseline", args.baseline), ("change", args.change))}
    data = work / "data"
    sweep_args = SWEEP + PRESETS[args.preset]
    patched: list[str] = []
    if not args.pruning:  # pruned trials do less work, and which are pruned depends on each commit's scores
        text = (revs["change"][0] / "mdd" / "sweep" / "spaces" / "maze2d.yaml").read_text()
        space = work / "maze2d-unpruned.yaml"
        space.write_text(re.sub(r"(?m)^pruner:.*$", "pruner: none", re.sub(r"(?m)^sampler:.*$", "sampler: random", text)))
        sweep_args += ["--space", str(space)]
        patched = [label for label, (src, _) in revs.items() if honour_no_pruner(src)]
        if patched:
            print(f"patched so that `pruner: none` holds on Ray: {', '.join(patched)}", flush=True)
    print(f"machine: {machine()}; sweep: mdd-sweep {' '.join(sweep_args)}", flush=True)
    # the dataset and reference scores once, before any timing, so no arm pays for them
    prep = subprocess.run([sys.executable, "-c", "from mdd.cli import resolve_dataset; from mdd.tasks import get_task; "
                           "t = get_task('maze2d-umaze'); resolve_dataset(t, None, 100_000, progress=False); "
                           "t.reference_scores()"], env=env_for(revs["change"][0], work / "prep-cache", data, work),
                          capture_output=True, text=True)
    if prep.returncode:
        raise SystemExit(f"dataset preparation failed: {prep.stderr[-1000:]}")
    results: dict = {"machine": machine(), "sweep": sweep_args, "commits": {k: v[1] for k, v in revs.items()},
                     "date": time.strftime("%Y-%m-%d"), "runs": {},
                     "patched_reporter": patched}
    for cache_state in caches:
        for round_ in range(args.rounds):
            order = arm_order(revs, round_, args.change_first)
            for label, (src, commit) in order:
                cache = work / f"caches-{commit}"
                if cache_state == "cold":
                    shutil.rmtree(cache, ignore_errors=True)
                name = f"{label} {cache_state}" + (f" #{round_ + 1}" if round_ else "")
                home = work / f"{label}-{cache_state}-{time.strftime('%H%M%S')}"
                r = run_sweep(src, sweep_args, cache, data, home, work / f"{label}-{cache_state}-{round_ + 1}.log")
                results["runs"][name] = r | {"commit": commit, "round": round_ + 1}
                print(f"{name:<19} {commit}: {r['trained']} trials in {r['wall_s']:.0f} s = {r['trials_per_hour']:.1f} "
                      f"trials/hour; steal {steal_text(r) or 'unknown'}; trial s {r['trial_s']}; summed over trials {r['split_s']}", flush=True)
    if args.quickstart:
        for label, (src, commit) in revs.items():
            cache = work / f"quickstart-caches-{commit}"
            shutil.rmtree(cache, ignore_errors=True)
            home = work / f"quickstart-{label}"
            r = run_sweep(src, QUICKSTART, cache, data, home, work / f"quickstart-{label}.log")
            results["runs"][f"quickstart {label}"] = r | {"commit": commit}
            print(f"quickstart {label:<8} {commit}: {r['wall_s']:.0f} s; steal {steal_text(r) or 'unknown'}; scores {r['scores']}", flush=True)
    if args.breakdown:
        for label, (src, commit) in revs.items():
            results[f"breakdown {label}"] = b = probe(src, work / f"caches-{commit}", data, work / f"probe-{label}")
            print(f"breakdown {label:<8} {commit}: " + "; ".join(f"{k} {v:.2f}" for k, v in b.items()), flush=True)
    for name, r in results["runs"].items():
        base = results["runs"].get(name.replace("change", "baseline"))
        if not args.pruning and base is not None and base is not r and (
                base["schedules"], base["pruned"]) != (r["schedules"], r["pruned"]):
            print(f"WARNING: {name} trained other schedules than its baseline: not the same work", flush=True)
    print()
    print("| run | commit | trials | wall s | steal | trials/hour | vs baseline |")
    print("|---|---|---|---|---|---|---|")
    for name, r in results["runs"].items():
        base = results["runs"].get(name.replace("change", "baseline"))
        ratio = f"{r['trials_per_hour'] / base['trials_per_hour']:.2f}x" if base is not None and base is not r else ""
        print(f"| {name} | {r['commit']} | {r['trained']} | {r['wall_s']:.0f} | {steal_text(r)} | {r['trials_per_hour']:.1f} | {ratio} |")
    if args.rounds > 1:
        results["pooled"] = pooled(results["runs"], caches)
        for state, ratio in results["pooled"].items():
            print(f"{state}, pooled over {args.rounds} rounds: {ratio['baseline_s']:.0f} s against {ratio['change_s']:.0f} s "
                  f"= {ratio['speedup']:.2f}x (rounds {', '.join(f'{x:.2f}x' for x in ratio['rounds'])})")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    if not args.keep_sources:
        for src, _ in revs.values():
            sh("git", "worktree", "remove", "--force", str(src), cwd=REPO)
    print(f"logs and sweep folders in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
