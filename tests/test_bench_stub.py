"""The scale benchmarks' stub trial: the real trial's bookkeeping around work of known length."""

import json
import sys
from pathlib import Path

import pytest

from mdd import checkpoint, tracking
from mdd.sweep import trial as trial_module
from mdd.sweep.runner import run_sweep
from test_sweep import ensure, options

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH / "stub"))
sys.path.insert(0, str(BENCH))

import mdd_stub_trial  # noqa: E402
from bench_scale import stub_work  # noqa: E402


def test_a_stub_sweep_logs_what_a_real_trial_logs_and_accounts_its_work(tmp_path, monkeypatch):
    log = tmp_path / "stub.jsonl"
    monkeypatch.setenv(mdd_stub_trial.SECONDS_ENV, "0.4")
    monkeypatch.setenv(mdd_stub_trial.LOG_ENV, str(log))
    monkeypatch.setattr(trial_module, "train", mdd_stub_trial.train)
    monkeypatch.setattr(trial_module, "evaluate", mdd_stub_trial.evaluate)
    overrides = {"train.steps": 1000, "train.log_every": 200, "train.checkpoint_every": 500}
    opts = options(tmp_path, 3, track=True, overrides=overrides)
    opts.space = opts.space.with_overrides(rungs=2, pruner="none")
    study = run_sweep(opts, ensure, echo=lambda _: None)
    done = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert len(done) == 3

    work, last_end, first_start, pieces, trained = stub_work(log)
    assert pieces == 6 and trained == 3 and work == pytest.approx(3 * 0.4)  # two rungs of training per trial
    assert last_end > first_start
    client = tracking.client()
    for t in done:
        run_dir = Path(t.user_attrs["work_dir"]) / "maze2d-umaze" / "seed0"
        state = checkpoint.load(run_dir)
        assert state["step"] == 1000 and state["schedule"] == t.user_attrs["schedule"]
        history = client.get_metric_history(state["mlflow_run_id"], "lr")
        assert sorted(m.step for m in history) == [200, 400, 500, 600, 800, 1000]  # and at the rung, as train does
        evals = client.get_metric_history(state["mlflow_run_id"], "eval/normalized_mean")
        assert sorted(m.step for m in evals) == [500, 1000]  # the rung's and the final evaluation
        assert {a.path for a in client.list_artifacts(state["mlflow_run_id"])} >= {"eval.json", "evals"}
        # the score is the stub's function of the schedule: what the sampler and the ranking see
        final = json.loads((run_dir / "eval.json").read_text())
        assert t.value == pytest.approx(final["normalized_mean"])


def test_the_stub_score_prefers_a_mean_jump_of_15():
    near = [mdd_stub_trial.score([15] * 31, k, 0) for k in range(50)]
    far = [mdd_stub_trial.score([30] * 31, k, 0) for k in range(50)]
    assert sum(near) / 50 > 90 and sum(far) / 50 < 10
