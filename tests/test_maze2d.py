import numpy as np
import pytest

from mdd.data import storage
from mdd.data.windows import path_bounds
from mdd.tasks import domain_tasks, get_task
from mdd.tasks.maze2d import GOAL_RADIUS, MazeGrid, _maps


@pytest.mark.parametrize("maze", ["umaze", "medium", "large"])
def test_q_iteration_waypoints_reach_every_goal_from_every_cell(maze):
    grid = MazeGrid(_maps()[maze])
    for goal in grid.open_cells:
        nxt = grid.next_cells(goal)
        for cell in grid.open_cells:
            path = [cell]
            while path[-1] != goal:
                step = nxt[path[-1]]
                assert abs(step[0] - path[-1][0]) + abs(step[1] - path[-1][1]) == 1  # neighbours only
                assert not grid.walls[step]
                path.append(step)
                assert len(path) <= len(grid.open_cells)


def test_grid_coordinates_match_gymnasium_robotics():
    task = get_task("maze2d-medium")
    env = task.make_env()
    maze = env.unwrapped.maze
    grid = task.grid
    for cell in grid.open_cells:
        np.testing.assert_allclose(grid.cell_to_xy(cell), maze.cell_rowcol_to_xy(np.array(cell)))
        assert grid.xy_to_cell(grid.cell_to_xy(cell)) == cell
    env.close()


def test_registry_has_the_three_mazes_with_dv_settings():
    tasks = domain_tasks("maze2d")
    assert [t.name for t in tasks] == ["maze2d-large", "maze2d-medium", "maze2d-umaze"]
    assert {t.episode_steps for t in tasks} == {300, 600, 800}
    for t in tasks:
        assert str(t.dv_schedule) == "15x31"
        t.validate_schedule("15x31")


def test_expert_reaches_the_goal_and_beats_random():
    task = get_task("maze2d-umaze")
    scores = task.run_episodes(task.expert_policy(), episodes=4, seed=7, num_envs=4, progress=False)
    assert (scores > 0).all()
    ref = task.reference_scores()
    assert ref.expert > 3 * ref.random > 0
    assert ref.normalize(ref.expert) == pytest.approx(100.0) and ref.normalize(ref.random) == pytest.approx(0.0)


def test_generated_dataset_follows_the_format(umaze_dataset_path):
    task = get_task("maze2d-umaze")
    ds = storage.load(umaze_dataset_path)
    assert len(ds) == 3000 and ds.obs_dim == 4 and ds.act_dim == 2
    assert np.abs(ds.actions).max() <= 1.0
    assert ds.meta["task"] == "maze2d-umaze" and ds.meta["env_id"] == "PointMaze_UMaze-v3"
    assert ds.meta["seed"] == 1 and ds.meta["generator_version"] == task.generator_version
    assert ds.meta["ref_max_score"] == pytest.approx(task.reference_scores().expert)
    # Rewards are the evaluation goal's sparse reward on the next state.
    goal = task.grid.cell_to_xy(task.goal_cell)
    reached = np.linalg.norm(ds.observations[1:, :2] - goal, axis=1) <= GOAL_RADIUS
    np.testing.assert_array_equal(ds.rewards[:-1].astype(bool), reached)
    assert ds.rewards.sum() > 0
    # One continuing stream; paths end at goal steps or after the episode length.
    starts, stops = path_bounds(ds, task.value)
    assert (stops - starts).max() <= task.episode_steps
    assert ds.infos["goal"].shape == (3000, 2)


def test_generation_is_reproducible():
    task = get_task("maze2d-umaze")
    a = task.generate_dataset(300, seed=5, progress=False)
    b = task.generate_dataset(300, seed=5, progress=False)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)


def test_evaluation_plans_only_for_episodes_that_have_not_arrived():
    """An arrived episode's score is fixed: it leaves the policy's batch, and the scores are those of
    an evaluation that kept planning for it (the expert decides each row on its own)."""
    task = get_task("maze2d-umaze")
    expert, sizes = task.expert_policy(), []

    def recording(obs):
        sizes.append(len(obs))
        return expert(obs)

    scores = task.run_episodes(recording, episodes=4, seed=7, num_envs=4, progress=False)
    full = task.run_episodes(expert, episodes=4, seed=7, num_envs=4, progress=False, only_running=False)
    np.testing.assert_array_equal(scores, full)
    arrivals = sorted(task.episode_steps - scores)
    assert sizes[0] == 4 and sizes == sorted(sizes, reverse=True) and len(sizes) == arrivals[-1] + 1
    for k, t in enumerate(arrivals[:-1]):  # after the k-th arrival, k+1 fewer rows
        assert sizes[int(t) + 1] <= 3 - k



@pytest.mark.parametrize("name", ["maze2d-umaze", "antmaze-medium-diverse", "waypoint-ant"])
def test_a_maze_env_leaves_no_file_in_the_temp_directory(name, tmp_path, monkeypatch):
    import tempfile

    from mdd.tasks.antmaze.controller import WaypointAnt

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where gymnasium-robotics writes its maze XML
    make = WaypointAnt if name == "waypoint-ant" else get_task(name).make_env
    for _ in range(3):
        env = make()
        env.reset(seed=0)
        env.step(env.action_space.sample())
        env.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == []
