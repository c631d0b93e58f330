"""The sweep at cluster scale on one machine: what the harness itself costs as workers and trials grow,
beside Ray Tune on the same work.

    sudo python benchmarks/bench_scale.py [--workers 4 8 16 32] [--lengths 5 60] [--rounds 3]
        [--prune-workers 16] [--harness mdd tune] [--json FILE] [--figure FILE]

Real parts (cluster_drill's): PostgreSQL 15 holding the Optuna study and MLflow's backend, an
``mlflow server``, a Ray head (token authentication on) advertising one logical CPU per worker,
so that W workers are W Ray actors sharing this machine's cores. The trials are stubs
(``benchmarks/stub``): their training and evaluation sleep a fixed time and log what the real ones
log (losses every ``train.log_every`` steps, checkpoints, rung and final evaluations with their
artifacts), so what remains is the harness's cost: the driver's ask/tell on PostgreSQL, MLflow's
writes, Ray's scheduling, the hand-over of a finished trial's slot, the tail of a study.

Each configuration runs ``rounds x workers`` trials of one length (``--lengths``, seconds), without
pruning, and with ``--prune-workers`` also a pruning mix (two rungs, a median pruner for mdd and
ASHA for Ray Tune: about half the trials stop at their first rung). Ray Tune runs the same stub
work: ``Tuner`` with ``OptunaSearch`` over the same schedule space, the same concurrency, and
``MLflowLoggerCallback`` on the same server. Per run it records:
- ``utilization``: stub work done (the seconds the stubs slept, pruned trials' partial work
  included) over workers x wall time, the wall from the driver's start to its exit (startup, every
  harness call and the tail count against it); ``busy_utilization`` the same over the window from
  the first piece of work's start to the last one's end (no startup, no tail);
- ``trials_per_hour`` beside ``ideal_per_hour`` (workers x 3600 / the mean work of a finished trial);
- ``driver_cpu_per_trial`` (the driver process's user+system seconds over the trials finished) and,
  for mdd, ``storage_seconds_per_trial`` (wall time inside Optuna's storage calls);
- ``tail_seconds``: from the last trial's end to the driver's exit;
- ``driver_peak_mb`` and ``worker_peak_mb`` (the largest resident set of one worker process).

On 2 cores the workers' start (each imports torch, as a real worker does) competes for the same
cores that a cluster would give every node: the figures are an upper bound on the harness's cost.
Needs root (PostgreSQL as ``postgres``) and ``ray[tune]`` for the Tune runs (not an mdd dependency).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from cluster_drill import BIN, Drill, _kill, session_pids  # noqa: E402

STUB = HERE / "stub"
STEPS, LOG_EVERY, CHECKPOINT_EVERY, EPISODES, RUNG_EPISODES = 10_000, 200, 1000, 20, 5
SPACE = """domain: maze2d
horizon: 32
segments: {{min: 1, max: 3}}
jump: {{low: 2, high: 30}}
profile: smoke
fidelity: {{rungs: {rungs}, episodes: {rung_episodes}}}
episodes: {episodes}
sampler: tpe
pruner: {pruner}
overrides: {{train.steps: {steps}, train.log_every: {log_every}, train.checkpoint_every: {checkpoint_every},
            train.threads: 1, train.compile: false, plan.compile: false}}
"""


def stub_path(checkout: Path = HERE.parent) -> str:
    """PYTHONPATH for the driver and the workers: the stubs, then ``checkout``'s mdd (this one's by
    default, never an installed one)."""
    return os.pathsep.join(p for p in (str(STUB), str(checkout), os.environ.get("PYTHONPATH", "")) if p)


# -- what the stubs and the driver left behind -----------------------------------------------------
def stub_work(log: Path) -> tuple[float, float | None, float | None, int]:
    """(seconds of stub work, the last piece's end, the first piece's start, pieces, trials trained) from
    the stubs' JSON lines (a trial trains in one folder per task and seed)."""
    if not log.exists():
        return 0.0, None, None, 0, 0
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    if not rows:
        return 0.0, None, None, 0, 0
    return (sum(r["seconds"] for r in rows), max(r["end"] for r in rows), min(r["start"] for r in rows), len(rows),
            len({r["dir"] for r in rows}))


def _time_file(path: Path) -> dict:
    """``/usr/bin/time -f '%e %U %S %M'``'s line: wall, user, system seconds and peak KB."""
    wall, user, system, peak_kb = path.read_text().strip().splitlines()[-1].split()
    return {"wall": float(wall), "cpu": float(user) + float(system), "peak_mb": int(peak_kb) / 1024}


class PeakMemory(threading.Thread):
    """The largest resident set (VmHWM) any process whose command line contains ``needle`` reaches."""

    def __init__(self, needles: tuple[str, ...], every: float = 1.0):
        super().__init__(daemon=True)
        self.needles, self.every, self.peak_kb, self.seen = needles, every, 0, set()
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.wait(self.every):
            for entry in os.listdir("/proc"):
                if not entry.isdigit():
                    continue
                try:
                    cmd = Path(f"/proc/{entry}/cmdline").read_bytes().decode(errors="replace")
                    if not any(n in cmd for n in self.needles):
                        continue
                    status = Path(f"/proc/{entry}/status").read_text()
                except OSError:
                    continue
                self.seen.add(int(entry))
                for line in status.splitlines():
                    if line.startswith("VmHWM:"):
                        self.peak_kb = max(self.peak_kb, int(line.split()[1]))

    def stop(self) -> float:
        self.done.set()
        self.join(timeout=5)
        return self.peak_kb / 1024


