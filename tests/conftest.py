import os
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore")

# A skip whose reason starts so is a fact about the machine (no AVX2, a GPU present, another
# torch). With MDD_STRICT_SKIPS=1 (.ci/run) any other skip fails: a test that should run here did not.
MACHINE_SKIP = "not on this machine: "


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and os.environ.get("MDD_STRICT_SKIPS") == "1" and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        if MACHINE_SKIP not in reason:
            report.outcome = "failed"
            report.longrepr = f"skipped on a machine where it should run (MDD_STRICT_SKIPS=1): {reason}"


@pytest.fixture(scope="session", autouse=True)
def isolated_dirs(tmp_path_factory):
    """Keep generated data, cached reference scores and MLflow runs out of the user's home."""
    root = tmp_path_factory.mktemp("mdd-home")
    os.environ["MDD_DATA_DIR"] = str(root / "data")
    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{root / 'mlflow.db'}"
    yield root


@pytest.fixture(scope="session")
def umaze_dataset_path(tmp_path_factory):
    from mdd.data import storage
    from mdd.tasks import get_task

    path = tmp_path_factory.mktemp("data") / "umaze-3k.hdf5"
    storage.save(get_task("maze2d-umaze").generate_dataset(3000, seed=1, progress=False), path)
    return path


def make_dataset(n=10, obs_dim=2, act_dim=1, rewards=None, terminals=None, timeouts=None):
    from mdd.data.storage import Dataset

    obs = np.stack([np.arange(n, dtype=np.float32)] * obs_dim, axis=1) * np.arange(1, obs_dim + 1)
    return Dataset(
        observations=obs.astype(np.float32),
        actions=np.arange(n * act_dim, dtype=np.float32).reshape(n, act_dim) / (n * act_dim),
        rewards=np.zeros(n, np.float32) if rewards is None else np.asarray(rewards, np.float32),
        terminals=np.zeros(n, bool) if terminals is None else np.asarray(terminals, bool),
        timeouts=np.zeros(n, bool) if timeouts is None else np.asarray(timeouts, bool),
    )


def write_hdf5(path, obs_dim, act_dim, n=10):
    """A D4RL-keyed HDF5 file of zeros with the given dims (for malformed-dataset tests)."""
    import h5py

    with h5py.File(path, "w") as f:
        for k, v in dict(observations=np.zeros((n, obs_dim)), actions=np.zeros((n, act_dim)), rewards=np.zeros(n),
                         terminals=np.zeros(n), timeouts=np.zeros(n)).items():
            f[k] = v
    return path


class TokenCluster:
    """A Ray head of known size started as users start one (``ray start --head``), in a session of
    its own, with token authentication on and its token in a file; ``env`` is what a driver needs."""

    def __init__(self, root, cpus=1, gpus=0):
        import secrets
        import socket
        import subprocess
        import sys
        import time
        from pathlib import Path

        self.root = Path(root)
        (self.root / "ray").mkdir(parents=True)
        (self.root / "home").mkdir()
        self.token_file = self.root / "ray-token"
        self.token_file.write_text(secrets.token_hex(32))
        self.token_file.chmod(0o600)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.address = f"127.0.0.1:{port}"
        self.env = {**os.environ, "HOME": str(self.root / "home"), "RAY_TMPDIR": str(self.root / "ray"),
                    "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(self.token_file),
                    "RAY_USAGE_STATS_ENABLED": "0", "PYTHONWARNINGS": "ignore"}
        for key in ("RAY_ADDRESS", "RAY_AUTH_TOKEN"):
            self.env.pop(key, None)
        ray = Path(sys.executable).parent / "ray"
        self.proc = subprocess.Popen([str(ray), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                                      "--num-cpus", str(cpus), "--num-gpus", str(gpus), "--include-dashboard", "false",
                                      "--disable-usage-stats", "--block"],
                                     env=self.env, stdout=open(self.root / "head.log", "wb"),
                                     stderr=subprocess.STDOUT, start_new_session=True)
        end = time.time() + 90
        while time.time() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ray start --head exited: {(self.root / 'head.log').read_text()[-2000:]}")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return
            except OSError:
                time.sleep(0.5)
        self.stop()
        raise RuntimeError("the Ray head did not come up within 90 s")

    def stop(self):
        import signal

        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    stat = open(f"/proc/{entry}/stat").read()
                except OSError:
                    continue
                if int(stat.rsplit(")", 1)[1].split()[3]) == self.proc.pid:
                    try:
                        os.kill(int(entry), signal.SIGKILL)
                    except OSError:
                        pass


