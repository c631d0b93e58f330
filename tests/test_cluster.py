"""The multi-node path, on one machine: store checks, datasets by content, retried trials, lost workers.

The whole cluster (PostgreSQL, an mlflow server, two Ray nodes in separate mount namespaces, a
node killed mid-trial) is benchmarks/cluster_drill.py, which .ci/run runs beside this suite.
"""

import json
from pathlib import Path

import optuna
import pytest

from mdd.cli import resolve_dataset, sweep_main
from mdd.data import storage
from mdd.data.defaults import DatasetRef
from mdd.errors import ConfigError, DatasetError, MddError
from mdd.sweep import results, runner, workers
from mdd.sweep.runner import SweepOptions, check_cluster, run_sweep
from mdd.sweep.space import space_for
from mdd.sweep.trial import ATTEMPTS_FILE, TrialSpec, run_trial
from mdd.sweep.workers import WorkerLost
from mdd.tasks import get_task

from test_sweep import ensure, options


class FakeCluster:
    def __init__(self, nodes=2, unreached=()):
        self._nodes, self._unreached = nodes, list(unreached)

    def nodes(self):
        return [{"NodeID": f"n{i}", "Alive": True} for i in range(self._nodes)]

    def unreached(self, path):
        assert Path(path).exists()  # the driver wrote the probe where it asks the nodes to look
        return self._unreached


def _opts(tmp_path, **kw):
    kw = {"storage": "postgresql+psycopg://u@db/optuna", "storage_path": tmp_path / "shared", "track": True, **kw}
    return SweepOptions(domain="maze2d", trials=1, space=space_for("maze2d"), out=tmp_path / "s", **kw)


@pytest.mark.parametrize("kw, env, words", [
    ({"storage": None}, {}, "not the default SQLite file in --out: pass --storage postgresql://"),
    ({"storage": "sqlite:////x/study.db"}, {}, "not sqlite:////x/study.db"),
    ({}, {"MLFLOW_TRACKING_URI": "sqlite:////x/mlflow.db"}, "set MLFLOW_TRACKING_URI=http://HOST:PORT"),
    ({}, {"MLFLOW_TRACKING_URI": "/x/mlruns"}, "needs an MLflow server every node reaches"),
    ({"storage_path": None}, {}, "needs --storage-path DIR"),
])
def test_a_multi_node_sweep_refuses_what_only_this_machine_has(tmp_path, monkeypatch, kw, env, words):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", env.get("MLFLOW_TRACKING_URI", "http://mlflow:5000"))
    with pytest.raises(ConfigError, match=None) as err:
        check_cluster(_opts(tmp_path, **kw), FakeCluster(2))
    assert words in str(err.value) and "2 nodes" in str(err.value)


def test_a_multi_node_sweep_passes_with_server_stores_and_shared_storage(tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://mlflow:5000")
    check_cluster(_opts(tmp_path), FakeCluster(3))
    check_cluster(_opts(tmp_path, track=False), FakeCluster(2))  # --no-mlflow needs no server
    assert not list((tmp_path / "shared" / ".mdd-probe").iterdir())  # the probe is cleaned up
    with pytest.raises(ConfigError, match="not visible on node"):
        check_cluster(_opts(tmp_path), FakeCluster(2, unreached=["10.0.0.7"]))
    check_cluster(_opts(tmp_path, storage=None, storage_path=None), FakeCluster(1))  # one node: the defaults do
    # --resume keeps the stores the sweep was started with, whatever the flags say now
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "sweep.json").write_text(json.dumps({"storage": "postgresql+psycopg://u@db/optuna",
                                                            "storage_path": str(tmp_path / "shared")}))
    check_cluster(_opts(tmp_path, storage=None, storage_path=None, resume=True), FakeCluster(2))
    (tmp_path / "s" / "sweep.json").write_text(json.dumps({"storage": "sqlite:////x.db", "storage_path": None}))
    with pytest.raises(ConfigError, match="not sqlite:////x.db"):
        check_cluster(_opts(tmp_path, resume=True), FakeCluster(2))


