"""Capacity: --workers checked against a real cluster of known size, and no sweep that waits forever."""

import json
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest

SMOKE = ["maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze", "--no-mlflow", "--rungs", "1"]


def _sweep(cluster, tmp_path, *args, timeout=300):
    script = str(Path(sys.executable).parent / "mdd-sweep")
    out = subprocess.run([script, *SMOKE, "--address", cluster.address, "--out", str(tmp_path / "s"), *args],
                         env=cluster.env, capture_output=True, text=True, timeout=timeout)
    return out.returncode, (out.stdout + out.stderr).strip().splitlines()


@pytest.mark.slow
def test_more_workers_than_the_cluster_holds_are_refused_before_any_trial(tmp_path, token_cluster):
    cluster = token_cluster(cpus=2, gpus=1)
    code, lines = _sweep(cluster, tmp_path, "--workers", "3", "--trials", "3", "--device", "cpu")
    assert code == 2 and len(lines) == 1, lines
    assert "--workers 3 need 3 CPUs (1 CPU each); the cluster has 2 CPUs" in lines[0]
    code, lines = _sweep(cluster, tmp_path, "--workers", "2", "--trials", "2", "--device", "cuda")
    assert code == 2 and len(lines) == 1, lines
    assert "need 2 GPUs" in lines[0] and "has 1 GPUs" in lines[0] and "train.gpus=0.5" in lines[0]
    code, lines = _sweep(cluster, tmp_path, "--workers", "2", "--trials", "2")  # auto: the cluster's GPU
    assert code == 2 and "need 2 GPUs" in lines[0], lines
    start = time.time()
    code, lines = _sweep(cluster, tmp_path, "--workers", "3", "--trials", "3", "--wait-for-nodes", "4",
                         "--device", "cpu")
    assert code == 2 and time.time() - start >= 4
    assert any(line.startswith("waiting for 3 CPUs: the cluster has 2 CPUs") for line in lines), lines
    assert "after waiting 4 s for nodes" in lines[-1]
    assert not (tmp_path / "s" / "sweep.json").exists()


BLOCKER = """
import sys, ray
ray.init(address=sys.argv[1], namespace="other", log_to_driver=False)

@ray.remote(num_cpus=1)
class Other:
    def ready(self):
        return True

other = Other.options(name="other", lifetime="detached").remote()
ray.get(other.ready.remote())
"""


@pytest.mark.slow
def test_a_worker_no_node_has_room_for_is_given_up_and_the_sweep_ends(tmp_path, token_cluster):
    """Two workers fit the cluster (its 2 CPUs), but another user's actor holds one of them, so one
    worker is never placed: after --pending-timeout its trial is reported by resource and re-enqueued,
    the other worker carries the sweep to its end, and the driver exits instead of waiting forever."""
    cluster = token_cluster(cpus=2)
    subprocess.run([sys.executable, "-c", BLOCKER, cluster.address], env=cluster.env, check=True, timeout=120)
    code, lines = _sweep(cluster, tmp_path, "--workers", "2", "--trials", "3", "--span-min", "100",
                         "--pending-timeout", "8", timeout=900)
    out = "\n".join(lines)
    assert code == 0, out[-3000:]
    assert "not placed: its worker waited" in out and "for a node with 1 CPU free (free now: 0 CPU)" in out
    assert "1 worker(s) left" in out
    meta = json.loads((tmp_path / "s" / "sweep.json").read_text())
    study = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
    counted = [t for t in study.trials if "constraint" not in t.user_attrs and "interrupted" not in t.user_attrs]
    assert sum(t.state.name == "COMPLETE" for t in counted) == 3
    unplaced = [t for t in study.trials if t.user_attrs.get("interrupted")]
    assert len(unplaced) == 1 and unplaced[0].state.name == "FAIL"
