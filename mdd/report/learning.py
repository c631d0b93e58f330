"""Learning curves: normalized score against training steps, with the BC floor drawn in.

A series is the runs (training seeds) of one setting (profile, data, schedule, planned length,
variant, recipe, precision) of a task that were evaluated at the same steps (``mdd-train --eval-at``), or
part-way through (a run stopped before its planned steps); each point pools those runs at one
step, like a table cell. Runs evaluated at other steps form another series: a curve never joins
one run's early points to another run's later ones.
Beside them, DV's schedule trained to other budgets (finished runs of fewer planned steps) shows
as single points: a 2k-step run is not the 2k point of a 10k run (its learning rate has decayed).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

from mdd.report.tables import Cell, Measurement, pool
from mdd.tasks import get_task


@dataclass
class Series:
    label: str
    points: dict[int, Cell]  # steps -> pooled cell
    train_seconds: dict[int, float]  # steps -> mean training wall time to that step


@dataclass
class Curve:
    task: str
    series: list[Series] = field(default_factory=list)
    bc: dict[str, Cell] = field(default_factory=dict)  # "profile, data, recipe" -> BC's pooled cell


def _series_label(m: Measurement, runs: int, steps) -> str:
    return (f"{m.schedule}, {m.profile} profile, {m.data} data, {runs} run{'s' if runs != 1 else ''} of "
            f"{m.planned} steps evaluated at {'/'.join(map(str, steps))}" + (f", {m.variant}" if m.variant else "")
            + (f", recipe {m.recipe}" if m.recipe else "") + (f", {m.precision}" if m.precision else ""))


def _run_of(m: Measurement) -> str:
    return m.run_id.rsplit("@", 1)[0]  # a ledger id is run@step


def curves(ms: list[Measurement]) -> dict[str, Curve]:
    out: dict[str, Curve] = {}
    evaluated: dict[str, set[int]] = {}
    for m in ms:
        evaluated.setdefault(_run_of(m), set()).add(m.steps)

    def key_of(m: Measurement):
        return (m.profile, m.data, m.schedule, m.planned, m.variant, m.recipe, m.precision,
                tuple(sorted(evaluated[_run_of(m)])))

    for task in sorted({m.task for m in ms}):
        planner = [m for m in ms if m.task == task and m.method == "mdd"]
        grouped: dict[tuple, list[Measurement]] = {}
        for m in planner:
            grouped.setdefault(key_of(m), []).append(m)
        keys = sorted(grouped)
        dv = str(get_task(task).dv_schedule)
        series, budgets = [], []
        for key in keys:
            runs = grouped[key]
            steps = sorted({m.steps for m in runs})
            if len(steps) < 2 and all(m.finished for m in runs):
                if key[2] == dv:  # DV's schedule trained to this budget: a point beside its curves
                    budgets.append(key)
                continue  # otherwise a finished run evaluated once is a table cell, not a curve
            at = {s: [m for m in runs if m.steps == s] for s in steps}
            seconds = {s: sum(m.train_seconds for m in v) / len(v) for s, v in at.items()
                       if all(m.train_seconds is not None for m in v)}
            n_runs = len({_run_of(m) for m in runs})
            series.append(Series(_series_label(runs[0], n_runs, key[-1]), {s: pool(v) for s, v in at.items()}, seconds))
        if not series:
            continue
        for key in budgets:
            runs = grouped[key]
            seconds = ({runs[0].steps: sum(m.train_seconds for m in runs) / len(runs)}
                       if all(m.train_seconds is not None for m in runs) else {})
            series.append(Series(_series_label(runs[0], len({_run_of(m) for m in runs}), key[-1]),
                                 {runs[0].steps: pool(runs)}, seconds))
        curve = Curve(task, series)
        for profile, data in sorted({(m.profile, m.data) for m in planner}):
            bc = [m for m in ms if m.task == task and m.method == "bc" and m.finished
                  and m.profile == profile and m.data == data and not m.variant]
            for recipe in sorted({m.recipe for m in bc}):  # never one level pooled over code versions
                curve.bc[f"{profile} profile, {data} data, recipe {recipe or 'not recorded'}"] = pool(
                    [m for m in bc if m.recipe == recipe])
        out[task] = curve
    return out


def _spread(c: Cell) -> str:
    return f"[{c.ci[0]:.1f}, {c.ci[1]:.1f}]" if c.ci else f"± {c.se:.1f}"


def to_markdown(curve: Curve) -> str:
    lines = [f"**Learning curve: {curve.task}** (normalized score against training steps)", "",
             "| series | steps | score | episodes | seeds | training wall time (s) |", "|---|---|---|---|---|---|"]
    for s in curve.series:
        for steps, c in s.points.items():
            secs = f"{s.train_seconds[steps]:.0f}" if steps in s.train_seconds else "—"
            lines.append(f"| {s.label} | {steps} | {c.mean:.1f} {_spread(c)} | {c.episodes} | {c.seeds} | {secs} |")
    for label, c in curve.bc.items():
        lines.append(f"| BC, {label} | — | {c.mean:.1f} {_spread(c)} | {c.episodes} | {c.seeds} | — |")
    return "\n".join(lines) + "\n"


def to_csv(curve: Curve, path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "series", "steps", "mean", "se", "ci_low", "ci_high", "episodes", "seeds",
                    "train_seconds", "run_ids"])
        rows = [(s.label, steps, c, s.train_seconds.get(steps, "")) for s in curve.series for steps, c in s.points.items()]
        rows += [(f"BC, {label}", "", c, "") for label, c in curve.bc.items()]
        for label, steps, c, secs in rows:
            w.writerow([curve.task, label, steps, c.mean, c.se, *(c.ci or ("", "")), c.episodes, c.seeds, secs,
                        " ".join(c.run_ids)])
