import numpy as np
import torch
import pytest

from mdd.cli import data_main, eval_main, train_main
from mdd.data import storage
from mdd.errors import MddError
from mdd.tasks import domain_tasks, get_task
from mdd.tasks.kitchen import (COMPOSITIONS, SUBTASKS, TARGETS, demo_sequence, make_env, run_demo)

from conftest import write_hdf5
from test_cli import one_line_error


def test_registry_has_partial_and_mixed_with_dv_settings():
    assert [t.name for t in domain_tasks("kitchen")] == ["kitchen-mixed", "kitchen-partial"]
    complete = get_task("kitchen-complete")  # generated on demand, not part of the tables
    assert not complete.benchmark
    for t in domain_tasks("kitchen"):
        assert t.obs_dim == 59 and t.act_dim == 9 and t.episode_steps == 280
        assert str(t.dv_schedule) == "4x31" and t.paper_schedule == "4x10,6x21"
        assert t.validate_schedule("4x10,6x21").span == 166
        assert t.value.mode == "episode" and t.value.discount == 0.997
        assert t.overrides_for("paper")["plan.candidates"] == 150
        ref = t.reference_scores()
        assert ref.normalize(4.0) == pytest.approx(100.0) and ref.normalize(1.0) == pytest.approx(25.0)


def test_env_observation_is_the_full_59_dims():
    env = make_env()
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (59,)
    env.close()


@pytest.mark.parametrize("composition", COMPOSITIONS)
def test_compositions_follow_d4rl(composition):
    rng = np.random.default_rng(0)
    seqs = [demo_sequence(composition, rng) for _ in range(200)]
    full = [set(s) == set(TARGETS) for s in seqs]
    assert all(len(s) == 4 and len(set(s)) == 4 and set(s) <= set(SUBTASKS) for s in seqs)
    if composition == "complete":
        assert all(s == list(TARGETS) for s in seqs)
    elif composition == "partial":
        assert 0.3 < np.mean(full) < 0.7  # some demos solve the four targets, the others do not
    else:
        assert not any(full) and all(set(s) & set(TARGETS) for s in seqs)


def test_unknown_subtask_or_composition_is_a_user_error():
    with pytest.raises(MddError, match="unknown kitchen subtask 'toaster'"):
        make_env(("microwave", "toaster"))
    with pytest.raises(MddError, match="unknown kitchen composition 'all'"):
        demo_sequence("all", np.random.default_rng(0))


@pytest.mark.parametrize("subtask", ["microwave", "light switch", "bottom burner"])
def test_scripted_expert_completes_a_subtask(subtask):
    env = make_env(tuple(SUBTASKS), terminate_on_tasks_completed=False)
    demo = run_demo(env, [subtask], seed=3, rng=np.random.default_rng(3))
    env.close()
    k = SUBTASKS.index(subtask)
    assert demo["completed"][-1, k]  # the env's own completion test
    assert not demo["completed"][0].any()
    assert (demo["subtask"][:5] == k).all()
    assert np.abs(demo["actions"]).max() <= 1.0


def test_generated_dataset_follows_the_format(tmp_path):
    task = get_task("kitchen-complete")
    ds = task.generate_dataset(1, seed=0, progress=False)
    assert ds.obs_dim == 59 and ds.act_dim == 9 and len(ds) <= 280
    assert ds.timeouts[-1] and ds.timeouts.sum() == 1 and not ds.terminals.any()
    assert ds.infos["completed"].shape == (len(ds), 7)
    # rewards count the evaluation targets completed so far: non-decreasing, 0..4
    assert (np.diff(ds.rewards) >= 0).all() and ds.rewards.max() <= 4
    targets = [SUBTASKS.index(t) for t in TARGETS]
    np.testing.assert_array_equal(ds.rewards, ds.infos["completed"][:, targets].sum(1))
    assert ds.meta["composition"] == "complete" and ds.meta["env_id"] == "FrankaKitchen-v1"
    path = tmp_path / "k.hdf5"
    storage.save(ds, path)
    back = storage.load(path)
    np.testing.assert_array_equal(back.observations, ds.observations)
    np.testing.assert_array_equal(back.infos["completed"], ds.infos["completed"])


def test_evaluation_scores_completed_targets(monkeypatch):
    import mdd.tasks.kitchen as kitchen
    from mdd.tasks.kitchen.expert import ScriptedExpert

    task = get_task("kitchen-partial")
    scores = task.run_episodes(lambda obs: np.zeros((len(obs), 9)), episodes=2, num_envs=2, progress=False)
    assert scores.shape == (2,) and (scores == 0).all()
    # the scripted demonstrator drives the evaluation's own envs: one environment does the
    # microwave only, the other all four targets in order
    envs, experts = [], []
    make_env = kitchen.make_env
    monkeypatch.setattr(kitchen, "make_env", lambda *a, **k: envs.append(make_env(*a, **k)) or envs[-1])
    sequences = [["microwave"], kitchen.in_order(kitchen.TARGETS)]

    def demonstrator(obs):
        if not experts:
            experts.extend(ScriptedExpert(env, seq, np.random.default_rng(0), action_noise=0.0)
                           for env, seq in zip(envs, sequences))
        return np.stack([a if (a := e.act()) is not None else np.zeros(9) for e in experts])

    scores = task.run_episodes(demonstrator, episodes=2, num_envs=2, progress=False)
    np.testing.assert_array_equal(scores, [1, 4])


