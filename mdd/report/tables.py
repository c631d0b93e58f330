"""The paper's Tables 1 and 2, rebuilt from measured runs beside the published numbers.

Published rows are bundled data (``mdd/report/data``, transcribed from the paper). Measured
rows come from results-ledger records (``mdd.report.ledger``: read from the committed ledger,
or made from an MLflow store's evaluated runs). A cell pools the finished runs of one (row,
task): the mean over runs, with a 95% interval over training seeds (rliable's stratified
bootstrap) when there are several and the episodes' standard error when there is one. Every
measured group has a BC row (the behaviour-cloning floor on the same data and profile), and a
planner cell that does not beat it is marked. A cell with no run is None and renders as an em dash.
"""

from __future__ import annotations

import csv
import functools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from mdd import provenance
from mdd.errors import MddError
from mdd.schedule import Schedule
from mdd.report.variants import variant_of
from mdd.tasks import domain_tasks, get_task

CITATION = ("Mixed-Density Diffuser: Efficient Planning with Non-Uniform Temporal Resolution "
            "(Tables 1 and 2, as published)")
MISSING = "—"
BELOW_BC = "†"
BELOW_BC_NOTE = (f"{BELOW_BC} the planner's mean does not beat the measured BC row of its data and profile "
                 "(behaviour cloning on the same dataset, same evaluation protocol).")


@dataclass
class Cell:
    mean: float
    se: float | None = None
    episodes: int = 0
    seeds: int = 0
    run_ids: list[str] = field(default_factory=list)
    published: str | None = None  # a reported number exactly as the paper prints it
    ci: tuple[float, float] | None = None  # 95% interval over seeds (two or more runs)
    below_bc: bool = False
    unclean: int = 0  # runs trained by a dirty tree or an unknown commit: flagged, never hidden
    left_out: int = 0  # runs of the same row on another dataset, not pooled into this cell
    seed_ids: tuple[int, ...] = ()  # the training seeds of its runs, where known

    def text(self) -> str:
        if self.published is not None:
            return self.published
        if self.se is None:
            return f"{self.mean:.1f}"
        seeds = f"{self.seeds} seed" + ("s" if self.seeds != 1 else "")
        spread = f"[{self.ci[0]:.1f}, {self.ci[1]:.1f}]" if self.ci else f"± {self.se:.1f}"
        mark = f" {BELOW_BC}" if self.below_bc else ""
        flags = (f", {self.unclean} not from a clean commit" if self.unclean else "") + (
            f", {self.left_out} on other data left out" if self.left_out else "")
        return f"{self.mean:.1f} {spread}{mark} (n={self.episodes}, {seeds}{flags})"


@dataclass
class Row:
    method: str
    source: str  # "reported" (the paper) or "measured"
    cells: dict[str, Cell | None]  # column -> cell
    note: str = ""  # which data and profile produced a measured row, or the citation key
    group: str = ""  # a measured row's data / profile / training length (its note's first part)
    schedules: dict[str, str] = field(default_factory=dict)  # domain -> schedule of a measured row
    trained: str = ""  # how its runs were trained where that is not its group's (BC floors: BC's own steps)

    @property
    def label_note(self) -> str:
        """What a figure's label says of the row: how its own runs were trained."""
        return self.trained or self.group


@dataclass
class Table:
    title: str
    columns: list[str]  # task names, plus "<domain> avg" columns
    rows: list[Row]

    def averages(self) -> None:
        """Fill the average columns from the row's cells (only when every task of the domain has one)."""
        for row in self.rows:
            for col in self.columns:
                if not col.endswith(" avg") or row.source == "reported":
                    continue
                members = [c for c in self.columns if c.startswith(col[:-4]) and not c.endswith(" avg")]
                cells = [row.cells.get(c) for c in members]
                if cells and all(cells):
                    mean = sum(c.mean for c in cells) / len(cells)
                    se = math.sqrt(sum((c.se or 0.0) ** 2 for c in cells)) / len(cells)
                    # an average's seeds are those measured on every task, not the best-covered task's
                    common = set.intersection(*(set(c.seed_ids) for c in cells))
                    seeds = len(common) if all(c.seed_ids for c in cells) else min(c.seeds for c in cells)
                    row.cells[col] = Cell(mean, se, sum(c.episodes for c in cells), seeds,
                                          [r for c in cells for r in c.run_ids], seed_ids=tuple(sorted(common)))
                else:
                    row.cells[col] = None


