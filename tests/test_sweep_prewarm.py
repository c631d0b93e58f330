"""A cold sweep's workers split the first compilation; what one compiles, the others' trials load."""

import json
import os
import subprocess
import sys

import pytest

from mdd.config import resolve
from mdd.planner import MCSSPlanner, padded_size
from mdd.sweep import prewarm
from test_sweep import ensure

COMPILED = {"train.compile": True, "plan.compile": True, "plan.autotune": False, "train.steps": 5}


def _spec(**kw):
    from mdd.tasks import get_task

    task = get_task("maze2d-umaze")
    return dict(task=task.name, dataset=ensure(task), profile="smoke", schedule="15x31", episodes=3,
                overrides=dict(COMPILED), **kw)


def test_prewarm_is_planned_only_where_workers_share_what_it_compiles():
    cfg = resolve("smoke", {}, COMPILED)
    spec = dict(task="maze2d-umaze", dataset=None, profile="smoke", schedule="15x31", episodes=3)
    parts = prewarm.plan(3, 1, "cpu", cfg, **spec)
    assert [p and p.part for p in parts] == ["train", "evaluate", None]
    assert prewarm.plan(1, 1, "cpu", cfg, **spec) == []  # one worker compiles everything itself anyway
    assert prewarm.plan(2, 2, "cpu", cfg, **spec) == []  # two nodes: two caches
    assert prewarm.plan(2, 1, "cuda", cfg, **spec) == []
    frozen = resolve("smoke", {}, {**COMPILED, "plan.freeze": "on"})  # graphs that hold one trial's weights
    assert prewarm.plan(2, 1, "cpu", frozen, **spec) == []
    assert prewarm.plan(2, 1, "cpu", resolve("smoke", {}, {}), **spec) == []  # nothing compiled


def test_batch_sizes_are_every_size_a_shrinking_evaluation_plans_in():
    assert prewarm.batch_sizes(10, 5) == [5, 3, 2, 1]
    assert prewarm.batch_sizes(2, 20) == [2, 1]
    assert prewarm.batch_sizes(50, 50) == [50, 25, 13, 7, 4, 2, 1]
    for num_envs, episodes in ((10, 5), (20, 20), (50, 50), (4, 1)):
        largest = min(num_envs, episodes)
        met = {padded_size(running, largest) for running in range(largest, 0, -1)}
        assert set(prewarm.batch_sizes(num_envs, episodes)) == met


def test_a_prewarm_that_fails_only_says_so(monkeypatch):
    def broken(*a, **k):
        raise RuntimeError("no compiler")

    monkeypatch.setattr(MCSSPlanner, "__call__", broken)
    line = prewarm.run(prewarm.Prewarm(part="evaluate", **_spec()))
    assert line.startswith("prewarm evaluate failed after") and "RuntimeError: no compiler" in line


CHILD = r"""
import json, sys
import numpy as np, torch
from torch._dynamo.utils import counters
from mdd.data.defaults import DatasetRef
from mdd.sweep import prewarm

spec = json.loads(sys.argv[1])
spec["dataset"] = DatasetRef(**spec["dataset"])
if sys.argv[2] == "prewarm":
    for part in prewarm.PARTS:
        print(prewarm.run(prewarm.Prewarm(part=part, **spec)), file=sys.stderr)
else:  # what a trial does: train a few steps, then evaluate from its checkpoint
    from pathlib import Path
    from mdd.config import resolve
    from mdd.evaluate import evaluate
    from mdd.schedule import Schedule
    from mdd.tasks import get_task
    from mdd.train import train
    task = get_task(spec["task"])
    cfg = resolve(spec["profile"], task.overrides_for(spec["profile"]), spec["overrides"])
    run = Path(sys.argv[3])
    train(task, Schedule.parse("5x10,20x21"), cfg, spec["dataset"].open(task), run, progress=False, track=False)
    evaluate(run, spec["episodes"], progress=False, track=False)
print(json.dumps({k: dict(v) for k, v in counters.items() if k in ("inductor", "aot_autograd")}))
"""


