"""MLflow tracking: a local SQLite store by default, ``MLFLOW_TRACKING_URI`` respected.

Runs are driven through ``MlflowClient`` with explicit run ids rather than MLflow's global
"active run", so a sweep can nest trial and task runs across processes and Ray workers
(nesting is the ``mlflow.parentRunId`` tag the UI reads).
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path
from typing import Any, Iterator

from mdd.paths import default_tracking_uri

# MLflow's telemetry thread, when it cannot reach its server (a cluster's nodes often cannot), removes an
# environment variable while other threads' requests read os.environ: a sweep's log call then failed
# with KeyError('_MLFLOW_TELEMETRY_SESSION_ID') (1 trial in 48 at 16 workers). Off unless a user sets it.
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

PARENT_TAG = "mlflow.parentRunId"
EXPERIMENT_KIND = "mlflow.experimentKind"


def client(uri: str | None = None):
    """A quiet client of ``uri``, else of the project's store (which also becomes MLflow's default)."""
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    import mlflow
    from mlflow.tracking import MlflowClient

    for name in ("mlflow", "alembic"):
        logging.getLogger(name).setLevel(logging.WARNING)
    if uri is None:
        uri = default_tracking_uri()
        mlflow.set_tracking_uri(uri)
    _create_store_once(uri)
    return MlflowClient(tracking_uri=uri)


_READY: set[str] = set()


def _create_store_once(uri: str) -> None:
    """MLflow creates (migrates) a SQLite store on first touch; two processes touching a fresh
    store at once both try to create its tables and one fails. The first touch happens under a
    file lock beside the store, so runs started together (``mdd-train`` twice, sweep workers) are safe."""
    if not uri.startswith("sqlite:///") or uri in _READY:
        return
    from filelock import FileLock
    from mlflow.tracking import MlflowClient

    path = Path(uri[len("sqlite:///"):])
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock"):
        MlflowClient(tracking_uri=uri).search_experiments(max_results=1)
        _write_ahead_log(path)
    _READY.add(uri)


def _write_ahead_log(path: Path) -> None:
    """Put the SQLite store in WAL mode (kept in the file): readers then never block the one writer,
    which is what several sweep workers logging at once need."""
    import sqlite3

    with contextlib.closing(sqlite3.connect(path, timeout=60)) as db:
        if db.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
            db.execute("PRAGMA journal_mode=WAL")


def _locked(exc: BaseException) -> bool:
    return "database is locked" in str(exc) or "database is busy" in str(exc)


def _retrying(call, *args, **kwargs):
    """``call`` again while a local SQLite store is locked by another writer (up to about 2 minutes):
    a sweep's workers write to one file, and a lost metric or run is worse than a wait."""
    delay = 0.05
    for attempt in range(40):
        try:
            return call(*args, **kwargs)
        except Exception as exc:
            if not _locked(exc) or attempt == 39:
                raise
            time.sleep(delay)
            delay = min(delay * 2, 5.0)


def _artifact_location(uri: str, experiment: str) -> str | None:
    """Artifacts of a local SQLite store live beside its file, not in whatever folder MLflow ran
    from (its default, ./mlruns, scatters them across working directories)."""
    if not uri.startswith("sqlite:///"):
        return None  # a server or file store chooses its own
    root = Path(uri[len("sqlite:///"):]).resolve().parent / "mlartifacts"
    slug = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in experiment)
    return (root / slug).as_uri()


def experiment_id(name: str) -> str:
    c = client()
    exp = _retrying(c.get_experiment_by_name, name)
    if exp is not None:
        return exp.experiment_id
    try:
        # tagged as model training, not GenAI (the UI's mode is a per-browser setting that MLflow 3.18 does
        # not take from the tag, so dashboard_url asks for it too; later UIs may read the tag)
        return _retrying(c.create_experiment, name, artifact_location=_artifact_location(c.tracking_uri, name),
                         tags={EXPERIMENT_KIND: "custom_model_development"})
    except Exception:  # another worker created it first
        return _retrying(c.get_experiment_by_name, name).experiment_id


