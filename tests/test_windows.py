import numpy as np
import pytest
import torch

from conftest import make_dataset
from mdd.data.windows import MIN_STATE_STD, ValueSpec, WindowDataset, monte_carlo_values, path_bounds
from mdd.errors import DatasetError
from mdd.schedule import Schedule

GOAL = ValueSpec(mode="goal", discount=1.0, max_path_length=5)


def goal_dataset():
    # Goals are reached at steps 3 and 9; a path is at most the 5 steps that end at a goal.
    rewards = np.zeros(12)
    rewards[[3, 9]] = 1
    return make_dataset(12, rewards=rewards)


def test_goal_paths_end_at_goals_and_keep_the_last_max_path_length_steps():
    starts, stops = path_bounds(goal_dataset(), GOAL)
    assert starts.tolist() == [0, 5]  # steps 4 and the tail 10-11 reach no goal in time
    assert stops.tolist() == [4, 10]


def test_goal_values_hand_computed_and_normalized():
    ds = goal_dataset()
    starts, stops = path_bounds(ds, GOAL)
    values = monte_carlo_values(ds, GOAL, starts, stops)
    assert values[[0, 1, 2, 3]].tolist() == [-3, -2, -1, 0]
    assert values[5:10].tolist() == [-4, -3, -2, -1, 0]
    w = WindowDataset(ds, Schedule.parse("2x2"), GOAL)
    assert len(w) == 9 and sorted(w.valid_starts.tolist()) == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    # min-max to [-1, 1] over (-4, 0)
    np.testing.assert_allclose(w.values[[0, 1, 2, 3, 5, 9]].numpy(), [-0.5, 0, 0.5, 1, -1, 1], atol=1e-6)
    assert (w.value_min, w.value_max) == (-4.0, 0.0)
    starts = w.sample_starts(200, torch.Generator().manual_seed(0))
    assert set(starts.tolist()) <= {0, 1, 2, 3, 5, 6, 7, 8, 9}


def test_steps_dwelling_in_the_goal_start_no_path_as_in_dv():
    """DV's segmentation: a path starts at a step outside the goal and ends at the first goal step
    after it. A stream that arrives at step 3, dwells there to step 6, leaves, and arrives again at 9
    and stays to the end has 2 paths, not 2 plus one one-step path per dwelling step."""
    rewards = np.zeros(14)
    rewards[[3, 4, 5, 6, 9, 10, 11, 12, 13]] = 1
    ds = make_dataset(14, rewards=rewards)
    starts, stops = path_bounds(ds, ValueSpec(mode="goal", max_path_length=100))
    assert starts.tolist() == [0, 7] and stops.tolist() == [4, 10]
    w = WindowDataset(ds, Schedule.parse("1x3"), ValueSpec(mode="goal", max_path_length=100))
    assert w.num_paths == 2 and len(w) == 7 and w.valid_starts.tolist() == [0, 1, 2, 3, 7, 8, 9]
    # an episode boundary inside a dwell: the next episode's first step is in the goal, no path
    timeouts = np.zeros(14, bool)
    timeouts[4] = True
    starts, stops = path_bounds(make_dataset(14, rewards=rewards, timeouts=timeouts), ValueSpec(mode="goal"))
    assert starts.tolist() == [0, 7] and stops.tolist() == [4, 10]


def test_a_dataset_that_never_reaches_a_goal_is_rejected():
    with pytest.raises(DatasetError, match="never reaches the goal"):
        path_bounds(make_dataset(6), GOAL)


def dv_stride_window(obs, start, stop, t, stride, horizon):
    """DV's construction: the path padded with its last state, read every `stride` steps."""
    path = list(obs[start:stop])
    padded = path + [path[-1]] * (stride * horizon)
    i = t - start
    return np.stack([padded[i + k * stride] for k in range(horizon)])