def _column(csv_key: str) -> str:
    """Paper CSV column (kitchen_mixed, maze2d_avg) -> table column (kitchen-mixed, maze2d avg)."""
    if csv_key.endswith("_avg"):
        return csv_key[:-4] + " avg"
    domain, rest = csv_key.split("_", 1)
    return f"{domain}-{rest.replace('_', '-')}"


@functools.cache
def _read(name: str) -> tuple[dict[str, str], ...]:
    with resources.files("mdd.report").joinpath("data", name).open() as f:
        return tuple(csv.DictReader(f))


def _task_keys() -> list[str]:
    return [k for k in _read("table1.csv")[0] if k not in ("method", "source")]


# The tables' layout comes from the published data: Table 1's column groups in the paper's
# order, and Table 2's uniform jumps J (its "DV-J" rows) per domain.
def _ablations() -> dict[str, tuple[int, ...]]:
    jumps: dict[str, set[int]] = {}
    for rec in _read("table2.csv"):
        if rec["method"].startswith("DV-"):
            jumps.setdefault(rec["domain"], set()).add(int(rec["method"][3:]))
    return {d: tuple(sorted(js)) for d, js in jumps.items()}


DOMAINS = tuple(dict.fromkeys(k.split("_", 1)[0] for k in _task_keys()))
ABLATIONS = _ablations()


def published_table1() -> list[Row]:
    rows = []
    for rec in _read("table1.csv"):
        cells = {_column(k): (Cell(float(v), published=v.strip()) if v.strip() else None)
                 for k, v in rec.items() if k not in ("method", "source")}
        rows.append(Row(rec["method"], "reported", cells, note=rec["source"] or "paper"))
    return rows


def published_table2() -> dict[str, list[Row]]:
    out: dict[str, dict[str, Row]] = {}
    for rec in _read("table2.csv"):
        col = f"{rec['domain']} avg" if rec["task"] == "avg" else _column(rec["task"])
        row = out.setdefault(rec["domain"], {}).setdefault(rec["method"], Row(rec["method"], "reported", {}, "paper"))
        row.cells[col] = Cell(float(rec["score"]), published=rec["score"].strip())
    return {d: list(rows.values()) for d, rows in out.items()}


def _columns(domains) -> list[str]:
    cols = []
    for d in domains:
        cols += [_column(k) for k in _task_keys() if k.startswith(d + "_") and not k.endswith("_avg")]
        cols.append(f"{d} avg")
    return cols


