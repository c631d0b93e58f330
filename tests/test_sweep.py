"""Sweeps on the smoke profile, restricted to maze2d-umaze to stay fast."""

import json
from pathlib import Path

import optuna
import pytest

from mdd.cli import resolve_dataset, sweep_main
from mdd.data.defaults import DatasetRef
from mdd.sweep import results
from mdd.sweep.results import ranked
from mdd.sweep.runner import SweepOptions, run_sweep
from mdd.sweep.space import space_for
from test_cli import one_line_error

SMALL = ["--profile", "smoke", "--tasks", "maze2d-umaze", "--no-mlflow"]


def options(tmp_path, trials, **kw):
    space = space_for("maze2d").with_overrides(profile="smoke", span_min=100)
    kw = {"use_ray": False, "track": False, "tasks": ["maze2d-umaze"], **kw}
    return SweepOptions(domain="maze2d", trials=trials, space=space, out=tmp_path / "sweep", **kw)


def ensure(task, root=None):
    ds, path = resolve_dataset(task, None, 4000, progress=False, root=root)
    return DatasetRef.of(task, ds, path, 4000)


def states(study):
    return [t.state.name for t in study.trials]


@pytest.mark.slow
def test_sweep_enqueues_the_reference_and_ranks_against_it(tmp_path, monkeypatch):
    from mdd.sweep import runner

    warmed = []
    monkeypatch.setattr(runner, "warm_interval", lambda scores: warmed.append(scores) or results.warm_interval(scores))
    study = run_sweep(options(tmp_path, 3), ensure, echo=lambda s: None)
    # each trial's interval computed as it finished (the ranking at the end then only looks them up)
    assert sorted(json.dumps(w, sort_keys=True) for w in warmed) == sorted(
        json.dumps(t.user_attrs["scores"], sort_keys=True) for t in study.trials if t.state.name == "COMPLETE")
    trials = study.trials
    assert trials[0].user_attrs["reference"] == "DV" and trials[0].user_attrs["schedule"] == "15x31"
    finished = results.counted_trials(study)  # a schedule proposed twice is trained once, counted once
    assert len(finished) == 3 and len({t.user_attrs["schedule"] for t in finished}) == 3
    rows = ranked(study)
    dv = next(r for r in rows if r["reference"] == "DV")
    assert dv["vs_dv"] == 0.0
    assert all("maze2d-umaze" in r["scores"] for r in rows)
    for r in rows:  # per-episode scores kept, so the ranking carries a bootstrap interval when there are 2+
        episodes = r["scores"]["maze2d-umaze"]["normalized"]
        assert len(episodes) == r["scores"]["maze2d-umaze"]["episodes"]
        assert (r["ci"] is None) == (len(episodes) < 2)
        if r["ci"]:
            assert r["ci"][0] <= r["score"] <= r["ci"][1]
    # Every trial trained in its own directory with a checkpoint per task and seed.
    for t in finished:
        assert (tmp_path / "sweep" / "trials" / f"{t.number:04d}" / "maze2d-umaze" / "seed0" / "checkpoint.pt").exists()


def test_an_interval_is_computed_once_per_set_of_scores_and_the_same_as_computed_afresh():
    import numpy as np

    scores = {"a": {"normalized": list(np.random.default_rng(1).normal(50, 10, 20))},
              "b": {"normalized": list(np.random.default_rng(2).normal(70, 10, 20))}}
    results._bootstrap.cache_clear()
    results.warm_interval(scores)
    first = results._bootstrap.cache_info()
    again = results._interval(scores)
    assert results._bootstrap.cache_info().misses == first.misses == 1
    results._bootstrap.cache_clear()
    assert results._interval(scores) == again and again[0] < 60 < again[1]
    results.warm_interval({"a": {"normalized": [float("nan")] * 3}})  # never raises; the ranking would report it
    assert results._interval({"a": {"normalized": [1.0]}}) is None


@pytest.mark.slow
def test_constraint_violations_are_recorded_and_not_trained(tmp_path):
    opts = options(tmp_path, 2)
    opts.space = opts.space.with_overrides(span_min=400, span_max=430, jump_low=2, jump_high=30)
    lines = []
    study = run_sweep(opts, ensure, echo=lines.append)
    violated = [t for t in study.trials if "constraint" in t.user_attrs]
    assert violated and all(t.state.name == "PRUNED" for t in violated)
    for t in violated:  # logged (every trial number gets a line) but never trained
        assert any(line.startswith(f"trial {t.number:>3} breaks the space's constraints") for line in lines)
        assert not (tmp_path / "sweep" / "trials" / f"{t.number:04d}").exists()
    trained = [t for t in study.trials if "constraint" not in t.user_attrs]
    assert len(trained) == 2