@pytest.mark.parametrize("stride, horizon", [(2, 3), (1, 4), (3, 5)])
def test_uniform_schedule_equals_dv_stride_windows(stride, horizon):
    ds = goal_dataset()
    w = WindowDataset(ds, Schedule.uniform(stride, horizon), GOAL)
    starts, stops = path_bounds(ds, GOAL)
    got = w.windows(torch.arange(len(ds))).numpy()
    for t in w.valid_starts.tolist():
        p = np.searchsorted(starts, t, side="right") - 1
        np.testing.assert_array_equal(got[t], dv_stride_window(ds.observations, starts[p], stops[p], t, stride, horizon))


def test_hand_computed_windows():
    ds = goal_dataset()
    uniform = WindowDataset(ds, Schedule.parse("2x2"), GOAL)
    first_dim = lambda w, t: w.windows(torch.tensor([t]))[0, :, 0].tolist()
    assert first_dim(uniform, 1) == [1, 3, 3]  # padded with the path's last state (3)
    assert first_dim(uniform, 5) == [5, 7, 9]
    assert first_dim(uniform, 8) == [8, 9, 9]
    mixed = WindowDataset(ds, Schedule.parse("1,3"), GOAL)
    assert first_dim(mixed, 5) == [5, 6, 9]
    assert first_dim(mixed, 0) == [0, 1, 3]


def test_episode_values_discounted_with_last_reward_padding():
    spec = ValueSpec(mode="episode", discount=0.5, max_path_length=4)
    timeouts = np.zeros(6, bool)
    timeouts[2] = True
    ds = make_dataset(6, rewards=[0, 1, 1, 0, 0, 2], timeouts=timeouts)
    starts, stops = path_bounds(ds, spec)
    assert starts.tolist() == [0, 3] and stops.tolist() == [3, 6]
    values = monte_carlo_values(ds, spec, starts, stops)
    np.testing.assert_allclose(values, [0.875, 1.75, 1.5, 0.75, 1.5, 3.0])