# -- measured runs ---------------------------------------------------------------------------
@dataclass
class Measurement:
    run_id: str  # the ledger record's id (run@step)
    task: str
    schedule: str  # "" for BC
    profile: str
    data: str  # "generated" or the user's dataset
    steps: int  # training steps behind the evaluation
    mean: float
    se: float
    episodes: int
    method: str = "mdd"
    seed: int = 0
    planned: int = 0  # steps the run was configured for (steps < planned: evaluated part-way)
    scores: list[float] = field(default_factory=list)  # per-episode normalized scores
    train_seconds: float | None = None
    variant: str = ""  # settings that differ from the profile's for the task, e.g. "planner.time_embedding=dv"
    recipe: str = ""  # the code's computation version (mdd.provenance.RECIPE); "" when not recorded
    dataset: str = ""  # which data: file name and generator version
    clean: bool = True  # trained by clean, named commits only (not +dirty, not unknown)
    precision: str = ""  # how its networks computed (``precision_of``); "" when not recorded

    @property
    def finished(self) -> bool:
        return self.steps >= self.planned

    @classmethod
    def from_record(cls, rec: dict) -> "Measurement":
        scores = [float(x) for x in rec["normalized"]]
        n = len(scores)
        mean = sum(scores) / n if n else float("nan")
        se = math.sqrt(sum((x - mean) ** 2 for x in scores) / (n - 1) / n) if n > 1 else 0.0
        return cls(rec["id"], rec["task"], rec.get("schedule", ""), rec["profile"],
                   _data_label(rec.get("data_generator", "user")), int(rec["steps"]), mean, se, n,
                   rec["method"], int(rec["seed"]), int(rec["planned_steps"]), scores, rec.get("train_seconds"),
                   variant(rec), recipe_of(rec),
                   f"{rec.get('dataset') or 'unnamed'} gen {rec.get('data_generator_version') or '?'}",
                   all(provenance.clean(c) for c in rec.get("commits") or [rec.get("commit", "")]),
                   precision_of(rec))


def recipe_of(rec: dict) -> str:
    """The computation version a record's score belongs to: its training's recipe, and its
    evaluation's where that differs ("2, evaluated at 3"); "" when not recorded."""
    train, evaluated = rec.get("recipe"), rec.get("eval_recipe")
    if train is None:
        return ""
    return str(train) if evaluated in (None, train) else f"{train}, evaluated at {evaluated}"


def precision_of(rec: dict) -> str:
    """How a record's networks computed: its training's precision, and its evaluation's where that
    differs ("bf16, evaluated in fp32"); "" when not recorded. Under "auto" a machine with bf16
    units (AMX, AVX-512-bf16, most GPUs) computes in bf16 and one without in fp32: different numbers
    from one config, so they never share a cell."""
    train, evaluated = rec.get("precision", ""), rec.get("eval_precision", "")
    if not train:
        return f"evaluated in {evaluated}" if evaluated else ""
    return train if evaluated in ("", train) else f"{train}, evaluated in {evaluated}"


def variant(rec: dict) -> str:
    """The record's settings that differ from its profile's, as ``key=value`` joined by spaces;
    "" for a run of the profile as it stood. Runs of different variants never share a table row
    or a learning-curve series. A record keeps the variant it was written with (``variant``), so
    a later change to a profile never regroups it; only records older than that field are
    compared with today's profiles."""
    if "variant" in rec:
        return rec["variant"]
    return variant_of(rec.get("config"), rec.get("profile", ""), rec.get("task", ""), rec.get("method", "mdd"))


def measurements(records: list[dict], finished_only: bool = True) -> list[Measurement]:
    """The records' measurements; retired records (``mdd-report retire``) and a sweep's trials (its
    best was picked on them: ``mdd-report ablations --sweep`` re-measures it) are left out."""
    ms = [Measurement.from_record(r) for r in records if not r.get("retired") and r.get("sweep_trial") is None]
    return [m for m in ms if m.finished] if finished_only else ms


def measured_runs(store: str | None = None) -> list[Measurement]:
    """Every finished, evaluated training run in the MLflow store."""
    from mdd.paths import default_tracking_uri
    from mdd.report import ledger

    return measurements(ledger.from_store(store or default_tracking_uri()))


def _data_label(generator: str) -> str:
    return "generated" if generator.startswith("mdd.") else f"user ({generator})"


def seed_interval(means: list[float], reps: int = 2000) -> tuple[float, float] | None:
    """95% stratified-bootstrap interval of the mean of per-run means (rliable; one stratum: the task)."""
    if len(means) < 2:
        return None
    import numpy as np
    from rliable import library as rly

    np.random.seed(0)  # rliable draws from numpy's global generator
    per_run = np.asarray([[m] for m in means], float)
    _, interval = rly.get_interval_estimates({"cell": per_run}, lambda x: np.array([x.mean()]), reps=reps)
    return float(interval["cell"][0][0]), float(interval["cell"][1][0])


