"""Tracking against an MLflow server: metrics are sent in the background, and stored before the
checkpoint of their steps exists, before a run ends and before its history is read."""

import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from mdd import checkpoint, tracking
from mdd.config import resolve
from mdd.data import storage
from mdd.schedule import Schedule
from mdd.tasks import get_task


@pytest.fixture
def mlflow_server(tmp_path, monkeypatch):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mlflow = Path(sys.executable).parent / "mlflow"
    proc = subprocess.Popen([str(mlflow), "server", "--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}",
                             "--artifacts-destination", str(tmp_path / "artifacts"), "--host", "127.0.0.1",
                             "--port", str(port), "--workers", "1"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if urllib.request.urlopen(f"{url}/health", timeout=2).status == 200:
                    break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail("mlflow server did not start")
                time.sleep(0.5)
        monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
        yield url
    finally:
        os.killpg(proc.pid, 9)
        proc.wait()


def test_every_step_a_checkpoint_holds_is_stored_before_the_checkpoint_is_written(
        mlflow_server, tmp_path, umaze_dataset_path, monkeypatch):
    from mdd import train as train_module

    assert tracking._deferred()
    task = get_task("maze2d-umaze")
    ds = storage.load(umaze_dataset_path)
    cfg = resolve("smoke", overrides={"train.steps": 12, "train.checkpoint_every": 4, "train.log_every": 1})
    seen = []
    real_save = checkpoint.save

    def save(state, path):
        history = tracking.client().get_metric_history(state["mlflow_run_id"], "lr")
        seen.append((int(state["step"]), max((m.step for m in history), default=-1)))
        return real_save(state, path)

    monkeypatch.setattr(train_module.checkpoint, "save", save)
    result = train_module.train(task, Schedule.parse("2x10,4x21"), cfg, ds, tmp_path / "run", progress=False,
                                experiment=f"server-{tmp_path.name}")
    assert seen == [(4, 4), (8, 8), (12, 12)]
    run = tracking.client().get_run(result.mlflow_run_id)
    assert run.info.status == "FINISHED"
    steps = [m.step for m in tracking.client().get_metric_history(result.mlflow_run_id, "loss/planner")]
    assert sorted(steps) == list(range(1, 13))


def test_a_metric_the_server_refuses_fails_the_run_loudly(mlflow_server, tmp_path):
    with pytest.raises(Exception):
        with tracking.run(f"refused-{tmp_path.name}") as tracker:
            run_id = tracker.run_id
            tracker.metrics({"x" * 300: 1.0}, step=1)  # longer than any key MLflow stores
    assert tracking.client().get_run(run_id).info.status == "FAILED"
