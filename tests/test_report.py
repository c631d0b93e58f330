import csv
import json
from pathlib import Path

import pytest

from mdd import tracking
from mdd.cli import report_main
from mdd.report import tables
from mdd.schedule import Schedule

from test_cli import one_line_error


def _scores(mean, episodes, spread=3.0):
    """Per-episode scores with the given mean: mean -/+ spread, alternating."""
    return [mean + (spread if i % 2 else -spread) for i in range(episodes)]


def _se(scores):
    import numpy as np

    return float(np.std(scores, ddof=1) / np.sqrt(len(scores)))


def _log_run(tmp_path, task, schedule, mean, episodes, steps=100, profile="cpu", generator="mdd.tasks.x",
             method="mdd", planned=None, tags=None):
    """A training run as mdd-train + mdd-eval leave it in the store; returns its ledger id (run@step)."""
    from mdd.config import resolve
    from mdd.tasks import get_task

    planned = planned or steps
    cfg = resolve(profile, get_task(task).overrides_for(profile))
    params = {**cfg.flat(), "train.steps": planned, "bc.steps": planned}  # as mdd-train logs them
    with tracking.run(f"mdd/{task}", params=params,
                      tags={"mdd.task": task, "mdd.schedule": schedule, "mdd.profile": profile,
                            "mdd.dataset_generator": generator, "mdd.method": method,
                            "mdd.commit": "0123456789ab", "mdd.recipe": "2", "mdd.precision": "fp32",
                            **(tags or {})}) as run:
        pass
    scores = _scores(mean, episodes)
    path = tmp_path / f"{run.run_id}" / "eval.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"normalized": scores, "step": steps, "seed": 0, "seconds": 1.0}))
    tracking.log_to_run(run.run_id, {"eval/normalized_mean": mean, "eval/normalized_se": _se(scores),
                                     "eval/episodes": episodes}, step=steps, artifacts=[str(path)])
    return f"{run.run_id}@{steps}"


@pytest.fixture()
def store(tmp_path, monkeypatch):
    uri = f"sqlite:///{tmp_path / 'fixture.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    ids = {
        "umaze-dv": _log_run(tmp_path, "maze2d-umaze", "15x31", 90.0, 20),
        "medium-dv": _log_run(tmp_path, "maze2d-medium", "15x31", 70.0, 10),
        "medium-dv-2": _log_run(tmp_path, "maze2d-medium", "15x31", 80.0, 30),
        "umaze-17": _log_run(tmp_path, "maze2d-umaze", "17x31", 85.5, 20),
        "kp-mdd": _log_run(tmp_path, "kitchen-partial", "4x10,6x21", 50.0, 4),
        "partial-step": _log_run(tmp_path, "maze2d-large", "15x31", 99.0, 6, steps=50),
        "umaze-bc": _log_run(tmp_path, "maze2d-umaze", "", 88.0, 20, steps=2000, method="bc"),
    }
    # a pruned trial's task run: evaluated at step 50 of 100, must not count
    with tracking.run("mdd/maze2d-large", params={"train.steps": 100},
                      tags={"mdd.task": "maze2d-large", "mdd.schedule": "15x31", "mdd.profile": "cpu",
                            "mdd.dataset_generator": "mdd.tasks.x"}) as run:
        pass
    tracking.log_to_run(run.run_id, {"eval/normalized_mean": 1.0, "eval/episodes": 5}, step=50)
    # a learning curve: one run evaluated at 50 and at 100 of its 100 steps
    curve = _log_run(tmp_path, "maze2d-umaze", "5x31", 40.0, 10, steps=50, planned=100)
    run_id = curve.split("@")[0]
    path = tmp_path / run_id / "eval-step100.json"
    path.write_text(json.dumps({"normalized": _scores(60.0, 10), "step": 100, "seed": 0, "seconds": 1.0}))
    tracking.log_to_run(run_id, {"eval/normalized_mean": 60.0, "eval/episodes": 10}, step=100)
    tracking.log_to_run(run_id, {}, step=100, artifacts=[str(path)], artifact_dir="evals")
    ids["umaze-5-final"] = f"{run_id}@100"
    return uri, ids


def _row(table, method, source="measured", note_has=""):
    rows = [r for r in table.rows if r.method == method and r.source == source and note_has in r.note]
    assert len(rows) == 1, [(r.method, r.note) for r in table.rows]
    return rows[0]


# Typed from the paper's LaTeX (shared/paper/mixed-density-diffuser.tex, Tables 1 and 2), not read from
# the CSV the tables are built from: a wrong transcription in mdd/report/data fails here.
PAPER_TABLE1 = {
    # kitchen mixed, partial, avg | antmaze L-diverse, L-play, M-diverse, M-play, avg | maze2d L, M, umaze, avg
    "BC": ("47.5", "33.8", "40.7", "0.0", "0.0", "0.0", "0.0", "0.0", "5", "30.3", "3.8", "13.0"),
    "DQL": ("62.6", "60.5", "61.6", "56.6", "46.4", "78.6", "76.6", "64.6", None, None, None, None),
    "HD": ("71.7", "73.3", "72.5", "83.6", None, "88.7", None, None, "128.4", "135.6", "155.8", "139.9"),
    "DV": ("73.6", "94.0", "83.8", "80.0", "76.4", "87.4", "89.0", "83.2", "203.6", "150.7", "136.6", "163.6"),
    "MDD": ("75.0", "99.7", "87.4", "80.7", "77.3", "87.3", "88.7", "83.5", "206.1", "154.5", "138.3", "166.3"),
}
PAPER_TABLE2 = {
    ("kitchen", "DV-5"): ("74.7", "99.4", "87.05"), ("kitchen", "DV-6"): ("74.65", "98.5", "86.6"),
    ("kitchen", "MDD"): ("75.0", "99.7", "87.4"),
    # Table 2 prints MDD's Maze2D as 151.5 / 138.2 where Table 1 has 154.5 / 138.3
    ("maze2d", "DV-17"): ("125.9", "150.8", "195.3", "157.33"), ("maze2d", "DV-25"): ("130.4", "153.5", "199.5", "161.13"),
    ("maze2d", "MDD"): ("206.1", "151.5", "138.2", "166.3"),
}
TABLE1_COLUMNS = ["kitchen-mixed", "kitchen-partial", "kitchen avg", "antmaze-large-diverse", "antmaze-large-play",
                  "antmaze-medium-diverse", "antmaze-medium-play", "antmaze avg", "maze2d-large", "maze2d-medium",
                  "maze2d-umaze", "maze2d avg"]