def test_cli_generates_with_episodes_and_rejects_bad_input(capsys, tmp_path):
    out = tmp_path / "kp.hdf5"
    assert data_main(["generate", "kitchen-mixed", "--demos", "1", "--out", str(out), "--quiet"]) == 0
    assert storage.load(out).meta["demos"] == 1
    bad = write_hdf5(tmp_path / "bad.hdf5", obs_dim=60, act_dim=9)
    code = train_main(["kitchen-partial", "--profile", "smoke", "--dataset", str(bad), "--out", str(tmp_path / "r")])
    assert "observations have 60 dims but the task's env has 59" in one_line_error(capsys, code)
    assert not (tmp_path / "r").exists()


def test_train_and_evaluate_end_to_end(tmp_path, capsys):
    run = tmp_path / "run"
    assert train_main(["kitchen-partial", "--profile", "smoke", "--schedule", "4x10,6x21",
                       "--out", str(run), "--no-mlflow", "--quiet"]) == 0
    assert eval_main([str(run), "--episodes", "1", "--no-mlflow", "--quiet"]) == 0
    assert "kitchen-partial 4x10,6x21: normalized" in capsys.readouterr().out


def test_the_planner_sees_dvs_positions_by_default_and_the_full_59_as_an_option(tmp_path):
    from mdd.config import resolve
    from mdd.evaluate import load_planner
    from mdd.schedule import Schedule
    from mdd.train import train

    task = get_task("kitchen-partial")
    positions = task.state_dims()
    assert len(positions) == 30 and positions[:9] == tuple(range(9)) and positions[9:] == tuple(range(18, 39))
    ds = task.generate_dataset(2, seed=5, progress=False)
    assert ds.obs_dim == 59  # stored data keep every value
    for view, dim in (("", 30), ("full", 59)):
        cfg = resolve("smoke", overrides={"train.steps": 2, "data.state": view})
        run = tmp_path / (view or "default")
        train(task, Schedule.parse("4x31"), cfg, ds, run, progress=False, track=False)
        planner, _ = load_planner(run)
        assert planner.agent.obs_dim == dim
        seen = []
        planner.act = lambda obs: (seen.append(obs.shape), torch.zeros(len(obs), 9))[1]
        planner(np.zeros((3, 59), np.float32))  # the env's observation, projected the same way
        assert seen == [(3, dim)]
    with pytest.raises(MddError, match="no state view 'velocities'"):
        task.state_dims("velocities")


def test_looking_ahead_leaves_the_episode_untouched_and_sees_where_the_demonstrator_goes():
    """Oracle plans (mdd/tasks/kitchen/oracle.py): peeking k steps ahead restores everything (physics,
    derived quantities, the servo's last observation, the noise generator, the script), so an episode
    that peeks every step is the one that never peeks; and the peeked state is the one reached."""
    from mdd.tasks.base import episode_seed
    from mdd.tasks.kitchen.oracle import Lookahead

    def episode(peek: bool):
        env = make_env()
        obs = env.reset(seed=episode_seed(0, 3))[0]["observation"]
        look = Lookahead(env, TARGETS)
        states, ahead = [obs.copy()], []
        for _ in range(60):
            if peek:
                ahead.append(look.ahead(4))
            states.append(env.step(look.action())[0]["observation"].copy())
        env.close()
        return np.array(states), ahead

    plain, _ = episode(False)
    peeked, ahead = episode(True)
    assert np.array_equal(plain, peeked)
    assert all(np.array_equal(ahead[t], peeked[t + 4]) for t in range(50))
    assert np.abs(peeked[-1] - peeked[0]).max() > 0.1  # the arm moved: the check is not of a frozen scene


def test_the_demonstrator_in_the_evaluation_loop_completes_the_targets():
    from mdd.tasks.kitchen.oracle import DemonstratorPolicy

    scores = get_task("kitchen-partial").run_episodes(DemonstratorPolicy(TARGETS), 2, seed=0, num_envs=2,
                                                      progress=False)
    assert list(scores) == [4.0, 4.0]


@pytest.mark.slow
def test_oracle_plans_through_a_fitted_inverse_dynamics_complete_targets():
    """The action path end to end (reports/kitchen.md, 1b): the generator's (s_t, s_{t+4}) -> a_t pairs,
    the state view, the inverse dynamics' features and the evaluation loop. A regression inverse
    dynamics fitted on generated demos, acting toward the demonstrator's state 4 steps ahead, must
    complete targets; misaligned pairs, a wrong state view or wrong features leave it near 0. Measured
    (AMD EPYC Zen 5): 2-3 targets in every episode (100 demos, 3,000 steps, 10 episodes); with the
    pairs' second state 3 steps late, 0 in every episode."""
    from mdd.data.windows import WindowDataset, inverse_dynamics_features
    from mdd.tasks.kitchen.oracle import OraclePlanPolicy
    from mdd.tasks.kitchen.probe import train_mlp_invdyn

    task = get_task("kitchen-partial")
    dims = list(task.state_dims())
    data = task.generate_dataset(100, seed=0, progress=False).with_state(tuple(dims))
    windows = WindowDataset(data, task.dv_schedule, task.value, task.rebase_dims)
    torch.set_num_threads(1)
    net = train_mlp_invdyn(windows, task.act_dim, steps=3000, batch=256)

    @torch.no_grad()
    def act_toward(obs, target):
        s = torch.as_tensor(obs, dtype=torch.float32)[:, dims]
        t = torch.as_tensor(target, dtype=torch.float32)[:, dims]
        return net(inverse_dynamics_features(s, t, windows.mean, windows.std, task.rebase_dims)).numpy()

    done = task.run_episodes(OraclePlanPolicy(act_toward, task.dv_schedule.first_jump, TARGETS), 10, seed=0,
                             num_envs=10, progress=False)
    assert done.mean() >= 1.0, list(done)
