"""A task's default dataset: generated on first use, deterministically, so any node can build it."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from filelock import FileLock

from mdd.data import loaders, storage
from mdd.errors import DatasetError
from mdd.paths import data_dir


def default_path(task, size: int | None = None, seed: int = 0, root: Path | None = None) -> Path:
    size = size or task.default_dataset_size
    name = f"{task.name}.hdf5" if size == task.default_dataset_size and not seed else f"{task.name}-{size}-s{seed}.hdf5"
    return Path(root or data_dir() / "datasets") / name


def default_dataset(task, size: int | None = None, seed: int = 0, progress: bool = True,
                    root: Path | None = None) -> tuple[storage.Dataset, str]:
    """The task's generated dataset of ``size`` steps and its path, made (under a lock beside it,
    so concurrent trials on one node build it once) when missing or made by another generator version."""
    size = size or task.default_dataset_size
    path = default_path(task, size, seed, root)
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock"):
        ds = loaders.load_dataset(str(path)) if path.exists() else None
        # only files this project generated carry a generator version; a user's own file is kept
        made_by = ds.meta.get("generator_version") if ds is not None else None
        stale = made_by is not None and str(made_by) != task.generator_version
        if ds is None or stale:
            why = (f"its generator version {made_by} is not the current "
                   f"{task.generator_version}: regenerating" if stale else "generating")
            print(f"{task.name} dataset ({size}) at {path}: {why}", file=sys.stderr)
            storage.save(task.generate_dataset(size, seed=seed, progress=progress), path)
            ds = loaders.load_dataset(str(path))
    return ds.validate(f"dataset {path}", task.obs_dim, task.act_dim), str(path)


@dataclass
class DatasetRef:
    """A dataset as the sweep's driver saw it, for a trial on any node: where it lies, the hash of
    its content, and (for a generated default) how to build it again where that path is missing."""

    task: str
    path: str
    sha256: str
    size: int = 0  # > 0: a generated default of this many steps, which a node may rebuild
    seed: int = 0

    @classmethod
    def of(cls, task, ds: storage.Dataset, path: str, size: int = 0, seed: int = 0) -> "DatasetRef":
        """The reference to ``ds``, read from ``path``; ``size`` > 0 marks it a generated default."""
        where = path if str(path).startswith(loaders.MINARI_PREFIX) else str(Path(path).resolve())
        return cls(task.name, where, storage.content_hash(ds), size, seed)

    @classmethod
    def shared(cls, task, ds: storage.Dataset, source: str, root: Path | None) -> "DatasetRef":
        """A user's dataset for a sweep's trials: with a shared ``root`` (the sweep's --storage-path),
        a copy there (named by its content hash, written once) that every node reads; a Minari id is
        read from each node's own Minari store and checked by content the same way."""
        digest = storage.content_hash(ds)
        if root is None or str(source).startswith(loaders.MINARI_PREFIX):
            return cls(task.name, source if str(source).startswith(loaders.MINARI_PREFIX)
                       else str(Path(source).resolve()), digest)
        root = Path(root)
        if Path(source).resolve().is_relative_to(root.resolve()):
            return cls(task.name, str(Path(source).resolve()), digest)
        copy = root / f"{task.name}-{digest[:12]}-{Path(source).name}"
        if not copy.exists():
            storage.save(ds, copy)
        return cls(task.name, str(copy.resolve()), digest)

    def open(self, task) -> storage.Dataset:
        """The dataset, read from ``path`` or rebuilt on this node; a content mismatch is a DatasetError."""
        path = Path(self.path)
        if self.path.startswith(loaders.MINARI_PREFIX) or path.exists():
            ds = loaders.load_dataset(self.path, task)
        elif self.size:
            ds, where = default_dataset(task, self.size, self.seed, progress=False)
            path = Path(where)
        else:
            raise DatasetError(f"dataset {self.path} is not on this node: put it under the sweep's --storage-path")
        got = storage.content_hash(ds)
        if got != self.sha256:
            raise DatasetError(f"dataset {path} here has content hash {got[:12]}, the driver's has {self.sha256[:12]}: "
                               "the nodes' generators or files differ")
        return ds
