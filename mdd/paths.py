"""Where generated datasets, cached reference scores and the default MLflow store live."""

from __future__ import annotations

import os
from pathlib import Path


def data_dir() -> Path:
    """``MDD_DATA_DIR``, else ~/.cache/mdd (XDG_CACHE_HOME respected)."""
    env = os.environ.get("MDD_DATA_DIR")
    if env:
        return Path(env).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(cache) / "mdd"


def default_tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` if set, else a SQLite store in the data directory."""
    uri = os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        return uri
    path = data_dir() / "mlflow.db"
    path.parent.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{path}"
