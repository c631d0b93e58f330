import sys

import h5py
import numpy as np
import pytest

from conftest import make_dataset
from mdd.data import loaders, storage
from mdd.errors import DatasetError


def test_roundtrip_keeps_arrays_and_metadata(tmp_path):
    ds = make_dataset(7, obs_dim=3, act_dim=2)
    ds.infos["goal"] = np.ones((7, 2), np.float32)
    ds.meta.update({"task": "maze2d-umaze", "seed": 3, "env_kwargs": {"continuing_task": True}})
    path = storage.save(ds, tmp_path / "d.hdf5")
    back = loaders.load_dataset(str(path))
    np.testing.assert_array_equal(back.observations, ds.observations)
    np.testing.assert_array_equal(back.infos["goal"], ds.infos["goal"])
    assert back.meta["task"] == "maze2d-umaze" and back.meta["seed"] == 3
    assert back.meta["env_kwargs"] == {"continuing_task": True}
    assert back.meta["format"] == storage.FORMAT
    # Plain h5py reads it too, with D4RL's keys.
    with h5py.File(path) as f:
        assert set(storage.REQUIRED) <= set(f)
    assert not list(tmp_path.glob("*.partial"))


def test_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    ds = make_dataset(5)
    ds.meta["bad"] = object()  # not serializable: the write fails mid-way
    with pytest.raises(TypeError):
        storage.save(ds, tmp_path / "d.hdf5")
    assert list(tmp_path.iterdir()) == []


def write_raw(path, **arrays):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f[k] = v


def good_arrays(n=5):
    return dict(observations=np.zeros((n, 4), np.float32), actions=np.zeros((n, 2), np.float32),
                rewards=np.zeros(n), terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool))


@pytest.mark.parametrize("mutate, message", [
    (lambda a: a.pop("actions"), "lacks the key"),
    (lambda a: a.update(rewards=np.zeros(4)), "rewards has 4 rows"),
    (lambda a: a.update(observations=np.zeros(5)), "observations has shape"),
    (lambda a: a.update(observations=np.full((5, 4), np.nan)), "NaN or inf"),
    (lambda a: a.update(actions=np.full((5, 2), np.inf)), "NaN or inf"),
    (lambda a: a.update(rewards=np.zeros((5, 2))), "rewards has shape"),
])
def test_malformed_files_raise_dataset_errors(tmp_path, mutate, message):
    arrays = good_arrays()
    mutate(arrays)
    write_raw(tmp_path / "bad.hdf5", **arrays)
    with pytest.raises(DatasetError, match=message):
        storage.load(tmp_path / "bad.hdf5")


def test_missing_and_non_hdf5_files(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        storage.load(tmp_path / "none.hdf5")
    (tmp_path / "text.hdf5").write_text("hello")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        storage.load(tmp_path / "text.hdf5")


def test_dimension_mismatch_with_the_task(tmp_path):
    write_raw(tmp_path / "d.hdf5", **good_arrays())
    ds = storage.load(tmp_path / "d.hdf5")
    with pytest.raises(DatasetError, match="observations have 4 dims but the task's env has 59"):
        ds.validate("d", obs_dim=59)


class FakeEpisode:
    def __init__(self, n, dict_obs=False):
        obs = np.arange((n + 1) * 4, dtype=np.float32).reshape(n + 1, 4)
        self.observations = {"observation": obs, "desired_goal": obs[:, :2]} if dict_obs else obs
        self.actions = np.zeros((n, 2))
        self.rewards = np.ones(n)
        self.terminations = np.zeros(n, bool)
        self.truncations = np.zeros(n, bool)


def test_minari_episodes_flatten_to_d4rl_layout():
    ds = loaders.episodes_to_dataset([FakeEpisode(3, dict_obs=True), FakeEpisode(2)], {"dataset_id": "x"})
    assert len(ds) == 5 and ds.obs_dim == 4
    assert ds.timeouts.tolist() == [False, False, True, False, True]
    np.testing.assert_array_equal(ds.observations[3], FakeEpisode(2).observations[0])


def test_minari_prefix_without_minari_installed(monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)  # makes `import minari` raise ImportError
    with pytest.raises(DatasetError, match=r"needs minari: pip install 'mdd\[minari\]'"):
        loaders.load_dataset("minari:pointmaze-umaze-v2")


def test_minari_prefix_with_a_dataset_that_is_not_local():
    pytest.importorskip("minari")  # the test extra installs it; .ci/run fails on a skip
    with pytest.raises(DatasetError, match="not available locally"):
        loaders.load_dataset("minari:definitely-not-a-dataset-v0")
