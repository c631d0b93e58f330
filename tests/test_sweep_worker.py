"""A sweep worker serves trial after trial in one process: nothing of one trial leaks into the next."""

import json
import os
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
import torch

from mdd import checkpoint
from mdd.sweep.runner import run_sweep
from mdd.sweep.trial import SPEC_FILE, TrialSpec
from test_sweep import ensure, options

ALONE = """
import json, sys
from mdd.sweep.trial import TrialSpec, run_trial
spec = TrialSpec.load(sys.argv[1])
spec.work_dir = sys.argv[2]
print(json.dumps(run_trial(spec).scores))
"""


def _pids(work: Path) -> set[str]:
    return {line.split(" pid ")[1].split()[0] for line in (work / "attempts.log").read_text().splitlines()
            if " pid " in line}


def _tensors(state, prefix=""):
    """Every tensor of a checkpoint (weights, EMA, optimizer moments, RNG state) by its path."""
    if torch.is_tensor(state):
        yield prefix, state
    elif isinstance(state, dict):
        for k, v in state.items():
            yield from _tensors(v, f"{prefix}/{k}")
    elif isinstance(state, (list, tuple)):
        for i, v in enumerate(state):
            yield from _tensors(v, f"{prefix}/{i}")


def _run_alone(spec_path: Path, work: Path) -> dict:
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", ALONE, str(spec_path), str(work)], capture_output=True, text=True,
                         env=env, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _check_two_trials_in_one_worker_equal_each_alone(tmp_path, overrides, atol, compiled=False):
    opts = options(tmp_path, 2, use_ray=True, workers=1, overrides=overrides)
    study = run_sweep(opts, ensure, echo=lambda _: None)
    trials = sorted((t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE), key=lambda t: t.number)
    assert len(trials) == 2 and trials[0].user_attrs["schedule"] != trials[1].user_attrs["schedule"]
    works = [Path(t.user_attrs["work_dir"]) for t in trials]
    assert len(_pids(works[0]) | _pids(works[1])) == 1, "both trials ran in the one worker's process"
    for t, work in zip(trials, works):
        for name in t.user_attrs["scores"]:  # the graphs ran (a silent fallback to eager would pass the rest)
            assert json.loads((work / name / "seed0" / "run.json").read_text())["compiled"] is compiled
            assert json.loads((work / name / "seed0" / "eval.json").read_text())["compiled"] is compiled
        alone = tmp_path / f"alone{t.number}"
        scores = _run_alone(work / SPEC_FILE, alone)
        for name, s in scores.items():
            assert t.user_attrs["scores"][name]["normalized"] == pytest.approx(s["normalized"], abs=atol * 100)
            run = f"{name}/seed0"
            ours = dict(_tensors(checkpoint.load(work / run / checkpoint.NAME)))
            theirs = dict(_tensors(checkpoint.load(alone / run / checkpoint.NAME)))
            assert ours.keys() == theirs.keys() and ours
            for key, a in ours.items():
                b = theirs[key]
                if atol == 0:
                    assert torch.equal(a, b), f"trial {t.number}: {key} differs from the trial run alone"
                else:
                    torch.testing.assert_close(a, b, atol=atol, rtol=0, msg=f"trial {t.number}: {key}")
    return trials


def test_two_trials_in_one_worker_equal_each_run_alone_bitwise_in_eager_mode(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    trials = _check_two_trials_in_one_worker_equal_each_alone(tmp_path, {"train.steps": 30}, atol=0)
    assert TrialSpec.load(Path(trials[1].user_attrs["work_dir"]) / SPEC_FILE).schedule == trials[1].user_attrs["schedule"]


@pytest.mark.slow
def test_two_compiled_trials_in_one_worker_equal_each_run_alone(tmp_path, monkeypatch):
    """Compiled: the second trial runs the graphs the first one built (training, and evaluation graphs
    that take the weights as inputs); weights and scores agree with a fresh process to 1e-5."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    _check_two_trials_in_one_worker_equal_each_alone(
        tmp_path, {"train.steps": 30, "train.compile": True, "plan.compile": True}, atol=1e-5, compiled=True)


def test_a_workers_warm_up_that_fails_still_leaves_a_worker(monkeypatch):
    """The warm-up only pre-pays a first trial's setup: an MLflow store or kernel build that fails
    there must not kill the actor (Ray would restart it forever); the trial meets the error itself."""
    from mdd import kernels, tracking
    from mdd.sweep.workers import TrialWorker

    calls = []

    def broken(*a, **k):
        calls.append("called")
        raise RuntimeError("store unreachable")

    monkeypatch.setattr(tracking, "client", broken)
    monkeypatch.setattr(kernels, "prepare", broken)
    worker = TrialWorker(cpu_kernels=True, track=True)
    assert hasattr(worker, "run") and calls == ["called"]  # the first failure ends the warm-up


def test_a_worker_warms_up_the_mlflow_store_its_trials_log_to(tmp_path, monkeypatch):
    from mdd import tracking
    from mdd.sweep.workers import TrialWorker

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setattr(tracking, "_READY", set())
    TrialWorker(cpu_kernels=False, track=True)
    assert uri in tracking._READY and (tmp_path / "mlflow.db").exists()


def test_the_report_mailbox_hands_out_a_report_until_it_is_answered():
    """A reply lost on its way to the driver (Ray 2.52 fails calls in flight when another node dies) costs
    no report: ``take`` hands out every unanswered report again, and only ``decide`` retires it."""
    import asyncio

    from mdd.sweep.workers import ReportMailbox

    async def scenario():
        box = ReportMailbox()
        waiting = asyncio.ensure_future(box.report_values(7, {100: 1.5}))
        first = await box.take(timeout=1.0)
        again = await box.take(timeout=0.05)  # the driver never saw the first reply: asks again
        box.decide(first[0][0], True)
        after = await box.take(timeout=0.05)
        return first, again, await waiting, after

    first, again, answer, after = asyncio.run(scenario())
    assert first == again == [(0, 7, {100: 1.5})]
    assert answer is True and after == []


def test_the_driver_tells_the_study_each_report_once(monkeypatch):
    from mdd.sweep.workers import RayExecutor

    told, decided = [], []
    executor = RayExecutor.__new__(RayExecutor)
    executor.answered = set()
    executor.local_reporter = type("R", (), {"report_values": lambda self, n, v: told.append((n, v)) or False})()
    executor.reporter = type("M", (), {"decide": type("D", (), {"remote": lambda self, k, p: decided.append(k)})()})()
    executor.echo = print
    executor._answer([(0, 7, {100: 1.5})])
    executor._answer([(0, 7, {100: 1.5}), (1, 8, {100: 2.0})])  # the first handed out again
    assert told == [(7, {100: 1.5}), (8, {100: 2.0})] and decided == [0, 1]