@pytest.mark.slow
def test_what_the_prewarms_compile_serves_a_trial_of_another_schedule(tmp_path):
    """The premise: a trial of any schedule finds every graph it needs in the cache the prewarms filled."""
    spec = _spec()
    spec["dataset"] = spec["dataset"].__dict__
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor"), "OMP_NUM_THREADS": "1",
           "PYTHONWARNINGS": "ignore"}

    def child(*args):
        out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(spec), *args], capture_output=True,
                             text=True, env=env, timeout=1200)
        assert out.returncode == 0, out.stderr[-3000:]
        return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr

    filled, told = child("prewarm")
    assert "failed" not in told and filled["inductor"].get("fxgraph_cache_miss", 0) > 0
    served, _ = child("trial", str(tmp_path / "run"))
    assert served["inductor"].get("fxgraph_cache_miss", 0) == 0, served  # nothing compiled again
    assert served["inductor"]["fxgraph_cache_hit"] > 0 and served["aot_autograd"]["autograd_cache_hit"] > 0


def test_a_local_cpu_sweep_builds_the_kernels_while_ray_starts(monkeypatch):
    import threading

    from mdd import kernels
    from mdd.sweep import runner

    built = threading.Event()
    monkeypatch.setattr(kernels, "prepare", lambda: built.set())
    runner._start_kernel_build(resolve("smoke", {}, {}))  # nothing compiled: nothing to build
    assert not built.wait(0.5)
    runner._start_kernel_build(resolve("smoke", {}, {**COMPILED, "train.device": "cpu"}))
    assert built.wait(10)


def test_every_workers_first_trial_waits_for_the_training_prewarm_and_no_later_call_does():
    from mdd.sweep import runner, workers

    calls = []

    class Method:
        def __init__(self, worker, name):
            self.worker, self.name = worker, name

        def remote(self, *args):
            if self.name != "ping":  # the executor's placement check
                calls.append((self.worker, self.name, args[2:] if self.name == "run" else args[0].part))
            return f"{self.worker}.{self.name}"

    class Worker:
        def __init__(self, name):
            self.prewarm, self.run, self.ping = Method(name, "prewarm"), Method(name, "run"), Method(name, "ping")

    ex = object.__new__(workers.RayExecutor)  # its Ray calls faked, as in test_cluster
    ex.idle, ex.refs, ex.waiting, ex.reporter = [Worker("a"), Worker("b")], {}, [], "reporter"
    ex.started, ex.pings = set(), {}
    spec = _spec()
    ex.prewarm([prewarm.Prewarm(part=part, **spec) for part in prewarm.PARTS])
    assert calls == [("a", "prewarm", "train"), ("b", "prewarm", "evaluate")]
    trial = runner.TrialSpec(number=0, schedule="15x31", tasks=[], datasets={}, profile="smoke")
    ex.submit(trial)
    ex.submit(trial)
    assert calls[2:] == [("b", "run", ("a.prewarm",)), ("a", "run", ("a.prewarm",))]
    ex._call(trial, ex.refs.pop("a.run")[1], 0)  # the worker's next trial
    assert calls[4] == ("a", "run", ())


def test_a_worker_busy_in_a_prewarm_longer_than_the_pending_timeout_is_placed_not_given_up(tmp_path, monkeypatch):
    """A cold compile on a busy node can outlast --pending-timeout. The worker is placed all along: its
    first trial runs after the prewarm, and the placement check never gives it up (it did when the
    check's ping was sent after the prewarm and waited behind it: 'not placed', the worker killed)."""
    import time
    from types import SimpleNamespace

    import ray

    from mdd.sweep import workers
    from mdd.sweep.trial import TrialSpec

    monkeypatch.setenv("MDD_DATA_DIR", str(tmp_path))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    cluster = workers.RayCluster(None, num_cpus=1, threads=1)
    try:
        @ray.remote(num_cpus=1)
        class SlowToWarm:
            def ping(self):
                return "placed"

            def prewarm(self, spec):
                time.sleep(8)
                return f"prewarm {spec.part}: 8 s"

            def run(self, spec, reporter, *after):
                return f"trial {spec.number} after {list(after)}"

        worker = SlowToWarm.remote()
        assert ray.get(worker.ping.remote(), timeout=120) == "placed"  # up before the clock starts, however busy the machine
        lines = []
        ex = workers.RayExecutor(cluster, None, [worker], echo=lines.append, pending_timeout=3.0)
        ex.prewarm([SimpleNamespace(part="train")])
        ex.submit(TrialSpec(number=0, schedule="15x31", tasks=[], datasets={}, profile="smoke"))
        out, deadline = [], time.monotonic() + 90
        while not out and time.monotonic() < deadline:
            out = ex.poll()
        assert out == [(0, "trial 0 after ['prewarm train: 8 s']")], lines
        assert not any("not placed" in line for line in lines) and ex.slots == 1
        ex.shutdown()
    finally:
        cluster.shutdown()