@pytest.mark.slow
def test_resume_marks_interrupted_trials_and_loses_no_finished_one(tmp_path):
    study = run_sweep(options(tmp_path, 2), ensure, echo=lambda s: None)
    finished_before = {t.number: t.value for t in study.trials if t.state.name == "COMPLETE"}
    # Simulate a driver killed while a trial ran: a RUNNING trial left in storage.
    meta = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    stored = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
    orphan = stored.ask()
    orphan.suggest_int("segments", 1, 3)
    orphan.set_user_attr("schedule", "2x31")
    lines = []
    resumed = run_sweep(options(tmp_path, 3, resume=True), ensure, echo=lines.append)
    assert any("interrupted" in line for line in lines)
    by_number = {t.number: t for t in resumed.trials}
    assert by_number[orphan.number].state.name == "FAIL" and by_number[orphan.number].user_attrs["interrupted"]
    for number, value in finished_before.items():  # kept, not repeated
        assert by_number[number].value == value
    counted = [t for t in resumed.trials if t.state.name in ("COMPLETE", "PRUNED") and "constraint" not in t.user_attrs]
    assert len(counted) == 3


def test_a_failing_trial_is_recorded_and_the_sweep_goes_on(tmp_path, monkeypatch):
    import mdd.sweep.runner as runner

    real = runner.run_trial
    calls = []

    def flaky(spec, reporter):
        calls.append(spec.number)
        if len(calls) == 1:
            raise RuntimeError("worker exploded")
        return real(spec, reporter)

    monkeypatch.setattr(runner, "run_trial", flaky)
    lines = []
    study = run_sweep(options(tmp_path, 2), ensure, echo=lines.append)
    failed = [t for t in study.trials if t.state.name == "FAIL"]
    assert len(failed) == 1 and "worker exploded" in failed[0].user_attrs["error"]
    assert any("FAILED" in line for line in lines)
    assert len([t for t in study.trials if t.state.name in ("COMPLETE", "PRUNED")]) == 1