def pool(ms: list[Measurement]) -> Cell | None:
    """One cell from runs of one dataset: where a task's runs used several (another file, another
    generator version), the cell keeps the dataset most runs used and says how many it left out."""
    if not ms:
        return None
    counts: dict[str, int] = {}
    for m in ms:
        counts[m.dataset] = counts.get(m.dataset, 0) + 1
    if len(counts) > 1:
        keep = max(counts, key=lambda d: (counts[d], d))
        cell = pool([m for m in ms if m.dataset == keep])
        cell.left_out = len(ms) - counts[keep]
        return cell
    n = sum(max(m.episodes, 1) for m in ms)
    mean = sum(m.mean * max(m.episodes, 1) for m in ms) / n
    se = math.sqrt(sum((m.se * max(m.episodes, 1)) ** 2 for m in ms)) / n
    return Cell(mean, se, sum(m.episodes for m in ms), len(ms), [m.run_id for m in ms], ci=seed_interval([m.mean for m in ms]),
                unclean=sum(not m.clean for m in ms), seed_ids=tuple(sorted({m.seed for m in ms})))


def _measured_row(method: str, ms: list[Measurement], columns: list[str], note: str) -> Row:
    cells = {c: pool([m for m in ms if m.task == c]) for c in columns if not c.endswith(" avg")}
    return Row(method, "measured", cells, note)


Key = tuple[str, str, int, str, str, str]  # profile, data kind, training steps, variant, recipe, precision


def row_labels(rows: list[tuple[str, str]]) -> tuple[list[str], str]:
    """Short labels for (method, group note) rows: each method with only what sets its group apart
    from the others (e.g. "planner.time_embedding=offset"), and what all the groups share."""
    parts = [[p.strip() for chunk in group.split(";") for p in chunk.split(",") if p.strip()] for _, group in rows]
    shared = [p for p in parts[0] if all(p in ps for ps in parts)] if parts else []
    labels = []
    for (method, _), ps in zip(rows, parts):
        own = [p for p in ps if p not in shared]
        labels.append(f"{method} ({', '.join(own)})" if own else method)
    if len(set(labels)) < len(labels):  # the same method twice in one group: keep every note whole
        return [f"{method} ({group})" for method, group in rows], ""
    return labels, ", ".join(shared)


def distinct_runs(rows: list[Row], tasks: list[str]) -> list[Row]:
    """The rows measured on every one of ``tasks``, each set of runs once (BC closes every block;
    the best schedule may be MDD's row again)."""
    out, seen = [], set()
    for row in rows:
        runs = tuple(sorted(rid for c in tasks if row.cells.get(c) for rid in row.cells[c].run_ids))
        if tasks and all(row.cells.get(c) for c in tasks) and runs not in seen:
            seen.add(runs)
            out.append(row)
    return out


def _groups(ms: list[Measurement]) -> dict[Key, list[Measurement]]:
    """Planner runs comparable enough to share a row: same profile, data kind, training length,
    variant, recipe (the code's computation version) and precision. Within a row, a cell pools only
    runs on one dataset (``_cells``)."""
    out: dict[Key, list[Measurement]] = {}
    for m in ms:
        if m.method == "mdd":
            out.setdefault((m.profile, m.data, m.steps, m.variant, m.recipe, m.precision), []).append(m)
    return out


def _bc_row(ms: list[Measurement], key: Key, columns: list[str]) -> Row | None:
    """The BC floor of a planner group: BC runs of the profile's own BC settings on the same data
    kind, profile and recipe (BC's own steps; BC computes in fp32 everywhere)."""
    profile, data, planner_steps, _, recipe, _ = key
    bc = [m for m in ms if m.method == "bc" and m.profile == profile and m.data == data and not m.variant
          and m.recipe == recipe]
    if not bc:
        return None
    steps = sorted({m.steps for m in bc})
    row = _measured_row("BC", bc, columns, f"{data} data, {profile} profile, BC {'/'.join(map(str, steps))} steps "
                                           f"(the floor of the {planner_steps}-step rows above)")
    row.group = _note(key)
    # a figure labels BC by its own steps, not those of the planner rows it is the floor of
    row.trained = _note((profile, data, "/".join(map(str, steps)), "", recipe, ""))
    return row


