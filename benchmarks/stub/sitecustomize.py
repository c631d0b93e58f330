"""Put on PYTHONPATH (with MDD_STUB_SECONDS set) by the scale benchmarks: every Python process that
then imports ``mdd.sweep.trial`` (a sweep's Ray workers, started by a raylet with this environment)
gets the stub trial of ``mdd_stub_trial`` instead of real training and evaluation. With
MDD_BENCH_DRIVER_LOG set, the driver's time inside Optuna's RDB storage is written there at exit."""

import os
import sys


def _after_import(name, change):
    """Run ``change(module)`` once the module ``name`` has been imported (by whoever imports it)."""
    import importlib.abc
    import importlib.util

    class _Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path=None, target=None):
            if fullname != name:
                return None
            sys.meta_path.remove(self)  # find the real module with the other finders
            spec = importlib.util.find_spec(fullname)
            real_exec = spec.loader.exec_module

            def exec_module(module):
                real_exec(module)
                change(module)

            spec.loader.exec_module = exec_module
            return spec

    sys.meta_path.insert(0, _Finder())


def _install_stub(module):
    import mdd_stub_trial

    mdd_stub_trial.install(module)


def _time_storage(module):
    """Every public method of Optuna's RDBStorage timed: every ask, tell and read goes through it."""
    import atexit
    import functools
    import json
    import resource
    import time
    import types

    spent = {"seconds": 0.0, "calls": 0}

    def timed(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent["seconds"] += time.perf_counter() - t
                spent["calls"] += 1
        return wrapper

    cls = module.RDBStorage
    for attr in [a for a, v in vars(cls).items() if not a.startswith("_") and isinstance(v, types.FunctionType)]:
        setattr(cls, attr, timed(getattr(cls, attr)))

    @atexit.register
    def write():
        spent["peak_self_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        spent["peak_children_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        with open(os.environ["MDD_BENCH_DRIVER_LOG"], "w") as f:
            json.dump(spent, f)


if os.environ.get("MDD_STUB_SECONDS"):
    _after_import("mdd.sweep.trial", _install_stub)
if os.environ.get("MDD_BENCH_DRIVER_LOG"):
    _after_import("optuna.storages._rdb.storage", _time_storage)
