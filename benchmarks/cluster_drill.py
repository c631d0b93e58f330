"""Cluster drill: a sweep across two Ray nodes survives losing one, with nothing lost or repeated.

    sudo python benchmarks/cluster_drill.py [--keep] [--json drill.json]

Real parts, all on this machine (root is needed for ``unshare -m`` and to run PostgreSQL as
its own user): a PostgreSQL 15 server (``initdb``/``pg_ctl`` as ``postgres``) holding the Optuna
study and the MLflow backend store, an ``mlflow server`` proxying artifacts, a Ray head
(``ray start --head``) and a worker node (``ray start --address``) as separate processes. The
worker node runs in its own mount namespace with an empty tmpfs over the driver's directory
(its working, data and output directories), so only ``--storage-path`` is common to both
nodes, and a path that exists only on the driver fails loudly. The cluster runs with Ray's token
authentication on (``RAY_AUTH_MODE=token``): the drill makes one token, and every node and the
driver get it through ``RAY_AUTH_TOKEN_PATH``; everything runs with HOME a fresh empty directory,
so no token an earlier Ray left in ~/.ray can make it pass.

The drill:
1. drivers that cannot join (no token, a wrong token, an address nothing listens on) and a sweep
   on the two nodes with the default SQLite study are refused (exit 2, one line each);
2. a 4-trial smoke sweep (2 workers, longer training so there is a middle to kill it in) on a
   user's D4RL-layout file that only the driver has (``--dataset``) runs with trials on both nodes;
3. once a trial on the worker node has written a checkpoint mid-training, a third node joins in a
   mount namespace without the shared directory, and every process of the worker node (raylet,
   workers, agents) gets SIGKILL; its worker restarts on node 3, which must refuse the trial before
   writing anything; then a replacement worker node starts as the first did;
4. pass: the sweep exits 0 with its table; every trial COMPLETE exactly once in Optuna; exactly
   one MLflow trial run per trial and one training run per trial, task and seed on the server;
   the killed trial's attempts.log shows a second attempt resuming from the checkpoint step it
   was killed after; no metric step of its training run logged twice over its whole history; every
   trial read the user's file from the shared path by its content hash; node 3 refused its trial
   and holds no file of the sweep; the token is in no file the sweep wrote. Exit 1 naming the first
   check that fails.

It stops only what it started (its own sessions, namespaces and PostgreSQL), never other Ray
processes on the machine.
Takes about 5-6 minutes on 2 cores. ``.ci/run`` runs it before the test suite.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
TRIALS, STEPS, CHECKPOINT_EVERY = 4, 3000, 250
SWEEP = ["maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze", "--rungs", "1", "--seed", "3",
         "--set", f"train.steps={STEPS}", "--set", f"train.checkpoint_every={CHECKPOINT_EVERY}",
         "--set", "train.log_every=50", "--set", "eval.episodes=4"]


class DrillFailed(Exception):
    pass


def check(ok: bool, what: str) -> None:
    print(f"  [{'pass' if ok else 'FAIL'}] {what}", flush=True)
    if not ok:
        raise DrillFailed(what)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(what: str, ready, timeout: float, every: float = 0.5):
    end = time.time() + timeout
    while time.time() < end:
        value = ready()
        if value:
            return value
        time.sleep(every)
    raise DrillFailed(f"{what}: not within {timeout:.0f} s")


class Drill:
    def __init__(self, root: Path):
        self.root = root
        self.driver = root / "driver"  # the driver's working, data and output directories
        self.shared = root / "shared"  # --storage-path: what every node mounts
        for d in (self.driver, self.shared):
            d.mkdir(parents=True)
        self.procs: list[subprocess.Popen] = []  # each the leader of a session of its own
        # A fresh empty HOME, so a token an earlier local Ray left in ~/.ray cannot make the drill
        # pass; the cluster's token is made once and handed to every node and to the driver.
        home, secrets_dir = root / "home", root / "secrets"
        home.mkdir()
        secrets_dir.mkdir(mode=0o700)
        self.token = secrets.token_hex(32)
        self.token_file = secrets_dir / "ray-token"
        self.token_file.touch(mode=0o600)
        self.token_file.write_text(self.token)
        self.env = {**os.environ, "HOME": str(home), "RAY_TMPDIR": str(root / "ray"), "PYTHONWARNINGS": "ignore",
                    "RAY_USAGE_STATS_ENABLED": "0", "RAY_health_check_period_ms": "1000",
                    "RAY_health_check_failure_threshold": "5",
                    "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(self.token_file)}
        for key in ("RAY_ADDRESS", "RAY_AUTH_TOKEN"):
            self.env.pop(key, None)
        (root / "ray").mkdir()
        self.workers: list[subprocess.Popen] = []

    def log(self, name: str):
        return open(self.root / f"{name}.log", "ab")

    # -- services ---------------------------------------------------------------------------
    def postgres(self) -> str:
        bins = sorted(glob.glob("/usr/lib/postgresql/*/bin"))
        if not bins:
            raise DrillFailed("PostgreSQL server binaries (initdb, pg_ctl) not found under /usr/lib/postgresql")
        pg, data, port = Path(bins[-1]), self.root / "pg", free_port()
        data.mkdir()
        shutil.chown(data, "postgres", "postgres")
        as_pg = ["runuser", "-u", "postgres", "--"]
        subprocess.run(as_pg + [str(pg / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres"],
                       check=True, capture_output=True)
        self.pg_start = as_pg + [str(pg / "pg_ctl"), "-D", str(data), "-l", str(data / "server.log"), "-w", "-o",
                                 f"-p {port} -k {data} -c listen_addresses=127.0.0.1 -c max_connections=300", "start"]
        subprocess.run(self.pg_start, check=True, capture_output=True)
        self.pg_stop = as_pg + [str(pg / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"]
        for db in ("optuna", "mlflow"):
            subprocess.run(as_pg + [str(pg / "createdb"), "-h", "127.0.0.1", "-p", str(port), db], check=True)
        return f"postgresql+psycopg://postgres@127.0.0.1:{port}"  # psycopg 3, whatever SQLAlchemy defaults to

    def mlflow_server(self, pg: str, port: int | None = None, workers: int = 1) -> str:
        port = port or free_port()
        proc = subprocess.Popen([str(BIN / "mlflow"), "server", "--backend-store-uri", f"{pg}/mlflow",
                                 "--artifacts-destination", str(self.root / "mlartifacts"), "--serve-artifacts",
                                 "--host", "127.0.0.1", "--port", str(port), "--workers", str(workers)],
                                env=self.env, stdout=self.log("mlflow"), stderr=subprocess.STDOUT,
                                start_new_session=True)
        self.procs.append(proc)
        self.mlflow_proc = proc
        url = f"http://127.0.0.1:{port}"

        def healthy():
            import urllib.request

            if proc.poll() is not None:
                raise DrillFailed(f"mlflow server exited ({self.root / 'mlflow.log'})")
            try:
                return urllib.request.urlopen(f"{url}/health", timeout=2).status == 200
            except OSError:
                return False

        wait_for("mlflow server", healthy, 120)
        return url

    def ray_head(self, num_cpus: int = 1, env: dict | None = None) -> str:
        """The head node, blocking in a session of its own: teardown stops that session, no other Ray."""
        port = free_port()
        proc = subprocess.Popen([str(BIN / "ray"), "start", "--head", "--node-ip-address", "127.0.0.1", "--port",
                                 str(port), "--num-cpus", str(num_cpus), "--include-dashboard", "false",
                                 "--disable-usage-stats", "--block", *self._agent_ports()],
                                env={**self.env, "MDD_DATA_DIR": str(self.driver / "data"), **(env or {})},
                                stdout=self.log("ray-head"), stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(proc)
        address = f"127.0.0.1:{port}"

        def up():
            if proc.poll() is not None:
                raise DrillFailed(f"ray start --head exited {proc.returncode} ({self.root / 'ray-head.log'})")
            return self.nodes_alive(address) >= 1

        wait_for("the Ray head", up, 90, every=1)
        return address

    @staticmethod
    def _agent_ports() -> list[str]:
        # two nodes on one machine: every per-node port must differ
        return ["--dashboard-agent-listen-port", str(free_port()), "--dashboard-agent-grpc-port", str(free_port()),
                "--runtime-env-agent-port", str(free_port()), "--metrics-export-port", str(free_port()),
                "--node-manager-port", str(free_port()), "--object-manager-port", str(free_port())]

    def ray_worker(self, address: str, n: int, shared: bool = True) -> subprocess.Popen:
        """A worker node in its own mount namespace, the driver's directory an empty tmpfs there (and,
        with ``shared=False``, the shared directory too: a node that joined without the mount)."""
        data = self.root / f"worker{n}-data"  # the node's own disk
        data.mkdir()
        ports = " ".join(self._agent_ports())
        # Ray's temporary folder too: a machine of its own keeps its own sockets and session files (in
        # the head's folder, Ray 2.52's driver joined the last-started node's raylet, whose loss then
        # took every actor the driver owned)
        hidden = [self.driver, self.root / "ray"] + ([] if shared else [self.shared])
        mounts = " && ".join(f"mount -t tmpfs drill-hidden {d} && test -z \"$(ls -A {d})\"" for d in hidden)
        # Each node its own loopback address, as each machine of a cluster has its own.
        script = (f"mount --make-rprivate / && {mounts} && cd / && "
                  f"exec {BIN / 'ray'} start --address {address} --node-ip-address 127.0.0.{n + 1} --num-cpus 1 "
                  f"--disable-usage-stats --block {ports}")
        proc = subprocess.Popen(["unshare", "-m", "bash", "-c", script],
                                env={**self.env, "MDD_DATA_DIR": str(data)}, stdout=self.log(f"ray-worker{n}"),
                                stderr=subprocess.STDOUT, start_new_session=True)
        self.workers.append(proc)
        return proc

    def node_files(self, proc: subprocess.Popen, dirs: list[Path]) -> dict[str, list[str]]:
        """The files under ``dirs`` as the node of ``proc`` (its own mount namespace) sees them."""
        pids = self.namespace_pids(proc)
        if not pids:
            raise DrillFailed("node 3 is not running")
        view = Path(f"/proc/{pids[-1]}/root")
        return {str(d): sorted(str(p.relative_to(view / d.relative_to("/"))) for p in (view / d.relative_to("/")).rglob("*"))
                for d in dirs}

    def user_dataset(self) -> Path:
        """A user's own data, as D4RL lays it out (its five keys and nothing of mdd's), in the driver's
        directory only: the sweep must carry it to the nodes (a copy on the shared storage path)."""
        import h5py

        from mdd.tasks import get_task

        path = self.driver / "umaze-d4rl.hdf5"
        ds = get_task("maze2d-umaze").generate_dataset(20_000, seed=5, progress=False)
        with h5py.File(path, "w") as f:
            for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
                f.create_dataset(key, data=getattr(ds, key))
        return path

    def nodes_alive(self, address: str) -> int:
        code = ("import ray, sys; ray.init(address=sys.argv[1], log_to_driver=False, configure_logging=False); "
                "print(sum(n['Alive'] for n in ray.nodes()))")
        out = subprocess.run([sys.executable, "-c", code, address], env=self.env, capture_output=True, text=True,
                             timeout=60)
        return int(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else 0

    def namespace_pids(self, proc: subprocess.Popen) -> list[int]:
        """Every process in ``proc``'s mount namespace: all of that worker node."""
        try:
            ns = os.readlink(f"/proc/{proc.pid}/ns/mnt")
        except OSError:
            return []
        pids = []
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    if os.readlink(f"/proc/{entry}/ns/mnt") == ns:
                        pids.append(int(entry))
                except OSError:
                    pass
        return pids

    def sweep(self, address: str, storage: str | None, tracking: str | None, out: str, extra=(),
              env_changes: dict | None = None) -> subprocess.Popen:
        env = {**self.env, "MDD_DATA_DIR": str(self.driver / "data")}
        for key, value in (env_changes or {}).items():
            if value is None:
                env.pop(key, None)
            else:
                env[key] = value
        if tracking:
            env["MLFLOW_TRACKING_URI"] = tracking
        cmd = [str(BIN / "mdd-sweep"), *SWEEP, "--address", address, "--out", str(self.driver / out), *extra]
        if storage:
            cmd += ["--storage", storage]
        return subprocess.Popen(cmd, cwd=self.driver, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)

    def teardown(self) -> None:
        """Stop what the drill started and nothing else: its sessions (the head and every process
        Ray started under it, the mlflow server), its worker nodes' namespaces, its PostgreSQL."""
        for proc in self.workers:
            for pid in self.namespace_pids(proc):
                _kill(pid)
        for proc in self.procs:
            for pid in session_pids(proc.pid):
                _kill(pid)
        if getattr(self, "pg_stop", None):
            subprocess.run(self.pg_stop, capture_output=True)