@pytest.mark.slow
def test_a_stale_ray_current_cluster_file_is_never_joined(tmp_path, monkeypatch, capsys):
    """After a `ray start --head` that was killed, its address file stays behind; a sweep without
    --address still starts its own local Ray (it used to die with ValueError in ray.init)."""
    import tempfile

    ray_tmp = Path(tempfile.mkdtemp(prefix="mrt", dir="/tmp"))  # short: Ray's socket paths live under it
    (ray_tmp / "ray").mkdir()
    (ray_tmp / "ray" / "ray_current_cluster").write_text("127.0.0.1:1")  # nothing listens there
    monkeypatch.setenv("RAY_TMPDIR", str(ray_tmp))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    code = sweep_main(["maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze", "--no-mlflow", "--trials", "1",
                       "--rungs", "1", "--out", str(tmp_path / "s")])
    captured = capsys.readouterr()
    assert code == 0, captured.err[-2000:]
    assert "15x31" in captured.out


@pytest.mark.slow
def test_a_dataset_is_rebuilt_where_its_path_is_missing_and_checked_by_content(tmp_path, monkeypatch):
    task = get_task("maze2d-umaze")
    ds, path = resolve_dataset(task, None, 2000, progress=False, root=tmp_path / "driver")
    ref = DatasetRef.of(task, ds, path, 2000)
    assert ref.open(task).observations.shape == ds.observations.shape
    monkeypatch.setenv("MDD_DATA_DIR", str(tmp_path / "node"))
    moved = DatasetRef(ref.task, str(tmp_path / "gone" / "x.hdf5"), ref.sha256, ref.size, ref.seed)
    rebuilt = moved.open(task)  # another node: built again from (task, size, seed), the same content
    assert storage.content_hash(rebuilt) == ref.sha256
    assert (tmp_path / "node" / "datasets").exists()
    with pytest.raises(DatasetError, match="content hash .* the driver's has"):
        DatasetRef(ref.task, ref.path, "0" * 64, ref.size).open(task)
    with pytest.raises(DatasetError, match="is not on this node: put it under the sweep's --storage-path"):
        DatasetRef(ref.task, str(tmp_path / "gone.hdf5"), ref.sha256, 0).open(task)


@pytest.mark.slow
def test_a_retried_trial_continues_its_mlflow_run_and_its_checkpoints(tmp_path, umaze_dataset_path):
    """A worker that dies mid-trial: the retry resumes from the checkpoint, in the same MLflow runs."""
    from mdd import tracking

    task = get_task("maze2d-umaze")
    ref = DatasetRef.of(task, storage.load(umaze_dataset_path), str(umaze_dataset_path))
    spec = TrialSpec(number=7, schedule="15x31", tasks=[task.name], datasets={task.name: ref}, profile="smoke",
                     overrides={"train.steps": 40, "train.checkpoint_every": 10}, rungs=2, rung_episodes=1,
                     episodes=2, work_dir=str(tmp_path / "trial"), experiment="test-retry")

    class Dies:
        def report(self, number, value, step):
            raise SystemExit("worker killed")  # after rung 1's training (step 20) and its evaluation

    with pytest.raises(SystemExit):
        run_trial(spec, Dies())
    result = run_trial(spec, None)
    assert not result.pruned
    log = (tmp_path / "trial" / ATTEMPTS_FILE).read_text().splitlines()
    assert sum(" attempt " in line for line in log) == 2
    assert any("train maze2d-umaze seed0: resumed from step 20 to step 40" in line for line in log)
    assert sum("from step 0 to step 20" in line for line in log) == 1  # rung 1 was not trained again
    c = tracking.client()
    exp = c.get_experiment_by_name("test-retry")
    runs = c.search_runs([exp.experiment_id])
    trial_runs = [r for r in runs if r.data.tags.get("mdd.kind") == "trial"]
    train_runs = [r for r in runs if r.data.tags.get("mdd.task")]
    assert len(trial_runs) == 1 and len(train_runs) == 1
    assert trial_runs[0].info.status == "FINISHED" and trial_runs[0].info.run_id == result.run_id
    steps = [m.step for m in c.get_metric_history(train_runs[0].info.run_id, "loss/planner")]
    assert sorted(steps) == sorted(set(steps)) and max(steps) == 40  # no step logged twice


