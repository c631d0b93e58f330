"""A sweep's best schedules re-measured at seeds it never trained, beside DV and the hand-picked ones."""

import json

import pytest

from mdd.cli import report_main
from mdd.report import sweeps, tables

from test_cli import one_line_error

FOUND, SECOND, HAND = "10x16,20x15", "4x20,30x11", "5x10,20x21"
TASKS = ("maze2d-large", "maze2d-medium")


def _rec(task, schedule, seed, mean, variant="", recipe=3):
    return {"id": f"{task}-{schedule}-{seed}-{variant}@2000", "task": task, "method": "mdd" if schedule else "bc",
            "schedule": schedule, "profile": "cpu", "seed": seed, "steps": 2000, "planned_steps": 2000,
            "normalized": [mean - 1.0, mean + 1.0], "recipe": recipe, "commit": "0123456789ab",
            "dataset": f"{task}.hdf5", "data_generator": "mdd.tasks.maze2d", "data_generator_version": "2",
            "precision": "bf16", "variant": variant}


def _result(**more):
    ranked = [{"rank": 1, "schedule": FOUND, "score": 70.0, "se": 2.0, "reference": "", "trial": 5, "ci": None},
              {"rank": 2, "schedule": "15x31", "score": 60.0, "se": 2.0, "reference": "DV", "trial": 0, "ci": None},
              {"rank": 3, "schedule": SECOND, "score": 55.0, "se": 2.0, "reference": "", "trial": 7, "ci": None}]
    return sweeps.SweepResult(**{"name": "mz", "domain": "maze2d", "tasks": list(TASKS), "seeds": 1, "profile": "cpu",
                                 "overrides": {"train.steps": "2000"}, "ranked": ranked,
                                 "trials": {"complete": 3, "pruned": 2}, **more})


def _records():
    recs = []
    for task in TASKS:
        recs.append(_rec(task, FOUND, 0, 99.0))  # the sweep's own seed: chose the schedule, never in the table
        for seed in (1, 2, 3):
            recs += [_rec(task, FOUND, seed, 60.0 + seed), _rec(task, "15x31", seed, 40.0 + seed),
                     _rec(task, HAND, seed, 50.0 + seed), _rec(task, "", seed, 10.0)]
        recs.append(_rec(task, "25x31", 1, 45.0))  # a DV-J stride at a fresh seed: its own row
        recs.append(_rec(task, FOUND, 1, 30.0, variant="planner.time_embedding=offset"))
    recs.append(_rec("maze2d-medium", "3x31", 1, 80.0))  # on one of the sweep's tasks only: no row
    return recs


def _row(t, method, group_has=""):
    rows = [r for r in t.rows if r.method == method and group_has in r.group]
    assert len(rows) == 1, [(r.method, r.group) for r in t.rows]
    return rows[0]


def test_a_sweeps_best_is_compared_at_seeds_it_never_trained():
    ms = tables.measurements(_records())
    t = sweeps.table(_result(), ms, top=2)
    assert t.columns == ["maze2d-large", "maze2d-medium", "maze2d avg"]
    plain = [r for r in t.rows if "offset" not in r.group]
    assert [r.method for r in plain] == [f"sweep #1 {FOUND}", "DV 15x31", f"hand-picked {HAND}", "DV-25", "BC"]
    found = _row(t, f"sweep #1 {FOUND}", "2000 steps;")
    cell = found.cells["maze2d-medium"]
    assert cell.seeds == 3 and cell.mean == pytest.approx(62.0)  # seeds 1-3; seed 0's 99 left out
    assert "in the sweep 70.0 ± 2.0 (trial 5, seed 0)" in found.note
    avg = found.cells["maze2d avg"]
    assert avg.mean == pytest.approx(62.0) and avg.ci is not None and avg.ci[0] > 60.0
    assert _row(t, "DV 15x31", "2000 steps;").cells["maze2d avg"].ci[1] < avg.ci[0]
    # the best schedule with the real time offsets: a block of its own, never pooled with the plain runs
    offset = _row(t, f"sweep #1 {FOUND}", "offset")
    assert offset.cells["maze2d-large"].mean == pytest.approx(30.0) and offset.cells["maze2d-large"].seeds == 1
    said = sweeps.verdicts(t)
    assert said[0].startswith(f"- sweep #1 {FOUND} (") and " against DV 15x31: 62.0 vs 42.0 (+20.0)" in said[0]
    assert said[0].endswith("above, outside the intervals")
    assert any("against hand-picked" in s and "above, outside the intervals" in s for s in said)
    # the offset run against the same schedule without it
    assert any(s.startswith(f"- sweep #1 {FOUND} (generated data, cpu profile, 2000 steps, planner.time_embedding=offset")
               and "30.0 vs 62.0 (-32.0); no interval" in s for s in said)
    # once per pair: the plain row is not compared back with the variant
    assert not [s for s in said if "2000 steps; recipe 3; bf16) against" in s and "offset" in s]
    # a variant block without DV is compared with the DV of the block above, which it names
    assert any("time_embedding=offset" in s.split(" against ")[0] and " against DV 15x31 (generated data" in s
               and "30.0 vs 42.0 (-12.0)" in s for s in said)


