"""Load a dataset from a path: the project's HDF5 format (also plain D4RL files) or Minari.

``minari:<dataset_id>`` reads a locally installed Minari dataset (``pip install mdd[minari]``);
its episodes are flattened into D4RL's layout, with ``timeouts`` from truncations.
"""

from __future__ import annotations

import numpy as np

from mdd.data import storage
from mdd.data.storage import Dataset
from mdd.errors import DatasetError

MINARI_PREFIX = "minari:"


def load_dataset(source: str) -> Dataset:
    if str(source).startswith(MINARI_PREFIX):
        return load_minari(str(source)[len(MINARI_PREFIX):])
    return storage.load(source)


def _flat_observation(obs) -> np.ndarray:
    # Goal-conditioned Minari datasets store dict observations; the planner plans over "observation".
    if isinstance(obs, dict):
        if "observation" not in obs:
            raise DatasetError(f"Minari observation dict has keys {sorted(obs)}, none named 'observation'")
        return np.asarray(obs["observation"])
    return np.asarray(obs)


def episodes_to_dataset(episodes, meta: dict) -> Dataset:
    """Flatten Minari-style episodes (observations has one more row than actions)."""
    obs, act, rew, term, trunc = [], [], [], [], []
    for ep in episodes:
        o = _flat_observation(ep.observations)[:-1]
        n = len(o)
        obs.append(o)
        act.append(np.asarray(ep.actions).reshape(n, -1))
        rew.append(np.asarray(ep.rewards, dtype=np.float32).reshape(n))
        t = np.asarray(ep.terminations, dtype=bool).reshape(n)
        tr = np.asarray(ep.truncations, dtype=bool).reshape(n).copy()
        if not (t[-1] or tr[-1]):
            tr[-1] = True  # an episode's end is a path boundary whatever the file says
        term.append(t)
        trunc.append(tr)
    if not obs:
        raise DatasetError(f"Minari dataset {meta.get('dataset_id')} has no episodes")
    ds = Dataset(
        observations=np.concatenate(obs).astype(np.float32),
        actions=np.concatenate(act).astype(np.float32),
        rewards=np.concatenate(rew),
        terminals=np.concatenate(term),
        timeouts=np.concatenate(trunc),
        meta=meta,
    )
    return ds.validate(source=f"Minari dataset {meta.get('dataset_id')}")


def load_minari(dataset_id: str) -> Dataset:
    try:
        import minari
    except ImportError:
        raise DatasetError("reading Minari datasets needs minari: pip install 'mdd[minari]'") from None
    try:
        data = minari.load_dataset(dataset_id, download=False)
    except Exception as exc:  # minari raises several types for a missing local dataset
        raise DatasetError(f"Minari dataset {dataset_id!r} is not available locally ({exc})") from None
    meta = {"source": "minari", "dataset_id": dataset_id, "generator": "minari"}
    return episodes_to_dataset(data.iterate_episodes(), meta)