TABLE2_COLUMNS = {"kitchen": ["kitchen-mixed", "kitchen-partial", "kitchen avg"],
                  "maze2d": ["maze2d-large", "maze2d-medium", "maze2d-umaze", "maze2d avg"]}


def test_published_rows_are_the_papers():
    t1 = tables.build_table1([])
    reported = [r.method for r in t1.rows if r.source == "reported"]
    assert reported[:3] == ["BC", "SfBC", "DQL"] and reported[-2:] == ["DV", "MDD"] and len(reported) == 12
    for method, values in PAPER_TABLE1.items():
        row = _row(t1, method, "reported")
        for column, value in zip(TABLE1_COLUMNS, values):
            cell = row.cells[column]
            assert (cell.text() if cell else None) == value, (method, column)
    t2 = tables.build_table2([])
    for (domain, method), values in PAPER_TABLE2.items():
        row = _row(t2[domain], method, "reported")
        for column, value in zip(TABLE2_COLUMNS[domain], values):
            assert row.cells[column].text() == value, (domain, method, column)


def test_measured_cells_reproduce_the_store(store):
    uri, ids = store
    ms = tables.measured_runs(uri)
    assert {m.run_id for m in ms} == set(ids.values())  # the umaze-5 run's step-50 point is not finished
    t1 = tables.build_table1(ms)
    dv = _row(t1, "DV", note_has="100 steps")
    umaze = dv.cells["maze2d-umaze"]
    se = _se(_scores(90.0, 20))
    assert (umaze.mean, umaze.se, umaze.episodes, umaze.seeds) == (90.0, pytest.approx(se), 20, 1)
    assert umaze.run_ids == [ids["umaze-dv"]] and umaze.ci is None
    medium = dv.cells["maze2d-medium"]  # two seeds pooled, weighted by episodes
    assert medium.mean == pytest.approx((70 * 10 + 80 * 30) / 40) and medium.seeds == 2 and medium.episodes == 40
    assert medium.se == pytest.approx(((_se(_scores(70, 10)) * 10) ** 2 + (_se(_scores(80, 30)) * 30) ** 2) ** 0.5 / 40)
    assert medium.ci is not None and 70.0 <= medium.ci[0] < medium.ci[1] <= 80.0  # bootstrap over the two seeds
    # missing cells stay missing: no large run finished 100 steps, so no average either
    assert dv.cells["maze2d-large"] is None and dv.cells["maze2d avg"] is None
    assert dv.cells["kitchen-partial"] is None
    md = tables.to_markdown(t1)
    assert f"90.0 ± {se:.1f} (n=20, 1 seed)" in md and tables.MISSING in md
    # BC: its own row in every group of its data and profile; planner cells at or below it are marked
    bc = _row(t1, "BC", note_has="100-step rows").cells["maze2d-umaze"]
    assert bc.mean == 88.0 and not umaze.below_bc
    assert _row(tables.build_table2(ms)["maze2d"], "DV-17", note_has="100 steps").cells["maze2d-umaze"].below_bc
    assert tables.BELOW_BC_NOTE in tables.to_markdown(tables.build_table2(ms)["maze2d"])
    # the paper's schedule is Kitchen's MDD row
    assert _row(t1, "MDD", note_has="100 steps").cells["kitchen-partial"].mean == 50.0
    # the 50-step run is its own row, never pooled with the 100-step runs
    assert _row(t1, "DV", note_has="50 steps").cells["maze2d-large"].mean == 99.0
    t2 = tables.build_table2(ms)["maze2d"]
    assert _row(t2, "DV-17", note_has="100 steps").cells["maze2d-umaze"].mean == 85.5
    # a jump with no run in a group gets no row of dashes
    assert not [r for r in t2.rows if r.method == "DV-25" and r.source == "measured" and "100 steps" in r.note]


def test_runs_of_another_variant_get_their_own_row(store, tmp_path):
    """A run with a setting changed from its profile's is not pooled with the profile's runs."""
    from mdd import tracking as tr
    from mdd.config import resolve

    params = {**resolve("cpu").flat(), "train.steps": 100, "planner.time_embedding": "dv"}
    with tr.run("mdd/maze2d-umaze", params=params, tags={"mdd.task": "maze2d-umaze", "mdd.schedule": "15x31",
                                                         "mdd.profile": "cpu", "mdd.dataset_generator": "mdd.x",
                                                         "mdd.recipe": "2", "mdd.precision": "fp32"}) as run:
        pass
    path = tmp_path / "variant" / "eval.json"
    path.parent.mkdir()
    path.write_text(json.dumps({"normalized": _scores(10.0, 4), "step": 100, "seed": 0}))
    tr.log_to_run(run.run_id, {"eval/normalized_mean": 10.0}, step=100, artifacts=[str(path)])
    ms = tables.measured_runs(store[0])
    assert {m.variant for m in ms} == {"", "planner.time_embedding=dv"}
    t1 = tables.build_table1(ms)
    assert _row(t1, "DV", note_has="100 steps, planner.time_embedding=dv").cells["maze2d-umaze"].mean == 10.0
    plain = [r for r in t1.rows if r.method == "DV" and r.note == "generated data, cpu profile, 100 steps; recipe 2; fp32"]
    assert len(plain) == 1 and plain[0].cells["maze2d-umaze"].mean == 90.0


def test_latex_bolds_the_best_and_shades_averages():
    tex = tables.to_latex(tables.build_table1([]))
    assert r"\toprule" in tex and r"\bottomrule" in tex
    assert r"\textbf{99.7}" in tex  # MDD's kitchen-partial, best of its column
    assert r"\cellcolor{gray!15}" in tex