@pytest.mark.slow
def test_a_trial_whose_worker_is_lost_is_failed_and_enqueued_again(tmp_path, monkeypatch):
    """Ray's retries spent (WorkerLost): the driver marks the trial FAIL (Optuna's heartbeat does
    not work with ask/tell), enqueues its schedule again to continue from its directory, and it completes."""
    lost = []

    class Losing(runner.InProcessExecutor):
        def poll(self):
            if self.pending and self.pending[0].number == 0 and not lost:
                spec = self.pending.pop(0)
                lost.append(spec)
                return [(spec.number, WorkerLost("NodeDiedError: node 10.0.0.7 died"))]
            return super().poll()

    monkeypatch.setattr(runner, "InProcessExecutor", Losing)
    lines = []
    study = run_sweep(options(tmp_path, 2), ensure, echo=lines.append)
    first = study.trials[0]
    assert first.state.name == "FAIL" and first.user_attrs["interrupted"] and "NodeDiedError" in first.user_attrs["error"]
    again = [t for t in study.trials if t.user_attrs.get("resume_dir") == first.user_attrs["work_dir"]]
    assert len(again) == 1 and again[0].state.name == "COMPLETE" and again[0].user_attrs["schedule"] == "15x31"
    assert again[0].user_attrs["requeues"] == 1
    assert any("lost its worker" in line and "re-enqueued" in line for line in lines)
    counted = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert len(counted) == 2  # --trials 2: the lost attempt is not counted


def test_a_schedule_lost_again_and_again_is_failed_for_good(tmp_path, monkeypatch):
    class AlwaysLost(runner.InProcessExecutor):
        def poll(self):
            if self.pending and self.pending[0].schedule == "15x31":
                spec = self.pending.pop(0)
                return [(spec.number, WorkerLost("WorkerCrashedError"))]
            return super().poll()

    monkeypatch.setattr(runner, "InProcessExecutor", AlwaysLost)
    study = run_sweep(options(tmp_path, 2), ensure, echo=lambda s: None)
    dv = [t for t in study.trials if t.user_attrs.get("schedule") == "15x31"]
    assert len(dv) == 1 + runner.MAX_REQUEUES and all(t.state.name == "FAIL" for t in dv)
    assert "interrupted" not in dv[-1].user_attrs  # counted as a failure: the sweep does not loop forever
    assert results.failed_trials(study)[0][1] == "15x31"