def test_a_sweep_report_is_rebuilt_from_its_snapshot(tmp_path, monkeypatch):
    """The committed report needs no study database: the snapshot it wrote gives the same table."""
    from mdd.report import build

    monkeypatch.chdir(tmp_path)
    ledger = tmp_path / "runs.jsonl"
    ledger.write_text("".join(json.dumps(r) + "\n" for r in _records()))
    snap = tmp_path / "sweep-mz.json"
    snap.write_text(sweeps.snapshot(_result()))
    out = tmp_path / "reports"
    markdown, paths = build.build(out, ledger_path=ledger, sweep_paths=[snap], with_figures=True)
    names = {p.name for p in paths}
    assert {"sweep-mz.md", "sweep-mz.csv", "sweep-mz.tex", "sweep-mz.json", "sweep-mz-schedules.png",
            "sweep-mz-scores.png"} <= names
    first = (out / "sweep-mz.md").read_text()
    assert f"sweep #1 {FOUND}" in first and "seeds 1-3" in first and "2 pruned" in first
    assert f"sweep #1 {FOUND}" in markdown
    # rebuilt with no --sweep: the snapshot in the output folder is found, and nothing changes
    build.build(out, ledger_path=ledger, with_figures=False)
    assert (out / "sweep-mz.md").read_text() == first
    assert sweeps.load(out / "sweep-mz.json") == _result()


def test_a_sweep_folder_is_read_from_its_study(tmp_path):
    import optuna

    folder = tmp_path / "sw"
    folder.mkdir()
    storage = f"sqlite:///{folder / 'study.db'}"
    study = optuna.create_study(study_name="mdd-maze2d", storage=storage, direction="maximize")
    for number, (schedule, value, ref) in enumerate([("15x31", 40.0, "DV"), (FOUND, 60.0, ""), (SECOND, 50.0, "")]):
        trial = study.ask()
        for k, v in {"schedule": schedule, "se": 1.0, "reference": ref, "scores": {}}.items():
            if v != "":
                trial.set_user_attr(k, v)
        study.tell(trial, value)
    pruned = study.ask()
    pruned.set_user_attr("schedule", "2x31")
    study.tell(pruned, state=optuna.trial.TrialState.PRUNED)
    (folder / "sweep.json").write_text(json.dumps({
        "domain": "maze2d", "study_name": "mdd-maze2d", "profile": "cpu", "seeds": 2,
        "settings": {"tasks": ["maze2d-medium", "maze2d-large"], "overrides": {"train.steps": "2000"}}}))
    result = sweeps.load(folder)
    assert result.tasks == ["maze2d-large", "maze2d-medium"] and result.seeds == 2
    assert [r["schedule"] for r in result.top(2)] == [FOUND, SECOND] and result.trials == {"complete": 3, "pruned": 1}


