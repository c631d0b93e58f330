"""MLflow's telemetry is off in mdd's processes unless the user turns it on: its thread, unable to
reach its server, removed an environment variable under other threads' requests (a failed trial)."""

import os
import subprocess
import sys

CODE = """
import os
import mdd.tracking as t
t.client("sqlite:///" + os.path.join(os.environ["TMP_STORE"], "m.db"))
from mlflow.telemetry.client import get_telemetry_client
print(os.environ["MLFLOW_DISABLE_TELEMETRY"], get_telemetry_client() is None)
"""


def _run(tmp_path, **env):
    base = {k: v for k, v in os.environ.items() if k not in ("MLFLOW_DISABLE_TELEMETRY", "DO_NOT_TRACK")}
    out = subprocess.run([sys.executable, "-c", CODE], env={**base, "TMP_STORE": str(tmp_path), **env},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-1500:]
    return out.stdout.split()


def test_telemetry_is_off_by_default_and_a_users_choice_is_kept(tmp_path):
    assert _run(tmp_path) == ["true", "True"]
    assert _run(tmp_path, MLFLOW_DISABLE_TELEMETRY="false")[0] == "false"
