"""Real Minari datasets, written with minari's own DataCollector from the same gymnasium-robotics
envs the generators use, loaded through ``--dataset minari:<id>``.

Each dataset records exactly the steps of one of the project's generated datasets (the
generator's env is wrapped in the collector), so the loaded Minari data must mean the same:
the same states in the task's layout, the same paths and the same value targets once the
rewards are put in the task's convention.
"""

import numpy as np
import pytest
from minari import DataCollector  # the test extra installs minari[create,hdf5]

import mdd.tasks.kitchen as kitchen
from mdd.cli import eval_main, resolve_dataset, train_main
from mdd.data.windows import monte_carlo_values, path_bounds
from mdd.errors import MddError
from mdd.tasks import get_task
from mdd.tasks.antmaze import AntMazeTask
from mdd.tasks.maze2d import Maze2DTask

CASES = {  # task, generator size, Minari id, where the generator makes its env
    "pointmaze": ("maze2d-umaze", 1500, "mdd/pointmaze/umaze-test-v0", (Maze2DTask, "make_env")),
    "antmaze": ("antmaze-medium-diverse", 2500, "mdd/antmaze/medium-diverse-test-v0", (AntMazeTask, "make_env")),
    "kitchen": ("kitchen-partial", 3, "mdd/kitchen/partial-test-v0", (kitchen, "make_env")),
}


class _KeptOpen(DataCollector):
    """The generators close their env when done; the collector's files must outlive that."""

    def close(self):
        pass


def _collect(case, monkeypatch, tmp_path):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("MDD_DATA_DIR", str(tmp_path / "data"))
    name, size, dataset_id, (owner, attr) = CASES[case]
    task, real, collectors = get_task(name), getattr(owner, attr), []
    task.reference_scores()  # cached first, so the generator makes one env: the one recorded

    def collecting(*args, **kwargs):
        collectors.append(_KeptOpen(real(*args, **kwargs), record_infos=False))
        return collectors[-1]

    monkeypatch.setattr(owner, attr, collecting)
    generated = task.generate_dataset(size, seed=3, progress=False)
    monkeypatch.setattr(owner, attr, real)
    assert len(collectors) == 1
    collectors[0].create_dataset(dataset_id=dataset_id, algorithm_name="mdd generator (test)",
                                  ref_min_score=0.0, ref_max_score=1.0, description="mdd test data")
    return task, generated, dataset_id


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_a_real_minari_dataset_means_the_same_as_the_generated_one(case, monkeypatch, tmp_path):
    task, generated, dataset_id = _collect(case, monkeypatch, tmp_path)
    loaded, source = resolve_dataset(task, f"minari:{dataset_id}")
    assert source == f"minari:{dataset_id}" and loaded.obs_dim == task.obs_dim
    np.testing.assert_allclose(loaded.observations, generated.observations, atol=1e-5)
    np.testing.assert_allclose(loaded.actions, generated.actions, atol=1e-6)
    np.testing.assert_array_equal(loaded.rewards, generated.rewards)
    for a, b in zip(path_bounds(loaded, task.value), path_bounds(generated, task.value)):
        np.testing.assert_array_equal(a, b)
    starts, stops = path_bounds(generated, task.value)
    np.testing.assert_allclose(monte_carlo_values(loaded, task.value, starts, stops),
                               monte_carlo_values(generated, task.value, starts, stops))


@pytest.mark.slow
def test_minari_data_trains_and_evaluates_through_the_cli(monkeypatch, tmp_path, capsys):
    task, _, dataset_id = _collect("antmaze", monkeypatch, tmp_path)
    run = tmp_path / "run"
    assert train_main([task.name, "--profile", "smoke", "--dataset", f"minari:{dataset_id}", "--out", str(run),
                       "--no-mlflow", "--quiet"]) == 0
    assert eval_main([str(run), "--episodes", "1", "--no-mlflow", "--quiet"]) == 0
    assert f"{task.name} 25x39: normalized" in capsys.readouterr().out


@pytest.mark.slow
def test_a_minari_dataset_of_another_task_is_one_line_exit_2(monkeypatch, tmp_path, capsys):
    _, _, dataset_id = _collect("pointmaze", monkeypatch, tmp_path)
    code = train_main(["kitchen-partial", "--profile", "smoke", "--dataset", f"minari:{dataset_id}",
                       "--out", str(tmp_path / "run"), "--no-mlflow", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "observations map to 4 values per step, task kitchen-partial has 59" in err
    with pytest.raises(MddError, match="'observation' and 'achieved_goal'"):
        get_task("antmaze-medium-diverse").minari_observations(np.zeros((3, 27)))
