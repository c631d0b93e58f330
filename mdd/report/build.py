"""`mdd-report tables`: tables (Markdown, LaTeX, CSV) and figures from a results ledger or an MLflow store."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from mdd.errors import MddError
from mdd.report import figures, learning, sweeps, tables
from mdd.tasks import domain_tasks

SUFFIXES = (".md", ".tex", ".csv")


def store_uri(store: str | None) -> str:
    """The store to read; a local store that does not exist is a user error, not an empty one."""
    from mdd.paths import default_tracking_uri

    uri = store or default_tracking_uri()
    local = uri[len("sqlite:///"):] if uri.startswith("sqlite:///") else (
        uri[len("file://"):] if uri.startswith("file://") else (uri if "://" not in uri else None))
    if local is not None and not Path(local).exists():
        raise MddError(f"no MLflow store at {uri}: run mdd-sweep or mdd-train/mdd-eval first, or set MLFLOW_TRACKING_URI")
    return uri


def _write_learning(curve: "learning.Curve", stem: Path) -> list[Path]:
    stem.with_suffix(".md").write_text(learning.to_markdown(curve))
    learning.to_csv(curve, stem.with_suffix(".csv"))
    return [stem.with_suffix(".md"), stem.with_suffix(".csv")]


def _write_table(table: tables.Table, stem: Path) -> list[Path]:
    stem.with_suffix(".md").write_text(tables.to_markdown(table))
    stem.with_suffix(".tex").write_text(tables.to_latex(table))
    tables.to_csv(table, stem.with_suffix(".csv"))
    return [stem.with_suffix(s) for s in SUFFIXES]


def _figures(measured: list[tables.Measurement], t1: tables.Table, t2: dict[str, tables.Table], work: Path,
             sweep_dirs: list[Path]) -> list[Path]:
    out: list[Path] = []
    by_id = {m.run_id: m for m in measured}

    def episode_scores(run_ids: list[str]) -> list[float]:
        return [x for rid in run_ids for x in (by_id[rid].scores if rid in by_id else [])]

    def seed_means(run_ids: list[str]) -> list[float]:
        return [by_id[rid].mean for rid in run_ids if rid in by_id]

    for domain in tables.DOMAINS:
        try:
            tasks = domain_tasks(domain)
        except MddError:
            continue
        names = [t.name for t in tasks]
        schedules: dict[str, str] = {"DV": str(tasks[0].dv_schedule)}
        if tasks[0].paper_schedule:
            schedules["MDD (paper)"] = tasks[0].paper_schedule
        rows = [r for r in t1.rows if r.source == "measured" and any(r.cells.get(n) for n in names)]
        dv_label = f"DV-{tasks[0].dv_stride}"  # Table 2's DV-J rows, less the one that is Table 1's DV
        rows += [r for r in (t2[domain].rows if domain in t2 else []) if r.source == "measured"
                 and r.method.startswith("DV-") and r.method != dv_label and any(r.cells.get(n) for n in names)]
        # The bootstrap needs the same tasks in every row: those of the DV row that covers the most
        # of the domain's tasks, the later (newer) of equals (else the first row).
        dv_rows = reversed([r for r in rows if r.method == "DV"])  # max keeps the first of equals
        base = max(dv_rows, key=lambda r: sum(bool(r.cells.get(n)) for n in names), default=rows[0] if rows else None)
        # the best of the base row's group where it has one (not of whichever variant sorts last)
        best = [r for r in rows if r.method == "best schedule" and domain in r.schedules]
        best = [r for r in best if base is not None and r.group == base.group] or best
        if best:
            schedules["best measured"] = best[-1].schedules[domain]
        # The tasks every row of the base's group has: DV measured on a second task before the others
        # are does not leave it alone in the figure (else, all of the base row's tasks).
        covered = [n for n in names if base is not None and base.cells.get(n)]
        group = [r for r in rows if base is not None and r.group == base.group]
        common = [n for n in covered if all(r.cells.get(n) for r in group)] or covered
        kept = tables.distinct_runs(rows, common)
        # Seeds are the bootstrap's runs when every row has two or more per task, else episodes are.
        by_seed = bool(kept) and all(len(r.cells[n].run_ids) >= 2 for r in kept for n in common)
        shown: list[tuple[tables.Row, dict[str, list[float]]]] = []
        for row in kept:
            scores = {n: (seed_means if by_seed else episode_scores)(row.cells[n].run_ids) for n in common}
            if all(scores.values()):
                shown.append((row, scores))
        if shown:
            labels, shared = tables.row_labels([(row.method, row.label_note) for row, _ in shown])
            unit = "training seeds" if by_seed else "episodes"
            out += figures.score_intervals(dict(zip(labels, (scores for _, scores in shown))), work / f"scores-{domain}",
                                           f"{domain} ({', '.join(common)}; runs = {unit})" + (f"\n{shared}" if shared else ""))
        out += figures.schedule_diagram(schedules, work / f"schedules-{domain}", title=f"{domain} schedules")
    import optuna

    for sweep in sweep_dirs:
        if not (sweep / "study.db").exists():
            continue  # a snapshot: its optimization history needs the study itself
        storage = f"sqlite:///{sweep / 'study.db'}"
        for summary in optuna.get_all_study_summaries(storage):
            study = optuna.load_study(study_name=summary.study_name, storage=storage)
            out += figures.sweep_figures(study, work / f"sweep-{sweep.name}")
    return out


def _sweep_reports(results: list[sweeps.SweepResult], measured: list[tables.Measurement], work: Path,
                   with_figures: bool, top: int = 3) -> tuple[list[str], list[Path]]:
    """Each sweep's comparison table (Markdown, LaTeX, CSV), its snapshot, and its two figures."""
    markdown, out = [], []
    for result in results:
        stem = work / f"sweep-{result.name}"
        t = sweeps.table(result, measured, top)
        text = sweeps.to_markdown(result, t, top)
        markdown.append(text)
        stem.with_suffix(".md").write_text(text)  # the table with the sweep's ranking and the verdicts
        stem.with_suffix(".tex").write_text(tables.to_latex(t))
        tables.to_csv(t, stem.with_suffix(".csv"))
        out += [stem.with_suffix(s) for s in SUFFIXES]
        snap = work / f"sweep-{result.name}.json"
        snap.write_text(sweeps.snapshot(result))
        out.append(snap)
        if with_figures:
            out += figures.schedule_diagram(sweeps.schedules_shown(result, t, top), work / f"sweep-{result.name}-schedules",
                                            title=f"sweep {result.name}: its best {top} beside DV and the hand-picked")
            rows, shared = sweeps.figure_rows(t, measured)
            if rows:
                out += figures.score_intervals(rows, work / f"sweep-{result.name}-scores",
                                               f"sweep {result.name} ({', '.join(result.tasks)}; runs = training seeds "
                                               f"the sweep never used)" + (f"\n{shared}" if shared else ""))
    return markdown, out


