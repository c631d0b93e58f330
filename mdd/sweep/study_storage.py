"""The study's Optuna storage, riding out short outages of its database.

A sweep's driver asks and tells through Optuna's RDB storage for hours; a PostgreSQL restart (a
failover, an upgrade, a node reboot) must not end it. ``open_storage`` gives the storage Optuna
itself would open (its ``RDBStorage``, whose connection pool checks a connection before use so one
left dead by a restart is replaced, behind Optuna's cache of finished trials) behind
``RetryingStorage``: every storage call that fails because the database cannot be
reached is made again with backoff, for up to ``OUTAGE`` seconds, then fails loudly. Errors that
are not about the connection (a bad value, an integrity error) are raised at once.
"""

from __future__ import annotations

import time
from typing import Any, Callable

from optuna.storages import BaseStorage, RDBStorage
from optuna.trial import TrialState

from mdd.errors import MddError

OUTAGE = 300.0  # seconds of unreachable database a sweep waits out before it fails
FIRST_DELAY, MAX_DELAY = 0.5, 10.0


def transient(exc: BaseException) -> bool:
    """Whether ``exc`` (or what caused it: Optuna wraps SQLAlchemy's errors) says the database could
    not be reached or the connection was lost, rather than that the call itself was wrong."""
    import sqlalchemy.exc as sa

    seen, depth = exc, 0
    while seen is not None and depth < 8:
        if isinstance(seen, (sa.OperationalError, sa.InterfaceError, sa.DisconnectionError)):
            return True
        if isinstance(seen, sa.DBAPIError) and seen.connection_invalidated:
            return True
        seen, depth = seen.__cause__ or seen.__context__, depth + 1
    return False


_CALLS = [name for name, value in vars(BaseStorage).items() if callable(value) and not name.startswith("_")]


def _delegate(name: str) -> Callable:
    def call(self, *args, **kwargs):
        return self._call(name, args, kwargs)

    call.__name__ = call.__qualname__ = name
    call.__doc__ = getattr(BaseStorage, name).__doc__
    return call


class _Retrying:
    def __init__(self, inner: BaseStorage, outage: float = OUTAGE, echo: Callable[[str], None] | None = None,
                 reset: Callable[[], None] | None = None):
        self.inner, self.outage, self.echo = inner, outage, echo
        self.reset = reset or inner.remove_session  # drops the connections a lost database left behind

    def __getattr__(self, name: str) -> Any:  # anything else the inner storage has (its url, engine)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def _call(self, name: str, args: tuple, kwargs: dict) -> Any:
        deadline, delay, failed = time.monotonic() + self.outage, FIRST_DELAY, None
        while True:
            try:
                result = getattr(self.inner, name)(*args, **kwargs)
                if result is False and failed is not None and self._already_done(name, args, None):
                    return True  # RUNNING set by the failed attempt (a waiting trial this driver popped)
                return result
            except Exception as exc:
                if failed is not None and self._already_done(name, args, exc):
                    return True  # the failed attempt's commit went through; its reply was lost
                if not transient(exc) or time.monotonic() + delay > deadline:
                    if failed is not None:
                        raise MddError(f"the study's database stayed unreachable for {self.outage:.0f} s "
                                       f"({exc.__class__.__name__}): bring it back, then mdd-sweep --resume") from exc
                    raise
                if failed is None and self.echo is not None:
                    self.echo(f"the study's database cannot be reached ({exc.__class__.__name__}): retrying for up to "
                              f"{self.outage:.0f} s")
                failed = exc
            try:
                self.reset()  # the next attempt gets a fresh connection from the pool
            except Exception:  # noqa: BLE001 (nothing to release while the database is down)
                pass
            time.sleep(delay)
            delay = min(delay * 2, MAX_DELAY)

    def _already_done(self, name: str, args: tuple, exc: BaseException | None) -> bool:
        """A state change retried after its first attempt was committed: done, not an error (a sweep has
        one driver, its lease says so, so the trial's new state is this driver's)."""
        if name != "set_trial_state_values" or (exc is not None and transient(exc)):
            return False
        trial_id, state = args[0], args[1]
        try:
            return self.inner.get_trial(trial_id).state == state and state != TrialState.WAITING
        except Exception:  # noqa: BLE001
            return False


RetryingStorage = type("RetryingStorage", (_Retrying, BaseStorage), {name: _delegate(name) for name in _CALLS})
RetryingStorage.__doc__ = "An Optuna storage whose calls wait out an unreachable database (``_Retrying``)."


def open_storage(url: str, echo: Callable[[str], None] | None = None, outage: float = OUTAGE) -> BaseStorage:
    """Optuna's storage for ``url`` as Optuna would open it (its RDB storage behind its cache of finished
    trials, ``optuna.storages.get_storage``), retrying its calls through database outages of up to
    ``outage`` s."""
    import optuna

    engine_kwargs = {} if url.startswith("sqlite") else {"pool_pre_ping": True}
    rdb = RDBStorage(url, engine_kwargs=engine_kwargs)
    return RetryingStorage(optuna.storages.get_storage(rdb), outage=outage, echo=echo, reset=rdb.remove_session)