# -- one run ----------------------------------------------------------------------------------
class Bench:
    def __init__(self, root: Path):
        self.root = root
        self.drill = Drill(root)
        self.pg = self.drill.postgres()
        self.tracking = self.drill.mlflow_server(self.pg, workers=2)
        self.data, self.shared = root / "data", root / "shared"  # one storage path, as a cluster's persists
        self.runs = 0
        # What a first sweep on fresh storage does once (the dataset, Maze2D's reference scores: 100
        # MuJoCo episodes at once, about 2 GB in the driver), done before the timed runs.
        warm = ("import sys; from pathlib import Path; from mdd.tasks import get_task; from mdd.cli import resolve_dataset; "
                "t = get_task('maze2d-umaze'); t.reference_scores(); resolve_dataset(t, None, 20000, root=Path(sys.argv[1]))")
        subprocess.run([sys.executable, "-c", warm, str(self.shared / "datasets")], check=True,
                       env={**self.drill.env, "MDD_DATA_DIR": str(self.data)}, capture_output=True)

    def close(self) -> None:
        self.drill.teardown()

    def _createdb(self, name: str) -> str:
        port = self.pg.rsplit(":", 1)[1]
        subprocess.run(["runuser", "-u", "postgres", "--", "createdb", "-h", "127.0.0.1", "-p", port, name],
                       check=True, capture_output=True)
        return f"{self.pg}/{name}"

    def run(self, harness: str, workers: int, length: float, prune: bool, rounds: int,
            tune_reuse: bool = False, checkout: Path = HERE.parent, label: str | None = None) -> dict:
        self.runs += 1
        tag = f"{harness}-w{workers}-t{length:g}-{'prune' if prune else 'full'}-{self.runs}"
        run_dir = self.root / tag
        run_dir.mkdir()
        stub_log = run_dir / "stub.jsonl"
        env = {"PYTHONPATH": stub_path(checkout),
               "MDD_STUB_SECONDS": str(length), "MDD_STUB_LOG": str(stub_log),
               "MDD_DATA_DIR": str(self.data), "MLFLOW_TRACKING_URI": self.tracking}
        head_procs = len(self.drill.procs)
        address = self.drill.ray_head(num_cpus=workers, env=env)
        trials = rounds * workers
        timing = run_dir / "driver.time"
        driver_log = run_dir / "driver.jsonl"
        peak = PeakMemory(("ray::TrialWorker", "ray::ImplicitFunc", "ray::_Inner"))
        if harness == "mdd":
            space = run_dir / "space.yaml"
            space.write_text(SPACE.format(rungs=2 if prune else 1, rung_episodes=RUNG_EPISODES, episodes=EPISODES,
                                          pruner="median" if prune else "none", steps=STEPS, log_every=LOG_EVERY,
                                          checkpoint_every=CHECKPOINT_EVERY))
            storage = self._createdb(f"optuna_{self.runs}")
            cmd = [str(BIN / "mdd-sweep"), "maze2d", "--tasks", "maze2d-umaze", "--space", str(space),
                   "--trials", str(trials), "--workers", str(workers), "--address", address, "--storage", storage,
                   "--storage-path", str(self.shared), "--out", str(run_dir / "out"), "--seed", "0"]
        else:
            storage = None
            spec = {"address": address, "workers": workers, "trials": trials, "prune": prune, "length": length,
                    "experiment": f"tune-{tag}", "storage_path": str(run_dir / "tune"), "reuse": tune_reuse}
            cmd = [sys.executable, str(HERE / "tune_stub.py"), json.dumps(spec)]
        full_env = {**self.drill.env, **env, "MDD_BENCH_DRIVER_LOG": str(driver_log)}
        peak.start()
        start = time.time()
        with open(run_dir / "driver.log", "wb") as out:
            # its own session, so that a stopped benchmark (timeout, SIGTERM, ^C) stops the driver under
            # /usr/bin/time too, not /usr/bin/time alone
            proc = subprocess.Popen(["/usr/bin/time", "-f", "%e %U %S %M", "-o", str(timing), *cmd], cwd=run_dir,
                                    env=full_env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
            try:
                proc.wait(timeout=3600)
            finally:
                for pid in session_pids(proc.pid):
                    _kill(pid)
        end = time.time()
        worker_mb = peak.stop()
        for p in self.drill.procs[head_procs:]:  # this run's Ray head and everything under it
            for pid in session_pids(p.pid):
                _kill(pid)
        del self.drill.procs[head_procs:]
        if proc.returncode != 0:
            tail = (run_dir / "driver.log").read_text()[-2000:]
            raise RuntimeError(f"{tag}: the driver exited {proc.returncode}:\n{tail}")
        work, last_end, first_start, pieces, trained = stub_work(stub_log)
        rows_log = [json.loads(line) for line in stub_log.read_text().splitlines()] if stub_log.exists() else []
        firsts: dict[int, float] = {}
        for r in rows_log:
            firsts[r["pid"]] = min(firsts.get(r["pid"], r["start"]), r["start"])
        # the harness's time inside a piece of work (MLflow calls, checkpoints): its wall beyond the stub's sleep
        inside = sum(r["end"] - r["start"] - r["seconds"] for r in rows_log)
        driver = _time_file(timing)
        counted = (self._mdd_counts(storage) if harness == "mdd" else
                   json.loads((run_dir / "tune" / "counts.json").read_text()))
        finished = counted["complete"] + counted["pruned"]
        wall = end - start
        row = {"harness": label or harness + ("-reuse" if tune_reuse else ""), "workers": workers,
               "startup_seconds": round(first_start - start, 1) if first_start else None,
               "all_started_seconds": round(max(firsts.values()) - start, 1) if firsts else None,
               "in_piece_overhead_per_trial": round(inside / max(trained, 1), 2), "trial_seconds": length,
               "pruning": prune, "trials": trials, **counted, "wall_seconds": round(wall, 1),
               "work_seconds": round(work, 1), "utilization": round(work / (workers * wall), 4),
               "busy_utilization": (round(work / (workers * (last_end - first_start)), 4)
                                    if last_end and first_start else None),
               "trials_per_hour": round(finished * 3600 / wall, 1),
               # mdd reuses a schedule it has measured (a duplicate TPE proposal) instead of training it again
               "trained": trained, "trained_per_hour": round(trained * 3600 / wall, 1),
               "ideal_per_hour": round(workers * 3600 / (work / trained), 1) if trained and work else None,
               "driver_cpu_per_trial": round(driver["cpu"] / max(finished, 1), 4),
               "tail_seconds": round(end - last_end, 1) if last_end else None,
               "driver_peak_mb": round(driver["peak_mb"], 1), "worker_peak_mb": round(worker_mb, 1),
               "worker_processes": len(peak.seen), "stub_pieces": pieces}
        if driver_log.exists():
            storage_time = json.loads(driver_log.read_text())
            row["storage_seconds_per_trial"] = round(storage_time["seconds"] / max(finished, 1), 4)
            row["storage_calls_per_trial"] = round(storage_time["calls"] / max(finished, 1), 1)
        print(json.dumps(row), flush=True)
        return row

    @staticmethod
    def _mdd_counts(storage: str) -> dict:
        import optuna

        from mdd.sweep.results import proposal_only  # a baseline's repeats were COMPLETE: left out as well

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.load_study(study_name="mdd-maze2d", storage=storage)
        states = [t.state.name for t in study.trials if not proposal_only(t)]
        return {"complete": states.count("COMPLETE"), "pruned": states.count("PRUNED"),
                "repeats": sum("duplicate_of" in t.user_attrs for t in study.trials),
                "failed": states.count("FAIL"), "other": len(states) - sum(map(states.count, ("COMPLETE", "PRUNED", "FAIL")))}


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4))
    keys = sorted({(r["harness"], r["trial_seconds"], r["pruning"]) for r in rows})
    for harness, length, prune in keys:
        pts = sorted((r["workers"], r["utilization"]) for r in rows
                     if (r["harness"], r["trial_seconds"], r["pruning"]) == (harness, length, prune))
        ax.plot(*zip(*pts), marker="o" if harness == "mdd" else "s", linestyle="-" if harness == "mdd" else "--",
                label=f"{harness}, {length:g} s trials" + (", pruning mix" if prune else ""))
    ax.axhline(0.95, color="grey", linewidth=0.8, linestyle=":")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("workers")
    ax.set_ylabel("utilization (stub work / workers x wall)")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title("sweep harness cost, stub trials (one machine)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _commit(checkout: Path) -> str:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=checkout, capture_output=True,
                          text=True).stdout.strip()