def dashboard(experiment: str, uri: str | None = None) -> tuple[str | None, str]:
    """How to open an experiment in MLflow's UI: the command that serves the store (None for a
    tracking server, which is its own dashboard) and the page of its runs, in model-training mode."""
    uri = uri or default_tracking_uri()
    c = client(uri)
    exp = _retrying(c.get_experiment_by_name, experiment)
    if exp is not None and EXPERIMENT_KIND not in exp.tags:
        _retrying(c.set_experiment_tag, exp.experiment_id, EXPERIMENT_KIND, "custom_model_development")
    page = f"#/experiments/{exp.experiment_id}/runs?workflowType=machine_learning" if exp else "#/experiments"
    if uri.startswith(("http://", "https://")):
        from mdd.redact import redact

        return None, f"{redact(uri).rstrip('/')}/{page}"
    return f"mlflow ui --backend-store-uri {uri} --port 5000", f"http://127.0.0.1:5000/{page}"

class Tracker:
    """Logs to one MLflow run; a no-op when tracking is off (run_id None)."""

    def __init__(self, run_id: str | None):
        self.run_id = run_id

    def params(self, values: dict[str, Any]) -> None:
        if self.run_id:
            from mlflow.entities import Param

            _retrying(client().log_batch, self.run_id, params=[Param(k, str(v)[:6000]) for k, v in values.items()])

    def metrics(self, values: dict[str, float], step: int | None = None) -> None:
        if self.run_id:
            _retrying(client().log_batch, self.run_id, metrics=_metric_list(values, step or 0))

    def last_step(self, key: str) -> int:
        """The highest step at which ``key`` was logged to this run (-1 if never, or tracking off)."""
        if not self.run_id:
            return -1
        history = _retrying(client().get_metric_history, self.run_id, key)
        return max((m.step for m in history), default=-1)

    def tags(self, values: dict[str, str]) -> None:
        if self.run_id:
            from mlflow.entities import RunTag

            _retrying(client().log_batch, self.run_id, tags=[RunTag(k, str(v)) for k, v in values.items()])

    def artifact(self, path: str, artifact_path: str | None = None) -> None:
        if self.run_id:
            _retrying(client().log_artifact, self.run_id, path, artifact_path)


def _metric_list(values: dict[str, float], step: int) -> list:
    """MLflow's Metric objects for ``values`` at ``step``, stamped now."""
    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    return [Metric(k, float(v), now, step) for k, v in values.items()]


class MetricBuffer:
    """One run's metrics gathered and sent in one call: at ``flush`` or once the oldest has waited
    ``seconds``. Training logs its losses every ``log_every`` steps, and on a tracking server each
    call is a round trip (a 16-worker stub sweep's trial made 50: sent once per checkpoint instead,
    its MLflow time inside training went from 1.42 to 0.87 s).

    The caller flushes before each checkpoint: a run that dies then loses only steps after its
    checkpoint, which its resumed attempt computes and logs again (no gap, no step twice)."""

    BATCH = 1000  # MLflow's limit on metrics in one log_batch

    def __init__(self, tracker: "Tracker", seconds: float = 10.0, clock=time.monotonic):
        self.tracker, self.seconds, self.clock = tracker, seconds, clock
        self.pending: list = []
        self.since: float | None = None

    def add(self, values: dict[str, float], step: int) -> None:
        if not self.tracker.run_id:
            return
        self.pending += _metric_list(values, step)
        if self.since is None:
            self.since = self.clock()
        if self.clock() - self.since >= self.seconds or len(self.pending) >= self.BATCH:
            self.flush()

    def flush(self) -> None:
        pending, self.pending, self.since = self.pending, [], None
        for i in range(0, len(pending), self.BATCH):
            _retrying(client().log_batch, self.tracker.run_id, metrics=pending[i:i + self.BATCH])