@pytest.mark.slow
def test_four_workers_on_the_local_sqlite_defaults_lose_nothing(tmp_path, monkeypatch, capsys):
    """Four trials at once on 2 cores, every one writing to the default SQLite MLflow store and the
    driver to the SQLite study: every trial and every run recorded, no "database is locked" lost."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    code = sweep_main(["maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze", "--trials", "6", "--workers", "4",
                       "--rungs", "2", "--span-min", "100", "--out", str(tmp_path / "s"),
                       "--set", "train.log_every=1", "--set", "train.checkpoint_every=2"])
    out = capsys.readouterr().out
    assert code == 0, out[-3000:]
    meta = json.loads((tmp_path / "s" / "sweep.json").read_text())
    study = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
    counted = results.counted_trials(study)
    assert len(counted) == 6 and all(t.state.name in ("COMPLETE", "PRUNED") for t in counted)
    assert "database is locked" not in out
    from mdd import tracking

    c = tracking.client()
    runs = c.search_runs([c.get_experiment_by_name("mdd-sweep").experiment_id], max_results=1000)
    for t in counted:
        mine = [r for r in runs if r.data.tags.get("mdd.trial") == str(t.number)]
        assert sum(r.data.tags.get("mdd.kind") == "trial" for r in mine) == 1, t.number
        assert sum(bool(r.data.tags.get("mdd.task")) for r in mine) == 1, t.number
        assert all(r.info.status == "FINISHED" for r in mine)
        (train_run,) = [r for r in mine if r.data.tags.get("mdd.task")]
        steps = [m.step for m in c.get_metric_history(train_run.info.run_id, "loss/planner")]
        assert steps and len(steps) == len(set(steps)) == max(steps)  # every step's loss, once
    assert sum(r.data.tags.get("mdd.kind") == "sweep" for r in runs) == 1



class _FakeRay:
    """Enough of Ray for RayExecutor: every call's result is ready at once; ``lose`` calls raise
    what a dead actor's call raises (anything but the trial's own RayTaskError)."""

    def __init__(self, lose: int):
        self.lose, self.calls, self.killed = lose, [], []

    def wait(self, refs, num_returns, timeout):
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref):
        spec, handle = ref.call
        if len(self.calls) <= self.lose:
            raise ConnectionError("ActorUnavailableError: The actor is temporarily unavailable: RpcError")
        return f"result of trial {spec.number} on {handle.name}"

    def kill(self, handle):
        self.killed.append(handle)


class _FakeWorker:
    def __init__(self, ray, name):
        self.ray, self.name = ray, name
        self.run = self
        self.ping = _FakePing()

    def remote(self, spec, reporter):
        self.ray.calls.append((spec.number, self.name))
        return _Ref((spec, self))


class _FakePing:
    def remote(self):
        return _Ref(("ping",))


class _Ref:
    def __init__(self, call):
        self.call = call


def _executor(lose: int, lines: list):
    ex = object.__new__(workers.RayExecutor)
    ex.ray, ex.echo, ex.reporter = _FakeRay(lose), lines.append, "reporter"
    ex.idle, ex.refs, ex.waiting = [_FakeWorker(ex.ray, "worker-a")], {}, []
    ex.prewarms, ex.barrier, ex.started = [], [], set()
    ex.mail = _Ref(None)  # the report mailbox: nothing to collect
    ex.pings, ex.slots, ex.unfit, ex.spawn, ex.pending_timeout = {}, 1, set(), None, 900.0
    return ex


def _poll_until_done(ex):
    for _ in range(20):
        if out := ex.poll():
            return out
    raise AssertionError("no result")


def test_a_trial_whose_worker_is_lost_runs_again_on_it_after_a_pause(monkeypatch):
    """The actor Ray restarts gets the trial again (from its checkpoints) once per RETRY_DELAYS, before
    the driver ever sees WorkerLost: calls to a killed node's actors fail at once until Ray declares it dead."""
    monkeypatch.setattr(workers, "RETRY_DELAYS", (0.0, 0.0, 0.0))
    spec = TrialSpec(number=7, schedule="15x31", tasks=[], datasets={}, profile="smoke")
    lines = []
    ex = _executor(lose=2, lines=lines)
    ex.submit(spec)
    ((number, result),) = _poll_until_done(ex)
    assert (number, result) == (7, "result of trial 7 on worker-a")
    assert ex.ray.calls == [(7, "worker-a")] * 3 and len(ex.idle) == 1
    assert sum("lost its worker" in line and "running it again" in line for line in lines) == 2

    ex = _executor(lose=99, lines=[])
    ex.submit(spec)
    ((number, result),) = _poll_until_done(ex)
    assert isinstance(result, WorkerLost) and "lost 4 times" in str(result)
    assert len(ex.ray.calls) == 4 and len(ex.idle) == 1  # the worker serves the re-enqueued trial
    ex.shutdown()
    assert ex.ray.killed[-1] == "reporter" and len(ex.ray.killed) == 2


def test_a_refused_connection_is_one_line_naming_the_fix():
    from ray.exceptions import AuthenticationError

    no_token = AuthenticationError("Token authentication is enabled on this client, but it has no token or the "
                                   "cluster has token authentication disabled. To connect ...")
    wrong = AuthenticationError("RPC error: InvalidAuthToken: Authentication token is missing or incorrect. To ...")
    for exc, why in ((no_token, "this driver has no token"), (wrong, "refused this driver's token")):
        line = workers.connect_error("10.0.0.1:6379", exc)
        assert why in line and "RAY_AUTH_TOKEN_PATH" in line and "ray get-auth-token" in line and "\n" not in line
        assert "disabled" not in line  # never the advice to switch authentication off
    line = workers.connect_error("10.0.0.1:6379", ConnectionError("Could not find any running Ray instance.\nmore"))
    assert line == ("cannot connect to the Ray cluster at 10.0.0.1:6379 "
                    "(ConnectionError: Could not find any running Ray instance.)")


def test_an_address_nothing_listens_on_is_refused_in_seconds():
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.perf_counter()
    with pytest.raises(MddError, match=f"no Ray cluster answers at 127.0.0.1:{port}"):
        workers.RayCluster(f"127.0.0.1:{port}", 1, 1)
    assert time.perf_counter() - start < 10
    with pytest.raises(MddError, match="is not HOST:PORT"):
        workers.RayCluster("127.0.0.1:http", 1, 1)


