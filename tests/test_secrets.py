"""Secrets stay out of files and output: a store's password, Ray's token."""

import json
import os
import subprocess
import sys
from pathlib import Path

import optuna
import pytest

from mdd.redact import redact, with_password, without_password

PASSWORD = "S3cr3t-pw_9"


def test_a_url_is_written_without_its_password_and_shown_with_stars(monkeypatch):
    url = f"postgresql+psycopg://alice:{PASSWORD}@db.example:5432/optuna"
    assert without_password(url) == "postgresql+psycopg://alice@db.example:5432/optuna"
    assert redact(f"cannot open {url} (OperationalError)") == \
        "cannot open postgresql+psycopg://alice:***@db.example:5432/optuna (OperationalError)"
    assert redact("sqlite:////x/study.db and http://mlflow:5000") == "sqlite:////x/study.db and http://mlflow:5000"
    monkeypatch.delenv("MDD_STORAGE_PASSWORD", raising=False)
    assert with_password(without_password(url)) == without_password(url)  # libpq finds it (PGPASSWORD, ~/.pgpass)
    monkeypatch.setenv("MDD_STORAGE_PASSWORD", "p@ss/w:rd")
    assert with_password(without_password(url)) == "postgresql+psycopg://alice:p%40ss%2Fw%3Ard@db.example:5432/optuna"
    assert with_password("sqlite:////x/study.db") == "sqlite:////x/study.db"


def _files_holding(needle: str, *roots: Path) -> list[str]:
    found = []
    for root in roots:
        for path in (p for p in root.rglob("*") if p.is_file()):
            if needle.encode() in path.read_bytes():
                found.append(str(path))
    return found


@pytest.mark.slow
def test_a_sweep_on_a_password_url_leaves_no_trace_of_it_and_resumes(tmp_path, postgres):
    host, make_db = postgres
    make_db("alice", PASSWORD, "mdd")
    url = f"postgresql+psycopg://alice:{PASSWORD}@{host}/mdd"
    out, data = tmp_path / "sweep", tmp_path / "data"
    env = {**os.environ, "MDD_DATA_DIR": str(data), "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}"}
    env.pop("PGPASSWORD", None)
    script = str(Path(sys.executable).parent / "mdd-sweep")
    args = [script, "maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze", "--rungs", "1", "--no-ray",
            "--out", str(out)]
    first = subprocess.run(args + ["--trials", "1", "--storage", url], env=env, capture_output=True, text=True,
                           timeout=600)
    assert first.returncode == 0, first.stderr[-2000:]
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["storage"] == f"postgresql+psycopg://alice@{host}/mdd"
    # --resume finds the password where libpq looks (PGPASSWORD here; ~/.pgpass works the same)
    resumed = subprocess.run(args + ["--trials", "2", "--resume"], env={**env, "PGPASSWORD": PASSWORD},
                             capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    study = optuna.load_study(study_name=meta["study_name"], storage=url)
    assert sum(t.state.name == "COMPLETE" for t in study.trials) == 2
    wrong = subprocess.run(args + ["--trials", "1", "--storage", url.replace(PASSWORD, "Wr0ng-pw"),
                                   "--out", str(tmp_path / "other")], env=env, capture_output=True, text=True,
                           timeout=300)
    assert wrong.returncode == 2 and "alice:***@" in wrong.stderr and "Wr0ng-pw" not in wrong.stderr + wrong.stdout
    assert "PGPASSWORD" in wrong.stderr  # says where the password goes
    no_password = subprocess.run(args + ["--trials", "3", "--resume"], env=env, capture_output=True, text=True,
                                 timeout=300)
    assert no_password.returncode == 2 and len(no_password.stderr.strip().splitlines()) == 1
    for proc in (first, resumed, wrong, no_password):
        assert PASSWORD not in proc.stdout + proc.stderr
    assert not _files_holding(PASSWORD, out, data, tmp_path / "other", tmp_path / "mlartifacts") and \
        PASSWORD.encode() not in (tmp_path / "mlflow.db").read_bytes()