def test_inverse_dynamics_pairs_rebase_xy_on_current_state():
    ds = goal_dataset()  # observations[i] = (i, 2i)
    w = WindowDataset(ds, Schedule.parse("2x2"), GOAL, rebase_dims=(0,))
    cond, actions = w.inverse_dynamics_batch(torch.tensor([2, 5]))
    mean, std = ds.observations.mean(0), np.maximum(ds.observations.std(0), MIN_STATE_STD)
    # start 2: next = min(2 + K_1, last of its path = 3) = 3; start 5: next = 7.
    for row, (t, nxt) in enumerate([(2, 3), (5, 7)]):
        expected = [0.0, (2 * t - mean[1]) / std[1], (nxt - t) / std[0], (2 * nxt - mean[1]) / std[1]]
        np.testing.assert_allclose(cond[row].numpy(), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(actions.numpy(), ds.actions[[2, 5]])


def test_sampling_is_vectorized_and_seeded():
    w = WindowDataset(goal_dataset(), Schedule.parse("2x2"), GOAL)
    a = w.sample_starts(64, torch.Generator().manual_seed(3))
    b = w.sample_starts(64, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and a.shape == (64,)
    plans, values = w.planner_batch(a)
    assert plans.shape == (64, 3, 2) and values.shape == (64,)
    np.testing.assert_allclose(w.denormalize(plans).numpy(), w.windows(a).numpy(), rtol=1e-5, atol=1e-5)


def test_near_constant_dims_are_not_blown_up():
    ds = make_dataset(n=50, obs_dim=2)
    ds.observations[:, 1] = 3.0 + 1e-7 * np.arange(50)  # an object no demonstration touches
    w = WindowDataset(ds, Schedule.parse("1,1"), ValueSpec(mode="episode", max_path_length=10))
    assert float(w.state_std[1]) == pytest.approx(MIN_STATE_STD)
    nudged = torch.tensor([[0.0, 3.001]])
    assert abs(float(w.normalize(nudged)[0, 1])) < 1.0  # a 1 mm nudge stays in distribution


def test_inverse_dynamics_trains_on_dvs_policy_data_not_only_the_planners_paths():
    from dataclasses import replace

    from mdd.data.windows import policy_segments

    ds = goal_dataset()  # goals at 3 and 9; planner paths [0, 4) and [5, 10)
    paths = policy_segments(ds, GOAL, span=2)
    assert [x.tolist() for x in paths] == [[0, 5], [4, 10], [4, 10]]
    # Maze2D: the whole stream in max_path_length (5) blocks, goals or not.
    blocks = WindowDataset(ds, Schedule.parse("2x2"), replace(GOAL, policy_data="blocks"))
    assert blocks.policy_starts.tolist() == list(range(12))
    assert blocks.policy_last.tolist() == [4] * 5 + [9] * 5 + [11] * 2
    cond, _ = blocks.inverse_dynamics_batch(torch.tensor([3, 4, 10]))
    # The second state stays in the block: 3 -> 5 would cross into the next block, so 4; 10 -> 11.
    nxt = cond[:, 2] * float(blocks.std[0]) + float(blocks.mean[0])
    np.testing.assert_allclose(nxt.numpy(), [4, 4, 11], atol=1e-5)

    # AntMaze: an episode up to its first goal step; a failed episode's starts whose plan fits.
    rewards = np.zeros(12)
    rewards[[3, 4]] = 1
    timeouts = np.zeros(12, bool)
    timeouts[[5, 11]] = True
    ant = make_dataset(12, rewards=rewards, timeouts=timeouts)
    spec = ValueSpec(mode="goal", max_path_length=6, policy_data="reached+failed-starts")
    assert [x.tolist() for x in policy_segments(ant, spec, span=2)] == [[0, 6], [4, 12], [4, 10]]
    w = WindowDataset(ant, Schedule.parse("1,1"), spec)
    assert w.policy_starts.tolist() == [0, 1, 2, 3, 6, 7, 8, 9]
    assert w.valid_starts.tolist() == [0, 1, 2, 3]  # the planner sees goal-reaching paths; step 4 dwells


def test_displacement_plans_round_trip_and_are_standardized_per_token():
    """planner.target=displacement: token 0 is the standardized state, token k the move from it,
    standardized per token and dim over the data's windows; decoding gives the states back."""
    rng = np.random.default_rng(0)
    n = 400
    walk = np.cumsum(rng.normal(size=(n, 3)) * [1.0, 0.1, 0.0], axis=0).astype(np.float32)  # dim 2 never moves
    timeouts = np.zeros(n, bool)
    timeouts[[199, 399]] = True
    ds = make_dataset(n, obs_dim=3, timeouts=timeouts)
    ds.observations[:] = walk
    w = WindowDataset(ds, Schedule.parse("2x4"), ValueSpec(mode="episode"), target="displacement")
    starts = w.valid_starts
    plans, _ = w.planner_batch(starts)
    windows = w.windows(starts)
    torch.testing.assert_close(plans[:, 0], w.normalize(windows[:, 0]))
    torch.testing.assert_close(w.normalizer.decode_plan(plans), windows, atol=1e-4, rtol=1e-4)
    moving = plans[:, 1:, :2]
    assert moving.mean(0).abs().max() < 0.05 and (moving.std(0) - 1).abs().max() < 0.05
    assert plans[:, 1:, 2].abs().max() < 1e-3  # a dim that never moves stays at 0, not blown up
    low, high = w.normalizer.plan_bounds()
    assert low.shape == high.shape == (5, 3)
    assert torch.equal(low[0], w.normalizer.state_low) and (plans >= low - 1e-5).all() and (plans <= high + 1e-5).all()
    # the state target keeps DV's coordinates
    same = WindowDataset(ds, Schedule.parse("2x4"), ValueSpec(mode="episode"))
    torch.testing.assert_close(same.planner_batch(starts)[0], same.normalize(windows))
    with pytest.raises(DatasetError, match="unknown planner target"):
        WindowDataset(ds, Schedule.parse("2x4"), ValueSpec(mode="episode"), target="delta")
