"""MLflow tracking: a local SQLite store by default, ``MLFLOW_TRACKING_URI`` respected."""

from __future__ import annotations

import contextlib
import logging
import os
from typing import Any, Iterator

from mdd.paths import default_tracking_uri


def _mlflow():
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    import mlflow

    for name in ("mlflow", "alembic"):
        logging.getLogger(name).setLevel(logging.WARNING)
    mlflow.set_tracking_uri(default_tracking_uri())
    return mlflow


@contextlib.contextmanager
def run(experiment: str, run_name: str | None = None, run_id: str | None = None,
        params: dict[str, Any] | None = None, tags: dict[str, str] | None = None,
        enabled: bool = True) -> Iterator["Tracker"]:
    if not enabled:
        yield Tracker(None)
        return
    mlflow = _mlflow()
    mlflow.set_experiment(experiment)
    with mlflow.start_run(run_id=run_id, run_name=run_name) as active:
        if params and run_id is None:
            mlflow.log_params({k: str(v)[:500] for k, v in params.items()})
        if tags:
            mlflow.set_tags(tags)
        yield Tracker(active.info.run_id)


class Tracker:
    """Logs to the active MLflow run; a no-op when tracking is off."""

    def __init__(self, run_id: str | None):
        self.run_id = run_id

    def metrics(self, values: dict[str, float], step: int | None = None) -> None:
        if self.run_id:
            _mlflow().log_metrics({k: float(v) for k, v in values.items()}, step=step)

    def artifact(self, path: str) -> None:
        if self.run_id:
            _mlflow().log_artifact(path)


def log_to_run(run_id: str, values: dict[str, float], tags: dict[str, str] | None = None) -> None:
    """Add metrics to a finished run (evaluation after training)."""
    mlflow = _mlflow()
    client = mlflow.tracking.MlflowClient()
    for key, value in values.items():
        client.log_metric(run_id, key, float(value))
    for key, value in (tags or {}).items():
        client.set_tag(run_id, key, value)