def test_report_command_writes_tables_and_figures(store, tmp_path, capsys):
    out = tmp_path / "reports"
    assert report_main(["tables", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "**Table 1" in printed and f"90.0 ± {_se(_scores(90.0, 20)):.1f}" in printed
    names = {p.name for p in out.iterdir()}
    for stem in ("table1", "table2-kitchen", "table2-maze2d"):
        assert {f"{stem}.md", f"{stem}.tex", f"{stem}.csv"} <= names
    assert {"schedules-maze2d.png", "schedules-maze2d.pdf", "sources.json"} <= names
    assert {"scores-maze2d.png", "scores-maze2d.pdf", "scores-kitchen.png"} <= names  # from the eval.json artifacts
    assert {"learning-maze2d-umaze.png", "learning-maze2d-umaze.md", "learning-maze2d-umaze.csv"} <= names
    curve = (out / "learning-maze2d-umaze.md").read_text()
    assert "| 5x31, cpu profile, generated data, 1 run of 100 steps evaluated at 50/100, recipe 2, fp32 | 50 | 40.0" in curve
    assert "| 100 | 60.0" in curve
    assert "| BC, cpu profile, generated data, recipe 2 | — | 88.0" in curve
    assert "| 15x31, cpu profile, generated data, 1 run of 100 steps evaluated at 100, recipe 2, fp32 | 100 | 90.0" in curve  # a point
    assert "17x31" not in curve  # other schedules' single finished runs are table cells only
    assert not [n for n in names if n.startswith(".partial")]
    sources = json.loads((out / "sources.json").read_text())
    assert store[1]["umaze-dv"] in sources["runs"]
    rows = list(csv.DictReader(open(out / "table1.csv")))
    dv = next(r for r in rows if r["method"] == "DV" and "100 steps" in r["note"])
    assert float(dv["maze2d-umaze"]) == 90.0 and dv["maze2d-umaze run_ids"] == store[1]["umaze-dv"]


def test_a_domains_score_figure_shows_the_dv_group_that_covers_the_most_tasks(tmp_path, monkeypatch):
    """Not the first DV row's: an older recipe measured on one maze must not hide the newer rows on two."""
    from mdd.report import build, figures

    def rec(run, task, mean, recipe, schedule="15x31"):
        return {**_record(run, mean, recipe=recipe, schedule=schedule), "task": task}

    records = [rec("old", "maze2d-medium", 40.0, 2),
               *(rec(f"{t}-{s}", t, m, 3, schedule=s) for t in ("maze2d-umaze", "maze2d-large")
                 for s, m in (("15x31", 50.0), ("5x10,20x21", 60.0)))]
    # a variant measured on one schedule only, which sorts after the plain group
    records.append({**rec("offset", "maze2d-umaze", 90.0, 3, schedule="22x31"), "variant": "planner.time_embedding=offset"})
    for r in records:
        r["id"] = f"{r['id'].split('@')[0]}-{r['task']}@100"
    ms = tables.measurements(records)
    titles, shown = [], []
    monkeypatch.setattr(figures, "score_intervals", lambda scores, path, title, **kw: titles.append((title, sorted(scores))) or [])
    monkeypatch.setattr(figures, "schedule_diagram", lambda schedules, *a, **kw: shown.append(dict(schedules)) or [])
    build._figures(ms, tables.build_table1(ms), tables.build_table2(ms), tmp_path, [])
    title, rows = next(t for t in titles if t[0].startswith("maze2d"))
    assert "maze2d-large" in title and "maze2d-umaze" in title and "maze2d-medium" not in title
    # the rows' shared settings go to the title, each label keeps what sets it apart
    assert any(r.startswith("MDD") for r in rows) and "recipe 3" in title and not any("offset" in r for r in rows)
    # the schedule figure's "best measured" is that of the score figure's DV group, not the variant's
    assert {"DV": "15x31", "best measured": "5x10,20x21"} in shown


def test_a_domains_score_figure_keeps_to_the_tasks_its_whole_group_has(tmp_path, monkeypatch):
    """DV measured on a second task before MDD is: the figure shows both on the task they share, not
    DV alone on two."""
    from mdd.report import build, figures

    def rec(run, task, schedule, mean):
        return {**_record(run, mean, recipe=3, schedule=schedule), "task": task, "id": f"{run}-{task}@100"}

    records = [rec("dv", "maze2d-umaze", "15x31", 50.0), rec("dv", "maze2d-large", "15x31", 40.0),
               rec("mdd", "maze2d-umaze", "5x10,20x21", 60.0)]
    ms = tables.measurements(records)
    titles = []
    monkeypatch.setattr(figures, "score_intervals", lambda scores, path, title, **kw: titles.append((title, sorted(scores))) or [])
    monkeypatch.setattr(figures, "schedule_diagram", lambda *a, **kw: [])
    build._figures(ms, tables.build_table1(ms), tables.build_table2(ms), tmp_path, [])
    title, rows = next(t for t in titles if t[0].startswith("maze2d"))
    assert "maze2d-umaze" in title and "maze2d-large" not in title
    assert any(r.startswith("MDD") for r in rows) and any(r.startswith("DV") for r in rows)


def test_a_score_figure_labels_bc_with_the_steps_bc_trained_not_the_planners(tmp_path, monkeypatch):
    """BC is the floor of the 100-step planner rows, but trained 20000 steps itself: its bar says so."""
    from mdd.report import build, figures

    def rec(run, method, schedule, steps):
        return {**_record(run, 50.0, recipe=3, schedule=schedule), "method": method, "id": f"{run}@{steps}",
                "steps": steps, "planned_steps": steps}

    records = [rec("dv", "mdd", "15x31", 100), rec("mdd", "mdd", "5x10,20x21", 100), rec("bc", "bc", "", 20000)]
    ms = tables.measurements(records)
    drawn = []
    monkeypatch.setattr(figures, "score_intervals", lambda scores, path, title, **kw: drawn.append(sorted(scores)) or [])
    monkeypatch.setattr(figures, "schedule_diagram", lambda *a, **kw: [])
    build._figures(ms, tables.build_table1(ms), tables.build_table2(ms), tmp_path, [])
    assert ["BC (20000 steps)", "DV (100 steps)", "MDD (100 steps)"] in drawn


def test_the_schedule_figure_falls_back_to_another_groups_best_where_the_dv_groups_has_none(tmp_path, monkeypatch):
    from mdd.report import build, figures

    def rec(run, task, schedule, steps):
        return {**_record(run, 50.0, recipe=3, schedule=schedule), "task": task, "id": f"{run}-{task}@{steps}",
                "steps": steps, "planned_steps": steps}

    records = [rec("dv", t, "15x31", 100) for t in ("maze2d-umaze", "maze2d-large")]  # the score figure's DV group
    records += [rec("dv", "maze2d-umaze", "15x31", 50), rec("mdd", "maze2d-umaze", "5x10,20x21", 50)]
    ms = tables.measurements(records)
    shown = []
    monkeypatch.setattr(figures, "score_intervals", lambda *a, **kw: [])
    monkeypatch.setattr(figures, "schedule_diagram", lambda schedules, *a, **kw: shown.append(dict(schedules)) or [])
    build._figures(ms, tables.build_table1(ms), tables.build_table2(ms), tmp_path, [])
    assert {"DV": "15x31", "best measured": "5x10,20x21"} in shown


@pytest.fixture
def drawn(monkeypatch):
    """The figures the code under test saves, kept open for the test to read what they plot."""
    from mdd import plots
    from mdd.report import figures

    figs = []

    def keep(fig, path, formats=(".png", ".pdf")):
        figs.append(fig)
        return [Path(str(path) + ".png")]

    monkeypatch.setattr(plots, "save", keep)
    monkeypatch.setattr(figures, "save", keep)
    yield figs
    plots.plt.close("all")


def test_score_figure_with_bootstrap_intervals(tmp_path, drawn):
    from mdd.report.figures import score_intervals

    score_intervals({"DV": {"a": [1.0, 2.0, 3.0], "b": [2.0, 2.0, 4.0]},
                     "MDD": {"a": [3.0, 3.0, 3.0], "b": [1.0, 5.0]}}, tmp_path / "s", "test", reps=50)
    (fig,) = drawn
    mean_ax, iqm_ax = fig.axes
    assert [t.get_text() for t in mean_ax.get_yticklabels()] == ["DV", "MDD"]
    # DV: 6 episodes; MDD: 2 per task (its smallest task's); the IQM of 1,2,2,2,3,4 is 2.25, of 1,3,3,5 is 3
    for ax, expected in ((mean_ax, [14 / 6, 3.0]), (iqm_ax, [2.25, 3.0])):
        points = [line.get_xdata()[0] for line in ax.lines]
        assert points == pytest.approx(expected)
        for bar, x in zip(ax.patches, points):  # each interval holds its point estimate
            assert bar.get_x() - 1e-9 <= x <= bar.get_x() + bar.get_width() + 1e-9


def test_schedule_figure_draws_each_schedules_offsets_and_jumps(tmp_path, drawn):
    from mdd.plots import schedule_diagram

    schedules = {"DV": Schedule.parse("15x31"), "MDD": Schedule.parse("5x10,20x21")}
    schedule_diagram(schedules, tmp_path / "s")
    (fig,) = drawn
    top, bottom = fig.axes
    for row, (points, s) in enumerate(zip(top.collections, schedules.values())):
        xy = points.get_offsets()
        assert list(xy[:, 0]) == list(s.offsets) and set(xy[:, 1]) == {row}
    assert [list(line.get_ydata()) for line in bottom.lines] == [list(s.jumps) for s in schedules.values()]


def test_sweep_figures_from_an_optuna_study(tmp_path, drawn):
    import optuna

    from mdd.report.figures import sweep_figures

    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.RandomSampler(seed=0))
    study.optimize(lambda t: t.suggest_float("x", 0, 1) + t.suggest_int("k", 1, 5), n_trials=6)
    names = {p.name for p in sweep_figures(study, tmp_path / "sweep")}
    assert names == {"sweep-history.png", "sweep-importances.png"}
    history = drawn[0].axes[0]
    plotted = [list(c.get_offsets()[:, 1]) for c in history.collections]
    assert [t.value for t in study.trials] in plotted  # every trial's objective, in order


def test_learning_figure_plots_each_series_points_and_bc(tmp_path, drawn):
    from mdd.report import figures, learning

    def rec(run, steps, mean, seed, method="mdd"):
        r = _record(run, mean)
        r.update(id=f"{run}@{steps}", steps=steps, planned_steps=5000, seed=seed, method=method)
        return r

    ms = tables.measurements([rec("b", 2000, 20.0, 1), rec("b", 5000, 30.0, 1), rec("c", 2000, 24.0, 2),
                              rec("c", 5000, 34.0, 2), rec("bc", 5000, 41.0, 0, "bc")], finished_only=False)
    figures.learning_figure(learning.curves(ms)["maze2d-umaze"], tmp_path / "l")
    (fig,) = drawn
    ax = fig.axes[0]
    series = [line for line in ax.lines if line.get_marker() == "o"]
    # each record's episodes score mean and mean + 2: b and c pooled are 23 at 2000 and 33 at 5000
    assert [(list(line.get_xdata()), list(line.get_ydata())) for line in series] == [([2000, 5000], [23.0, 33.0])]
    assert [line.get_ydata()[0] for line in ax.lines if line.get_linestyle() == "--"] == [42.0]


def test_bad_input_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'absent.db'}")
    assert "no MLflow store" in one_line_error(capsys, report_main(["tables", "--out", str(tmp_path / "r")]))
    assert not (tmp_path / "r").exists()
    empty = tmp_path / "empty.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{empty}")
    tracking.experiment_id("nothing-here")
    assert "holds no evaluated runs" in one_line_error(capsys, report_main(["tables", "--out", str(tmp_path / "r")]))
    assert "unknown domain 'maze3d'" in one_line_error(capsys, report_main(["ablations", "--domain", "maze3d"]))