def _kill(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def session_pids(sid: int) -> list[int]:
    """Every process in session ``sid`` (field 6 of /proc/PID/stat)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[3]) == sid:
                pids.append(int(entry))
    return pids


def refused_once(drill: Drill, label: str, proc: subprocess.Popen, words: str) -> None:
    """A sweep refused before any trial: exit 2, one line that says ``words``, no traceback."""
    out, _ = proc.communicate(timeout=180)
    lines = [line for line in out.strip().splitlines() if line.strip()]
    last = lines[-1] if lines else ""
    check(proc.returncode == 2 and len(lines) == 1 and words in last and drill.token not in out,
          f"a driver {label}: exit {proc.returncode}, {len(lines)} line(s): "
          + (last[:220] if len(lines) == 1 else " | ".join(lines)[-1500:]))


def holding(needle: str, roots: list[Path]) -> list[str]:
    """The files under ``roots`` whose bytes contain ``needle``."""
    found, raw = [], needle.encode()
    for top in roots:
        for path in (p for p in top.rglob("*") if p.is_file()) if top.exists() else []:
            try:
                if raw in path.read_bytes():
                    found.append(str(path))
            except OSError:
                pass
    return found


def trial_dirs(shared: Path) -> list[Path]:
    return sorted(Path(p) for p in glob.glob(str(shared / "trials" / "*" / "[0-9][0-9][0-9][0-9]")))


def attempts(trial: Path) -> list[str]:
    path = trial / "attempts.log"
    return path.read_text().splitlines() if path.exists() else []


def checkpoint_step(trial: Path) -> int | None:
    from mdd import checkpoint

    path = trial / "maze2d-umaze" / "seed0" / checkpoint.NAME
    try:
        return int(checkpoint.load(path)["step"])
    except Exception:
        return None


def last_pid(trial: Path) -> int | None:
    heads = [line for line in attempts(trial) if " attempt " in line]
    return int(heads[-1].split(" pid ")[1].split()[0]) if heads else None


def counts(storage: str, tracking: str) -> dict:
    """Optuna trials by state and MLflow runs by kind and status, as the stores hold them now."""
    import optuna
    from mlflow.tracking import MlflowClient

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.load_study(study_name="mdd-maze2d", storage=storage)
    trials: dict[str, int] = {}
    for t in study.trials:
        key = ("RESAMPLED" if "constraint" in t.user_attrs else "REPEATED" if "duplicate_of" in t.user_attrs
               else t.state.name)
        trials[key] = trials.get(key, 0) + 1
    client = MlflowClient(tracking_uri=tracking)
    runs: dict[str, int] = {}
    for r in client.search_runs([client.get_experiment_by_name("mdd-sweep").experiment_id], max_results=1000):
        kind = r.data.tags.get("mdd.kind") or ("training" if r.data.tags.get("mdd.task") else "other")
        runs[f"{kind} {r.info.status}"] = runs.get(f"{kind} {r.info.status}", 0) + 1
    return {"optuna_trials": trials, "mlflow_runs": runs}


def run(args) -> dict:
    if os.geteuid() != 0:
        raise DrillFailed("the drill needs root (unshare -m, PostgreSQL as the postgres user)")
    root = Path(tempfile.mkdtemp(prefix="mdrl"))  # short: Ray's socket paths live under it
    os.chmod(root, 0o755)
    drill = Drill(root)
    report: dict = {"root": str(root)}
    t0 = time.time()
    try:
        print(f"drill in {root}", flush=True)
        pg = drill.postgres()
        tracking = drill.mlflow_server(pg)
        address = drill.ray_head()
        first = drill.ray_worker(address, 1)
        wait_for("2 Ray nodes", lambda: drill.nodes_alive(address) == 2, 90, every=2)
        print(f"services up in {time.time() - t0:.0f} s: PostgreSQL, mlflow server {tracking}, Ray head {address}, "
              "worker node 1 (own mount namespace)", flush=True)

        print("1. drivers that cannot join, and a two-node sweep on the default SQLite study", flush=True)
        wrong = drill.root / "secrets" / "wrong-token"
        wrong.write_text(secrets.token_hex(32))
        for label, address_used, changes, words in (
                ("without the token", address, {"RAY_AUTH_TOKEN_PATH": None}, "RAY_AUTH_TOKEN_PATH"),
                ("with a wrong token", address, {"RAY_AUTH_TOKEN_PATH": str(wrong)}, "refused this driver's token"),
                ("at an address nothing listens on", f"127.0.0.1:{free_port()}", {}, "no Ray cluster answers")):
            refused_once(drill, label, drill.sweep(address_used, None, tracking, "refused", ["--trials", "1"],
                                                   env_changes=changes), words)
        refused_once(drill, "on the default SQLite study", drill.sweep(address, None, tracking, "refused",
                                                                       ["--trials", "1"]), "--storage")
        check(not (drill.driver / "refused" / "sweep.json").exists(), "nothing written for the refused sweeps")

        print(f"2. {TRIALS} trials, 2 workers, on both nodes", flush=True)
        proc = drill.sweep(address, f"{pg}/optuna", tracking, "sweep",
                           ["--trials", str(TRIALS), "--workers", "2", "--storage-path", str(drill.shared),
                            "--dataset", str(drill.user_dataset())])
        output: list[str] = []
        import threading

        reader = threading.Thread(target=lambda: output.extend(iter(proc.stdout.readline, "")), daemon=True)
        reader.start()

        def worker_trial_mid_training():
            if proc.poll() is not None:
                raise DrillFailed("the sweep ended before a trial on the worker node was mid-training:\n"
                                  + "".join(output[-20:]))
            on_worker = set(drill.namespace_pids(first))
            for trial in trial_dirs(drill.shared):
                step = checkpoint_step(trial)
                if last_pid(trial) in on_worker and step is not None and CHECKPOINT_EVERY <= step < STEPS // 2:
                    return trial, step
            return None

        victim, seen_step = wait_for("a trial mid-training on the worker node", worker_trial_mid_training, 300, 0.2)
        third = drill.ray_worker(address, 3, shared=False)  # joins the running sweep, without the shared dir
        wait_for("3 Ray nodes", lambda: drill.nodes_alive(address) == 3, 90, every=2)
        pids = drill.namespace_pids(first)
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        first.wait(timeout=30)
        killed_at = checkpoint_step(victim)  # its last checkpoint, final now
        before = counts(f"{pg}/optuna", tracking)
        print(f"3. SIGKILL to all {len(pids)} processes of worker node 1 while trial {victim.name} trained "
              f"(checkpoint at step {killed_at}); at the kill: {before}", flush=True)
        # The killed worker restarts on node 3, which joined without the shared directory: it must
        # refuse the trial before writing anything, and take no more of this sweep's trials.
        def refused_by_node3():
            if proc.poll() is not None:
                raise DrillFailed("the sweep ended before node 3 refused a trial:\n" + "".join(output[-20:]))
            return "refused by its node" in "".join(output)

        wait_for("the killed trial refused by node 3", refused_by_node3, 240, 1)
        third_view = drill.node_files(third, [drill.driver, drill.shared, drill.root / "worker3-data"])
        print(f"   node 3 refused it: {[line.strip() for line in output if 'refused by its node' in line][0][:200]}; "
              "starting worker node 2", flush=True)
        drill.ray_worker(address, 2)
        try:
            proc.wait(timeout=600)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise DrillFailed("the sweep did not finish within 10 minutes of the kill")
        reader.join(timeout=10)
        text = "".join(output)
        (root / "sweep.out").write_text(text)
        report.update(victim=victim.name, killed_at_step=killed_at, seen_step=seen_step, processes_killed=len(pids),
                      at_kill=before)

        print("4. checks", flush=True)
        check(proc.returncode == 0 and "rank  schedule" in text, f"the sweep exits 0 with its table (exit {proc.returncode})")
        import optuna

        from mdd.sweep.results import proposal_only

        study = optuna.load_study(study_name="mdd-maze2d", storage=f"{pg}/optuna")
        # resampled ones never train; an interrupted one (its worker lost, its node unfit) ran on as a new number
        counted = [t for t in study.trials if not proposal_only(t) and "interrupted" not in t.user_attrs]
        states = [t.state.name for t in counted]
        schedules = [t.user_attrs.get("schedule") for t in counted]
        check(states == ["COMPLETE"] * TRIALS and len(set(schedules)) == TRIALS,
              f"every trial COMPLETE exactly once in Optuna: {dict(zip(schedules, states))}")
        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking_uri=tracking)
        exp = client.get_experiment_by_name("mdd-sweep")
        runs = client.search_runs([exp.experiment_id], max_results=1000)
        trial_runs = [r for r in runs if r.data.tags.get("mdd.kind") == "trial"]
        train_runs = [r for r in runs if r.data.tags.get("mdd.task") and r.data.tags.get("mdd.trial")]
        # a trial's MLflow runs are the ones its folder names (a re-enqueued trial continues them)
        trained = {t.number: json.loads((Path(t.user_attrs["work_dir"]) / "trial.json").read_text())["mlflow_run_id"]
                   for t in counted if "duplicate_of" not in t.user_attrs}
        per_trial = {n: sum(r.info.run_id == rid for r in trial_runs) for n, rid in trained.items()}
        per_train = {n: sum(r.data.tags.get("mlflow.parentRunId") == rid for r in train_runs) for n, rid in trained.items()}
        check(all(v == 1 for v in per_trial.values()) and len(trial_runs) == len(trained),
              f"one MLflow trial run per trial, none more: {per_trial} ({len(trial_runs)} trial runs)")
        check(all(v == 1 for v in per_train.values()) and len(train_runs) == len(trained),
              f"one MLflow training run per trial, task and seed: {per_train}")
        check(all(r.info.status == "FINISHED" for r in trial_runs + train_runs), "every MLflow run FINISHED")
        lines = attempts(victim)
        heads = [line for line in lines if " attempt " in line]
        resumes = [line for line in lines if "resumed from step" in line]
        print("     " + "\n     ".join(lines), flush=True)
        check(len(heads) == 2, f"trial {victim.name} ran twice (killed, then run again on a replacement worker; "
              f"node 3 refused it before writing a line): {len(heads)} attempts")
        check(any(f"resumed from step {killed_at} " in line for line in resumes),
              f"its second attempt resumed from its last checkpoint, step {killed_at}")
        victim_run = json.loads((victim / "trial.json").read_text())["mlflow_run_id"]
        (train_run,) = [r for r in train_runs if r.data.tags.get("mlflow.parentRunId") == victim_run]
        repeated = {}
        for key in ("loss/planner", "loss/critic", "loss/invdyn", "lr"):
            steps = [m.step for m in client.get_metric_history(train_run.info.run_id, key)]
            repeated[key] = sorted({s for s in steps if steps.count(s) > 1})
            check(max(steps) == STEPS, f"{key}: training reached step {max(steps)} of {STEPS}")
        check(not any(repeated.values()), f"no metric step of the killed trial's training run logged twice, over its "
              f"whole history (the killed attempt logged past its checkpoint at {killed_at}): {repeated}")
        from mdd.data import loaders, storage

        want = storage.content_hash(loaders.load_dataset(str(drill.driver / "umaze-d4rl.hdf5")))
        specs = [json.loads((Path(t.user_attrs["work_dir"]) / "spec.json").read_text()) for t in counted]
        refs = [s["datasets"]["maze2d-umaze"] for s in specs]
        check(all(r["sha256"] == want and r["path"].startswith(str(drill.shared)) for r in refs),
              f"every trial trained on the user's D4RL file, read from the shared storage path by its content "
              f"hash: {sorted({(r['path'], r['sha256'][:12]) for r in refs})}")
        refusals = [line.strip() for line in text.splitlines() if "refused by its node" in line]
        check(bool(refusals) and all("not this sweep's trial root" in line for line in refusals),
              f"node 3 refused {len(refusals)} trial(s), for the missing shared directory")
        check(not any(third_view.values()), f"nothing written on node 3 (its data dir and its view of the driver's "
              f"and the shared directories): {third_view}")
        report.update(node3_refused=len(refusals), node3_files=third_view)
        leaks = holding(drill.token, [drill.driver, drill.shared, root / "mlartifacts", root / "home"]) + (
            ["the sweep's output"] if drill.token in text else [])
        check(not leaks, f"the Ray token is in no file the sweep wrote and not in its output: {leaks[:5]}")
        after = counts(f"{pg}/optuna", tracking)
        print(f"     after the sweep: {after}", flush=True)
        report.update(passed=True, after=after, trials=states, mlflow_trial_runs=per_trial, mlflow_training_runs=per_train,
                      attempts=lines, seconds=round(time.time() - t0), table=text[text.index("rank  schedule"):])
        print(text[text.index("rank  schedule"):], flush=True)
        print(f"drill passed in {time.time() - t0:.0f} s", flush=True)
        return report
    finally:
        drill.teardown()
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keep", action="store_true", help="keep the drill's folder (logs, stores) for a look")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    try:
        report = run(args)
    except DrillFailed as exc:
        print(f"cluster drill FAILED: {exc}", file=sys.stderr)
        return 1
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