def _mark_below_bc(rows: list[Row], bc: Row | None) -> None:
    if bc is None:
        return
    for row in rows:
        for col, cell in row.cells.items():
            floor = bc.cells.get(col)
            if cell is not None and floor is not None and not col.endswith(" avg"):
                cell.below_bc = cell.mean <= floor.mean


def _note(key: Key) -> str:
    profile, data, steps, variant, recipe, precision = key
    return (f"{data} data, {profile} profile, {steps} steps" + (f", {variant}" if variant else "")
            + f"; recipe {recipe or 'not recorded'}" + (f"; {precision}" if precision else ""))


def _domain_of(task: str) -> str | None:
    try:
        return get_task(task).domain
    except MddError:
        return None


def best_schedule(ms: list[Measurement], domain: str) -> str | None:
    """The schedule measured on the most of the domain's tasks, the highest average among those."""
    names = [t.name for t in domain_tasks(domain)]
    scores = {}
    for sched in {m.schedule for m in ms}:
        cells = [c for c in (pool([m for m in ms if m.schedule == sched and m.task == t]) for t in names) if c]
        if cells:
            scores[sched] = (len(cells), sum(c.mean for c in cells) / len(cells))
    return max(scores, key=scores.get) if scores else None


def _mixed(ms: list[Measurement]) -> list[Measurement]:
    """Runs of mixed-density schedules: without a paper schedule, MDD's row is the best of these
    (a uniform stride other than DV's is a DV-J ablation, never "MDD")."""
    out = []
    for m in ms:
        try:
            if not Schedule.parse(m.schedule).is_uniform:
                out.append(m)
        except MddError:
            continue
    return out


def _task_info(domain: str):
    tasks = domain_tasks(domain)
    return str(tasks[0].dv_schedule), tasks[0].paper_schedule, tasks[0].horizon


def measured_rows_table1(ms: list[Measurement], columns: list[str]) -> list[Row]:
    rows = []
    for key, group in sorted(_groups(ms).items()):
        note = _note(key)
        chosen: dict[str, dict[str, str]] = {"DV": {}, "MDD": {}, "best schedule": {}}  # row -> domain -> schedule
        mdd_labels = []
        for domain in DOMAINS:
            try:
                dv, paper, _ = _task_info(domain)
            except MddError:
                continue
            dom = [m for m in group if _domain_of(m.task) == domain]
            best = best_schedule([m for m in dom if m.schedule != dv], domain)
            chosen["DV"][domain] = dv
            mdd_schedule = paper or best_schedule(_mixed(dom), domain)
            if mdd_schedule:
                chosen["MDD"][domain] = mdd_schedule
                if any(m.schedule == mdd_schedule for m in dom):
                    mdd_labels.append(f"{domain} {mdd_schedule} ({'paper' if paper else 'best measured'})")
            if best:
                chosen["best schedule"][domain] = best
        notes = {"DV": note, "MDD": note + "; " + (", ".join(mdd_labels) or "no MDD schedule measured"),
                 "best schedule": note + "; " + ", ".join(f"{d} {s}" for d, s in chosen["best schedule"].items())}
        group_rows = []
        for method, picks in chosen.items():
            if method == "best schedule" and not picks:
                continue
            picked = [m for m in group if picks.get(_domain_of(m.task)) == m.schedule]
            row = _measured_row(method, picked, columns, notes[method])
            row.group, row.schedules = note, picks
            group_rows.append(row)
        bc = _bc_row(ms, key, columns)
        _mark_below_bc(group_rows, bc)
        rows += group_rows + ([bc] if bc else [])
    return rows