@pytest.mark.parametrize("args, words", [
    (["kitchenette"], "unknown domain 'kitchenette'"),
    (["maze2d", "--jump-low", "9", "--jump-high", "3"], "jump range [9, 3] is empty"),
    (["maze2d", "--tasks", "maze2d-tiny"], "'maze2d-tiny' is not a maze2d task"),
    (["maze2d", "--space", "/nonexistent.yaml"], "does not exist"),
    (["maze2d", "--workers", "0"], "--trials, --workers and --seeds must be >= 1"),
    (["maze2d", "--seeds", "0"], "--trials, --workers and --seeds must be >= 1"),
    (["maze2d", "--trials", "0"], "--trials, --workers and --seeds must be >= 1"),
    (["maze2d", "--episodes", "0"], "--episodes 0 must be >= 1"),
    (["maze2d", "--rungs", "0"], "--rungs 0 must be >= 1"),
    (["maze2d", "--tasks", "maze2d-umaze", "--dataset", "{tmp}/nope.hdf5"], "dataset {tmp}/nope.hdf5 does not exist"),
    (["maze2d", "--tasks", "maze2d-umaze", "--dataset", "{tmp}/junk.hdf5"], "junk.hdf5"),
    (["maze2d", "--tasks", "maze2d-umaze,maze2d-large", "--dataset", "x.hdf5"], "with 2 tasks say which"),
    (["maze2d", "--dataset", "maze2d-huge=x.hdf5"], "'maze2d-huge' is not one of this command's tasks"),
    (["maze2d", "--tasks", "maze2d-umaze", "--dataset", "maze2d-umaze=a.hdf5", "--dataset", "maze2d-umaze=b.hdf5"],
     "task maze2d-umaze given twice"),
])
def test_bad_sweep_input_is_one_line_and_exit_2(capsys, tmp_path, args, words):
    domain, *rest = args
    (tmp_path / "junk.hdf5").write_text("not HDF5")
    rest = [a.format(tmp=tmp_path) for a in rest]
    code = sweep_main([domain, *SMALL, *rest, "--no-ray", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and words.format(tmp=tmp_path) in err, err
    assert not (tmp_path / "s").exists()


def test_resume_without_a_sweep_and_restart_over_one(capsys, tmp_path):
    assert sweep_main(["maze2d", *SMALL, "--no-ray", "--out", str(tmp_path / "s"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err


def test_a_sweep_directory_is_resumed_only_as_it_was_started(capsys, tmp_path):
    """A second sweep into the same directory, a resume of another domain or with other settings
    is one line and exit 2, and the study is left as it was; more trials or workers may change."""
    out = str(tmp_path / "s")
    base = ["--no-ray", "--out", out, "--trials", "1", "--episodes", "1"]
    assert sweep_main(["maze2d", *SMALL, *base]) == 0
    study_db = (tmp_path / "s" / "study.db").read_bytes()
    capsys.readouterr()
    for args, words in [
        (["maze2d", *SMALL, *base], "already holds a sweep: pass --resume"),
        (["kitchen", "--profile", "smoke", "--tasks", "kitchen-partial", "--no-mlflow", *base, "--resume"],
         "holds a maze2d sweep, not kitchen"),
        (["maze2d", *SMALL, *base, "--resume", "--set", "train.steps=30"], "these differ: overrides.train.steps unset -> 30"),
        (["maze2d", *SMALL, *base, "--resume", "--jump-high", "20"], "these differ: space.jump_high 30 -> 20"),
        (["maze2d", *SMALL, *base, "--resume", "--seeds", "2"], "these differ: seeds 1 -> 2"),
    ]:
        err = one_line_error(capsys, sweep_main(args))
        assert words in err, (args, err)
    assert (tmp_path / "s" / "study.db").read_bytes() == study_db
    assert sweep_main(["maze2d", *SMALL, *base[:-4], "--trials", "2", "--episodes", "1", "--resume"]) == 0


def test_a_trial_with_two_seeds_trains_and_scores_both(tmp_path, capsys):
    out = tmp_path / "s"
    assert sweep_main(["maze2d", *SMALL, "--no-ray", "--out", str(out), "--trials", "1", "--seeds", "2",
                       "--episodes", "2"]) == 0
    printed = capsys.readouterr().out
    assert "1 of 1 trials done" in printed and "1 trained in" in printed and "trials per hour" in printed
    meta = json.loads((out / "sweep.json").read_text())
    (trial,) = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"]).trials
    work = Path(trial.user_attrs["work_dir"]) / "maze2d-umaze"
    per_seed = [json.loads((work / f"seed{s}" / "eval.json").read_text()) for s in (0, 1)]
    assert [r["seed"] for r in per_seed] == [1000, 1001]  # each seed's episodes are its own
    score = trial.user_attrs["scores"]["maze2d-umaze"]
    assert score["episodes"] == 4 and score["normalized"] == per_seed[0]["normalized"] + per_seed[1]["normalized"]
    assert trial.value == pytest.approx(sum(score["normalized"]) / 4)
    for s in (0, 1):
        assert json.loads((work / f"seed{s}" / "run.json").read_text())["config"]["train"]["seed"] == s


@pytest.mark.slow
def test_sweep_on_local_ray_with_two_workers(tmp_path, capsys, monkeypatch):
    """The default path: local Ray started and stopped by the sweep, tracked in MLflow. Two workers
    train two trials at the same time, in two processes, and each is recorded once."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    code = sweep_main(["maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze", "--trials", "2", "--workers", "2",
                       "--span-min", "100", "--set", "train.steps=60", "--out", str(tmp_path / "s")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert out.count("trial ") >= 2 and "rank" in out and "15x31" in out
    meta = json.loads((tmp_path / "s" / "sweep.json").read_text())
    study = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
    done = [t for t in study.trials if "constraint" not in t.user_attrs]
    assert len(done) == 2 and all(t.state.name == "COMPLETE" for t in done)
    from mdd import tracking

    c = tracking.client()
    runs = c.search_runs([c.get_experiment_by_name("mdd-sweep").experiment_id], max_results=100)
    training = {}
    for t in done:
        mine = [r for r in runs if r.data.tags.get("mdd.trial") == str(t.number)]
        assert sum(r.data.tags.get("mdd.kind") == "trial" for r in mine) == 1, t.number
        (training[t.number],) = [r for r in mine if r.data.tags.get("mdd.task")]
        assert t.user_attrs["mlflow_run_id"] in {r.info.run_id for r in mine}
        assert training[t.number].data.metrics["eval/normalized_mean"] == pytest.approx(t.user_attrs["scores"]["maze2d-umaze"]["mean"])
    first, second = (training[t.number].info for t in done)
    assert first.start_time < second.end_time and second.start_time < first.end_time, "the trials ran one after the other"
    pids = {line.split(" pid ")[1].split()[0] for t in done
            for line in (Path(t.user_attrs["work_dir"]) / "attempts.log").read_text().splitlines()
            if " pid " in line}
    assert len(pids) == 2
    import ray

    assert not ray.is_initialized()


@pytest.mark.slow
@pytest.mark.parametrize("workers,seen", [(1, "repeats trial 0 ("), (2, "repeats trial 0 (running)")])
def test_a_schedule_measured_or_running_is_not_trained_again_nor_counted(tmp_path, monkeypatch, workers, seen):
    from mdd.sweep import runner

    monkeypatch.setattr(runner, "MAX_REPEATS", 4)
    opts = options(tmp_path, 3, workers=workers)
    opts.space = opts.space.with_overrides(min_segments=1, max_segments=1, jump_low=15, jump_high=15, span_min=None)
    lines = []
    study = run_sweep(opts, ensure, echo=lines.append)  # only 15x31 exists in this space
    assert [t.number for t in results.counted_trials(study)] == [0]
    repeats = [t for t in study.trials if "duplicate_of" in t.user_attrs]
    assert len(repeats) == 4 and all(t.state.name == "PRUNED" and t.user_attrs["duplicate_of"] == 0 for t in repeats)
    assert sum(seen in line and "not trained, not counted" in line for line in lines) == 4
    assert sum("the space looks exhausted, the sweep ends with 1 of 3 trials" in line for line in lines) == 1
    assert not (tmp_path / "sweep" / "trials" / "0001").exists()
    assert [r["schedule"] for r in ranked(study)] == ["15x31"]
    assert results.trial_seconds(study) == [study.trials[0].user_attrs["seconds"]]


def test_heartbeat_names_running_trials_and_their_rungs():
    import time

    import optuna

    from mdd.sweep.results import Heartbeat

    study = optuna.create_study(direction="maximize")
    trial = study.ask()
    trial.report(5.0, 0)
    lines = []
    beat = Heartbeat(lines.append, every=0.0)
    beat.tick(study, {trial.number: (trial, "15x31", time.perf_counter() - 61)})
    assert lines == ["    running: trial 0 15x31 1:01 (rung 1: 5.0)"]
    # a paired pruner's trial reports every rung episode: the line shows each rung's mean
    from mdd.sweep.trial import episode_steps

    paired = study.ask()
    for rung, scores in enumerate(({"a": [10.0, 20.0], "b": [30.0, 40.0]}, {"a": [50.0, 50.0], "b": [50.0, 50.0]})):
        for step, value in episode_steps(rung, scores).items():
            paired.report(value, step)
    lines.clear()
    Heartbeat(lines.append, every=0.0, paired=True).tick(study, {paired.number: (paired, "5x10,20x21", time.perf_counter())})
    assert lines == ["    running: trial 1 5x10,20x21 0:00 (rung 1: 25.0, rung 2: 50.0)"]


def test_rungs_flag_is_checked(capsys, tmp_path):
    from mdd.cli import sweep_main

    from test_cli import one_line_error

    err = one_line_error(capsys, sweep_main(["maze2d", "--rungs", "0", "--out", str(tmp_path / "s")]))
    assert "--rungs 0 must be >= 1" in err and not (tmp_path / "s").exists()
    space = tmp_path / "space.yaml"  # the same bound on a search space's own fidelity
    space.write_text((Path(__file__).parents[1] / "sweeps/maze2d.yaml").read_text().replace("rungs: 3", "rungs: 0"))
    err = one_line_error(capsys, sweep_main(["maze2d", "--space", str(space), "--out", str(tmp_path / "s")]))
    assert "fidelity.rungs" in err and not (tmp_path / "s").exists()


def optuna_study_of(seconds):
    study = optuna.create_study(direction="maximize")
    for s in seconds:
        trial = study.ask()
        trial.set_user_attr("seconds", s)
        study.tell(trial, 1.0)
    return study


def test_the_expected_remaining_time_comes_from_the_measured_trials():
    from mdd.sweep.results import expected_remaining

    study = optuna.create_study(direction="maximize")
    assert expected_remaining(study, 8, 2) == "    0 of 8 trials done"
    for seconds in (100.0, 300.0, 200.0):
        trial = study.ask()
        trial.set_user_attr("seconds", seconds)
        study.tell(trial, 1.0)
    repeat = study.ask()  # a schedule proposed again: not trained, neither counted nor timed
    repeat.set_user_attr("duplicate_of", 0)
    study.tell(repeat, state=optuna.trial.TrialState.PRUNED)
    legacy = study.ask()  # as a study of an older mdd holds a repeat: complete, with its own seconds
    for k, v in {"seconds": 5.0, "duplicate_of": 0}.items():
        legacy.set_user_attr(k, v)
    study.tell(legacy, 1.0)
    # 5 left on 2 workers: 3 rounds of the 200 s mean
    assert expected_remaining(study, 8, 2) == "    3 of 8 trials done; about 10 min left (200 s per trial measured, 2 workers)"
    assert expected_remaining(study, 4, 1).endswith("about 3 min left (200 s per trial measured, 1 worker)")
    assert "about 70 s left" in expected_remaining(optuna_study_of([70.0]), 2, 1)
    assert expected_remaining(study, 3, 1) == "    3 of 3 trials done"
    # a running trial has had 190 of its 200 s measured: it ends in 10 s; the trials not started queue
    # on the worker free first
    assert expected_remaining(study, 4, 2, running=[190.0]).endswith("about 10 s left (200 s per trial measured, 2 workers)")
    assert "about 3 min left" in expected_remaining(study, 5, 2, running=[190.0])  # 200 s on the idle worker
    assert "about 4 min left" in expected_remaining(study, 6, 2, running=[190.0])  # and 10 + 200 s on the other
    assert "about 7 min left" in expected_remaining(study, 7, 2, running=[190.0])  # and 200 + 200 s on the first
    assert "about 70 s left" in expected_remaining(optuna_study_of([70.0]), 3, 2, running=[65.0])


def test_a_trials_report_waits_in_the_mailbox_until_the_driver_answers():
    """Trials report through an actor that only holds their reports: the driver, which alone holds the
    study (and its storage's password), records them and answers each whether to stop."""
    import asyncio

    from mdd.sweep.workers import ReportMailbox

    async def scenario():
        box = ReportMailbox()
        first = asyncio.ensure_future(box.report_values(3, {0: 1.5}))
        second = asyncio.ensure_future(box.report_values(4, {0: -2.0}))
        taken = await box.take(timeout=5)
        assert [(n, v) for _, n, v in taken] == [(3, {0: 1.5}), (4, {0: -2.0})]
        assert not first.done() and not second.done()  # nothing answered yet: the trials wait
        box.decide(taken[1][0], True)
        box.decide(taken[0][0], False)
        assert await first is False and await second is True
        assert await box.take(timeout=0.05) == [] and box.answers == {}

    asyncio.run(scenario())


def test_the_paired_pruner_stops_a_trial_worse_episode_by_episode_not_one_within_noise(tmp_path):
    """The Wilcoxon pruner compares a trial's rung episodes with the best trial's, pair by pair
    (the same episode seeds): consistently worse stops; the same up to noise goes on, though a
    rung's mean could fall either side of a median."""
    from mdd.sweep.runner import LocalReporter, _pruner
    from mdd.sweep.workers import RayExecutor
    from mdd.sweep.space import SearchSpace
    from mdd.sweep.trial import episode_steps

    pruner = _pruner(SearchSpace(domain="maze2d", horizon=32, pruner="wilcoxon"))
    assert isinstance(pruner, optuna.pruners.WilcoxonPruner)
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(study_name="s", storage=storage, direction="maximize", pruner=pruner)
    best_scores = {"maze2d-large": [120.0, 105.0, 115.0, 80.0, -6.0], "maze2d-medium": [123.0, 108.0, 120.0, 96.0, -4.0]}
    best = study.ask()
    for step, value in episode_steps(0, best_scores).items():
        best.report(value, step)
    study.tell(best, 55.0)
    local = LocalReporter(study)
    worse, level = study.ask(), study.ask()
    local.trials = {worse.number: worse, level.number: level}
    assert local.report_values(worse.number, episode_steps(0, {k: [v - 15.0 for v in vs] for k, vs in best_scores.items()}))
    jitter = {k: [v + (0.4 if i % 2 else -0.4) for i, v in enumerate(vs)] for k, vs in best_scores.items()}
    assert not local.report_values(level.number, episode_steps(0, jitter))
    # the same answered by the driver to a report that reached it through Ray's mailbox
    other = study.ask()
    local.trials[other.number] = other
    answered = []

    class Mailbox:
        class decide:
            @staticmethod
            def remote(key, prune):
                answered.append((key, prune))

    ex = object.__new__(RayExecutor)
    ex.local_reporter, ex.reporter, ex.echo, ex.answered = local, Mailbox, print, set()
    ex._answer([(7, other.number, episode_steps(0, {k: [v - 15.0 for v in vs] for k, vs in best_scores.items()}))])
    assert answered == [(7, True)]
    assert set(episode_steps(1, best_scores)) == {100_000 + i * 10_000 + k for i in (0, 1) for k in range(5)}
