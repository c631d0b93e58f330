"""The study's storage waits out an unreachable database and fails loudly after its budget."""

import threading
import time

import optuna
import pytest
import sqlalchemy.exc as sa
from optuna.trial import TrialState

from mdd.errors import MddError
from mdd.sweep import study_storage
from mdd.sweep.study_storage import RetryingStorage, open_storage, transient


def _unreachable():
    return sa.OperationalError("SELECT 1", {}, ConnectionRefusedError("connection refused"))


def test_connection_errors_are_transient_and_others_are_not():
    wrapped = optuna.exceptions.StorageInternalError("commit failed")
    wrapped.__cause__ = _unreachable()
    assert transient(_unreachable()) and transient(wrapped)
    assert not transient(ValueError("bad value"))
    assert not transient(sa.IntegrityError("INSERT", {}, Exception("duplicate key")))


class Flaky:
    """Optuna's in-memory storage whose next ``failures`` calls raise as an unreachable database does;
    with ``commit_then_fail``, the first failing call does its work before it raises (a lost reply)."""

    def __init__(self, failures=0, commit_then_fail=False):
        self.inner, self.failures, self.commit_then_fail, self.calls = optuna.storages.InMemoryStorage(), failures, \
            commit_then_fail, 0

    def __getattr__(self, name):
        real = getattr(self.inner, name)

        def call(*args, **kwargs):
            self.calls += 1
            if self.failures and name not in ("remove_session", "get_trial"):
                self.failures -= 1
                if self.commit_then_fail:
                    self.commit_then_fail = False
                    real(*args, **kwargs)
                raise _unreachable()
            return real(*args, **kwargs)

        return call


@pytest.fixture
def fast(monkeypatch):
    monkeypatch.setattr(study_storage, "FIRST_DELAY", 0.01)
    monkeypatch.setattr(study_storage, "MAX_DELAY", 0.02)


def test_calls_are_made_again_until_the_database_answers(fast):
    said = []
    flaky = Flaky()
    study = optuna.create_study(storage=RetryingStorage(flaky, outage=10, echo=said.append), direction="maximize")
    flaky.failures = 5
    trial = study.ask()
    study.tell(trial, 1.0)
    assert [t.value for t in study.trials] == [1.0]
    assert len(said) == 1 and "cannot be reached" in said[0] and "OperationalError" in said[0]


def test_a_tell_whose_first_attempt_was_committed_is_not_an_error(fast):
    flaky = Flaky()
    study = optuna.create_study(storage=RetryingStorage(flaky, outage=10), direction="maximize")
    trial = study.ask()
    flaky.failures, flaky.commit_then_fail = 1, True
    study.tell(trial, 2.0)  # committed, then the reply was lost: the retry finds it COMPLETE
    assert study.trials[0].state == TrialState.COMPLETE and study.trials[0].value == 2.0


def test_a_waiting_trial_popped_by_a_lost_reply_is_still_this_drivers(fast):
    flaky = Flaky()
    study = optuna.create_study(storage=RetryingStorage(flaky, outage=10), direction="maximize")
    study.enqueue_trial({"x": 1.0})
    flaky.failures, flaky.commit_then_fail = 1, True
    trial = study.ask()  # RUNNING set, reply lost: the retry must not skip the trial as someone else's
    assert trial.number == 0 and len(study.trials) == 1


def test_an_outage_longer_than_the_budget_fails_in_one_line_and_other_errors_at_once(fast):
    flaky = Flaky()
    storage = RetryingStorage(flaky, outage=0.2)
    study = optuna.create_study(storage=storage, direction="maximize")
    flaky.failures = 10_000
    started = time.monotonic()
    with pytest.raises(MddError, match="unreachable for 0 s .*--resume"):
        study.ask()
    assert time.monotonic() - started < 5
    flaky.failures = 0
    with pytest.raises(KeyError):
        storage.get_trial(12345)  # not about the connection: raised at once


def test_the_study_rides_out_a_postgres_restart(postgres):
    host, make_db = postgres
    make_db("sweeper", "outage-pw", "outage")
    said = []
    url = f"postgresql+psycopg://sweeper:outage-pw@{host}/outage"
    study = optuna.create_study(storage=open_storage(url, echo=said.append, outage=120), study_name="s",
                                direction="maximize")
    study.tell(study.ask(), 1.0)
    postgres.stop()
    restart = threading.Timer(3.0, postgres.start)
    restart.start()
    trial = study.ask()  # the database is down: this waits for it
    study.tell(trial, 2.0)
    restart.join()
    assert [t.value for t in study.trials] == [1.0, 2.0]
    assert len(said) == 1


def test_the_study_storage_keeps_optunas_cache_of_finished_trials(tmp_path):
    storage = open_storage(f"sqlite:///{tmp_path / 's.db'}")
    assert type(storage.inner) is type(optuna.storages.get_storage(f"sqlite:///{tmp_path / 'o.db'}"))
