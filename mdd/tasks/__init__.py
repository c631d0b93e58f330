"""Task registry: one module per domain registers its tasks by name.

Adding a domain is adding a module here that calls ``register``; nothing else in the package
branches on domain names.
"""

from __future__ import annotations

import importlib
import pkgutil

from mdd.errors import MddError
from mdd.tasks.base import Task

_TASKS: dict[str, Task] = {}
_loaded = False


def register(task: Task) -> Task:
    if task.name in _TASKS:
        raise ValueError(f"task {task.name} registered twice")
    _TASKS[task.name] = task
    return task


def _load_all() -> None:
    global _loaded
    if not _loaded:
        for info in pkgutil.iter_modules(__path__):
            if info.name != "base":  # a domain may be a module or a package
                importlib.import_module(f"{__name__}.{info.name}")
        _loaded = True


def task_names() -> list[str]:
    _load_all()
    return sorted(_TASKS)


def get_task(name: str) -> Task:
    _load_all()
    if name not in _TASKS:
        raise MddError(f"unknown task {name!r}: choose one of {', '.join(sorted(_TASKS))}")
    return _TASKS[name]


def domain_names() -> list[str]:
    _load_all()
    return sorted({t.domain for t in _TASKS.values()})


def domain_tasks(domain: str) -> list[Task]:
    """The domain's benchmark tasks (those its sweeps train and its tables report)."""
    _load_all()
    tasks = [t for t in _TASKS.values() if t.domain == domain and t.benchmark]
    if not tasks:
        raise MddError(f"unknown domain {domain!r}: choose one of {', '.join(domain_names())}")
    return sorted(tasks, key=lambda t: t.name)