def test_ablations_re_measure_a_sweeps_best_at_fresh_seeds(tmp_path, capsys, monkeypatch):
    from mdd import accel, provenance

    monkeypatch.setattr(provenance, "RECIPE", 3)
    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: True)  # "auto" computes in bf16, as the records did
    snap = tmp_path / "sweep-mz.json"
    snap.write_text(sweeps.snapshot(_result()))
    ledger = tmp_path / "runs.jsonl"
    ledger.write_text("".join(json.dumps(r) + "\n" for r in _records() if r["seed"] != 3))
    base = ["ablations", "--domain", "maze2d", "--sweep", str(snap), "--ledger", str(ledger), "--dry-run",
            "--episodes", "2"]
    assert report_main([*base, "--seeds", "3", "--schedule", HAND, "--top", "1"]) == 0
    out = capsys.readouterr().out
    # seeds 1-2 are measured (2000 steps: the sweep's override); seed 3 of its best, DV's and the hand-picked
    missing = sorted(line for line in out.splitlines() if line.startswith("missing"))
    assert missing == sorted(f"missing: {t} {s} seed 3 (cpu)" for t in TASKS for s in (FOUND, "15x31", HAND))
    assert report_main([*base, "--seeds", "1", "--top", "2"]) == 0
    assert f"missing: maze2d-large {SECOND} seed 1 (cpu)" in capsys.readouterr().out
    assert "trained seed 0, which chose its best" in one_line_error(capsys, report_main([*base, "--first-seed", "0"]))
    assert "not kitchen" in one_line_error(capsys, report_main([*base[:2], "kitchen", *base[3:]]))
    assert "the sweep trained the cpu profile" in one_line_error(capsys, report_main([*base, "--profile", "quick"]))
    assert "not a sweep snapshot" in one_line_error(capsys, report_main([*base[:4], str(ledger), *base[5:]]))
    assert "holds no sweep" in one_line_error(capsys, report_main([*base[:4], str(tmp_path), *base[5:]]))


def test_a_sweeps_trial_runs_stay_out_of_the_tables(tmp_path, monkeypatch):
    """A store holding a sweep: its trials' runs (tag mdd.trial) are exported, marked, and never pooled."""
    from mdd.report import ledger

    from test_report import _log_run

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'store.db'}")
    plain = _log_run(tmp_path, "maze2d-umaze", "15x31", 50.0, 4)
    trial = _log_run(tmp_path, "maze2d-umaze", "15x31", 90.0, 4, tags={"mdd.trial": "3"})
    records = {r["id"]: r for r in ledger.from_store(f"sqlite:///{tmp_path / 'store.db'}")}
    assert records[trial]["sweep_trial"] == 3 and records[plain]["sweep_trial"] is None
    ms = tables.measurements(list(records.values()))
    assert [m.run_id for m in ms] == [plain]
    dv = next(r for r in tables.build_table1(ms).rows if r.method == "DV" and r.source == "measured")
    assert dv.cells["maze2d-umaze"].mean == pytest.approx(50.0) and dv.cells["maze2d-umaze"].seeds == 1


def test_an_average_counts_only_the_seeds_measured_on_every_task():
    recs = [r for r in _records() if not (r["schedule"] == FOUND and r["seed"] in (2, 3) and r["task"] == "maze2d-medium")]
    t = sweeps.table(_result(), tables.measurements(recs), top=1)
    found = _row(t, f"sweep #1 {FOUND}", "2000 steps;")
    assert found.cells["maze2d-large"].seeds == 3 and found.cells["maze2d-medium"].seeds == 1
    avg = found.cells["maze2d avg"]
    assert avg.seeds == 1 and avg.ci is None and "1 seed)" in avg.text()  # only seed 1 covers both tasks
    assert any("no interval (fewer than 2 seeds)" in s for s in sweeps.verdicts(t))


def test_a_variant_measured_on_no_ablation_or_mdd_schedule_adds_no_block_to_table2():
    """Table 2 holds DV-J strides and MDD's row; an offset run of a stride outside its J gets no block
    of dashes there (it is the sweep table's row)."""
    recs = [_rec(t, "15x31", 1, 40.0) for t in TASKS] + [_rec(t, "22x31", s, 30.0, variant="planner.time_embedding=offset")
                                                       for t in TASKS for s in (1, 2)]
    t2 = tables.build_table2(tables.measurements(recs))["maze2d"]
    measured = [r for r in t2.rows if r.source == "measured"]
    assert measured and not [r for r in measured if "offset" in r.note]
    assert [r.method for r in measured if r.method != "BC"] == ["DV-15", "MDD"]


def test_figure_labels_keep_only_what_sets_a_row_apart():
    plain, offset = "generated data, cpu profile, 2000 steps; recipe 3; bf16", \
        "generated data, cpu profile, 2000 steps, planner.time_embedding=offset; recipe 3; bf16"
    labels, shared = tables.row_labels([("DV 15x31", plain), (f"sweep #1 {FOUND}", offset)])
    assert labels == ["DV 15x31", f"sweep #1 {FOUND} (planner.time_embedding=offset)"]
    assert shared == "generated data, cpu profile, 2000 steps, recipe 3, bf16"
    # one group: the method alone; a label that would repeat keeps its whole note
    assert tables.row_labels([("DV", plain), ("BC", plain)]) == (["DV", "BC"], shared)
    assert tables.row_labels([("DV", plain), ("DV", plain)])[0] == [f"DV ({plain})"] * 2