def build_table1(ms: list[Measurement]) -> Table:
    columns = _columns(DOMAINS)
    table = Table("Table 1: normalized scores", columns,
                  published_table1() + measured_rows_table1(ms, columns))
    table.averages()
    return table


def build_table2(ms: list[Measurement]) -> dict[str, Table]:
    tables = {}
    published = published_table2()
    for domain, jumps in ABLATIONS.items():
        columns = _columns([domain])
        rows = list(published.get(domain, []))
        try:
            dv, paper, horizon = _task_info(domain)
        except MddError:
            continue
        dom = [m for m in ms if _domain_of(m.task) == domain]
        for key, group in sorted(_groups(dom).items()):
            note = _note(key)
            group_rows = []
            for j in (*jumps, Schedule.parse(dv).jumps[0]):
                sched = str(Schedule.uniform(j, horizon))
                row = _measured_row(f"DV-{j}", [m for m in group if m.schedule == sched], columns, note)
                if any(row.cells.values()):  # a jump never run in this group gets no row of dashes
                    group_rows.append(row)
            mdd_schedule = paper or best_schedule(_mixed(group), domain)
            group_rows.append(_measured_row("MDD", [m for m in group if m.schedule == mdd_schedule], columns,
                                            f"{note}; {mdd_schedule or 'no schedule measured'}"))
            if not any(any(row.cells.values()) for row in group_rows):
                continue  # e.g. a variant measured only on a schedule that is neither a DV-J nor MDD's
            for row in group_rows:
                row.group = note
            bc = _bc_row(dom, key, columns)
            _mark_below_bc(group_rows, bc)
            rows += group_rows + ([bc] if bc else [])
        table = Table(f"Table 2 ({domain}): uniform jumps DV-J against MDD", columns, rows)
        table.averages()
        tables[domain] = table
    return tables


@dataclass(frozen=True)
class PlannedRun:
    """One run a table still lacks: a task, a method and its schedule ("" for BC), a training seed."""
    task: str
    method: str
    schedule: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.task} {self.schedule or self.method} seed {self.seed}"


def table_schedules(domain: str, extra: tuple[str, ...] = ()) -> list[str]:
    """The schedules Tables 1 and 2 compare on a domain: DV's, the paper's, ``extra`` (e.g. the MDD
    row's where the paper gives none), then the DV-J ablations."""
    if domain not in ABLATIONS:
        raise MddError(f"Table 2 has no ablations for {domain!r}: choose one of {', '.join(ABLATIONS)}")
    dv, paper, horizon = _task_info(domain)
    wanted = [dv, *([paper] if paper else []), *extra, *(str(Schedule.uniform(j, horizon)) for j in ABLATIONS[domain])]
    return list(dict.fromkeys(wanted))


def user_data_label(source: str) -> str:
    """How a user's dataset (a file or minari:ID) is told apart in a request: by its name."""
    return "user:" + Path(source).name  # as the ledger records a run's dataset


def _data_of(m: "Measurement") -> str:
    return "generated" if m.data == "generated" else "user:" + m.dataset.split(" gen ")[0]


