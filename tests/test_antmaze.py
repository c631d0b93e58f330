import numpy as np
import pytest

from mdd.tasks import domain_tasks, get_task
from mdd.tasks.antmaze import GOAL_RADIUS, PLAY_CELLS, observation
from mdd.tasks.antmaze import controller as ctl


def test_registry_has_the_four_tasks_with_dv_settings():
    tasks = domain_tasks("antmaze")
    assert [t.name for t in tasks] == ["antmaze-large-diverse", "antmaze-large-play",
                                       "antmaze-medium-diverse", "antmaze-medium-play"]
    for t in tasks:
        assert t.obs_dim == 29 and t.act_dim == 8 and t.episode_steps == 1000
        assert str(t.dv_schedule) == "25x39" and t.dv_schedule.span == 975
        assert t.overrides_for("paper") == {"planner.depth": 8}
        assert t.reference_scores().normalize(1.0) == pytest.approx(100.0)


@pytest.mark.parametrize("name", ["antmaze-medium-play", "antmaze-large-diverse"])
def test_grid_matches_the_env_and_play_cells_are_open(name):
    task = get_task(name)
    env = task.make_env()
    maze = env.unwrapped.maze
    grid = task.grid
    for cell in grid.open_cells:
        np.testing.assert_allclose(grid.cell_to_xy(cell), maze.cell_rowcol_to_xy(np.array(cell)))
    assert set(PLAY_CELLS[task.maze]) <= set(grid.open_cells)
    assert task.goal_cell in grid.open_cells
    env.reset(seed=0)
    obs = observation(env)
    assert obs.shape == (29,)
    data = env.unwrapped.ant_env.data
    np.testing.assert_allclose(obs[:2], data.qpos[:2], rtol=1e-6)
    env.close()


def test_evaluation_counts_success_only_at_the_goal():
    task = get_task("antmaze-medium-diverse")
    assert (task.run_episodes(lambda o: np.zeros((len(o), 8)), 2, num_envs=2, progress=False) == 0).all()
    # the data's navigator reaches D4RL's goal cell from the start: both episodes succeed
    np.testing.assert_array_equal(task.run_episodes(task.expert_policy(), 2, num_envs=2, progress=False), [1, 1])


def test_waypoint_env_rewards_progress_and_arrival():
    env = ctl.WaypointAnt(episode_steps=5)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (29,)
    d0 = env.dist
    assert ctl.WAYPOINT_RANGE[0] <= d0 <= ctl.WAYPOINT_RANGE[1]
    # the waypoint vector is in the torso's frame: same length, turned by the heading
    np.testing.assert_allclose(np.linalg.norm(obs[27:]), np.linalg.norm(env.waypoint - env._xy()), rtol=1e-5)
    yaw = ctl.heading(env.proprio)
    turned = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]) @ obs[27:]
    np.testing.assert_allclose(turned, env.waypoint - env._xy(), rtol=1e-4, atol=1e-5)
    _, r, _, _, _ = env.step(np.zeros(8))
    assert r == pytest.approx(10.0 * (d0 - env.dist) + ctl.ALIVE_BONUS)
    for _ in range(4):
        *_, trunc, _ = env.step(np.zeros(8))
    assert trunc


def test_heading_reads_the_torso_quaternion():
    proprio = np.zeros((2, 27))
    proprio[0, 1] = 1.0  # identity
    proprio[1, 1], proprio[1, 4] = np.cos(0.4), np.sin(0.4)  # yaw 0.8 about z
    np.testing.assert_allclose(ctl.heading(proprio), [0.0, 0.8], atol=1e-12)


def test_committed_controller_loads_and_acts():
    c = ctl.Controller()
    assert c.meta["seed"] == ctl.SEED and c.meta["steps"] > 0
    act = c(np.zeros((3, 27)), np.zeros((3, 2)), np.ones((3, 2)))
    assert act.shape == (3, 8) and np.abs(act).max() <= 1.0


def test_generated_dataset_follows_the_format():
    task = get_task("antmaze-medium-play")
    ds = task.generate_dataset(1200, seed=0, progress=False)
    assert ds.observations.shape == (1200, 29) and ds.actions.shape == (1200, 8)
    ends = np.flatnonzero(ds.timeouts)
    assert ds.timeouts[-1] and (np.diff(np.concatenate([[-1], ends])) <= 1000).all()  # episodes of <= 1000 steps
    flipped = ds.infos["fell"][ends[:-1]]
    assert ds.infos["fell"].sum() == flipped.sum()  # a fall always ends its episode
    assert ((np.diff(np.concatenate([[-1], ends]))[:-1] == 1000) | flipped).all()  # full length unless flipped
    goal = task.grid.cell_to_xy(task.goal_cell)
    reached = np.linalg.norm(ds.observations[1:, :2] - goal, axis=1) <= GOAL_RADIUS
    inside = ~ds.timeouts[:-1]  # the next row starts a new episode after a timeout
    np.testing.assert_array_equal(ds.rewards[:-1][inside].astype(bool), reached[inside])
    assert ds.meta["style"] == "play" and ds.meta["env_id"] == "AntMaze_Medium-v4"


def test_carrot_follows_the_path_of_cell_centers():
    from mdd.tasks.grid import MazeGrid

    grid = MazeGrid([[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 0, 1], [1, 1, 1, 1]])  # (1,1) -> (1,2) -> (2,2)
    goal_cell, goal_xy = (2, 2), np.array([0.5, -0.6])
    start = grid.cell_to_xy((1, 1))
    np.testing.assert_allclose(grid.path(start, goal_cell, goal_xy), [[-0.5, 0.5], [0.5, 0.5], [0.5, -0.6]])
    np.testing.assert_allclose(grid.carrot(start, goal_cell, goal_xy, 0.5), [0.0, 0.5])
    # off the center line: measured from the projection on the path, so it pulls back onto it
    np.testing.assert_allclose(grid.carrot(start + [0.2, 0.3], goal_cell, goal_xy, 0.5), [0.2, 0.5])
    np.testing.assert_allclose(grid.carrot(start, goal_cell, goal_xy, 1.5), [0.5, 0.0])  # round the corner
    np.testing.assert_allclose(grid.carrot(start, goal_cell, goal_xy, 9.0), goal_xy)
    np.testing.assert_allclose(grid.carrot(np.array([0.4, -0.3]), goal_cell, goal_xy, 0.5), goal_xy)  # goal cell


def test_expert_navigator_reaches_the_medium_goal():
    task = get_task("antmaze-medium-diverse")
    success = task.run_episodes(task.expert_policy(), 4, seed=10_000, num_envs=4, progress=False)
    assert success.mean() >= 0.5  # 92% over 40 episodes when it was committed