def test_ablations_dry_run_lists_what_the_tables_lack(store, capsys, monkeypatch):
    from mdd import accel, provenance

    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: False)  # "auto" computes in fp32, as the fixture did

    base = ["ablations", "--domain", "maze2d", "--profile", "cpu", "--dry-run", "--set", "train.steps=100"]
    monkeypatch.setattr(provenance, "RECIPE", 2)  # the fixture's runs are of recipe 2
    assert report_main([*base, "--episodes", "20"]) == 0
    out = capsys.readouterr().out
    assert "missing: maze2d-umaze 25x31 seed 0 (cpu)" in out and "missing: maze2d-large 17x31 seed 0 (cpu)" in out
    assert "missing: maze2d-umaze 17x31" not in out and "missing: maze2d-umaze 15x31" not in out
    assert "missing: maze2d-umaze bc" not in out  # BC only when asked for
    # another seed, more episodes than measured, or another budget: missing
    assert report_main([*base, "--episodes", "20", "--seeds", "2", "--bc"]) == 0
    out = capsys.readouterr().out
    assert "missing: maze2d-umaze 15x31 seed 1 (cpu)" in out and "missing: maze2d-umaze 15x31 seed 0" not in out
    assert "missing: maze2d-umaze bc seed 0 (cpu)" in out  # the fixture's BC ran 2000 steps, not the profile's
    # seeds 1 and 2 only (fresh seeds beside a sweep's seed 0): seed 0's measured run is not asked for
    assert report_main([*base, "--episodes", "20", "--seeds", "2", "--first-seed", "1", "--only", "15x31"]) == 0
    out = capsys.readouterr().out
    assert "missing: maze2d-umaze 15x31 seed 1 (cpu)" in out and "missing: maze2d-umaze 15x31 seed 2 (cpu)" in out
    assert "seed 0" not in out and "seed 3" not in out
    assert report_main([*base, "--episodes", "30", "--only", "15x31"]) == 0
    out = capsys.readouterr().out
    assert "missing: maze2d-umaze 15x31 seed 0 (cpu)" in out and "17x31" not in out and "25x31" not in out
    assert report_main([*base, "--episodes", "20", "--set", "planner.time_embedding=offset"]) == 0
    assert "missing: maze2d-umaze 15x31 seed 0 (cpu)" in capsys.readouterr().out  # another variant
    monkeypatch.setattr(provenance, "RECIPE", 3)  # today's code: every run of recipe 2 is run again
    assert report_main([*base, "--episodes", "20"]) == 0
    assert "missing: maze2d-umaze 15x31 seed 0 (cpu)" in capsys.readouterr().out


