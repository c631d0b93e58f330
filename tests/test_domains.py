"""Every domain on the smoke profile from an empty data directory; evaluation never starts where data did."""

import json

import gymnasium
import numpy as np
import pytest

from mdd.cli import eval_main, sweep_main, train_main
from mdd.tasks import get_task
from mdd.tasks.base import EVAL_SEED_BASE


ONE_TASK = {"maze2d": "maze2d-umaze", "kitchen": "kitchen-partial", "antmaze": "antmaze-medium-diverse"}


@pytest.fixture
def empty_data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("MDD_DATA_DIR", str(tmp_path / "data"))
    return tmp_path


@pytest.mark.slow
@pytest.mark.parametrize("domain", sorted(ONE_TASK))
def test_smoke_train_and_evaluate_every_domain_from_nothing(domain, empty_data_dir, capsys):
    task, run = ONE_TASK[domain], empty_data_dir / "run"
    assert train_main([task, "--profile", "smoke", "--out", str(run), "--no-mlflow", "--quiet"]) == 0
    capsys.readouterr()
    assert eval_main([str(run), "--episodes", "1", "--no-mlflow", "--quiet", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["task"] == task and result["episodes"] == 1
    assert result["episode_seeds"][0] >= EVAL_SEED_BASE


@pytest.mark.slow
@pytest.mark.parametrize("domain", sorted(ONE_TASK))
def test_smoke_sweep_of_every_domain_from_nothing(domain, empty_data_dir, capsys):
    code = sweep_main([domain, "--trials", "1", "--profile", "smoke", "--tasks", ONE_TASK[domain], "--no-ray",
                       "--no-mlflow", "--out", str(empty_data_dir / "sweep")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "FAILED" not in out and "   1  " in out  # one ranked row


@pytest.mark.slow
def test_a_sweep_whose_every_trial_fails_exits_1(empty_data_dir, capsys, monkeypatch):
    import mdd.sweep.runner as runner

    def explode(spec, reporter):
        raise RuntimeError("worker exploded")

    monkeypatch.setattr(runner, "run_trial", explode)
    code = sweep_main(["maze2d", "--trials", "2", "--profile", "smoke", "--tasks", "maze2d-umaze", "--no-ray",
                       "--no-mlflow", "--out", str(empty_data_dir / "sweep")])
    captured = capsys.readouterr()
    assert code == 1  # (the line before says the dataset is being generated)
    assert captured.err.strip().splitlines()[-1] == "mdd-sweep: no trial finished (2 failed)"
    assert "2 trial(s) failed:" in captured.out and "RuntimeError: worker exploded" in captured.out


@pytest.mark.slow
def test_an_untrainable_dataset_is_rejected_before_any_worker(empty_data_dir, capsys, monkeypatch):
    from mdd.data.storage import Dataset
    from mdd.tasks.maze2d import Maze2DTask
    import mdd.sweep.runner as runner

    def never_reaches(self, size, seed=0, progress=True):  # a dataset with no goal in it
        n = 2000
        return Dataset(np.zeros((n, 4), np.float32), np.zeros((n, 2), np.float32), np.zeros(n, np.float32),
                       np.zeros(n, bool), np.zeros(n, bool), meta={"generator_version": self.generator_version})

    monkeypatch.setattr(Maze2DTask, "generate_dataset", never_reaches)
    monkeypatch.setattr(runner, "RayExecutor", lambda *a, **k: pytest.fail("a worker was started"))
    monkeypatch.setattr(runner, "start_workers", lambda *a, **k: pytest.fail("a worker was started"))
    code = sweep_main(["maze2d", "--trials", "1", "--profile", "smoke", "--tasks", "maze2d-umaze",
                       "--no-mlflow", "--out", str(empty_data_dir / "sweep")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "Traceback" not in "\n".join(err)
    assert err[0].endswith(": generating")  # the generated dataset is announced, then rejected in one line
    assert err[1:] == ["mdd-sweep: error: maze2d-umaze: dataset never reaches the goal (no reward >= 1): "
                       "no value targets can be built"]


class _SeedRecorder(gymnasium.Wrapper):
    seen: list = []

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            _SeedRecorder.seen.append(seed)
        return self.env.reset(seed=seed, options=options)


@pytest.mark.slow
@pytest.mark.parametrize("domain", sorted(ONE_TASK))
def test_evaluation_seeds_are_disjoint_from_data_generation_seeds(domain, monkeypatch, empty_data_dir):
    real_make = gymnasium.make
    monkeypatch.setattr(gymnasium, "make", lambda *a, **k: _SeedRecorder(real_make(*a, **k)))
    task = get_task(ONE_TASK[domain])
    size = {"maze2d": 600, "kitchen": 2, "antmaze": 1100}[domain]
    task.reference_scores()  # cached first: generators look them up for their metadata
    _SeedRecorder.seen = []
    task.generate_dataset(size, seed=0, progress=False)
    data_seeds = set(_SeedRecorder.seen)
    _SeedRecorder.seen = []
    act = lambda obs: np.zeros((len(obs), task.act_dim))
    if domain == "antmaze":  # 1000-step episodes: one batch of two is enough
        task.run_episodes(act, 2, seed=0, num_envs=2, progress=False)
    else:
        task.run_episodes(act, 3, seed=0, num_envs=3, progress=False)
        task.compute_reference_scores(2)
    eval_seeds = set(_SeedRecorder.seen)
    assert data_seeds and eval_seeds and not data_seeds & eval_seeds
    assert min(eval_seeds) >= EVAL_SEED_BASE > max(data_seeds)
