import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import write_hdf5
from mdd.cli import data_main, eval_main, report_main, train_main


def one_line_error(capsys, code, expected_code=2):
    err = capsys.readouterr().err.strip()
    assert code == expected_code
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


def test_unknown_task(capsys):
    err = one_line_error(capsys, train_main(["maze9d-huge", "--profile", "smoke"]))
    assert "unknown task 'maze9d-huge'" in err and "maze2d-umaze" in err
    err = one_line_error(capsys, data_main(["generate", "nope"]))
    assert "unknown task 'nope'" in err


@pytest.mark.parametrize("schedule, words", [
    ("4x0", "repeats a jump 0 times"),
    ("4x30", "horizon is 32"),
    ("30x31", "longer than the task's limit"),
    ("a,b", "not 'K' or 'KxN'"),
])
def test_bad_schedule(capsys, tmp_path, schedule, words):
    code = train_main(["maze2d-umaze", "--schedule", schedule, "--profile", "smoke", "--out", str(tmp_path / "r")])
    assert words in one_line_error(capsys, code)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("args, words", [
    (["--profile", "huge"], "argument --profile: invalid choice: 'huge'"),
    (["--set", "train.stepz=3"], "unknown config key 'train.stepz'"),
    (["--set", "train.steps=many"], "not a valid int"),
    (["--set", "planner.d_model=100"], "multiple of 32"),
    (["--set", "nonsense"], "not of the form"),
])
def test_bad_config(capsys, tmp_path, args, words):
    try:
        code = train_main(["maze2d-umaze", "--profile", "smoke", "--out", str(tmp_path / "r"), *args])
    except SystemExit as exc:  # argparse's own checks (choices) exit from parse_args, with code 2
        code = exc.code
    assert words in one_line_error(capsys, code)
    assert not (tmp_path / "r").exists()


def test_malformed_dataset(capsys, tmp_path):
    bad = tmp_path / "bad.hdf5"
    with h5py.File(bad, "w") as f:
        f["observations"] = np.zeros((10, 4))
    code = train_main(["maze2d-umaze", "--profile", "smoke", "--dataset", str(bad), "--out", str(tmp_path / "r")])
    assert "lacks the key(s) actions" in one_line_error(capsys, code)
    write_hdf5(bad, obs_dim=7, act_dim=2)
    code = train_main(["maze2d-umaze", "--profile", "smoke", "--dataset", str(bad), "--out", str(tmp_path / "r")])
    assert "observations have 7 dims but the task's env has 4" in one_line_error(capsys, code)
    assert not (tmp_path / "r").exists()


def test_argparse_errors_are_one_line_with_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        eval_main(["--episodes", "x"])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_eval_of_a_missing_run(capsys, tmp_path):
    assert "no checkpoint" in one_line_error(capsys, eval_main([str(tmp_path / "nowhere")]))