def test_ablations_refuses_bad_requests_in_one_line(capsys):
    from test_cli import one_line_error

    base = ["ablations", "--domain", "maze2d", "--dry-run"]
    assert "--tasks 'kitchen-mixed'" in one_line_error(capsys, report_main([*base, "--tasks", "kitchen-mixed"]))
    assert "not among the table's schedules" in one_line_error(capsys, report_main([*base, "--only", "9x31"]))
    assert "at least 1" in one_line_error(capsys, report_main([*base, "--seeds", "0"]))
    assert "--first-seed -1" in one_line_error(capsys, report_main([*base, "--first-seed", "-1"]))
    assert "9x99" in one_line_error(capsys, report_main([*base, "--schedule", "9x99"]))


def test_artifacts_live_beside_the_local_store(store, tmp_path):
    from mlflow.tracking import MlflowClient

    uri, ids = store
    run = MlflowClient(uri).get_run(ids["umaze-dv"].split("@")[0])
    assert run.info.artifact_uri.startswith((tmp_path / "mlartifacts").as_uri())
    assert list((tmp_path / "mlartifacts").rglob("eval.json"))


@pytest.mark.slow
def test_ablations_runs_what_is_missing_then_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'abl.db'}")
    args = ["ablations", "--domain", "kitchen", "--profile", "smoke", "--episodes", "1", "--out", str(tmp_path / "runs")]
    assert report_main(args) == 0
    out = capsys.readouterr().out
    for schedule in ("5x31", "6x31", "4x31", "4x10,6x21"):
        for task in ("kitchen-partial", "kitchen-mixed"):
            assert f"{task} {schedule} seed 0: normalized" in out
    # one folder per setting (its config hash) under each task and schedule
    assert len(list((tmp_path / "runs" / "kitchen-mixed" / "4x10_6x21").glob("*/seed0/checkpoint.pt"))) == 1
    assert report_main(args) == 0
    assert "the tables have every run asked for" in capsys.readouterr().out
    t2 = tables.build_table2(tables.measured_runs(f"sqlite:///{tmp_path / 'abl.db'}"))["kitchen"]
    assert _row(t2, "DV-5", note_has="smoke").cells["kitchen avg"] is not None


def test_ledger_round_trip_rebuilds_the_same_report(store, tmp_path, capsys):
    """export copies every evaluated step once; tables --ledger prints what the store gives."""
    from mdd.report import ledger

    path = tmp_path / "runs.jsonl"
    assert report_main(["export", "--ledger", str(path)]) == 0
    assert "new records" in capsys.readouterr().out
    records = ledger.read(path)
    assert {r["id"] for r in records} >= set(store[1].values())
    curve = [r for r in records if r["schedule"] == "5x31"]
    assert sorted(r["steps"] for r in curve) == [50, 100] and all(r["planned_steps"] == 100 for r in curve)
    assert report_main(["export", "--ledger", str(path)]) == 0
    assert "0 new records" in capsys.readouterr().out and len(ledger.read(path)) == len(records)
    assert report_main(["tables", "--out", str(tmp_path / "a"), "--no-figures"]) == 0
    from_store = capsys.readouterr().out.split("wrote")[0]
    assert report_main(["tables", "--ledger", str(path), "--out", str(tmp_path / "b"), "--no-figures"]) == 0
    assert capsys.readouterr().out.split("wrote")[0] == from_store
    assert json.loads((tmp_path / "b" / "sources.json").read_text())["ledger"] == str(path)


def test_malformed_ledger_is_one_line(tmp_path, capsys):
    bad = tmp_path / "runs.jsonl"
    bad.write_text('{"id": "x"}\n')
    assert "runs.jsonl:1: ledger record lacks task" in one_line_error(
        capsys, report_main(["tables", "--ledger", str(bad), "--out", str(tmp_path / "r")]))
    bad.write_text("not json\n")
    assert "runs.jsonl:1: not a JSON record" in one_line_error(
        capsys, report_main(["tables", "--ledger", str(bad), "--out", str(tmp_path / "r")]))
    assert "no results ledger" in one_line_error(
        capsys, report_main(["tables", "--ledger", str(tmp_path / "none.jsonl"), "--out", str(tmp_path / "r")]))
    assert not (tmp_path / "r").exists()


def test_committed_tables_are_what_the_committed_ledger_gives(tmp_path):
    """reports/ is rebuilt from reports/runs.jsonl; a stale committed table fails here."""
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "reports"
    sweeps = [a for p in sorted(root.glob("sweep-*.json")) for a in ("--sweep", str(p))]
    assert report_main(["tables", "--ledger", str(root / "runs.jsonl"), "--out", str(tmp_path), "--no-figures",
                        *sweeps]) == 0
    names = ["table1.md"] + [p.name for p in root.glob("table2-*.md")] + [p.name for p in root.glob("learning-*.md")]
    for name in names + [p.name for p in root.glob("sweep-*.md")]:
        assert (tmp_path / name).read_text() == (root / name).read_text(), name


