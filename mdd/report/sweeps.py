"""A sweep's best schedules beside DV's and the hand-picked ones, at training seeds it never used.

A sweep ranks schedules on the runs it trained (seeds 0..seeds-1) and the episodes it evaluated,
so its top scores are chosen on those very runs and are optimistic. The comparison table pools
only ledger runs of other seeds (``mdd-report ablations --sweep DIR`` trains them), so every row
is measured the same way: the sweep's best, DV's stride, every other schedule measured on all the
sweep's tasks at those seeds (hand-picked mixed ones, the DV-J strides) and BC's floor.

A sweep is read from its folder (``study.db`` and ``sweep.json``) or from the snapshot that
``mdd-report tables`` writes beside the tables (``sweep-<name>.json``), so a committed report
rebuilds without the study's database.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mdd.errors import MddError
from mdd.report import tables
from mdd.schedule import Schedule
from mdd.tasks import domain_tasks

SNAPSHOT_FORMAT = 1


@dataclass
class SweepResult:
    name: str  # the sweep folder's name: its tables and figures are named after it
    domain: str
    tasks: list[str]  # the tasks every trial trained on
    seeds: int  # the sweep trained seeds 0..seeds-1 of every trial
    profile: str
    overrides: dict[str, str]  # config overrides of every trial (the space's and --set)
    ranked: list[dict] = field(default_factory=list)  # mdd.sweep.results.ranked rows, best first
    trials: dict[str, int] = field(default_factory=dict)  # trial counts by state

    def top(self, n: int) -> list[dict]:
        """The ``n`` best schedules the sweep found (its reference trials, such as DV's, left out)."""
        return [r for r in self.ranked if not r.get("reference")][:n]


def load(path: Path) -> SweepResult:
    """A sweep from its folder or from a snapshot file."""
    path = Path(path)
    if path.is_file():
        try:
            data = json.loads(path.read_text())
            if data.get("format") != SNAPSHOT_FORMAT:
                raise ValueError(f"format {data.get('format')!r}, expected {SNAPSHOT_FORMAT}")
            data.pop("format")
            return SweepResult(**data)
        except (ValueError, TypeError) as exc:
            raise MddError(f"{path} is not a sweep snapshot: {exc}") from None
    if not (path / "study.db").exists() or not (path / "sweep.json").exists():
        raise MddError(f"{path} holds no sweep (no study.db and sweep.json)")
    import optuna

    from mdd.sweep.results import ranked

    meta = json.loads((path / "sweep.json").read_text())
    study = optuna.load_study(study_name=meta["study_name"], storage=f"sqlite:///{(path / 'study.db').resolve()}")
    settings = meta.get("settings", {})
    tasks = settings.get("tasks") or [t.name for t in domain_tasks(meta["domain"])]
    counts: dict[str, int] = {}
    for t in study.get_trials(deepcopy=False):
        # resampled proposals were never trained; a repeated schedule was measured once, by another trial
        state = "repeated" if "duplicate_of" in t.user_attrs else t.state.name.lower()
        if "constraint" not in t.user_attrs:
            counts[state] = counts.get(state, 0) + 1
    rows = [{k: v for k, v in r.items() if k != "scores"} for r in ranked(study)]
    for r in rows:
        r["ci"] = list(r["ci"]) if r["ci"] else None
    return SweepResult(path.absolute().name, meta["domain"], sorted(tasks, key=_task_order(meta["domain"])),
                       int(meta.get("seeds", 1)), meta.get("profile", ""), dict(settings.get("overrides", {})),
                       rows, counts)


def snapshot(result: SweepResult) -> str:
    return json.dumps({"format": SNAPSHOT_FORMAT, **asdict(result)}, indent=1, sort_keys=True) + "\n"


def _task_order(domain: str):
    """Tasks in Table 1's column order."""
    names = [c for c in tables._columns([domain]) if not c.endswith(" avg")]
    return lambda task: (names.index(task) if task in names else len(names), task)


def _label(schedule: str, dv: str) -> tuple[str, tuple]:
    """A compared schedule's row label, and where its row goes (DV, the hand-picked, the DV-J by J)."""
    if schedule == dv:
        return f"DV {schedule}", (1,)
    s = Schedule.parse(schedule)
    return (f"DV-{s.jumps[0]}", (3, s.jumps[0])) if s.is_uniform else (f"hand-picked {schedule}", (2, schedule))


def table(result: SweepResult, ms: list[tables.Measurement], top: int = 3) -> tables.Table:
    """The sweep's ``top`` schedules against every other schedule measured on all its tasks, at the
    training seeds the sweep never trained; one block of rows per comparable group (profile,
    training length, variant, recipe, precision), so e.g. a ``planner.time_embedding=offset`` run
    of the best schedule sits in a block of its own."""
    tasks = result.tasks
    columns = [*tasks, f"{result.domain} avg"]
    dv = str(domain_tasks(result.domain)[0].dv_schedule)
    best = {r["schedule"]: (k, r) for k, r in enumerate(result.top(top), 1)}
    fresh = [m for m in ms if m.task in tasks and m.seed >= result.seeds]
    rows: list[tables.Row] = []
    for key, group in sorted(tables._groups(fresh).items()):
        if not any(m.schedule in best for m in group):
            continue
        note = tables._note(key)
        covered = [s for s in {m.schedule for m in group}
                   if all(any(m.schedule == s and m.task == t for m in group) for t in tasks)]
        keyed = []
        for sched in covered:
            if sched in best:
                k, r = best[sched]
                label, order = f"sweep #{k} {sched}", (0, k)
                extra = f"; in the sweep {r['score']:.1f} ± {r['se']:.1f} (trial {r['trial']}, {_seed_span(result.seeds)})"
            else:
                (label, order), extra = _label(sched, dv), ""
            row = tables._measured_row(label, [m for m in group if m.schedule == sched], columns, note + extra)
            row.group, row.schedules = note, {result.domain: sched}
            keyed.append((order, row))
        block = [row for _, row in sorted(keyed, key=lambda kr: kr[0])]
        bc = tables._bc_row([m for m in ms if m.task in tasks], key, columns)
        tables._mark_below_bc(block, bc)
        rows += block + ([bc] if bc else [])
    seeds = sorted({m.seed for m in fresh if m.method == "mdd"})
    span = f"seeds {seeds[0]}-{seeds[-1]}" if seeds else "no fresh seeds yet"
    t = tables.Table(f"Sweep {result.name} ({result.domain}: {', '.join(tasks)}): its best {top} at training seeds "
                     f"it never used ({span}) beside DV and the hand-picked schedules", columns, rows)
    t.averages()
    by_id = {m.run_id: m for m in ms}
    for row in t.rows:
        _average_interval(row, tasks, columns[-1], by_id)
    return t


def _average_interval(row: tables.Row, tasks: list[str], avg: str, by_id: dict) -> None:
    """The average column's 95% interval over seeds: each seed's mean over the tasks, bootstrapped
    (seeds trained on every task only)."""
    cell = row.cells.get(avg)
    if cell is None:
        return
    per_seed: dict[int, dict[str, float]] = {}
    for task in tasks:
        for rid in row.cells[task].run_ids:
            m = by_id[rid]
            per_seed.setdefault(m.seed, {})[task] = m.mean
    means = [sum(v.values()) / len(tasks) for v in per_seed.values() if len(v) == len(tasks)]
    if len(means) >= 2:
        cell.ci = tables.seed_interval(means)


def verdicts(t: tables.Table) -> list[str]:
    """One plain line per sweep row: its average against DV's and each hand-picked schedule's, and
    whether their 95% intervals over seeds are apart."""
    avg = t.columns[-1]
    lines = []
    blocks: dict[str, list[tables.Row]] = {}
    for row in t.rows:
        blocks.setdefault(row.group, []).append(row)
    earlier: list[tables.Row] = []  # the rows of the blocks above: a variant is compared with them once
    for group, rows in blocks.items():
        for r in (r for r in rows if r.method.startswith("sweep #")):
            a = r.cells.get(avg)
            if a is None:
                continue
            # DV and the hand-picked in its block, else those of the blocks above (e.g. a
            # planner.time_embedding=offset block holds the best schedule alone), and the same
            # schedule in the blocks above
            baselines = [(o, "") for o in rows if o.method.startswith(("DV ", "hand-picked"))]
            baselines = baselines or [(o, f" ({o.group})") for o in earlier if o.method.startswith(("DV ", "hand-picked"))]
            others = baselines + [(o, f" ({o.group})") for o in earlier if o.method == r.method]
            if not others:
                lines.append(f"- {r.method} ({group}): {a.mean:.1f}; nothing else measured in this block")
            for o, where in others:
                b = o.cells.get(avg)
                if b is None:
                    continue
                if a.ci and b.ci:
                    apart = ("above, outside the intervals" if a.ci[0] > b.ci[1] else
                             "below, outside the intervals" if a.ci[1] < b.ci[0] else "the intervals overlap")
                else:
                    apart = "no interval (fewer than 2 seeds)"
                lines.append(f"- {r.method} ({group}) against {o.method}{where}: {a.mean:.1f} vs {b.mean:.1f} "
                             f"({a.mean - b.mean:+.1f}); {apart}")
        earlier += rows
    return lines


def _seed_span(n: int) -> str:
    return "seed 0" if n == 1 else f"seeds 0-{n - 1}"


def to_markdown(result: SweepResult, t: tables.Table, top: int) -> str:
    counts = ", ".join(f"{n} {state}" for state, n in sorted(result.trials.items()))
    lines = [tables.to_markdown(t).rstrip("\n"), "",
             f"The sweep: {result.profile} profile, overrides {_overrides(result)}, {result.seeds} training "
             f"seed{'s' if result.seeds != 1 else ''} a trial; trials {counts or 'none'}. Its ranking ({_seed_span(result.seeds)}, the sweep's own "
             "evaluation episodes):", ""]
    lines += [f"{r['rank']}. {r['schedule']}: {r['score']:.1f} ± {r['se']:.1f}" + (f" ({r['reference']})" if r.get("reference") else "")
              for r in result.ranked[: max(top, 5) + 1]]
    said = verdicts(t)
    if said:
        lines += ["", "Average over the tasks, 95% intervals over training seeds:", "", *said]
    return "\n".join(lines) + "\n"


def _overrides(result: SweepResult) -> str:
    return " ".join(f"{k}={v}" for k, v in sorted(result.overrides.items())) or "none"


def figure_rows(t: tables.Table, ms: list[tables.Measurement]) -> tuple[dict[str, dict[str, list[float]]], str]:
    """Row label -> task -> the seeds' mean scores, for the score figure (rows on every task, each
    set of runs once: BC closes every block), and the settings every row shares."""
    by_id = {m.run_id: m for m in ms}
    tasks = [c for c in t.columns if not c.endswith(" avg")]
    rows = tables.distinct_runs(t.rows, tasks)
    labels, shared = tables.row_labels([(row.method, row.label_note) for row in rows])
    return {label: {c: [by_id[rid].mean for rid in row.cells[c].run_ids] for c in tasks}
            for label, row in zip(labels, rows)}, shared


def schedules_shown(result: SweepResult, t: tables.Table, top: int) -> dict[str, str]:
    """The schedules of the schedule figure: the sweep's best beside DV's and the hand-picked ones."""
    shown = {f"sweep #{k}": r["schedule"] for k, r in enumerate(result.top(top), 1)}
    shown["DV"] = str(domain_tasks(result.domain)[0].dv_schedule)
    picked = list(dict.fromkeys(r.schedules[result.domain] for r in t.rows if r.method.startswith("hand-picked")))
    for k, sched in enumerate(picked, 1):
        shown["hand-picked" + (f" {k}" if len(picked) > 1 else "")] = sched
    return shown
