"""`mdd-report ablations`: train and evaluate, seed by seed, the runs a table still lacks.

Any number of processes may work through the same request (on one machine, or on several that
share the run folders and the ledger): each claims a run under a lock in its folder before it
trains it, skips a run another process holds, and checks again, once it holds the lock, that the
run is still missing, so no run is trained or evaluated twice.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mdd.errors import MddError
from mdd.report.tables import PlannedRun

LOCK_NAME = ".ablations.lock"


@dataclass
class Request:
    """What is asked for, checked: the tasks, schedules (and BC) and training seeds, on one profile
    with one set of overrides; ``wanted(run)`` is what a measurement must have to count."""

    domain: str
    profile: str
    tasks: list[str]
    schedules: list[str]
    seeds: range
    bc: bool
    overrides: dict[str, Any] = field(default_factory=dict)
    episodes: int | None = None
    datasets: dict[str, str] = field(default_factory=dict)  # task -> the user's dataset (else generated)

    def config(self, run: PlannedRun):
        from mdd.config import resolve
        from mdd.tasks import get_task

        task = get_task(run.task)
        cfg = resolve(self.profile, task.overrides_for(self.profile), {**self.overrides, "train.seed": run.seed})
        task.check_config(cfg)
        return cfg

    def data(self, task: str) -> str:
        """Which data a measurement of ``task`` must have: "generated", or "user:FILE" for --dataset."""
        from mdd.report.tables import user_data_label

        source = self.datasets.get(task)
        return user_data_label(source) if source else "generated"

    def wanted(self, run: PlannedRun) -> tuple[str, int, str, int, str | None, str]:
        from mdd import accel
        from mdd import device as devices
        from mdd.report.variants import variant_of

        cfg = self.config(run)
        steps = cfg.bc.steps if run.method == "bc" else cfg.train.steps
        # What the planner would compute here ("auto": bf16 on a CPU with bf16 units): a run of
        # another precision sits in another table row, so it does not count (BC is fp32 everywhere).
        precision = None if run.method == "bc" else accel.precision_name(
            accel.compute_dtype(cfg.train.precision, devices.resolve(cfg.train.device)))
        return (self.profile, steps, variant_of(cfg.to_dict(), self.profile, run.task, run.method),
                self.episodes or cfg.eval.episodes, precision, self.data(run.task))

    def missing(self, have: list) -> list[PlannedRun]:
        """The runs asked for that no measurement in ``have`` matches."""
        from mdd.report.tables import missing_runs

        return missing_runs(have, self.tasks, self.schedules, self.seeds, self.bc, self.wanted)

    def still_missing(self, have: list, run: PlannedRun) -> bool:
        """Whether no measurement in ``have`` matches ``run`` (one of this request's)."""
        from mdd.report.tables import missing_runs

        bc = run.method == "bc"
        return bool(missing_runs(have, [run.task], [] if bc else [run.schedule], [run.seed], bc, self.wanted))


def request_from_args(args: argparse.Namespace) -> Request:
    """The command line checked into a ``Request``; bad input raises ``MddError`` (one line)."""
    from mdd.config import parse_set_args, resolve
    from mdd.report.tables import table_schedules
    from mdd.tasks import domain_tasks, get_task

    names = [t.name for t in domain_tasks(args.domain)]  # unknown domain: one line
    swept = None
    if args.sweep is not None:
        from mdd.report import sweeps

        swept = sweeps.load(args.sweep)
        if swept.domain != args.domain:
            raise MddError(f"--sweep {args.sweep} is a {swept.domain} sweep, not {args.domain}")
        if args.top < 1 or not swept.top(args.top):
            raise MddError(f"--sweep {args.sweep} has no finished trial to re-measure" if args.top >= 1
                           else f"--top {args.top}: re-measure at least 1 schedule")
    tasks = (swept.tasks if swept and args.tasks is None else names if args.tasks is None
             else [t.strip() for t in args.tasks.split(",") if t.strip()])
    if not tasks or set(tasks) - set(names):
        raise MddError(f"--tasks {args.tasks!r}: choose among {', '.join(names)}")
    if args.seeds < 1 or (args.episodes is not None and args.episodes < 1):
        raise MddError("--seeds and --episodes must be at least 1")
    profile = args.profile or (swept.profile if swept else "cpu")
    first_seed = args.first_seed if args.first_seed is not None else (swept.seeds if swept else 0)
    if first_seed < 0:
        raise MddError(f"--first-seed {first_seed}: a training seed is 0 or more")
    if swept and first_seed < swept.seeds:
        used = "seed 0" if swept.seeds == 1 else f"seeds 0-{swept.seeds - 1}"
        raise MddError(f"--first-seed {first_seed}: the sweep trained {used}, which chose its best; "
                       f"re-measure at seed {swept.seeds} or later")
    extra = tuple(str(get_task(tasks[0]).validate_schedule(s)) for s in args.schedule)
    if swept:
        found = tuple(r["schedule"] for r in swept.top(args.top))
        schedules = list(dict.fromkeys([str(get_task(tasks[0]).dv_schedule), *extra, *found]))
        if profile != swept.profile:
            raise MddError(f"--profile {profile}: the sweep trained the {swept.profile} profile; "
                           "re-measure it on that one")
    else:
        schedules = table_schedules(args.domain, extra)
    bc = args.bc or "bc" in args.only
    if args.only:
        unknown = set(args.only) - set(schedules) - {"bc"}
        if unknown:
            raise MddError(f"--only {', '.join(sorted(unknown))}: not among the table's schedules "
                           f"({', '.join(schedules)}, bc); add one with --schedule")
        schedules = [s for s in schedules if s in args.only]
    overrides = {**(swept.overrides if swept else {}), **parse_set_args(args.set)}
    if args.device is not None:
        overrides["train.device"] = args.device
    resolve(profile, None, overrides)  # bad profile or override: one line, before any work
    from mdd.cli import dataset_args

    return Request(args.domain, profile, tasks, schedules, range(first_seed, first_seed + args.seeds), bc,
                   overrides, args.episodes, dataset_args(getattr(args, "dataset", []), tasks))


def measured(ledger_path: Path | None) -> list:
    """What has been measured: the ledger's measurements, else the MLflow store's (none if no store)."""
    if ledger_path is not None:
        from mdd.report import ledger
        from mdd.report.tables import measurements

        return measurements(ledger.read(ledger_path)) if ledger_path.exists() else []
    from mdd.report.build import store_uri
    from mdd.report.tables import measured_runs

    try:
        return measured_runs(store_uri(None))
    except MddError:
        return []  # no store yet: everything is missing


def run_dir(out: Path, run: PlannedRun, cfg) -> Path:
    """OUT/TASK/SCHEDULE/HASH/seedN, HASH the ledger's hash of what the run's config ``cfg``
    (``Request.config``) computes: a request with other settings (steps, a variant) never resumes
    this one's checkpoint."""
    from mdd.report.ledger import config_hash

    setting = config_hash(cfg.to_dict())
    return out / run.task / (run.schedule.replace(",", "_") or run.method) / setting / f"seed{run.seed}"


def run_missing(request: Request, todo: list[PlannedRun], out: Path, ledger_path: Path | None,
                track: bool = True, progress: bool = True) -> tuple[int, int]:
    """Train and evaluate each run of ``todo`` that no other process holds and that is still missing;
    returns (runs done here, runs left to others)."""
    from filelock import FileLock, Timeout

    from mdd import checkpoint
    from mdd.data import defaults
    from mdd.evaluate import evaluate
    from mdd.tasks import get_task
    from mdd.train import train

    done = skipped = 0
    for k, run in enumerate(todo, 1):
        task, cfg = get_task(run.task), request.config(run)
        folder = run_dir(out, run, cfg)
        folder.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(folder / LOCK_NAME))
        try:
            lock.acquire(timeout=0)
        except Timeout:
            print(f"[{k}/{len(todo)}] {run.name}: another process has it", flush=True)
            skipped += 1
            continue
        try:
            if not request.still_missing(measured(ledger_path), run):
                print(f"[{k}/{len(todo)}] {run.name}: measured meanwhile", flush=True)
                continue
            if run.task in request.datasets:
                from mdd.cli import resolve_dataset

                dataset, source = resolve_dataset(task, request.datasets[run.task])
            else:
                dataset, source = defaults.default_dataset(task, cfg.data.size or None, 0, progress, None)
            schedule = task.validate_schedule(run.schedule or str(task.dv_schedule))
            train(task, schedule, cfg, dataset, folder, resume=(folder / checkpoint.NAME).exists(),
                  profile=request.profile, dataset_source=source, method=run.method, progress=progress,
                  track=track)
            res = evaluate(folder, request.episodes, progress=progress, track=track)
            if ledger_path is not None:
                from mdd.report import ledger

                ledger.append(ledger_path, [ledger.record_from_run(folder, res)])
            done += 1
            print(f"[{k}/{len(todo)}] {run.name}: normalized {res.normalized_mean:.1f} ± {res.normalized_se:.1f} "
                  f"({res.episodes} episodes, {res.seconds:.0f} s)", flush=True)
        finally:
            lock.release()
    return done, skipped
