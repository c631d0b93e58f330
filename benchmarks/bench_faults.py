"""Faults at scale: a stub sweep of 200+ trials on 16 workers that loses workers, its driver, its
MLflow server and its PostgreSQL along the way, and must lose and repeat nothing.

    sudo python benchmarks/bench_faults.py [--trials 200] [--workers 16] [--trial-seconds 20]
        [--worker-kills 12] [--outage 15] [--json benchmarks/results/faults.json]

The parts are bench_scale's (PostgreSQL holding the study and MLflow's backend, an ``mlflow
server``, a Ray head with one logical CPU per worker, stub trials that log what real ones log,
two rungs and a median pruner). While the sweep runs, at random times:
- SIGKILL to a worker process running a trial, ``--worker-kills`` times (Ray restarts the worker;
  the trial runs again from its checkpoints);
- kill -9 to the driver once, then ``mdd-sweep --resume`` (its running trials are re-enqueued
  and continue from their checkpoints, in their MLflow runs);
- the MLflow server stopped for ``--outage`` seconds and started again on its port, once;
- PostgreSQL stopped (immediate shutdown) for ``--outage`` seconds and started again, once.
Afterwards it reads the stores and writes ``trials`` (finished: complete or pruned), ``kills``,
``restarts``, ``lost`` (trials of the sweep never finished), ``repeated`` (a trial folder finished
twice, or more than one MLflow run for one trial or one training of a trial), ``runs_left_running``
(runs of the sweep not FINISHED/FAILED/KILLED), ``steps_logged_twice`` (a metric step of any of the
sweep's runs logged more than once) and ``ranking_matches`` (the driver's printed ranking is the
one recomputed from the study). Exit 1 when any of lost, repeated, runs_left_running or
steps_logged_twice is not 0, or the ranking differs.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_scale import (CHECKPOINT_EVERY, EPISODES, LOG_EVERY, RUNG_EPISODES, SPACE, STEPS, Bench,  # noqa: E402
                         machine, stub_path)
from cluster_drill import BIN, _kill, session_pids  # noqa: E402

FINISHED = ("FINISHED", "FAILED", "KILLED")


def running_trial_workers(session: int) -> list[int]:
    """This bench's worker processes (in its Ray head's session) in the middle of a trial (Ray titles
    them by the method they run); another sweep's on the machine are left alone."""
    pids = []
    for entry in map(str, session_pids(session)):
        if entry.isdigit():
            try:
                if Path(f"/proc/{entry}/cmdline").read_bytes().startswith(b"ray::TrialWorker.run"):
                    pids.append(int(entry))
            except OSError:
                pass
    return pids