def test_a_later_change_to_a_profile_never_regroups_the_ledger(tmp_path, monkeypatch):
    """Each record keeps the variant it was written with: with the cpu profile's candidates and
    token positions changed, the committed ledger gives the same tables; a new record's variant
    is taken against the profile as it is when it is written."""
    from pathlib import Path

    from mdd import config
    from mdd.report import ledger, tables

    root = Path(__file__).resolve().parent.parent / "reports"
    records = ledger.read(root / "runs.jsonl")
    assert all("variant" in r for r in records)
    monkeypatch.setitem(config.PROFILES, "cpu", {**config.PROFILES["cpu"], "plan.candidates": 64,
                                                 "planner.time_embedding": "offset"})
    assert [tables.variant(r) for r in records] == [r["variant"] for r in records]
    assert report_main(["tables", "--ledger", str(root / "runs.jsonl"), "--out", str(tmp_path), "--no-figures"]) == 0
    assert (tmp_path / "table1.md").read_text() == (root / "table1.md").read_text()
    cfg = config.resolve("cpu").to_dict()
    new = ledger._record(run_id="r", task="maze2d-umaze", method="mdd", schedule="15x31", profile="cpu", config=cfg,
                         steps=10, dataset="d.hdf5", generator="mdd.tasks.maze2d", generator_version="1",
                         dataset_steps=10, commit="c", normalized=[1.0], eval_seed=0, train_seconds=1.0,
                         eval_seconds=1.0, machine="m", recipe=2, eval_recipe=3)
    assert new["variant"] == "" and new["eval_recipe"] == 3  # the profile as it is now
    plain = next(r for r in records if r["method"] == "mdd" and r["profile"] == "cpu" and r["variant"] == "")
    legacy = {k: v for k, v in plain.items() if k != "variant"}  # a record from before the field regroups
    assert "plan.candidates=16" in tables.variant(legacy)


def _record(run, mean, recipe=2, commit="0123456789ab", dataset="maze2d-umaze.hdf5", version="1", schedule="15x31",
            **more):
    return {**more, "id": f"{run}@100", "task": "maze2d-umaze", "method": "mdd", "schedule": schedule, "profile": "cpu",
            "seed": 0, "steps": 100, "planned_steps": 100, "normalized": [mean, mean + 2.0], "recipe": recipe,
            "commit": commit, "dataset": dataset, "data_generator": "mdd.tasks.maze2d",
            "data_generator_version": version}


def test_a_cell_never_pools_recipes_or_datasets_and_flags_unclean_commits():
    from mdd.report import tables

    ms = tables.measurements([
        _record("a", 50.0), _record("b", 60.0),  # recipe 2, one dataset: one cell of 2 seeds
        _record("c", 90.0, recipe=None),  # recorded before recipes: its own row
        _record("d", 10.0, dataset="maze2d-umaze-20000-s0.hdf5"),  # other data: left out of the cell, said so
        _record("e", 70.0, recipe=None, commit="0123456789ab+dirty"),
        _record("f", 20.0, eval_recipe=3),  # trained at recipe 2, evaluated by recipe 3's code: its own row
        _record("g", 30.0, eval_recipe=2),  # evaluated by its own recipe: pooled with a and b
    ])
    t1 = tables.build_table1(ms)
    dv = [r for r in t1.rows if r.method == "DV" and r.source == "measured"]
    assert len(dv) == 3
    mixed = next(r for r in dv if r.note.endswith("recipe 2, evaluated at 3"))
    assert mixed.cells["maze2d-umaze"].mean == 21.0
    new = next(r for r in dv if r.note.endswith("recipe 2"))
    old = next(r for r in dv if r.note.endswith("recipe not recorded"))
    cell = new.cells["maze2d-umaze"]
    assert cell.seeds == 3 and cell.mean == pytest.approx(47.6667, abs=1e-3) and cell.left_out == 1 and cell.unclean == 0
    assert "1 on other data left out" in cell.text()
    old_cell = old.cells["maze2d-umaze"]
    assert old_cell.seeds == 2 and old_cell.unclean == 1 and "1 not from a clean commit" in old_cell.text()



def test_a_cell_never_pools_bf16_and_fp32_runs_and_a_resumed_runs_every_commit_counts():
    """Under precision "auto" one config computes in bf16 on a machine with bf16 units and in fp32
    on one without: the same settings, other numbers."""
    from mdd.report import tables

    ms = tables.measurements([
        _record("a", 50.0, precision="bf16", eval_precision="bf16"), _record("b", 60.0, precision="bf16"),
        _record("c", 90.0, precision="fp32", eval_precision="fp32"),
        _record("d", 20.0, precision="bf16", eval_precision="fp32"),
        _record("e", 30.0, precision="bf16", eval_precision="bf16", commits=["0123456789ab", "89abcdef0123+dirty"]),
        _record("f", 40.0),  # before precisions were recorded
    ])
    dv = [r for r in tables.build_table1(ms).rows if r.method == "DV" and r.source == "measured"]
    notes = sorted(r.note.rsplit("; ", 1)[-1] for r in dv)
    assert notes == ["bf16", "bf16, evaluated in fp32", "fp32", "recipe 2"]
    bf16 = next(r for r in dv if r.note.endswith("; bf16")).cells["maze2d-umaze"]
    assert bf16.seeds == 3 and bf16.unclean == 1  # e: a part of it was trained from a dirty tree
    assert next(r for r in dv if r.note.endswith("; fp32")).cells["maze2d-umaze"].mean == 91.0


def test_a_resumed_run_keeps_every_commit_and_precision_that_trained_it(tmp_path, umaze_dataset_path, monkeypatch):
    import json

    from mdd import accel, provenance
    from mdd.config import resolve
    from mdd.data import storage
    from mdd.schedule import Schedule
    from mdd.tasks import get_task
    from mdd.train import RUN_FILE, train

    task, ds = get_task("maze2d-umaze"), storage.load(umaze_dataset_path)
    cfg = resolve("smoke", {}, {"train.steps": 4, "train.precision": "fp32"})
    monkeypatch.setattr(provenance, "commit", lambda: "aaaaaaaaaaaa")
    train(task, Schedule.parse("15x31"), cfg, ds, tmp_path, progress=False, track=False, stop_after=2)
    info = json.loads((tmp_path / RUN_FILE).read_text())
    assert info["commit"] == "aaaaaaaaaaaa" and info["commits"] == ["aaaaaaaaaaaa"] and info["precision"] == "fp32"
    monkeypatch.setattr(provenance, "commit", lambda: "bbbbbbbbbbbb")
    monkeypatch.setattr(accel, "precision_name", lambda dtype: "bf16")  # resumed on a machine with bf16 units
    train(task, Schedule.parse("15x31"), cfg, ds, tmp_path, resume=True, progress=False, track=False)
    info = json.loads((tmp_path / RUN_FILE).read_text())
    assert info["commit"] == "aaaaaaaaaaaa" and info["commits"] == ["aaaaaaaaaaaa", "bbbbbbbbbbbb"]
    assert info["precision"] == "fp32+bf16"