def machine() -> str:
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor())
    return f"{model}, {os.cpu_count()} cores, {os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2**30:.0f} GiB"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[4, 8, 16, 32])
    parser.add_argument("--lengths", type=float, nargs="+", default=[5, 60])
    parser.add_argument("--rounds", type=int, default=3, help="trials = rounds x workers")
    parser.add_argument("--prune-workers", type=int, nargs="*", default=[16],
                        help="worker counts that also run the pruning mix (at the longest length)")
    parser.add_argument("--harness", nargs="+", choices=["mdd", "mdd-base", "tune", "tune-reuse"], default=["mdd", "tune"],
                        help="mdd-base: mdd from the --baseline checkout, for a before/after in one run")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="another checkout of mdd (e.g. `git worktree add /tmp/base COMMIT`) run as mdd-base")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--figure", type=Path, default=None)
    parser.add_argument("--keep", action="store_true", help="keep the run folders (printed) for a look")
    parser.add_argument("--label", default="", help="what this run measures (e.g. the commit compared)")
    args = parser.parse_args()
    if os.geteuid() != 0:
        print("bench_scale: needs root (PostgreSQL runs as the postgres user)", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # teardown (the finally below) on kill too
    root = Path(tempfile.mkdtemp(prefix="mdsc"))
    os.chmod(root, 0o755)
    bench = Bench(root)
    rows: list[dict] = []
    plan = [(h, w, length, False) for length in args.lengths for w in args.workers for h in args.harness]
    plan += [(h, w, max(args.lengths), True) for w in args.prune_workers for h in args.harness]
    try:
        from tqdm import tqdm

        for harness, workers, length, prune in tqdm(plan, desc="bench_scale", unit="run"):
            base = harness == "mdd-base"
            if base and args.baseline is None:
                parser.error("--harness mdd-base needs --baseline CHECKOUT")
            label = f"mdd@{_commit(args.baseline)}" if base else None
            rows.append(bench.run("tune" if harness.startswith("tune") else "mdd", workers, length, prune,
                                  args.rounds, tune_reuse=harness == "tune-reuse",
                                  checkout=args.baseline if base else HERE.parent, label=label))
    finally:
        bench.close()
    result = {"benchmark": "bench_scale", "machine": machine(), "date": time.strftime("%Y-%m-%d"),
              "commit": _commit(HERE.parent),
              "label": args.label, "steps": STEPS, "log_every": LOG_EVERY, "checkpoint_every": CHECKPOINT_EVERY,
              "rounds": args.rounds, "rows": rows}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    if args.figure:
        figure(rows, args.figure)
    if args.keep:
        print(f"run folders kept in {root}")
    else:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
