import os
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore")

# A skip whose reason starts so is a fact about the machine (no AVX2, a GPU present, another
# torch). With MDD_STRICT_SKIPS=1 (.ci/run) any other skip fails: a test that should run here did not.
MACHINE_SKIP = "not on this machine: "


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and os.environ.get("MDD_STRICT_SKIPS") == "1" and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        if MACHINE_SKIP not in reason:
            report.outcome = "failed"
            report.longrepr = f"skipped on a machine where it should run (MDD_STRICT_SKIPS=1): {reason}"


@pytest.fixture(scope="session", autouse=True)
def isolated_dirs(tmp_path_factory):
    """Keep generated data, cached reference scores and MLflow runs out of the user's home."""
    root = tmp_path_factory.mktemp("mdd-home")
    os.environ["MDD_DATA_DIR"] = str(root / "data")
    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{root / 'mlflow.db'}"
    yield root


@pytest.fixture(scope="session")
def umaze_dataset_path(tmp_path_factory):
    from mdd.data import storage
    from mdd.tasks import get_task

    path = tmp_path_factory.mktemp("data") / "umaze-3k.hdf5"
    storage.save(get_task("maze2d-umaze").generate_dataset(3000, seed=1, progress=False), path)
    return path


def make_dataset(n=10, obs_dim=2, act_dim=1, rewards=None, terminals=None, timeouts=None):
    from mdd.data.storage import Dataset

    obs = np.stack([np.arange(n, dtype=np.float32)] * obs_dim, axis=1) * np.arange(1, obs_dim + 1)
    return Dataset(
        observations=obs.astype(np.float32),
        actions=np.arange(n * act_dim, dtype=np.float32).reshape(n, act_dim) / (n * act_dim),
        rewards=np.zeros(n, np.float32) if rewards is None else np.asarray(rewards, np.float32),
        terminals=np.zeros(n, bool) if terminals is None else np.asarray(terminals, bool),
        timeouts=np.zeros(n, bool) if timeouts is None else np.asarray(timeouts, bool),
    )


def write_hdf5(path, obs_dim, act_dim, n=10):
    """A D4RL-keyed HDF5 file of zeros with the given dims (for malformed-dataset tests)."""
    import h5py

    with h5py.File(path, "w") as f:
        for k, v in dict(observations=np.zeros((n, obs_dim)), actions=np.zeros((n, act_dim)), rewards=np.zeros(n),
                         terminals=np.zeros(n), timeouts=np.zeros(n)).items():
            f[k] = v
    return path