@pytest.mark.slow
def test_a_driver_without_the_clusters_token_is_refused_in_one_line(tmp_path, token_cluster):
    """A cluster with token authentication, started as the README says: the sweep's driver without
    its token, or with a wrong one, prints one line naming the fix and exits 2, before any trial."""
    import subprocess
    import sys

    cluster = token_cluster(cpus=1)
    wrong = tmp_path / "wrong-token"
    wrong.write_text("0" * 64)
    script = str(Path(sys.executable).parent / "mdd-sweep")
    for token, words in ((None, "this driver has no token"), (str(wrong), "refused this driver's token")):
        env = {k: v for k, v in cluster.env.items() if k != "RAY_AUTH_TOKEN_PATH"}
        if token:
            env["RAY_AUTH_TOKEN_PATH"] = token
        out = subprocess.run([script, "maze2d", "--profile", "smoke", "--trials", "1", "--address", cluster.address,
                              "--out", str(tmp_path / "s")], env=env, capture_output=True, text=True, timeout=120)
        lines = (out.stdout + out.stderr).strip().splitlines()
        assert out.returncode == 2 and len(lines) == 1, out.stdout + out.stderr
        assert words in lines[0] and "RAY_AUTH_TOKEN_PATH" in lines[0]
        assert cluster.token_file.read_text() not in out.stdout + out.stderr
    assert not (tmp_path / "s" / "sweep.json").exists()


def test_an_authentication_error_behind_a_bare_connection_error_is_named():
    """Ray 2.52 raises a bare ConnectionError from the RuntimeError that holds the refusal."""
    from ray.exceptions import AuthenticationError

    try:
        try:
            try:
                raise AuthenticationError("RPC error: InvalidAuthToken: Authentication token is missing or incorrect.")
            except AuthenticationError as inner:
                raise RuntimeError(f"Failed to connect to GCS. Last connection error: {inner}")
        except RuntimeError:
            raise ConnectionError
    except ConnectionError as exc:
        line = workers.connect_error("10.0.0.1:6379", exc)
    assert "refused this driver's token" in line and "RAY_AUTH_TOKEN_PATH" in line


def test_a_trial_on_a_node_without_the_sweeps_root_fails_before_writing_anything(tmp_path, umaze_dataset_path,
                                                                                 monkeypatch):
    """A node that joined later without the shared --storage-path (or with another sweep's, or without
    the sweep's MLflow store) refuses the trial loudly, and leaves no file behind."""
    import pickle

    from mdd import tracking
    from mdd.sweep.trial import NodeUnfit

    task = get_task("maze2d-umaze")
    ref = DatasetRef.of(task, storage.load(umaze_dataset_path), str(umaze_dataset_path))
    root = tmp_path / "trials"
    spec = TrialSpec(number=3, schedule="15x31", tasks=[task.name], datasets={task.name: ref}, profile="smoke",
                     rungs=1, episodes=1, work_dir=str(root / "0003"), track=False, sweep_id="abc",
                     marker=str(root / ".sweep"))
    with pytest.raises(NodeUnfit, match="is not this sweep's trial root here \\(no sweep marker\\)") as err:
        run_trial(spec)
    assert not root.exists()
    unfit = pickle.loads(pickle.dumps(err.value))  # it crosses Ray's process boundary whole
    assert isinstance(unfit, NodeUnfit) and unfit.node == err.value.node and unfit.why == err.value.why
    root.mkdir()
    (root / ".sweep").write_text("another")
    with pytest.raises(NodeUnfit, match="another sweep's marker"):
        run_trial(spec)
    assert sorted(p.name for p in root.iterdir()) == [".sweep"]
    (root / ".sweep").write_text("abc")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'elsewhere' / 'mlflow.db'}")
    spec.track, spec.parent_run_id = True, "0123456789abcdef"
    with pytest.raises(NodeUnfit, match="does not exist here: a sweep across nodes logs to an MLflow server"):
        run_trial(spec)
    assert not (tmp_path / "elsewhere").exists()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    tracking.client().search_experiments()  # the store exists, but not the sweep's run
    with pytest.raises(NodeUnfit, match="has no run 0123456789abcdef"):
        run_trial(spec)
    assert sorted(p.name for p in root.iterdir()) == [".sweep"]