def test_a_learning_curve_never_joins_two_runs_evaluated_at_other_steps():
    """Two 5k-step runs of one setting, one evaluated at 1k and the other at 2k and 5k: two series,
    not one curve whose 1k point is another run's (the AntMaze curve did that)."""
    from mdd.report import learning

    def rec(run, steps, mean, seed):
        r = _record(run, mean)
        r.update(id=f"{run}@{steps}", steps=steps, planned_steps=5000, seed=seed)
        return r

    ms = tables.measurements([rec("a", 1000, 10.0, 0), rec("b", 2000, 20.0, 1), rec("b", 5000, 30.0, 1),
                              rec("c", 2000, 24.0, 2), rec("c", 5000, 34.0, 2)], finished_only=False)
    curve = learning.curves(ms)["maze2d-umaze"]
    steps = sorted(tuple(sorted(s.points)) for s in curve.series)
    assert steps == [(1000,), (2000, 5000)]
    joined = next(s for s in curve.series if len(s.points) == 2)
    assert joined.points[2000].seeds == 2 and joined.points[2000].mean == 23.0  # b and c pooled: same steps
    assert "2 runs of 5000 steps evaluated at 2000/5000" in joined.label


def test_a_learning_curves_bc_level_never_pools_two_recipes():
    from mdd.report import learning

    def rec(run, steps, mean, seed, method="mdd", recipe=3):
        r = _record(run, mean)
        r.update(id=f"{run}@{steps}", steps=steps, planned_steps=5000, seed=seed, method=method, recipe=recipe)
        return r

    bc = [rec(f"bc{i}", 5000, mean, i, "bc", recipe) for i, (mean, recipe) in enumerate([(10.0, 2), (30.0, 3), (50.0, 3)])]
    ms = tables.measurements([rec("a", 1000, 10.0, 0), rec("a", 5000, 30.0, 0), *bc], finished_only=False)
    levels = learning.curves(ms)["maze2d-umaze"].bc
    by_recipe = {k.rsplit("recipe ", 1)[1]: c for k, c in levels.items()}
    assert sorted(by_recipe) == ["2", "3"]  # one BC level per recipe, none pooled over both
    assert by_recipe["2"].mean == 11.0 and by_recipe["3"].mean == 41.0 and by_recipe["3"].seeds == 2


def test_tables_from_a_store_never_overwrite_the_committed_reports_by_default(store, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "reports").mkdir()
    (tmp_path / "reports" / "table1.md").write_text("committed")
    assert report_main(["tables", "--no-figures"]) == 0
    assert (tmp_path / "reports" / "table1.md").read_text() == "committed"
    assert (tmp_path / "runs" / "report" / "table1.md").exists()
    assert "under runs/report/" in capsys.readouterr().out


def test_ablations_read_what_is_measured_from_a_ledger(tmp_path, capsys, monkeypatch):
    from mdd import accel, provenance

    monkeypatch.setattr(provenance, "RECIPE", 2)
    book = tmp_path / "runs.jsonl"
    book.write_text(json.dumps(_record("a", 50.0, schedule="17x31", precision="bf16")) + "\n")
    args = ["ablations", "--domain", "maze2d", "--ledger", str(book), "--dry-run", "--set", "train.steps=100",
            "--episodes", "2"]
    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: True)
    assert report_main(args) == 0
    out = capsys.readouterr().out
    assert "missing: maze2d-umaze 25x31 seed 0 (cpu)" in out and "missing: maze2d-umaze 17x31" not in out


def test_ablations_run_again_what_was_measured_in_another_precision(tmp_path, capsys, monkeypatch):
    """A bf16 run sits in its own table row: on a CPU where "auto" computes in fp32 (or for a record
    from before precisions were recorded) it is missing; BC computes in fp32 everywhere and counts."""
    from mdd import accel, provenance

    monkeypatch.setattr(provenance, "RECIPE", 2)
    book = tmp_path / "runs.jsonl"
    bc = {**_record("bc", 50.0, schedule="", precision="bf16"), "method": "bc", "steps": 100, "planned_steps": 100}
    book.write_text("".join(json.dumps(r) + "\n" for r in (
        _record("a", 50.0, schedule="17x31", precision="bf16"), _record("b", 50.0, schedule="25x31"), bc)))
    args = ["ablations", "--domain", "maze2d", "--ledger", str(book), "--dry-run", "--set", "train.steps=100",
            "--set", "bc.steps=100", "--episodes", "2", "--tasks", "maze2d-umaze", "--bc"]
    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: False)
    assert report_main(args) == 0
    out = capsys.readouterr().out
    assert "missing: maze2d-umaze 17x31 seed 0 (cpu)" in out and "missing: maze2d-umaze 25x31 seed 0 (cpu)" in out
    assert "missing: maze2d-umaze bc" not in out


def test_retired_records_stay_in_the_ledger_and_leave_the_tables(tmp_path, capsys):
    import json

    from mdd.report import ledger, tables
    from test_cli import one_line_error

    path = tmp_path / "runs.jsonl"
    path.write_text("".join(json.dumps(_record(r, m)) + "\n" for r, m in (("a", 50.0), ("b", 60.0), ("c", 90.0))))
    assert report_main(["retire", "c@100", "--why", "re-run at recipe 3", "--ledger", str(path)]) == 0
    assert "retired 1 record(s)" in capsys.readouterr().out
    records = ledger.read(path)
    assert [r.get("retired") for r in records] == [None, None, "re-run at recipe 3"]
    assert sorted(m.mean for m in tables.measurements(records)) == [51.0, 61.0]
    before = path.read_bytes()
    for args, words in [(["retire", "zz@1", "--why", "x"], "has no record 'zz@1'"),
                        (["retire", "a@100", "--why", " "], "needs a reason")]:
        assert words in one_line_error(capsys, report_main([*args, "--ledger", str(path)]))
    assert path.read_bytes() == before


def test_without_a_paper_schedule_mdd_is_the_best_mixed_density_schedule():
    from mdd.report import tables

    ms = tables.measurements([_record("a", 70.0, schedule="25x31"), _record("b", 60.0, schedule="5x10,20x21"),
                              _record("c", 50.0)])
    (mdd,) = [r for r in tables.build_table2(ms)["maze2d"].rows if r.method == "MDD" and r.source == "measured"]
    assert "5x10,20x21" in mdd.note  # not the higher-scoring uniform 25x31, which is DV-25's row
    only_uniform = tables.measurements([_record("a", 70.0, schedule="25x31"), _record("c", 50.0)])
    (mdd,) = [r for r in tables.build_table2(only_uniform)["maze2d"].rows if r.method == "MDD" and r.source == "measured"]
    assert "no schedule measured" in mdd.note and not any(mdd.cells.values())


