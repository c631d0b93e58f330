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


def _check_two_trials_in_one_worker_equal_each_alone(tmp_path, overrides, atol):
    opts = options(tmp_path, 2, use_ray=True, workers=1, overrides=overrides)
    study = run_sweep(opts, ensure, echo=lambda _: None)
    trials = sorted((t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE), key=lambda t: t.number)
    assert len(trials) == 2 and trials[0].user_attrs["schedule"] != trials[1].user_attrs["schedule"]
    works = [Path(t.user_attrs["work_dir"]) for t in trials]
    assert len(_pids(works[0]) | _pids(works[1])) == 1, "both trials ran in the one worker's process"
    for t, work in zip(trials, works):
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
        tmp_path, {"train.steps": 30, "train.compile": True, "plan.compile": True}, atol=1e-5)