@pytest.mark.slow
def test_a_retry_skips_the_rungs_an_earlier_attempt_evaluated_and_reported(tmp_path, umaze_dataset_path):
    """Rung 1 evaluated and answered, then the worker dies at rung 2's report: the retry evaluates and
    reports rung 2 only, and rung 1's score is logged once."""
    from mdd import tracking

    task = get_task("maze2d-umaze")
    ref = DatasetRef.of(task, storage.load(umaze_dataset_path), str(umaze_dataset_path))
    spec = TrialSpec(number=8, schedule="15x31", tasks=[task.name], datasets={task.name: ref}, profile="smoke",
                     overrides={"train.steps": 30, "train.checkpoint_every": 10}, rungs=3, rung_episodes=1,
                     episodes=1, work_dir=str(tmp_path / "trial"), experiment="test-rungs")
    reports = []

    class DiesAtRung2:
        def report(self, number, value, step):
            reports.append(step)
            if step == 1:
                raise SystemExit("worker killed")
            return False

    with pytest.raises(SystemExit):
        run_trial(spec, DiesAtRung2())

    class Counts:
        def report(self, number, value, step):
            reports.append(step)
            return False

    run_trial(spec, Counts())
    assert reports == [0, 1, 1]  # rung 1 (step 0) reported once, rung 2 again after the kill
    log = (tmp_path / "trial" / ATTEMPTS_FILE).read_text()
    assert log.count("rung 1 at step 10") == 2 and "rung 1 at step 10: " in log
    assert log.count("recorded by an earlier attempt") == 1
    c = tracking.client()
    (trial_run,) = [r for r in c.search_runs([c.get_experiment_by_name("test-rungs").experiment_id])
                    if r.data.tags.get("mdd.kind") == "trial"]
    steps = [m.step for m in c.get_metric_history(trial_run.info.run_id, "rung/score")]
    assert sorted(steps) == [10, 20]
    (train_run,) = [r for r in c.search_runs([c.get_experiment_by_name("test-rungs").experiment_id])
                    if r.data.tags.get("mdd.task")]
    for key in ("eval/normalized_mean", "loss/planner"):
        steps = [m.step for m in c.get_metric_history(train_run.info.run_id, key)]
        assert len(steps) == len(set(steps)), (key, sorted(steps))  # no step logged twice


@pytest.mark.parametrize("prune", [True, False], ids=["pruned", "complete"])
def test_an_attempt_that_died_after_logging_its_outcome_is_retried_without_logging_it_twice(
        tmp_path, umaze_dataset_path, prune):
    """Found by bench_faults: a pruned trial's worker killed after it logged time/seconds; its retry
    logged it again. The retry of a finished attempt (a reply lost with its worker) logs nothing twice."""
    from mdd import tracking

    task = get_task("maze2d-umaze")
    ref = DatasetRef.of(task, storage.load(umaze_dataset_path), str(umaze_dataset_path))
    experiment = f"test-outcome-{prune}"
    spec = TrialSpec(number=3, schedule="15x31", tasks=[task.name], datasets={task.name: ref}, profile="smoke",
                     overrides={"train.steps": 8, "train.checkpoint_every": 4}, rungs=2, rung_episodes=1,
                     episodes=1, work_dir=str(tmp_path / "trial"), experiment=experiment)

    class Answers:
        def report(self, number, value, step):
            return prune

    first = run_trial(spec, Answers())
    again = run_trial(spec, Answers())  # the first attempt's result never reached the driver
    assert first.pruned is again.pruned is prune and again.value == first.value
    c = tracking.client()
    (trial_run,) = [r for r in c.search_runs([c.get_experiment_by_name(experiment).experiment_id])
                    if r.data.tags.get("mdd.kind") == "trial"]
    keys = ("time/seconds", "rung/score") + (() if prune else ("score/mean", "score/" + task.name))
    for key in keys:
        steps = [m.step for m in c.get_metric_history(trial_run.info.run_id, key)]
        assert steps and len(steps) == len(set(steps)), (key, steps)


