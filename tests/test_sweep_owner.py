"""One owner per sweep: the driver's lease, files no two writers can tear, a stopped driver's trials."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import optuna
import pytest

from mdd import atomic
from mdd.cli import sweep_main
from mdd.errors import MddError
from mdd.sweep import lease as leases
from mdd.sweep.lease import Lease

from test_cli import one_line_error


def _study(tmp_path):
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna.create_study(study_name="s", storage=f"sqlite:///{tmp_path / 'study.db'}", load_if_exists=True)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_second_driver_is_refused_naming_the_holder_until_the_first_releases(tmp_path, monkeypatch):
    monkeypatch.setattr(leases, "SETTLE", 0.0)
    first = Lease(_study(tmp_path)).acquire()
    with pytest.raises(MddError, match=f"being driven by {first.mine['holder']}") as err:
        Lease(_study(tmp_path)).acquire()
    assert "stop that driver first" in str(err.value)
    first.release()
    Lease(_study(tmp_path)).acquire().release()


def test_a_dead_drivers_lease_is_taken_over_and_a_live_remote_one_is_not(tmp_path, monkeypatch):
    monkeypatch.setattr(leases, "SETTLE", 0.0)
    study = _study(tmp_path)
    import socket

    here = socket.gethostname()
    study.set_user_attr(leases.KEY, {"holder": "a killed driver", "host": here, "pid": _dead_pid(), "token": "x",
                                     "expires": time.time() + 3600})
    taken = Lease(study).acquire()  # a process of this machine that is gone: at once, not after its TTL
    taken.release()
    study.set_user_attr(leases.KEY, {"holder": "gpu-node-7 pid 12", "host": "gpu-node-7", "pid": 12, "token": "y",
                                     "expires": time.time() + 3600})
    with pytest.raises(MddError, match="gpu-node-7 pid 12"):
        Lease(study).acquire()
    study.set_user_attr(leases.KEY, {"holder": "gpu-node-7 pid 12", "host": "gpu-node-7", "pid": 12, "token": "y",
                                     "expires": time.time() - 1})
    Lease(study).acquire().release()  # expired: --resume after a crash works


def test_a_lease_is_renewed_while_its_driver_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(leases, "SETTLE", 0.0)
    monkeypatch.setattr(leases, "RENEW", 0.05)
    monkeypatch.setattr(leases, "TTL", 0.5)
    held = Lease(_study(tmp_path)).acquire()
    time.sleep(1.0)  # two TTLs: only renewal keeps it
    with pytest.raises(MddError, match="being driven by"):
        Lease(_study(tmp_path)).acquire()
    held.release()


def test_a_resume_while_the_first_driver_lives_is_one_line_and_touches_no_trial(tmp_path, capsys):
    out = tmp_path / "s"
    code = sweep_main(["maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze", "--no-mlflow", "--no-ray",
                       "--trials", "1", "--rungs", "1", "--out", str(out)])
    assert code == 0
    meta = json.loads((out / "sweep.json").read_text())
    study = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
    running = study.ask()  # the first driver's trial, still training
    import socket

    study.set_user_attr(leases.KEY, {"holder": f"{socket.gethostname()} pid {os.getpid()}", "host": socket.gethostname(),
                                     "pid": os.getpid(), "token": "first", "expires": time.time() + 60})
    capsys.readouterr()
    line = one_line_error(capsys, sweep_main(["maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze",
                                              "--no-mlflow", "--no-ray", "--trials", "2", "--rungs", "1",
                                              "--out", str(out), "--resume"]))
    assert f"being driven by {socket.gethostname()} pid {os.getpid()}" in line
    study = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
    assert study.trials[running.number].state == optuna.trial.TrialState.RUNNING
    assert "interrupted" not in study.trials[running.number].user_attrs


def test_two_writers_of_one_file_never_publish_a_torn_one(tmp_path):
    path = tmp_path / "trial.json"
    texts = [json.dumps({"writer": w, "pad": "x" * 200_000}) for w in range(2)]
    stop, torn = threading.Event(), []

    def write(text):
        while not stop.is_set():
            atomic.write_text(path, text)

    def read():
        while not stop.is_set():
            if path.exists():
                got = path.read_text()
                if got not in texts:
                    torn.append(len(got))

    threads = [threading.Thread(target=write, args=(t,)) for t in texts] + [threading.Thread(target=read)]
    for t in threads:
        t.start()
    time.sleep(2.0)
    stop.set()
    for t in threads:
        t.join()
    assert not torn and path.read_text() in texts
    assert not list(tmp_path.glob("*.partial"))  # every writer's temporary file renamed or removed
    with atomic.replacing(path) as a, atomic.replacing(path) as b:
        assert a != b and a.parent == b.parent == tmp_path
        a.write_text("a")
        b.write_text("b")
    assert path.read_text() == "a"  # the outer block publishes last


@pytest.mark.slow
def test_a_driver_stopped_by_sigterm_fails_its_running_trials_kills_their_runs_and_resumes(tmp_path):
    """SIGTERM mid-trial: the trial is FAIL (interrupted) and enqueued again, every MLflow run ends KILLED
    or FINISHED (none left RUNNING), the lease is released, and --resume finishes the sweep."""
    store = f"sqlite:///{tmp_path / 'mlflow.db'}"
    env = {**os.environ, "MLFLOW_TRACKING_URI": store}
    script = str(Path(sys.executable).parent / "mdd-sweep")
    out = tmp_path / "s"
    args = [script, "maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze", "--trials", "1", "--workers", "1",
            "--rungs", "1", "--set", "train.steps=1500", "--set", "train.checkpoint_every=50", "--out", str(out)]
    proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    checkpoint = None
    end = time.time() + 300
    while time.time() < end and checkpoint is None:
        found = list(out.glob("trials/*/maze2d-umaze/seed0/checkpoint.pt"))
        checkpoint = found[0] if found else None
        time.sleep(0.5)
    assert checkpoint is not None, "no trial started training"
    proc.send_signal(signal.SIGTERM)
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, text[-3000:]
    assert "1 running trial(s) marked failed and re-enqueued" in text
    meta = json.loads((out / "sweep.json").read_text())
    study = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
    stopped = [t for t in study.trials if t.user_attrs.get("interrupted")]
    assert len(stopped) == 1 and stopped[0].state == optuna.trial.TrialState.FAIL
    assert any(t.state == optuna.trial.TrialState.WAITING and t.user_attrs.get("resume_dir") for t in study.trials)
    assert study.user_attrs[leases.KEY]["expires"] == 0.0  # released
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=store)
    runs = client.search_runs([client.get_experiment_by_name("mdd-sweep").experiment_id])
    assert runs and all(r.info.status in ("KILLED", "FINISHED", "FAILED") for r in runs)
    assert {r.data.tags.get("mdd.kind", "training") for r in runs if r.info.status == "KILLED"} >= {"sweep", "trial"}
    resumed = subprocess.run(args + ["--resume"], env=env, capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    study = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
    assert [t.state.name for t in study.trials if "constraint" not in t.user_attrs].count("COMPLETE") == 1


def test_kill_open_runs_ends_only_the_running_runs_under_the_parent(tmp_path, monkeypatch):
    from mdd import tracking

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    c = tracking.client()
    exp = tracking.experiment_id("kill-test")

    def make(parent=None, done=False):
        tags = {tracking.PARENT_TAG: parent} if parent else {}
        run_id = c.create_run(exp, tags=tags).info.run_id
        if done:
            c.set_terminated(run_id, status="FINISHED")
        return run_id

    sweep, other = make(), make()
    trial, finished_trial = make(sweep), make(sweep, done=True)
    training, under_other = make(trial), make(other)
    assert tracking.kill_open_runs(sweep) == 2  # the trial and its training run, at depth 1 and 2
    status = {r: c.get_run(r).info.status for r in (sweep, other, trial, finished_trial, training, under_other)}
    assert status == {sweep: "RUNNING", other: "RUNNING", trial: "KILLED", finished_trial: "FINISHED",
                      training: "KILLED", under_other: "RUNNING"}