@pytest.fixture
def token_cluster(tmp_path_factory):
    """Start Ray heads of a given size with token authentication (``token_cluster(cpus=2)``), all
    stopped, and only they, at the end of the test."""
    import tempfile
    from pathlib import Path

    started = []

    def start(cpus=1, gpus=0):
        root = Path(tempfile.mkdtemp(prefix="mtc", dir="/tmp"))  # short: Ray's socket paths live under it
        started.append(TokenCluster(root, cpus, gpus))
        return started[-1]

    yield start
    for cluster in started:
        cluster.stop()


@pytest.fixture
def postgres(tmp_path_factory):
    """A PostgreSQL server of this machine's (Debian's initdb/pg_ctl, run as the postgres user) on a
    free port with password authentication: yields (host:port, make_db(user, password) -> None)."""
    import glob
    import shutil
    import socket
    import subprocess

    bins = sorted(glob.glob("/usr/lib/postgresql/*/bin"))
    if os.geteuid() != 0 or not bins:
        pytest.skip(MACHINE_SKIP + "PostgreSQL server binaries and root (to run them as postgres) are needed")
    import tempfile
    from pathlib import Path

    pg = bins[-1]
    root = Path(tempfile.mkdtemp(prefix="mdd-pg-"))  # pytest's own folders are closed to other users
    root.chmod(0o755)
    data = root / "data"
    data.mkdir()
    shutil.chown(data, "postgres", "postgres")
    pwfile = root / "pw"
    pwfile.write_text("admin-pw\n")
    shutil.chown(pwfile, "postgres", "postgres")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    as_pg = ["runuser", "-u", "postgres", "--"]
    subprocess.run(as_pg + [f"{pg}/initdb", "-D", str(data), "-A", "scram-sha-256", "-U", "postgres",
                            "--pwfile", str(pwfile)], check=True, capture_output=True)
    subprocess.run(as_pg + [f"{pg}/pg_ctl", "-D", str(data), "-l", str(data / "server.log"), "-w", "-o",
                            f"-p {port} -k {data} -c listen_addresses=127.0.0.1", "start"], check=True, capture_output=True)
    env = {**os.environ, "PGPASSWORD": "admin-pw"}

    def make_db(user: str, password: str, db: str) -> None:
        sql = f"CREATE USER {user} PASSWORD '{password}'; CREATE DATABASE {db} OWNER {user};"
        for statement in sql.split("; "):
            subprocess.run(["psql", "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "-c", statement],
                           env=env, check=True, capture_output=True)

    start = as_pg + [f"{pg}/pg_ctl", "-D", str(data), "-l", str(data / "server.log"), "-w", "-o",
                     f"-p {port} -k {data} -c listen_addresses=127.0.0.1", "start"]
    stop = as_pg + [f"{pg}/pg_ctl", "-D", str(data), "-m", "immediate", "stop"]
    server = _Postgres(f"127.0.0.1:{port}", make_db, lambda: subprocess.run(start, check=True, capture_output=True),
                       lambda: subprocess.run(stop, check=True, capture_output=True))
    try:
        yield server
    finally:
        subprocess.run(stop, capture_output=True)
        shutil.rmtree(root, ignore_errors=True)


class _Postgres:
    """The postgres fixture's server: ``host, make_db = server``; ``stop()`` and ``start()`` for outages."""

    def __init__(self, host, make_db, start, stop):
        self.host, self.make_db, self.start, self.stop = host, make_db, start, stop

    def __iter__(self):
        return iter((self.host, self.make_db))
