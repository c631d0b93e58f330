"""Put on PYTHONPATH (with MDD_STUB_SECONDS set) by the scale benchmarks: every Python process that
then imports ``mdd.sweep.trial`` (a sweep's Ray workers, started by a raylet with this environment)
gets the stub trial of ``mdd_stub_trial`` instead of real training and evaluation."""

import os
import sys

if os.environ.get("MDD_STUB_SECONDS"):
    import importlib.abc
    import importlib.util

    class _StubTrials(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "mdd.sweep.trial":
                return None
            sys.meta_path.remove(self)  # find the real module with the other finders
            spec = importlib.util.find_spec(name)
            real_exec = spec.loader.exec_module

            def exec_module(module):
                real_exec(module)
                import mdd_stub_trial

                mdd_stub_trial.install(module)

            spec.loader.exec_module = exec_module
            return spec

    sys.meta_path.insert(0, _StubTrials())

if os.environ.get("MDD_BENCH_DRIVER_LOG"):
    # The sweep driver's time inside Optuna's RDB storage (every ask, tell and read goes through it),
    # written as {"seconds", "calls"} when the driver exits.
    import atexit
    import functools
    import json
    import time

    _spent = {"seconds": 0.0, "calls": 0}

    def _timed(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                _spent["seconds"] += time.perf_counter() - t
                _spent["calls"] += 1
        return wrapper

    import importlib.abc
    import importlib.util

    class _TimeStorage(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "optuna.storages._rdb.storage":
                return None
            sys.meta_path.remove(self)
            spec = importlib.util.find_spec(name)
            real_exec = spec.loader.exec_module

            def exec_module(module):
                real_exec(module)
                cls = module.RDBStorage
                import types

                for attr in [a for a, v in vars(cls).items() if not a.startswith("_") and isinstance(v, types.FunctionType)]:
                    setattr(cls, attr, _timed(getattr(cls, attr)))

            spec.loader.exec_module = exec_module
            return spec

    sys.meta_path.insert(0, _TimeStorage())

    @atexit.register
    def _write():
        import resource

        _spent["peak_self_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        _spent["peak_children_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        with open(os.environ["MDD_BENCH_DRIVER_LOG"], "w") as f:
            json.dump(_spent, f)
