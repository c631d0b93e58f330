"""On-disk dataset format: one HDF5 file readable with plain h5py.

Datasets (D4RL's keys, one row per environment step):
    observations (N, obs_dim) float32    actions (N, act_dim) float32
    rewards (N,) float32                 terminals (N,) bool     timeouts (N,) bool
    infos/<name> (N, ...)                optional per-step extras (e.g. infos/goal)
Root attributes (metadata):
    format = "mdd-dataset", format_version = 1, task, env_id, env_kwargs (JSON),
    seed, generator, generator_version, ref_min_score, ref_max_score, created (ISO time)
    and any further generator-specific keys (JSON-encoded when not scalar).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mdd import atomic
from mdd.errors import DatasetError

FORMAT = "mdd-dataset"
FORMAT_VERSION = 1
REQUIRED = ("observations", "actions", "rewards", "terminals", "timeouts")


@dataclass
class Dataset:
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    infos: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def with_state(self, dims: tuple[int, ...] | None) -> "Dataset":
        """The same steps with observations restricted to ``dims`` (None: unchanged)."""
        if dims is None:
            return self
        return dataclasses.replace(self, observations=self.observations[:, list(dims)])

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    def validate(self, source: str = "dataset", obs_dim: int | None = None,
                 act_dim: int | None = None) -> "Dataset":
        n = len(self.observations)
        if n == 0:
            raise DatasetError(f"{source}: observations is empty")
        if self.observations.ndim != 2:
            raise DatasetError(f"{source}: observations has shape {self.observations.shape}, expected (N, obs_dim)")
        if self.actions.ndim != 2:
            raise DatasetError(f"{source}: actions has shape {self.actions.shape}, expected (N, act_dim)")
        for name in REQUIRED[1:]:
            arr = getattr(self, name)
            if len(arr) != n:
                raise DatasetError(f"{source}: {name} has {len(arr)} rows but observations has {n}")
        for name in ("rewards", "terminals", "timeouts"):
            if getattr(self, name).ndim != 1:
                raise DatasetError(f"{source}: {name} has shape {getattr(self, name).shape}, expected (N,)")
        for name in ("observations", "actions", "rewards"):
            if not np.isfinite(getattr(self, name)).all():
                raise DatasetError(f"{source}: {name} contains NaN or inf")
        if obs_dim is not None and self.obs_dim != obs_dim:
            raise DatasetError(f"{source}: observations have {self.obs_dim} dims but the task's env has {obs_dim}")
        if act_dim is not None and self.act_dim != act_dim:
            raise DatasetError(f"{source}: actions have {self.act_dim} dims but the task's env has {act_dim}")
        return self


def content_hash(dataset: Dataset) -> str:
    """SHA-256 of the steps themselves (every array's dtype, shape and bytes), not of the file:
    two nodes that generate the same dataset agree although their files' creation times differ."""
    h = hashlib.sha256()
    arrays = [(k, getattr(dataset, k)) for k in REQUIRED] + sorted((f"infos/{k}", v) for k, v in dataset.infos.items())
    for name, arr in arrays:
        arr = np.ascontiguousarray(arr)
        h.update(f"{name}:{arr.dtype.str}:{arr.shape};".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def _encode_attr(value: Any) -> Any:
    if isinstance(value, (str, int, float, bool, np.integer, np.floating)):
        return value
    return json.dumps(value)


def save(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Write atomically: a crash leaves either the old file or none, never half a file."""
    path = Path(path)
    with atomic.replacing(path) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("observations", data=dataset.observations.astype(np.float32), compression="gzip", compression_opts=1)
        f.create_dataset("actions", data=dataset.actions.astype(np.float32), compression="gzip", compression_opts=1)
        f.create_dataset("rewards", data=dataset.rewards.astype(np.float32))
        f.create_dataset("terminals", data=dataset.terminals.astype(bool))
        f.create_dataset("timeouts", data=dataset.timeouts.astype(bool))
        for name, arr in dataset.infos.items():
            f.create_dataset(f"infos/{name}", data=arr)
        meta = {"format": FORMAT, "format_version": FORMAT_VERSION,
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
        meta.update(dataset.meta)
        for key, value in meta.items():
            f.attrs[key] = _encode_attr(value)
    return path


def _decode_attr(value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str) and value[:1] in "[{":
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    if isinstance(value, np.generic):
        return value.item()
    return value


def load(path: str | os.PathLike) -> Dataset:
    """Read an mdd/D4RL-style HDF5 file; raises DatasetError on anything malformed."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset {path} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"dataset {path} is not a readable HDF5 file ({exc.__class__.__name__})") from None
    with f:
        missing = [k for k in REQUIRED if k not in f]
        if missing:
            raise DatasetError(f"dataset {path} lacks the key(s) {', '.join(missing)}")
        arrays = {k: f[k][()] for k in REQUIRED}
        infos = {k: f["infos"][k][()] for k in f["infos"]} if "infos" in f else {}
        meta = {k: _decode_attr(v) for k, v in f.attrs.items()}
    ds = Dataset(
        observations=np.asarray(arrays["observations"], dtype=np.float32),
        actions=np.asarray(arrays["actions"], dtype=np.float32),
        rewards=np.asarray(arrays["rewards"], dtype=np.float32),
        terminals=np.asarray(arrays["terminals"]).astype(bool),
        timeouts=np.asarray(arrays["timeouts"]).astype(bool),
        infos=infos,
        meta=meta,
    )
    return ds.validate(source=f"dataset {path}")
