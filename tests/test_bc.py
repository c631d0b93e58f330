"""The behaviour-cloning floor and learning-curve runs: trained, evaluated and recorded like any run."""

import json
import multiprocessing

import pytest

from mdd.cli import eval_main, train_main
from mdd.report import ledger

from test_cli import one_line_error


def test_bc_trains_evaluates_and_resumes(capsys, tmp_path, umaze_dataset_path):
    run = tmp_path / "bc"
    args = ["maze2d-umaze", "--method", "bc", "--profile", "smoke", "--dataset", str(umaze_dataset_path),
            "--out", str(run), "--quiet"]
    assert train_main(args) == 0
    assert "trained maze2d-umaze bc to step 50" in capsys.readouterr().out  # bc.steps of the smoke profile
    assert json.loads((run / "run.json").read_text())["method"] == "bc"
    assert eval_main([str(run), "--episodes", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["method"] == "bc" and len(result["normalized"]) == 2
    assert train_main(args + ["--resume"]) == 0  # finished: a no-op
    assert "to step 50" in capsys.readouterr().out
    # a BC checkpoint is not a planner's, and the reverse
    err = one_line_error(capsys, train_main(["maze2d-umaze", "--profile", "smoke", "--dataset",
                                             str(umaze_dataset_path), "--out", str(run), "--resume", "--quiet"]))
    assert "holds a bc run, not mdd" in err


def test_bc_refuses_a_schedule(capsys, tmp_path):
    err = one_line_error(capsys, train_main(["maze2d-umaze", "--method", "bc", "--schedule", "5x31",
                                             "--profile", "smoke", "--out", str(tmp_path / "r")]))
    assert "--schedule does not apply to --method bc" in err
    assert not (tmp_path / "r").exists()


def test_eval_at_records_a_learning_curve(capsys, tmp_path, umaze_dataset_path):
    run, book = tmp_path / "run", tmp_path / "runs.jsonl"
    assert train_main(["maze2d-umaze", "--profile", "smoke", "--dataset", str(umaze_dataset_path), "--out", str(run),
                       "--eval-at", "10,20", "--episodes", "2", "--ledger", str(book), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "step 10" in out and "step 20" in out
    records = ledger.read(book)
    assert [(r["steps"], r["planned_steps"], r["episodes"]) for r in records] == [(10, 20, 2), (20, 20, 2)]
    first = records[0]
    assert first["task"] == "maze2d-umaze" and first["method"] == "mdd" and first["schedule"] == "15x31"
    assert first["profile"] == "smoke" and first["seed"] == 0 and first["data_generator"].startswith("mdd.")
    assert first["config_hash"] == records[1]["config_hash"] and first["commit"]
    assert records[1]["train_seconds"] >= first["train_seconds"] > 0  # cumulative over the resumed pieces
    assert (run / "eval-step10.json").exists() and (run / "eval-step20.json").exists()
    # mdd-eval appends too; the same (run, step) is not recorded twice
    assert eval_main([str(run), "--episodes", "2", "--ledger", str(book), "--quiet"]) == 0
    assert len(ledger.read(book)) == 2


def test_a_resumed_curve_goes_by_its_checkpoint(capsys, tmp_path, umaze_dataset_path):
    """A curve trained past the profile's steps resumes with the same --eval-at: the checkpoint's
    train.steps bounds it, points already evaluated are not evaluated again, the rest are."""
    run, book = tmp_path / "run", tmp_path / "runs.jsonl"
    first = ["maze2d-umaze", "--profile", "smoke", "--dataset", str(umaze_dataset_path), "--out", str(run),
             "--episodes", "2", "--ledger", str(book), "--quiet"]
    assert train_main([*first, "--set", "train.steps=40", "--eval-at", "10"]) == 0  # stops after its last point
    capsys.readouterr()
    assert train_main([*first, "--resume", "--eval-at", "10,30,40"]) == 0  # 30 > the smoke profile's 20
    out = capsys.readouterr().out
    assert "--eval-at 10: passed by the checkpoint at step 10, not evaluated again" in out
    assert [r["steps"] for r in ledger.read(book)] == [10, 30, 40]


def test_config_hash_ignores_seed_and_threads_only():
    from mdd.config import resolve

    a, b = resolve("cpu").to_dict(), resolve("cpu", overrides={"train.seed": 3, "train.threads": 1}).to_dict()
    assert ledger.config_hash(a) == ledger.config_hash(b)
    assert ledger.config_hash(a) != ledger.config_hash(resolve("cpu", overrides={"train.steps": 5}).to_dict())


@pytest.mark.parametrize("text, words", [("0,10", "must lie in 1..train.steps"), ("a", "comma-separated")])
def test_bad_eval_at(capsys, tmp_path, text, words):
    code = train_main(["maze2d-umaze", "--profile", "smoke", "--eval-at", text, "--out", str(tmp_path / "r")])
    assert words in one_line_error(capsys, code)
    assert not (tmp_path / "r").exists()


def _touch_store(uri, queue):
    try:
        from mdd import tracking

        tracking.client(uri).search_experiments()
        queue.put("ok")
    except Exception as exc:  # reported to the parent
        queue.put(repr(exc))


@pytest.mark.slow
def test_two_processes_can_create_a_fresh_store_at_once(tmp_path):
    uri = f"sqlite:///{tmp_path / 'fresh.db'}"
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_touch_store, args=(uri, queue)) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert sorted(queue.get(timeout=5) for _ in procs) == ["ok"] * 3


def test_config_hash_is_stable_across_versions():
    """A key added to the config later, at its neutral value, leaves an old record's hash alone;
    every key added since the committed ledger's first record is registered as neutral or unhashed."""
    import json
    from pathlib import Path

    from mdd.config import Config
    from mdd.report import ledger

    first = json.loads((Path(__file__).parents[1] / "reports" / "runs.jsonl").read_text().splitlines()[0])
    old_keys = {(s, k) for s, sec in first["config"].items() for k in sec}
    added = {(s, k) for s, sec in Config().to_dict().items() for k in sec} - old_keys
    assert added and added <= set(ledger.NEUTRAL) | ledger._UNHASHED, added - set(ledger.NEUTRAL) - ledger._UNHASHED
    new = Config.from_dict(first["config"]).to_dict()  # the same setting as today's code records it
    assert ledger.config_hash(new) == ledger.config_hash(first["config"])
    changed = json.loads(json.dumps(new))
    changed["invdyn"]["updates_per_step"] = 4  # not neutral: another computation
    assert ledger.config_hash(changed) != ledger.config_hash(first["config"])