def test_a_resumed_run_does_not_log_again_the_steps_the_dead_attempt_logged_past_its_checkpoint(
        tmp_path, umaze_dataset_path):
    from mdd import tracking
    from mdd.config import resolve
    from mdd.schedule import Schedule
    from mdd.train import train

    task = get_task("maze2d-umaze")
    ds = storage.load(umaze_dataset_path)
    cfg = resolve("smoke", overrides={"train.steps": 20, "train.checkpoint_every": 10, "train.log_every": 2})
    run_dir = tmp_path / "run"
    first = train(task, Schedule.parse("15x31"), cfg, ds, run_dir, progress=False, stop_after=10,
                  experiment="test-relog")
    # the attempt that died went on past its checkpoint at 10 and logged steps 12 and 14 before dying
    tracking.log_to_run(first.mlflow_run_id, {"lr": 1e-4, "loss/planner": 1.0}, step=12)
    tracking.log_to_run(first.mlflow_run_id, {"lr": 1e-4, "loss/planner": 1.0}, step=14)
    again = train(task, Schedule.parse("15x31"), cfg, ds, run_dir, resume=True, progress=False, experiment="test-relog")
    assert again.mlflow_run_id == first.mlflow_run_id and again.step == 20
    c = tracking.client()
    for key in ("lr", "loss/planner"):
        steps = [m.step for m in c.get_metric_history(first.mlflow_run_id, key)]
        assert sorted(steps) == list(range(2, 21, 2)), (key, sorted(steps))  # every step once


def test_a_trial_run_left_by_an_attempt_that_died_before_recording_it_is_reopened(tmp_path, umaze_dataset_path):
    """Found by bench_faults: the driver's kill -9 took a worker between creating its trial's MLflow run and
    writing trial.json; the retry opened a second run and the first stayed RUNNING."""
    from mdd import tracking
    from mdd.sweep.trial import TRIAL_FILE

    task = get_task("maze2d-umaze")
    ref = DatasetRef.of(task, storage.load(umaze_dataset_path), str(umaze_dataset_path))
    experiment = "test-orphan"
    parent = tracking.client().create_run(tracking.experiment_id(experiment)).info.run_id
    spec = TrialSpec(number=4, schedule="15x31", tasks=[task.name], datasets={task.name: ref}, profile="smoke",
                     overrides={"train.steps": 4, "train.checkpoint_every": 2}, rungs=1, episodes=1,
                     work_dir=str(tmp_path / "trial"), experiment=experiment, parent_run_id=parent)
    first = run_trial(spec)
    (tmp_path / "trial" / TRIAL_FILE).unlink()  # as if it died before recording its run
    for path in (tmp_path / "trial").rglob("run.json"):
        path.unlink()  # and its training before recording its own
    spec.number = 9  # re-enqueued by the driver: a new trial number, the same folder
    again = run_trial(spec)
    assert again.run_id == first.run_id
    c = tracking.client()
    runs = c.search_runs([tracking.experiment_id(experiment)], filter_string=f"tags.`mlflow.parentRunId` = '{first.run_id}'")
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    children = c.search_runs([tracking.experiment_id(experiment)], filter_string=f"tags.`mlflow.parentRunId` = '{parent}'")
    assert [r.info.run_id for r in children] == [first.run_id]


def test_what_ray_wrote_while_connecting_is_shown_less_what_the_connection_answered():
    """A connection that succeeded: Ray's INFO lines and its warning of a registration retry (a busy
    machine's raylet slow to register) are not shown; anything else Ray warned of or errored is.
    (The retry warning made a capacity refusal two lines under load.)"""
    info = "[2026-12-24 08:44:21,101 I 3729 3729] core_worker.cc:1: Loaded authentication token from file\n"
    retry = ("[2026-12-24 08:44:22,952 W 3729 3729] global_state_accessor.cc:505: Some processes that the driver "
             "needs to connect to have not registered with GCS, so retrying. Have you run 'ray start' on this node?\n")
    other = "[2026-12-24 08:44:23,000 W 3729 3729] core_worker.cc:9: something else Ray warns of\n"
    error = "[2026-12-24 08:44:23,500 E 3729 3729] raylet_client.cc:7: an error\n"
    assert workers.worth_showing(info + retry + other + error) == other + error
    assert workers.worth_showing("plain text\n") == "plain text\n"