def test_end_to_end_smoke(capsys, tmp_path):
    """Generate a tiny dataset, train a few steps, evaluate 2 episodes."""
    data = tmp_path / "umaze.hdf5"
    assert data_main(["generate", "maze2d-umaze", "--steps", "4000", "--out", str(data), "--quiet"]) == 0
    run = tmp_path / "run"
    assert train_main(["maze2d-umaze", "--schedule", "5x10,20x21", "--profile", "smoke", "--dataset", str(data),
                       "--out", str(run), "--quiet"]) == 0
    capsys.readouterr()
    assert eval_main([str(run), "--episodes", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 2 and result["schedule"] == "5x10,20x21"
    assert len(result["normalized"]) == 2
    expected = 100 * (np.mean([result["raw_mean"]]) - result["ref_random"]) / (result["ref_expert"] - result["ref_random"])
    assert result["normalized_mean"] == pytest.approx(expected)
    assert (run / "eval.json").exists() and (run / "checkpoint.pt").exists()
    # The run and its evaluation landed in the MLflow store.
    import mlflow

    run_id = json.loads((run / "run.json").read_text())["mlflow_run_id"]
    logged = mlflow.tracking.MlflowClient().get_run(run_id)
    assert logged.data.params["schedule"] == "5x10,20x21"
    assert logged.data.metrics["eval/normalized_mean"] == pytest.approx(result["normalized_mean"])
    assert "loss/planner" in logged.data.metrics
    # Resume of a finished run is a no-op that keeps the step count.
    assert train_main(["maze2d-umaze", "--schedule", "5x10,20x21", "--profile", "smoke", "--dataset", str(data),
                       "--out", str(run), "--resume", "--quiet"]) == 0
    assert "to step 20" in capsys.readouterr().out
    # Bad input against a real run: one line, exit 2, and the run and its evaluation untouched.
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    for main, args, words in [
        (train_main, ["maze2d-umaze", "--schedule", "5x10,20x21", "--profile", "smoke", "--dataset", str(data),
                      "--out", str(run), "--resume", "--set", "train.steps=40"], "--set cannot change a resumed run"),
        (eval_main, [str(run), "--episodes", "0"], "--episodes 0 must be >= 1"),
        (eval_main, [str(run), "--num-envs", "0"], "--num-envs 0 must be >= 1"),
        (report_main, ["tables", "--ledger", str(tmp_path / "l.jsonl"), "--store", "sqlite:///x.db",
                       "--out", str(tmp_path / "rep")], "--ledger and --store are two sources: give one"),
    ]:
        assert words in one_line_error(capsys, main(args)), args
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    assert not (tmp_path / "rep").exists() and not (tmp_path / "l.jsonl").exists()


@pytest.mark.parametrize("script, args, words", [
    ("mdd-data", ["info", "{tmp}/nope.hdf5"], "dataset {tmp}/nope.hdf5 does not exist"),
    ("mdd-train", ["maze2d-umaze", "--schedule", "0x31"], "schedule jump 0 is below 1"),
    ("mdd-eval", ["{tmp}/norun"], "no checkpoint at {tmp}/norun"),
    ("mdd-sweep", ["nodomain"], "unknown domain 'nodomain'"),
    ("mdd-report", ["tables", "--ledger", "{tmp}/nope.jsonl", "--out", "{tmp}/rep"], "no results ledger at {tmp}/nope"),
])
def test_console_scripts_are_installed_and_exit_2_on_bad_input(tmp_path, script, args, words):
    """The entry points pip installed beside this Python, run as a user runs them."""
    path = Path(sys.executable).parent / script
    assert path.is_file(), f"{script} is not installed beside {sys.executable}"
    proc = subprocess.run([str(path), *(a.format(tmp=tmp_path) for a in args)], capture_output=True, text=True,
                          cwd=tmp_path, timeout=300)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr[-2000:]
    assert lines[0].startswith(f"{script}: error: ") and words.format(tmp=tmp_path) in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing half-written


def test_generating_a_dataset_of_size_0_is_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MDD_DATA_DIR", str(tmp_path))
    assert "dataset size 0 must be >= 1" in one_line_error(capsys, data_main(["generate", "maze2d-umaze", "--size", "0"]))
    assert not (tmp_path / "datasets").exists()


def test_a_generated_dataset_of_another_size_or_seed_lies_where_training_looks(capsys, tmp_path, monkeypatch):
    """`mdd-data generate TASK --size N --seed S` writes the file a profile with data.size N and data.seed S
    loads, not the default size's (which a default run would then take, wrong size and all)."""
    from mdd.cli import resolve_dataset
    from mdd.tasks import get_task

    monkeypatch.setenv("MDD_DATA_DIR", str(tmp_path))
    assert data_main(["generate", "maze2d-umaze", "--steps", "3000", "--seed", "1", "--quiet"]) == 0
    made = sorted(p.name for p in (tmp_path / "datasets").glob("*.hdf5"))
    assert made == ["maze2d-umaze-3000-s1.hdf5"]
    capsys.readouterr()
    ds, path = resolve_dataset(get_task("maze2d-umaze"), None, 3000, seed=1, progress=False)
    assert path.endswith("maze2d-umaze-3000-s1.hdf5") and len(ds) == 3000 and ds.meta["seed"] == 1
    assert "generating" not in capsys.readouterr().err  # found, not made again


@pytest.mark.slow
def test_a_stale_generated_dataset_is_regenerated(capsys, tmp_path, monkeypatch):
    import h5py

    from mdd.cli import resolve_dataset
    from mdd.tasks import get_task

    monkeypatch.setenv("MDD_DATA_DIR", str(tmp_path))
    task = get_task("maze2d-umaze")
    _, path = resolve_dataset(task, None, 3000, progress=False)
    with h5py.File(path, "r+") as f:
        f.attrs["generator_version"] = "0"  # as if made before the generator changed
    ds, _ = resolve_dataset(task, None, 3000, progress=False)
    assert ds.meta["generator_version"] == task.generator_version
    assert "generator version 0 is not the current" in capsys.readouterr().err
    with h5py.File(path, "r+") as f:  # no generator version: someone's own file, kept as it is
        del f.attrs["generator_version"]
        f.attrs["marker"] = "mine"
    ds, _ = resolve_dataset(task, None, 3000, progress=False)
    assert ds.meta["marker"] == "mine"


def test_a_state_view_the_task_lacks_is_refused_before_any_data_is_made(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MDD_DATA_DIR", str(tmp_path / "data"))
    err = one_line_error(capsys, train_main(["kitchen-partial", "--profile", "smoke", "--set", "data.state=velocities",
                                             "--no-mlflow", "--quiet"]))
    assert "task kitchen-partial has no state view 'velocities': use one of positions, full" in err
    assert not (tmp_path / "data" / "datasets").exists()


def _parsers(main):
    """Every argparse parser behind a console script (its subcommands' too)."""
    import argparse

    grabbed = []

    class Stop(Exception):
        pass

    def grab(self, argv=None, namespace=None):
        grabbed.append(self)
        raise Stop

    orig = argparse.ArgumentParser.parse_args
    argparse.ArgumentParser.parse_args = grab
    try:
        main([])
    except Stop:
        pass
    finally:
        argparse.ArgumentParser.parse_args = orig
    out = list(grabbed)
    for action in grabbed[0]._actions:
        if isinstance(action, argparse._SubParsersAction):
            out += list(action.choices.values())
    return out


@pytest.mark.parametrize("name", ["data_main", "train_main", "eval_main", "sweep_main", "report_main"])
def test_every_option_has_help_and_every_command_a_version(name, capsys):
    import mdd.cli as cli
    from mdd.config import PROFILES

    main = getattr(cli, name)
    for parser in _parsers(main):
        undocumented = [a.dest for a in parser._actions if not a.help]
        assert not [d for d in undocumented if d != "command"], (parser.prog, undocumented)
        for action in parser._actions:
            if "--profile" in action.option_strings:
                assert list(action.choices) == list(PROFILES)  # quick included: from the registry
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out.startswith("mdd 0.1.0 (")


def test_data_tasks_lists_domain_horizon_stride_span_and_size(capsys):
    from mdd.tasks import task_names

    assert data_main(["tasks"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split()[:3] == ["task", "domain", "H"] and len(lines) == 1 + len(task_names())
    umaze = next(line.split() for line in lines if line.startswith("maze2d-umaze "))
    assert umaze[:5] == ["maze2d-umaze", "maze2d", "32", "15", "800"] and umaze[5] == "1,000,000"