class FaultRun:
    def __init__(self, args):
        self.args = args
        self.root = Path(tempfile.mkdtemp(prefix="mdfa"))
        os.chmod(self.root, 0o755)
        self.bench = Bench(self.root)
        self.drill = self.bench.drill
        self.events: list[dict] = []
        self.killed: set[int] = set()
        self.t0 = time.time()

    def event(self, what: str, **extra) -> None:
        self.events.append({"t": round(time.time() - self.t0, 1), "what": what, **extra})
        print(f"[{time.time() - self.t0:6.1f} s] {what} {extra if extra else ''}", flush=True)

    # -- the sweep -------------------------------------------------------------------------------
    def start(self) -> None:
        a = self.args
        env = {"PYTHONPATH": stub_path(),
               "MDD_STUB_SECONDS": str(a.trial_seconds), "MDD_STUB_LOG": str(self.root / "stub.jsonl"),
               "MDD_DATA_DIR": str(self.bench.data), "MLFLOW_TRACKING_URI": self.bench.tracking}
        self.env = {**self.drill.env, **env}
        self.address = self.drill.ray_head(num_cpus=a.workers, env=env)
        self.head_session = self.drill.procs[-1].pid  # the head's session holds its raylet's workers
        space = self.root / "space.yaml"
        # random proposals: TPE repeats measured schedules, which the sweep reuses rather than trains
        space.write_text(SPACE.format(rungs=2, rung_episodes=RUNG_EPISODES, episodes=EPISODES, pruner="median",
                                      steps=STEPS, log_every=LOG_EVERY, checkpoint_every=CHECKPOINT_EVERY)
                         .replace("sampler: tpe", "sampler: random"))
        self.storage = self.bench._createdb("optuna_faults")
        self.out = self.root / "sweep"
        self.cmd = [str(BIN / "mdd-sweep"), "maze2d", "--tasks", "maze2d-umaze", "--space", str(space),
                    "--trials", str(a.trials), "--workers", str(a.workers), "--address", self.address,
                    "--storage", self.storage, "--storage-path", str(self.bench.shared), "--out", str(self.out),
                    "--seed", "0"]
        self.driver = self._driver([])

    def _driver(self, extra: list[str]) -> subprocess.Popen:
        n = sum(1 for e in self.events if e["what"].startswith("driver started"))
        log = open(self.root / f"driver-{n}.log", "w")
        proc = subprocess.Popen(self.cmd + extra, cwd=self.root, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        self.event(f"driver started{' (--resume)' if extra else ''}", pid=proc.pid)
        return proc

    # -- faults ----------------------------------------------------------------------------------
    def kill_worker(self) -> bool:
        pids = [p for p in running_trial_workers(self.head_session) if p not in self.killed]
        if not pids:
            return False
        pid = random.choice(pids)
        _kill(pid)
        self.killed.add(pid)  # a killed process lingers in /proc until reaped: never counted twice
        self.event("SIGKILL worker", pid=pid)
        return True

    def kill_driver(self) -> None:
        _kill(self.driver.pid)
        self.driver.wait()
        self.event("kill -9 driver", pid=self.driver.pid)
        self.driver = self._driver(["--resume"])

    def restart_mlflow(self) -> None:
        proc = self.drill.mlflow_proc
        port = int(self.bench.tracking.rsplit(":", 1)[1])
        for pid in session_pids(proc.pid):
            _kill(pid)
        self.event("mlflow server stopped")
        time.sleep(self.args.outage)
        self.drill.mlflow_server(self.bench.pg, port=port, workers=2)
        self.event("mlflow server started", down_seconds=self.args.outage)

    def restart_postgres(self) -> None:
        subprocess.run(self.drill.pg_stop, check=True, capture_output=True)
        self.event("postgresql stopped")
        time.sleep(self.args.outage)
        subprocess.run(self.drill.pg_start, check=True, capture_output=True)
        self.event("postgresql started", down_seconds=self.args.outage)

    def drive(self) -> int:
        a = self.args
        expected = a.trials * a.trial_seconds * 0.75 / a.workers + 60  # pruned trials stop half-way
        rng = random.Random(a.seed)
        plan = sorted([(rng.uniform(30, expected), "worker") for _ in range(a.worker_kills)]
                      + [(expected * 0.25, "mlflow"), (expected * 0.45, "driver"), (expected * 0.65, "postgres")])
        kills = 0
        for at, what in plan:
            while time.time() - self.t0 < at:
                if self.driver.poll() is not None:
                    break
                time.sleep(0.5)
            if self.driver.poll() is not None:
                break
            if what == "worker":
                for _ in range(20):  # a moment with no trial running (between trials, a restart): wait
                    if self.kill_worker():
                        kills += 1
                        break
                    time.sleep(1)
            elif what == "driver":
                self.kill_driver()
                kills += 1
            elif what == "mlflow":
                self.restart_mlflow()
            else:
                self.restart_postgres()
        while kills < a.worker_kills + 1 and self.driver.poll() is None:  # the sweep outran the plan
            if self.kill_worker():
                kills += 1
            time.sleep(3)
        code = self.driver.wait(timeout=3600)
        self.event("driver exited", code=code)
        return code

    # -- the checks ------------------------------------------------------------------------------
    def check(self, code: int) -> dict:
        import optuna
        from mlflow.tracking import MlflowClient

        from mdd.sweep.results import format_table, proposal_only, ranked

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.load_study(study_name="mdd-maze2d", storage=self.storage)
        trials = [t for t in study.trials if not proposal_only(t)]
        done = [t for t in trials if t.state.name in ("COMPLETE", "PRUNED")]
        # A trial folder's work is finished once; interrupted trials hand theirs to a re-enqueued trial.
        by_dir = Counter(t.user_attrs["work_dir"] for t in done if t.user_attrs.get("work_dir"))
        unfinished_dirs = {t.user_attrs.get("work_dir") for t in trials if t.state.name not in ("COMPLETE", "PRUNED")
                           and t.user_attrs.get("work_dir")} - set(by_dir)
        failed = [t for t in trials if t.state.name == "FAIL" and "interrupted" not in t.user_attrs]
        client = MlflowClient(tracking_uri=self.bench.tracking)
        meta = json.loads((self.out / "sweep.json").read_text())
        parent = meta["mlflow_run_id"]
        exp = client.get_run(parent).info.experiment_id
        runs = client.search_runs([exp], max_results=50_000)
        by_id = {r.info.run_id: r for r in runs}

        def under_parent(r) -> bool:
            seen = r
            for _ in range(4):
                pid = seen.data.tags.get("mlflow.parentRunId")
                if pid == parent:
                    return True
                if pid not in by_id:
                    return False
                seen = by_id[pid]
            return False

        mine = [r for r in runs if r.info.run_id == parent or under_parent(r)]
        trial_runs = [r for r in mine if r.data.tags.get("mdd.kind") == "trial"]
        train_runs = [r for r in mine if r.data.tags.get("mdd.task")]
        per_training = Counter((r.data.tags.get("mlflow.parentRunId"), r.data.tags.get("mdd.task"),
                                r.data.tags.get("mdd.seed")) for r in train_runs)
        trial_dirs = {t.user_attrs.get("work_dir") for t in trials if t.user_attrs.get("work_dir")}
        repeated = (sum(n - 1 for n in by_dir.values() if n > 1) + max(0, len(trial_runs) - len(trial_dirs))
                    + sum(n - 1 for n in per_training.values() if n > 1))
        twice = 0
        for r in mine:
            for key in r.data.metrics:
                steps = Counter(m.step for m in client.get_metric_history(r.info.run_id, key))
                twice += sum(n - 1 for n in steps.values() if n > 1)
        printed = (self.root / f"driver-{sum(1 for e in self.events if e['what'].startswith('driver started')) - 1}.log"
                   ).read_text()
        table = format_table(ranked(study))
        result = {
            "benchmark": "bench_faults", "machine": machine(), "date": time.strftime("%Y-%m-%d"),
            "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True,
                                     text=True).stdout.strip(),
            "workers": self.args.workers, "trial_seconds": self.args.trial_seconds, "driver_exit": code,
            "trials": len(done), "trials_asked": self.args.trials,
            "kills": sum(e["what"] in ("SIGKILL worker", "kill -9 driver") for e in self.events),
            "worker_kills": sum(e["what"] == "SIGKILL worker" for e in self.events),
            "duplicates_reused": sum("duplicate_of" in t.user_attrs for t in study.trials),
            "restarts": sum(e["what"] in ("mlflow server started", "postgresql started") for e in self.events),
            "lost": max(0, self.args.trials - len(done)) + len(failed) + len(unfinished_dirs),
            "repeated": repeated,
            "runs_left_running": sum(r.info.status not in FINISHED for r in mine),
            "steps_logged_twice": twice,
            "ranking_matches": table in printed,
            "interrupted_and_requeued": sum("interrupted" in t.user_attrs for t in trials),
            "mlflow_runs": {"trial": len(trial_runs), "training": len(train_runs)},
            "wall_seconds": round(time.time() - self.t0, 1), "events": self.events,
        }
        return result

    def close(self) -> None:
        self.drill.teardown()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--workers", type=int, default=16)
    parser.add_argument("--trial-seconds", type=float, default=20)
    parser.add_argument("--worker-kills", type=int, default=12)
    parser.add_argument("--outage", type=float, default=15, help="seconds the MLflow server and PostgreSQL stay down")
    parser.add_argument("--seed", type=int, default=0, help="seeds the kill times")
    parser.add_argument("--json", type=Path, default=HERE / "results" / "faults.json")
    parser.add_argument("--keep", action="store_true")
    args = parser.parse_args()
    if os.geteuid() != 0:
        print("bench_faults: needs root (PostgreSQL runs as the postgres user)", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    run = FaultRun(args)
    try:
        run.start()
        code = run.drive()
        result = run.check(code)
    finally:
        run.close()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1) + "\n")
    keys = ("trials", "kills", "restarts", "lost", "repeated", "runs_left_running", "steps_logged_twice",
            "ranking_matches")
    print(json.dumps({k: result[k] for k in keys}))
    if args.keep:
        print(f"kept {run.root}")
    ok = code == 0 and result["ranking_matches"] and not any(
        result[k] for k in ("lost", "repeated", "runs_left_running", "steps_logged_twice"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
