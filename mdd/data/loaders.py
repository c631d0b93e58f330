"""Load a dataset from a path: the project's HDF5 format (also plain D4RL files) or Minari.

``minari:<dataset_id>`` reads a locally installed Minari dataset (``pip install mdd[minari]``);
its episodes are flattened into D4RL's layout, with ``timeouts`` from truncations. Given the
task, each episode's observations (dicts for the goal-conditioned mazes) are mapped to the
task's stored layout (``Task.minari_observations``: AntMaze puts ``achieved_goal``'s torso x, y
in front of the 27 ``observation`` values, as D4RL and the generated data do), and the rewards
are put in the task's convention (``Task.minari_rewards``): the goal-conditioned mazes are
relabelled for the task's fixed evaluation goal from ``achieved_goal`` (D4RL's: within 0.5),
Kitchen's per-step completions become completions so far.
"""

from __future__ import annotations

import numpy as np

from mdd.data import storage
from mdd.data.storage import Dataset
from mdd.errors import DatasetError

MINARI_PREFIX = "minari:"


def load_dataset(source: str, task=None) -> Dataset:
    """``task`` (optional) maps Minari observations to its layout and relabels goal rewards."""
    if str(source).startswith(MINARI_PREFIX):
        return load_minari(str(source)[len(MINARI_PREFIX):], task)
    return storage.load(source)


def flat_observation(obs) -> np.ndarray:
    """A Minari episode's observations as an array: a dict's "observation" entry, else as they are."""
    if isinstance(obs, dict):
        if "observation" not in obs:
            raise DatasetError(f"Minari observation dict has keys {sorted(obs)}, none named 'observation'")
        return np.asarray(obs["observation"])
    return np.asarray(obs)


def episodes_to_dataset(episodes, meta: dict, task=None) -> Dataset:
    """Flatten Minari-style episodes (observations has one more row than actions)."""
    name = f"Minari dataset {meta.get('dataset_id')}"
    obs, act, rew, term, trunc = [], [], [], [], []
    relabelled = False
    for ep in episodes:
        o = task.minari_observations(ep.observations) if task is not None else flat_observation(ep.observations)
        n = len(o) - 1
        if task is not None and o.shape[1] != task.obs_dim:
            raise DatasetError(f"{name}: observations map to {o.shape[1]} values per step, "
                               f"task {task.name} has {task.obs_dim}")
        r = np.asarray(ep.rewards, dtype=np.float32).reshape(n)
        if task is not None:
            mapped = np.asarray(task.minari_rewards(ep.observations, r), dtype=np.float32).reshape(n)
            relabelled |= not np.array_equal(mapped, r)
            r = mapped
        obs.append(o[:-1])
        act.append(np.asarray(ep.actions).reshape(n, -1))
        rew.append(r)
        t = np.asarray(ep.terminations, dtype=bool).reshape(n)
        tr = np.asarray(ep.truncations, dtype=bool).reshape(n).copy()
        if not (t[-1] or tr[-1]):
            tr[-1] = True  # an episode's end is a path boundary whatever the file says
        term.append(t)
        trunc.append(tr)
    if not obs:
        raise DatasetError(f"{name} has no episodes")
    if relabelled:
        meta = {**meta, "rewards": f"relabelled in {task.name}'s convention (Task.minari_rewards)"}
    ds = Dataset(
        observations=np.concatenate(obs).astype(np.float32),
        actions=np.concatenate(act).astype(np.float32),
        rewards=np.concatenate(rew),
        terminals=np.concatenate(term),
        timeouts=np.concatenate(trunc),
        meta=meta,
    )
    return ds.validate(source=name)


def load_minari(dataset_id: str, task=None) -> Dataset:
    try:
        import minari
    except ImportError:
        raise DatasetError("reading Minari datasets needs minari: pip install 'mdd[minari]'") from None
    try:
        data = minari.load_dataset(dataset_id, download=False)
    except Exception as exc:  # minari raises several types for a missing local dataset
        raise DatasetError(f"Minari dataset {dataset_id!r} is not available locally ({exc})") from None
    meta = {"source": "minari", "dataset_id": dataset_id, "generator": "minari"}
    return episodes_to_dataset(data.iterate_episodes(), meta, task)