@contextlib.contextmanager
def run(experiment: str, run_name: str | None = None, run_id: str | None = None,
        params: dict[str, Any] | None = None, tags: dict[str, str] | None = None,
        parent_run_id: str | None = None, enabled: bool = True, unique: tuple[str, ...] = ()) -> Iterator[Tracker]:
    """Open (or reopen, given ``run_id``) a run; it ends FINISHED, or FAILED on an exception.

    ``unique``: tags that name this run among its parent's children. Without ``run_id``, a child of
    ``parent_run_id`` with the same values of them is reopened rather than duplicated: an attempt that
    died between creating its run and recording the run's id left it behind."""
    if not enabled:
        yield Tracker(None)
        return
    c = client()
    all_tags = dict(tags or {})
    if parent_run_id:
        all_tags[PARENT_TAG] = parent_run_id
    if run_id is not None and not _exists(c, run_id):
        run_id = None  # recorded in another store (or deleted there): start a new run
    orphan = False
    if run_id is None and parent_run_id and unique:
        run_id = _child_run(c, experiment, parent_run_id, {k: all_tags[k] for k in unique})
        orphan = run_id is not None
    if run_id is None:
        created = _retrying(c.create_run, experiment_id(experiment), run_name=run_name, tags=all_tags)
        run_id = created.info.run_id
        tracker = Tracker(run_id)
        if params:
            tracker.params(params)
    else:
        _retrying(c.update_run, run_id, status="RUNNING")
        tracker = Tracker(run_id)
        if all_tags:
            tracker.tags(all_tags)
        if orphan and params:  # those its dead attempt did not log (a re-enqueued trial's number: kept)
            logged = _retrying(c.get_run, run_id).data.params
            tracker.params({k: v for k, v in params.items() if k not in logged})
    status = "FAILED"
    try:
        yield tracker
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        _retrying(c.set_terminated, run_id, status=status)


def _child_run(c, experiment: str, parent_run_id: str, tags: dict[str, str]) -> str | None:
    """The id of ``parent_run_id``'s child run in ``experiment`` that carries ``tags``, if there is one."""
    clauses = [f"tags.`{k}` = '{_quoted(v)}'" for k, v in {PARENT_TAG: parent_run_id, **tags}.items()]
    found = _retrying(c.search_runs, [experiment_id(experiment)], filter_string=" and ".join(clauses), max_results=1)
    return found[0].info.run_id if found else None


def _quoted(value) -> str:
    """``value`` inside a single-quoted MLflow filter string."""
    return str(value).replace("\\", "\\\\").replace("'", "\\'")


def _exists(c, run_id: str) -> bool:
    from mlflow.exceptions import MlflowException

    try:
        _retrying(c.get_run, run_id)
        return True
    except MlflowException as exc:
        if "RESOURCE_DOES_NOT_EXIST" in str(getattr(exc, "error_code", "")) or "not found" in str(exc).lower():
            return False
        raise


def kill_open_runs(parent_run_id: str) -> int:
    """Mark every RUNNING run nested under ``parent_run_id`` (at any depth) KILLED; how many were."""
    c = client()
    parent = _retrying(c.get_run, parent_run_id)
    running = _retrying(c.search_runs, [parent.info.experiment_id],
                        filter_string="attributes.status = 'RUNNING'", max_results=5000)
    parents = {r.info.run_id: r.data.tags.get(PARENT_TAG) for r in running}

    def parent_of(run_id: str) -> str | None:
        if run_id not in parents:
            parents[run_id] = _retrying(c.get_run, run_id).data.tags.get(PARENT_TAG)
        return parents[run_id]

    def nested(run_id: str) -> bool:
        seen = set()
        while (run_id := parent_of(run_id)) and run_id not in seen:
            if run_id == parent_run_id:
                return True
            seen.add(run_id)
        return False

    killed = 0
    for run in running:
        if nested(run.info.run_id):
            _retrying(c.set_terminated, run.info.run_id, status="KILLED")
            killed += 1
    return killed


def log_to_run(run_id: str, values: dict[str, float], tags: dict[str, str] | None = None,
               step: int | None = None, artifacts: list[str] | None = None,
               artifact_dir: str | None = None) -> None:
    """Add metrics (and tags, artifacts) to an existing run, e.g. an evaluation after training."""
    tracker = Tracker(run_id)
    if values:
        tracker.metrics(values, step=step)
    if tags:
        tracker.tags(tags)
    for path in artifacts or []:
        tracker.artifact(path, artifact_dir)