def default_sweeps(out_dir: Path) -> list[Path]:
    """The sweeps under runs/sweeps/, and the snapshots in ``out_dir`` of sweeps not there."""
    folders = sorted(p.parent for p in Path("runs/sweeps").glob("*/study.db"))
    names = {p.absolute().name for p in folders}
    snaps = sorted(p for p in out_dir.glob("sweep-*.json") if p.stem[len("sweep-"):] not in names)
    return folders + snaps


def load_records(store: str | None = None, ledger_path: Path | None = None) -> tuple[list[dict], dict]:
    """The records behind a report, and where they came from."""
    from mdd.report import ledger

    if ledger_path is not None:
        records = ledger.read(ledger_path)
        source = {"ledger": str(ledger_path)}
        if not records:
            raise MddError(f"the results ledger {ledger_path} holds no records")
    else:
        uri = store_uri(store)
        records = ledger.from_store(uri)
        source = {"mlflow_store": uri}
        if not records:
            raise MddError(f"the MLflow store at {uri} holds no evaluated runs: evaluate a run first "
                           "(mdd-eval, or mdd-sweep which evaluates its trials)")
    return records, source


def build(out_dir: Path, store: str | None = None, sweep_paths: list[Path] | None = None,
          with_figures: bool = True, ledger_path: Path | None = None, top: int = 3) -> tuple[str, list[Path]]:
    """Write every table and figure under ``out_dir``; returns the Markdown and the paths written."""
    records, source = load_records(store, ledger_path)
    every = tables.measurements(records, finished_only=False)
    measured = [m for m in every if m.finished]
    t1 = tables.build_table1(measured)
    t2 = tables.build_table2(measured)
    if sweep_paths is None:
        sweep_paths = default_sweeps(out_dir)
    results = [sweeps.load(p) for p in sweep_paths]  # read before any work, so a typo costs nothing
    out_dir.mkdir(parents=True, exist_ok=True)
    # Everything is made in a scratch folder beside the output, then moved in: no half-written report.
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".partial-") as tmp:
        work = Path(tmp)
        made = _write_table(t1, work / "table1")
        for domain, t in t2.items():
            made += _write_table(t, work / f"table2-{domain}")
        curves = learning.curves(every)
        for task, curve in curves.items():
            made += _write_learning(curve, work / f"learning-{task}")
        sweep_markdown, sweep_files = _sweep_reports(results, measured, work, with_figures, top)
        made += sweep_files
        if with_figures:
            made += _figures(measured, t1, t2, work, [p for p in sweep_paths if p.is_dir()])
            for task, curve in curves.items():
                made += figures.learning_figure(curve, work / f"learning-{task}")
        (work / "sources.json").write_text(json.dumps(
            {**source, "runs": sorted({m.run_id for m in every}), "published": tables.CITATION}, indent=1))
        made.append(work / "sources.json")
        final = []
        for path in made:
            dest = out_dir / path.name
            shutil.move(str(path), dest)
            final.append(dest)
    markdown = "\n".join([tables.to_markdown(t1), *[tables.to_markdown(t) for t in t2.values()],
                          *[learning.to_markdown(c) for c in curves.values()], *sweep_markdown])
    return markdown, final