def test_two_ablations_processes_share_a_request_and_never_run_one_twice(tmp_path, capsys, monkeypatch):
    """A run another process holds is left to it; one measured by another process after this one
    listed what is missing is not run again; the rest is trained, evaluated and recorded here."""
    import subprocess
    import sys
    from types import SimpleNamespace

    from mdd import accel, evaluate, provenance, train
    from mdd.data import defaults
    from mdd.report import ablations, ledger

    monkeypatch.setattr(provenance, "RECIPE", 2)
    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: False)
    book, out = tmp_path / "runs.jsonl", tmp_path / "runs"
    request = ablations.Request("maze2d", "cpu", ["maze2d-umaze"], ["15x31", "17x31", "25x31"], range(0, 1), False,
                                {"train.steps": 100}, episodes=2)
    todo = request.missing(ablations.measured(book))
    assert [r.schedule for r in todo] == ["15x31", "17x31", "25x31"]
    trained = []
    monkeypatch.setattr(defaults, "default_dataset", lambda *a, **k: (None, "generated"))
    monkeypatch.setattr(train, "train", lambda task, schedule, cfg, ds, folder, **k: trained.append(str(schedule)))
    monkeypatch.setattr(evaluate, "evaluate", lambda folder, episodes, **k: SimpleNamespace(
        normalized_mean=50.0, normalized_se=1.0, episodes=episodes, seconds=1.0, folder=folder))
    monkeypatch.setattr(ledger, "record_from_run", lambda folder, res: _record(
        folder.parent.parent.name, 50.0, schedule=folder.parent.parent.name.replace("_", ","), precision="fp32"))
    held = ablations.run_dir(out, todo[1], request.config(todo[1]))
    held.mkdir(parents=True)
    holder = subprocess.Popen([sys.executable, "-c", "import sys; from filelock import FileLock; "
                               f"lock = FileLock({str(held / ablations.LOCK_NAME)!r}); lock.acquire(); "
                               "print('held', flush=True); sys.stdin.read()"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        ledger.append(book, [_record("25x31", 50.0, schedule="25x31", precision="fp32")])  # another process finished it meanwhile
        assert ablations.run_missing(request, todo, out, book, track=False, progress=False) == (1, 1)
    finally:
        holder.communicate("")
    assert trained == ["15x31"]
    printed = capsys.readouterr().out
    assert "maze2d-umaze 17x31 seed 0: another process has it" in printed
    assert "maze2d-umaze 25x31 seed 0: measured meanwhile" in printed
    assert [r["schedule"] for r in ledger.read(book)] == ["25x31", "15x31"]
    assert [r.schedule for r in request.missing(ablations.measured(book))] == ["17x31"]  # once its holder is done


def test_an_ablations_run_of_other_settings_gets_its_own_folder(tmp_path):
    """The folder names the settings: a 10,000-step or offset request never resumes (and so never
    re-measures) the checkpoint of a 2,000-step run of the same task, schedule and seed."""
    from mdd.report import ablations, ledger

    def request(**overrides):
        return ablations.Request("maze2d", "cpu", ["maze2d-large"], ["22x31"], range(1, 2), False,
                                 {"train.steps": 2000, **overrides}, episodes=50)

    base = request()
    (run,) = base.missing([])
    folder = ablations.run_dir(tmp_path, run, base.config(run))
    assert folder.parent.name == ledger.config_hash(base.config(run).to_dict()) and folder.name == "seed1"
    assert folder.parent.parent == tmp_path / "maze2d-large" / "22x31"
    others = [request(**{"train.steps": 10000}), request(**{"planner.time_embedding": "offset"})]
    assert len({folder, *(ablations.run_dir(tmp_path, run, r.config(run)) for r in others)}) == 3
    # execution settings compute the same run: its folder, so it resumes there
    same = request(**{"train.threads": 1, "plan.num_envs": 50})
    assert ablations.run_dir(tmp_path, run, same.config(run)) == folder


def test_an_average_cell_counts_the_seeds_measured_on_every_task():
    def cell(seeds):
        return tables.Cell(50.0, 1.0, 50 * len(seeds), len(seeds), [f"r{s}" for s in seeds], seed_ids=tuple(seeds))

    row = tables.Row("DV", "measured", {"maze2d-large": cell([0, 1, 2, 3]), "maze2d-medium": cell([1, 2, 3]),
                                        "maze2d-umaze": cell([0, 1, 2])}, "")
    t = tables.Table("t", ["maze2d-large", "maze2d-medium", "maze2d-umaze", "maze2d avg"], [row])
    t.averages()
    avg = row.cells["maze2d avg"]
    assert avg.seeds == 2 and avg.seed_ids == (1, 2) and "2 seeds)" in avg.text()  # seeds 1 and 2 only


def test_ablations_on_a_users_dataset_count_only_runs_on_that_file(tmp_path, capsys, monkeypatch):
    """--dataset FILE asks for runs on that file: one on the generated data does not count, one on
    the file does, and the dry run says which data each missing run needs."""
    from mdd import accel, provenance

    monkeypatch.setattr(provenance, "RECIPE", 2)
    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: True)
    book = tmp_path / "runs.jsonl"
    generated = _record("a", 50.0, schedule="17x31", precision="bf16")
    users = {**_record("b", 50.0, schedule="25x31", precision="bf16", dataset="my-umaze.hdf5"),
             "data_generator": "user"}
    book.write_text("".join(json.dumps(r) + "\n" for r in (generated, users)))
    args = ["ablations", "--domain", "maze2d", "--tasks", "maze2d-umaze", "--ledger", str(book), "--dry-run",
            "--set", "train.steps=100", "--episodes", "2"]
    assert report_main(args) == 0
    assert "missing: maze2d-umaze 17x31" not in capsys.readouterr().out  # the generated data's run counts
    data = tmp_path / "my-umaze.hdf5"
    assert report_main([*args, "--dataset", str(data)]) == 0
    out = capsys.readouterr().out
    assert "missing: maze2d-umaze 17x31 seed 0 (cpu, on user:my-umaze.hdf5)" in out
    assert "missing: maze2d-umaze 15x31 seed 0 (cpu, on user:my-umaze.hdf5)" in out
    assert "missing: maze2d-umaze 25x31" not in out and "2 runs missing" in out
    from test_cli import one_line_error

    err = one_line_error(capsys, report_main([*args, "--dataset", "maze2d-large=x.hdf5"]))
    assert "'maze2d-large' is not one of this command's tasks" in err