def missing_runs(ms: list[Measurement], tasks: list[str], schedules: list[str], seeds: Iterable[int], bc: bool,
                 wanted: Callable[[PlannedRun], tuple]) -> list[PlannedRun]:
    """The runs of ``schedules`` (and BC) x ``tasks`` x training ``seeds`` that no measurement
    matches. ``wanted(run)`` is what a match must have: (profile, training steps, variant, episodes at
    least, precision or None for any[, data: "generated" (the default) or "user:NAME"]); a match is
    also of today's recipe, trained and evaluated."""
    recipe = str(provenance.RECIPE)
    have: dict[tuple, dict[str, int]] = {}
    for m in ms:
        if m.recipe == recipe:
            key = (m.task, m.method, m.schedule, m.seed, m.profile, m.steps, m.variant, _data_of(m))
            by_precision = have.setdefault(key, {})
            by_precision[m.precision] = max(by_precision.get(m.precision, 0), m.episodes)
    methods = [("mdd", s) for s in schedules] + ([("bc", "")] if bc else [])
    out = []
    for method, schedule in methods:
        for task in tasks:
            for seed in seeds:
                run = PlannedRun(task, method, schedule, seed)
                profile, steps, variant, episodes, precision, *data = wanted(run)
                data = data[0] if data else "generated"
                measured = have.get((task, method, schedule, seed, profile, steps, variant, data), {})
                most = max((n for p, n in measured.items() if precision is None or p == precision), default=-1)
                if most < episodes:
                    out.append(run)
    return out


# -- rendering -------------------------------------------------------------------------------
def _best_per_column(table: Table) -> dict[str, float]:
    best = {}
    for c in table.columns:
        vals = [r.cells[c].mean for r in table.rows if r.cells.get(c)]
        if vals:
            best[c] = max(vals)
    return best


def to_markdown(table: Table) -> str:
    head = ["method", "source", *table.columns, "data / note"]
    lines = [f"**{table.title}**", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in table.rows:
        cells = [r.cells[c].text() if r.cells.get(c) else MISSING for c in table.columns]
        lines.append("| " + " | ".join([r.method, r.source, *cells, r.note]) + " |")
    if any(r.source == "reported" for r in table.rows):
        lines += ["", f"Reported rows: {CITATION}."]
    if any(c is not None and c.below_bc for r in table.rows for c in r.cells.values()):
        lines += ["", BELOW_BC_NOTE]
    if any(c is not None and c.ci for r in table.rows for c in r.cells.values()):
        lines += ["", "Measured cells: mean over runs with a 95% stratified-bootstrap interval over training seeds "
                  "(rliable) where there are several, ± the episodes' standard error where there is one; n counts episodes. "
                  "An average column is the mean of its row's task cells; its seeds are those measured on every task."]
    return "\n".join(lines) + "\n"


def _tex(s: str) -> str:
    return (s.replace("_", r"\_").replace("%", r"\%").replace("&", r"\&").replace("±", r"$\pm$")
            .replace(BELOW_BC, r"$^\dagger$"))


def to_latex(table: Table) -> str:
    """booktabs layout: bold best per column, shaded average columns."""
    best = _best_per_column(table)
    spec = "ll" + "".join("c" for _ in table.columns)
    head = " & ".join(["Method", "Source", *[_tex(c) for c in table.columns]])
    lines = [r"% requires \usepackage{booktabs} and \usepackage[table]{xcolor}",
             rf"\begin{{tabular}}{{{spec}}}", r"\toprule", head + r" \\", r"\midrule"]
    for r in table.rows:
        cells = []
        for c in table.columns:
            cell = r.cells.get(c)
            text = _tex(cell.text()) if cell else "--"
            if cell and best.get(c) is not None and abs(cell.mean - best[c]) < 1e-9:
                text = rf"\textbf{{{text}}}"
            if c.endswith(" avg"):
                text = rf"\cellcolor{{gray!15}}{text}"
            cells.append(text)
        lines.append(" & ".join([_tex(r.method), r.source, *cells]) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def to_csv(table: Table, path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "source", "note", *[h for c in table.columns for h in (c, f"{c} se", f"{c} episodes",
                                                                                    f"{c} seeds", f"{c} run_ids")]])
        for r in table.rows:
            vals = []
            for c in table.columns:
                cell = r.cells.get(c)
                vals += ([cell.mean, "" if cell.se is None else cell.se, cell.episodes or "", cell.seeds or "",
                          " ".join(cell.run_ids)] if cell else ["", "", "", "", ""])
            w.writerow([r.method, r.source, r.note, *vals])
