import json

import pytest
import torch

from mdd import diagnose as diag
from mdd.cli import eval_main, train_main
from mdd.data import storage
from mdd.data.windows import WindowDataset
from mdd.schedule import Schedule
from mdd.tasks import get_task
from test_cli import one_line_error


class _OraclePlanner:
    """Plans the data's own window from any data state: a perfect planner's diagnosis."""

    def __init__(self, windows: WindowDataset):
        self.windows, self.norm = windows, windows.normalizer
        self.index = {tuple(row.tolist()): i for i, row in enumerate(windows.obs)}

    def _rows(self, obs):
        return torch.tensor([self.index[tuple(row.tolist())] for row in obs])

    def first_target(self, obs):
        return self.windows.windows(self._rows(obs))[:, 1]

    def actions_toward(self, obs, target):
        """A perfect inverse dynamics: the data's own action toward the data's own s_{t+K_1}, off
        by the target's distance from it otherwise (so a diagnosis must pass the right target)."""
        rows = self._rows(obs)
        true_next = self.windows.obs[torch.minimum(rows + self.windows.schedule.first_jump,
                                                   self.windows.policy_last[rows])]
        return self.windows.actions[rows] + (target - true_next).norm(dim=-1, keepdim=True)


def test_a_perfect_planner_and_inverse_dynamics_diagnose_as_the_data(umaze_dataset_path):
    task = get_task("maze2d-umaze")
    windows = WindowDataset(storage.load(umaze_dataset_path), Schedule.parse("5x10,20x21"), task.value)
    result = diag.diagnose(_OraclePlanner(windows), windows, samples=64)
    assert result.invdyn_action_mse == 0.0 and result.invdyn_explained == pytest.approx(1.0)
    assert result.plan_first_error == pytest.approx(0.0, abs=1e-5)
    assert result.plan_consistency == pytest.approx(result.data_consistency, abs=1e-5)
    # the action variance is that of the same draws of data steps
    drawn = windows.actions[windows.sample_policy_starts(64, torch.Generator().manual_seed(0))]
    assert result.action_variance == pytest.approx(float(((drawn - drawn.mean(0)) ** 2).mean()), rel=1e-6)


class _LinePlanner:
    """On a straight-line stream s_t = t v: plans ``overshoot`` times the data's first jump, the
    direction flipped at odd t when ``dither``; acts the data's action plus ``action_error``."""

    def __init__(self, windows, overshoot=1.0, dither=False, action_error=0.0):
        self.windows, self.overshoot, self.dither, self.action_error = windows, overshoot, dither, action_error
        self.move = windows.schedule.first_jump * (windows.obs[1] - windows.obs[0])

    def first_target(self, obs):
        sign = 1 - 2 * (obs[:, :1].round().long() % 2) if self.dither else 1
        return obs + sign * self.overshoot * self.move

    def actions_toward(self, obs, target):  # exact toward the data's next state, off by the miss otherwise
        rows = obs[:, 0].round().long()
        true_next = self.windows.obs[torch.minimum(rows + self.windows.schedule.first_jump,
                                                   self.windows.policy_last[rows])]
        miss = (target - true_next).norm(dim=-1, keepdim=True)
        return self.windows.actions[rows] + self.action_error + miss


def test_the_checks_measure_what_they_say_on_a_hand_made_stream():
    from conftest import make_dataset

    task = get_task("maze2d-umaze")
    rewards = [0.0] * 199 + [1.0]  # one path of 200 steps on a line, the goal at its end
    ds = make_dataset(n=200, obs_dim=4, act_dim=2, rewards=rewards)
    windows = WindowDataset(ds, Schedule.parse("3x31"), task.value)
    jump = 3 * float(torch.tensor([1.0, 2.0, 3.0, 4.0]).norm())
    exact = diag.diagnose(_LinePlanner(windows), windows, samples=32)
    assert exact.data_first_jump == pytest.approx(jump) and exact.data_consistency == pytest.approx(1.0)
    assert exact.plan_first_error == pytest.approx(0.0, abs=1e-5) and exact.plan_consistency == pytest.approx(1.0)
    assert exact.invdyn_action_mse == 0.0
    off = diag.diagnose(_LinePlanner(windows, overshoot=1.5, action_error=0.1), windows, samples=32)
    assert off.plan_first_error == pytest.approx(0.5 * jump, rel=1e-5) and off.plan_consistency == pytest.approx(1.0)
    assert off.invdyn_action_mse == pytest.approx(0.01, rel=1e-4) and off.action_variance == exact.action_variance
    dithering = diag.diagnose(_LinePlanner(windows, dither=True), windows, samples=32)
    assert dithering.plan_consistency == pytest.approx(-1.0) and dithering.data_consistency == pytest.approx(1.0)


def test_mdd_eval_diagnose_reports_the_three_checks(capsys, tmp_path, umaze_dataset_path):
    run = tmp_path / "run"
    assert train_main(["maze2d-umaze", "--profile", "smoke", "--dataset", str(umaze_dataset_path),
                       "--out", str(run), "--no-mlflow", "--quiet"]) == 0
    capsys.readouterr()
    assert eval_main([str(run), "--diagnose"]) == 0
    table = capsys.readouterr().out
    assert "maze2d-umaze 15x31, step 20" in table
    assert table.count("\n| ") == 4  # header and three checks
    assert eval_main([str(run), "--diagnose", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["step"] == 20 and result["samples"] > 0
    assert all(isinstance(result[k], float) for k in ("invdyn_action_mse", "plan_first_error", "plan_consistency"))
    assert not (run / "eval.json").exists()  # a diagnosis plays no episodes
    # planning settings apply as in an evaluation: a colder sample plans differently
    assert eval_main([str(run), "--diagnose", "--json", "--set", "plan.temperature=0.1"]) == 0
    cold = json.loads(capsys.readouterr().out)
    assert cold == json.loads(diag.diagnose_run(run, overrides={"plan.temperature": 0.1}).to_json())
    assert cold["plan_first_error"] != result["plan_first_error"]
    assert cold["invdyn_action_mse"] == result["invdyn_action_mse"]  # the same seed, the same actions
    assert eval_main([str(run), "--diagnose", "--json", "--set", "plan.temperature=1.0"]) == 0  # the default
    assert json.loads(capsys.readouterr().out) == result
    err = one_line_error(capsys, eval_main([str(run), "--diagnose", "--set", "plan.bogus=1"]))
    assert "unknown config key 'plan.bogus'" in err

    (run / "run.json").write_text(json.dumps({"dataset": str(tmp_path / "gone.hdf5")}))
    err = one_line_error(capsys, eval_main([str(run), "--diagnose"]))
    assert "gone.hdf5 not found" in err


def test_diagnose_refuses_a_bc_run(capsys, tmp_path, umaze_dataset_path):
    run = tmp_path / "bc"
    assert train_main(["maze2d-umaze", "--method", "bc", "--profile", "smoke", "--dataset", str(umaze_dataset_path),
                       "--out", str(run), "--no-mlflow", "--quiet"]) == 0
    capsys.readouterr()
    err = one_line_error(capsys, eval_main([str(run), "--diagnose"]))
    assert "is a bc run" in err
