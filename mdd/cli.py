"""Console scripts: mdd-data, mdd-train, mdd-eval, mdd-sweep, mdd-report.

User errors (unknown task, bad schedule, malformed dataset or config, foreign checkpoint) print
one line on stderr and exit with code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Callable

from mdd.errors import ConfigError, MddError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """One-line errors, defaults shown in --help, and --version on every command."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Help)
        super().__init__(*args, **kwargs)
        self.add_argument("--version", action="version", version=_version())

    def error(self, message: str) -> None:  # one line instead of usage + message
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a default where there is one to show and the help does not already say it."""

    def _get_help_string(self, action):
        if action.default in (None, False, [], argparse.SUPPRESS) or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def _version() -> str:
    from mdd import __version__, provenance

    return f"mdd {__version__} ({provenance.commit()}, recipe {provenance.RECIPE})"


def _profiles() -> list[str]:
    from mdd.config import PROFILES

    return list(PROFILES)


def _domains() -> str:
    from mdd.tasks import domain_names

    return ", ".join(domain_names())


def _quiet() -> None:
    warnings.filterwarnings("ignore")
    os.environ.setdefault("PYTHONWARNINGS", "ignore")


def _run(prog: str, body: Callable[[argparse.Namespace], int], parser: argparse.ArgumentParser,
         argv: list[str] | None) -> int:
    args = parser.parse_args(argv)
    _quiet()
    try:
        return body(args)
    except MddError as exc:
        from mdd.redact import redact

        print(f"{prog}: error: {redact(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def _add_device(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--device", default=None, metavar="{auto,cpu,cuda,cuda:N}",
                   help=f"{what}; auto = CUDA when torch sees a GPU (sets train.device)")


def _device(spec: str | None) -> str | None:
    """``--device`` checked on this machine before any work: CUDA where there is none is bad input."""
    if spec is None:
        return None
    from mdd import device

    device.resolve(spec)
    return spec


def _add_size(p: argparse.ArgumentParser) -> None:
    p.add_argument("--size", "--steps", "--demos", dest="size", type=int, default=None,
                   help="dataset size: environment steps for mazes, demonstrations for Kitchen (default: the task's)")


def resolve_dataset(task, source: str | None, size: int | None = None, seed: int = 0, progress: bool = True,
                    root: Path | None = None):
    """Load ``source``, or the task's default dataset, generating it on first use into ``root``
    (default: MDD_DATA_DIR's datasets/)."""
    from mdd.data import defaults, loaders

    if source:
        ds = loaders.load_dataset(source, task)
        return ds.validate(f"dataset {source}", task.obs_dim, task.act_dim), source
    return defaults.default_dataset(task, size, seed, progress, root)


def dataset_args(values: list[str], tasks: list[str]) -> dict[str, str]:
    """``--dataset [TASK=]FILE|minari:ID`` (repeatable) as task -> source; a bare source only when
    the command has one task."""
    out: dict[str, str] = {}
    for value in values:
        task, sep, source = value.partition("=")
        if not sep or ":" in task or "/" in task or task.endswith(".hdf5"):
            if len(tasks) != 1:
                raise MddError(f"--dataset {value}: with {len(tasks)} tasks say which: --dataset TASK=FILE "
                               f"(tasks: {', '.join(tasks)})")
            task, source = tasks[0], value
        if task not in tasks:
            raise MddError(f"--dataset {value}: {task!r} is not one of this command's tasks ({', '.join(tasks)})")
        if task in out:
            raise MddError(f"--dataset: task {task} given twice")
        out[task] = source
    return out


# -- mdd-data -----------------------------------------------------------------------------------
def data_main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="mdd-data", description="Generate and inspect offline datasets.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    gen = sub.add_parser("generate", help="generate a task's dataset")
    gen.add_argument("task", help="a registered task (mdd-data tasks)")
    _add_size(gen)
    gen.add_argument("--seed", type=int, default=0, help="generator seed (the default datasets use 0)")
    gen.add_argument("--out", type=Path, default=None, help="output HDF5 file (default: in MDD_DATA_DIR)")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    info = sub.add_parser("info", help="summarize a dataset file")
    info.add_argument("path", help="an HDF5 dataset file")
    sub.add_parser("tasks", help="list the registered tasks")

    def body(args: argparse.Namespace) -> int:
        from mdd.data import loaders, storage
        from mdd.tasks import get_task, task_names

        if args.command == "tasks":
            print(f"{'task':<24} {'domain':<8} {'H':>3} {'DV stride':>9} {'span limit':>10} {'default dataset':>16}")
            for name in task_names():
                t = get_task(name)
                print(f"{name:<24} {t.domain:<8} {t.horizon:>3} {t.dv_stride:>9} {t.max_span:>10} "
                      f"{t.default_dataset_size:>10,} {t.dataset_unit}")
            return 0
        if args.command == "info":
            ds = loaders.load_dataset(args.path)
            print(json.dumps({"steps": len(ds), "obs_dim": ds.obs_dim, "act_dim": ds.act_dim,
                              "reward_sum": float(ds.rewards.sum()), "timeouts": int(ds.timeouts.sum()),
                              "terminals": int(ds.terminals.sum()), "meta": ds.meta}, indent=2, default=str))
            return 0
        task = get_task(args.task)
        size = task.default_dataset_size if args.size is None else args.size
        if size < 1:
            raise MddError(f"dataset size {size} must be >= 1")
        from mdd.data.defaults import default_path

        out = args.out or default_path(task, size, args.seed)  # where training looks for this size and seed
        start = time.perf_counter()
        ds = task.generate_dataset(size, seed=args.seed, progress=not args.quiet)
        storage.save(ds, out)
        print(f"wrote {out}: {len(ds)} steps in {time.perf_counter() - start:.1f} s")
        return 0

    return _run("mdd-data", body, parser, argv)


# -- mdd-train ----------------------------------------------------------------------------------
def train_main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="mdd-train", description="Train a mixed-density planner on one task.")
    parser.add_argument("task", help="a registered task (mdd-data tasks)")
    parser.add_argument("--schedule", default=None, help="jumps, e.g. 4x10,6x21 (default: the task's DV stride)")
    parser.add_argument("--method", default="mdd", choices=("mdd", "bc"),
                        help="mdd: the diffusion planner (default); bc: the behaviour-cloning baseline (bc.* config)")
    parser.add_argument("--profile", default="cpu", choices=_profiles(), help="named settings (mdd/config.py)")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                        help="override any config value, e.g. --set train.steps=2000 (repeatable)")
    parser.add_argument("--dataset", default=None, help="HDF5 file or minari:<id> (default: generated)")
    parser.add_argument("--dataset-size", type=int, default=None,
                        help="size of a generated default dataset (default: the profile's data.size, else the task's)")
    parser.add_argument("--out", type=Path, default=None, help="run directory (default: runs/<task>/<schedule>)")
    parser.add_argument("--resume", action="store_true", help="continue from the run directory's checkpoint")
    parser.add_argument("--eval-at", default=None, metavar="STEPS",
                        help="evaluate at these steps on the way (comma-separated, e.g. 2500,5000,10000): a learning curve")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per --eval-at evaluation (default: eval.episodes)")
    parser.add_argument("--ledger", type=Path, default=None, help="append each --eval-at evaluation to this results ledger")
    parser.add_argument("--no-mlflow", action="store_true", help="do not track the run in MLflow")
    parser.add_argument("--quiet", action="store_true", help="no progress bar or per-step output")
    _add_device(parser, "where to train (default: the config's train.device, auto; a resumed run may move)")

    def body(args: argparse.Namespace) -> int:
        from mdd.config import parse_set_args, resolve
        from mdd.tasks import get_task
        from mdd.train import train

        device = _device(args.device)

        task = get_task(args.task)
        if args.method == "bc" and args.schedule:
            raise MddError("--schedule does not apply to --method bc")
        schedule = task.validate_schedule(args.schedule or task.dv_schedule)
        if args.resume and args.set:
            raise MddError("--set cannot change a resumed run: it continues with its checkpoint's config")
        cfg = resolve(args.profile, task.overrides_for(args.profile), parse_set_args(args.set))
        task.check_config(cfg)
        _device(device or (None if args.resume else cfg.train.device))  # no CUDA here: one line, before any work
        label = str(schedule).replace(",", "_") if args.method == "mdd" else args.method
        run_dir = args.out or Path("runs") / task.name / label
        done = 0
        if args.resume:  # the checkpoint's config and step, not the profile's, bound the curve
            cfg, done = _checkpoint_config(run_dir)
        budgets = _eval_steps(args.eval_at, cfg.bc.steps if args.method == "bc" else cfg.train.steps)
        passed = [b for b in budgets if b < done or (b == done and (run_dir / f"eval-step{b}.json").exists())]
        if passed:
            print(f"--eval-at {','.join(map(str, passed))}: passed by the checkpoint at step {done}, not evaluated again")
        budgets = [b for b in budgets if b not in passed]
        size = args.dataset_size or cfg.data.size or None
        ds, source = resolve_dataset(task, args.dataset, size, progress=not args.quiet)
        if args.method == "mdd":
            task.check_trainable(ds, schedule)
        resume = args.resume
        for stop in budgets or [None]:
            result = train(task, schedule, cfg, ds, run_dir, resume=resume, profile=args.profile,
                           dataset_source=source, progress=not args.quiet, track=not args.no_mlflow,
                           stop_after=stop, method=args.method, device_override=device)
            resume = True
            if stop is not None:
                _evaluate_and_record(run_dir, args.episodes, args.ledger, args.no_mlflow, args.quiet, device)
        print(f"trained {task.name} {schedule if args.method == 'mdd' else args.method} to step {result.step} in {result.seconds:.0f} s -> {result.run_dir}")
        return 0

    return _run("mdd-train", body, parser, argv)


def _checkpoint_config(run_dir: Path):
    """The config and step of the checkpoint a resumed run continues from."""
    from mdd import checkpoint
    from mdd.config import Config

    state = checkpoint.load(Path(run_dir) / checkpoint.NAME)
    return Config.from_dict(json.loads(state["config"])), int(state["step"])


def _eval_steps(text: str | None, total: int) -> list[int]:
    if not text:
        return []
    try:
        steps = sorted({int(float(x)) for x in text.split(",") if x.strip()})
    except ValueError:
        raise MddError(f"--eval-at {text!r} is not a comma-separated list of steps") from None
    if not steps or steps[0] < 1 or steps[-1] > total:
        raise MddError(f"--eval-at steps must lie in 1..train.steps ({total}), got {text!r}")
    return steps


def _evaluate_and_record(run_dir: Path, episodes: int | None, ledger: Path | None, no_mlflow: bool,
                         quiet: bool, device: str | None = None) -> None:
    from mdd.evaluate import evaluate

    result = evaluate(run_dir, episodes, progress=not quiet, track=not no_mlflow, device=device)
    print(result.summary(), flush=True)
    if ledger is not None:
        from mdd.report import ledger as results

        results.append(ledger, [results.record_from_run(run_dir, result)])


# -- mdd-eval -----------------------------------------------------------------------------------
def eval_main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="mdd-eval", description="Evaluate a trained run under its task's protocol.")
    parser.add_argument("run_dir", type=Path, help="a run directory (holds checkpoint.pt)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="evaluation episodes (default: the run's eval.episodes: 150 paper, 20 cpu, 10 quick, 2 smoke)")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed: episode seeds and the planner's noise")
    parser.add_argument("--num-envs", type=int, default=None, help="environments stepped in parallel")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                        help="override planning settings, e.g. --set plan.candidates=32")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--ledger", type=Path, default=None, help="append the evaluation to this results ledger")
    parser.add_argument("--diagnose", action="store_true",
                        help="no episodes: check the inverse dynamics and the plans on the run's data (mdd/diagnose.py)")
    parser.add_argument("--dataset", default=None, help="with --diagnose: data to check on (default: the run's)")
    parser.add_argument("--no-mlflow", action="store_true", help="do not log the evaluation to the run's MLflow run")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_device(parser, "where to evaluate (default: the device the run trained on)")

    def body(args: argparse.Namespace) -> int:
        from dataclasses import asdict

        from mdd.config import parse_set_args
        from mdd.evaluate import evaluate

        device = _device(args.device)
        if args.diagnose:
            from mdd.diagnose import diagnose_run

            result = diagnose_run(args.run_dir, args.dataset, seed=args.seed, overrides=parse_set_args(args.set),
                                  device=device)
            print(result.to_json() if args.json else result.to_markdown())
            return 0
        if args.episodes is not None and args.episodes < 1:
            raise MddError(f"--episodes {args.episodes} must be >= 1")
        if args.num_envs is not None and args.num_envs < 1:
            raise MddError(f"--num-envs {args.num_envs} must be >= 1")
        result = evaluate(args.run_dir, args.episodes, args.seed, args.num_envs, parse_set_args(args.set),
                          progress=not (args.quiet or args.json), track=not args.no_mlflow, device=device)
        if args.ledger is not None:
            from mdd.report import ledger

            ledger.append(args.ledger, [ledger.record_from_run(args.run_dir, result)])
        print(json.dumps(asdict(result), indent=2) if args.json else result.summary())
        return 0

    return _run("mdd-eval", body, parser, argv)


# -- mdd-sweep ----------------------------------------------------------------------------------
def sweep_main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="mdd-sweep", description="Search piecewise jump schedules for a domain with Optuna on Ray.")
    parser.add_argument("domain", help=f"a registered domain: {_domains()}")
    parser.add_argument("--trials", type=int, default=20, help="schedules to train, references included (a schedule proposed again is not trained twice "
                        "and not counted)")
    parser.add_argument("--workers", type=int, default=1, help="trials run concurrently")
    parser.add_argument("--seeds", type=int, default=1, help="training seeds per trial")
    parser.add_argument("--profile", default=None, choices=_profiles(), help="training profile (default: the search space's)")
    parser.add_argument("--space", type=Path, default=None, help="search-space YAML (default: sweeps/<domain>.yaml, shipped with the package)")
    parser.add_argument("--out", type=Path, default=None, help="sweep directory (default: runs/sweeps/<domain>)")
    parser.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else local Ray)")
    parser.add_argument("--storage", default=None, help="Optuna storage URL (default: SQLite in the sweep directory)")
    parser.add_argument("--seed", type=int, default=0, help="sampler seed")
    parser.add_argument("--episodes", type=int, default=None, help="final evaluation episodes per task")
    parser.add_argument("--rungs", type=int, default=None,
                        help="training pieces per trial, evaluated in between for pruning (default: the space's; 1: none)")
    for flag, help_ in (("--jump-low", "smallest K"), ("--jump-high", "largest K"),
                        ("--segments-min", "fewest segments"), ("--segments-max", "most segments"),
                        ("--span-min", "shortest span"), ("--span-max", "longest span")):
        parser.add_argument(flag, type=int, default=None, help=f"override the space's {help_}")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=[], help="config override for every trial")
    parser.add_argument("--tasks", default=None, help="comma-separated subset of the domain's tasks (default: all)")
    parser.add_argument("--storage-path", type=Path, default=None, metavar="DIR",
                        help="a directory every node mounts: trial directories, checkpoints and datasets live there "
                             "(needed on a cluster of several nodes)")
    parser.add_argument("--dataset", action="append", default=[], metavar="[TASK=]FILE|minari:ID",
                        help="train on your own data (D4RL keys, or a local Minari dataset) instead of the generated "
                             "default; TASK= picks the task when the sweep has several (repeatable)")
    parser.add_argument("--wait-for-nodes", type=float, default=0.0, metavar="SECONDS",
                        help="a cluster short of --workers' CPUs/GPUs: wait this long for nodes to join (default: "
                             "refuse at once)")
    parser.add_argument("--pending-timeout", type=float, default=None, metavar="SECONDS",
                        help="give up a trial whose worker no node has room for after this long (default 900)")
    parser.add_argument("--no-ray", action="store_true", help="run trials one by one in this process")
    parser.add_argument("--no-mlflow", action="store_true", help="track nothing in MLflow")
    _add_device(parser, "where the trials train and evaluate (auto: CUDA when the Ray cluster has GPUs; "
                        "train.gpus sets each trial's share, default 1 on CUDA)")

    def body(args: argparse.Namespace) -> int:
        from mdd.config import parse_set_args, resolve
        from mdd.sweep.results import failed_trials, format_table, ranked, verdict
        from mdd.sweep.runner import SweepOptions, run_sweep
        from mdd.sweep.space import space_for
        from mdd.tasks import domain_tasks

        for flag, value in (("--episodes", args.episodes), ("--rungs", args.rungs)):
            if value is not None and value < 1:  # 0 would mean "the space's own" further down
                raise ConfigError(f"{flag} {value} must be >= 1")
        tasks = domain_tasks(args.domain)
        space = space_for(args.domain, args.space).with_overrides(
            profile=args.profile, episodes=args.episodes, jump_low=args.jump_low, jump_high=args.jump_high,
            min_segments=args.segments_min, max_segments=args.segments_max, span_min=args.span_min,
            span_max=args.span_max, rungs=args.rungs)
        overrides = parse_set_args(args.set)
        if args.device is not None:
            overrides["train.device"] = args.device
        cfg = resolve(space.profile, tasks[0].overrides_for(space.profile), {**space.overrides, **overrides})
        for task in tasks:
            task.check_config(cfg)
        out = args.out or Path("runs") / "sweeps" / args.domain
        opts = SweepOptions(domain=args.domain, trials=args.trials, space=space, out=out, workers=args.workers,
                            seeds=args.seeds, resume=args.resume, address=args.address, storage=args.storage,
                            use_ray=not args.no_ray, seed=args.seed, track=not args.no_mlflow, overrides=overrides,
                            tasks=args.tasks.split(",") if args.tasks else None, storage_path=args.storage_path,
                            wait_for_nodes=args.wait_for_nodes)
        opts.datasets = dataset_args(args.dataset, [t.name for t in opts.domain_tasks()])
        if args.pending_timeout is not None:
            if args.pending_timeout <= 0:
                raise ConfigError(f"--pending-timeout {args.pending_timeout:g} must be > 0")
            opts.pending_timeout = args.pending_timeout

        def ensure_dataset(task, root: Path | None):
            """Before any worker starts: the dataset exists and the references can train on it."""
            from mdd.data.defaults import DatasetRef

            task.reference_scores()  # computed once here rather than by every worker
            user = opts.datasets.get(task.name)
            size = cfg.data.size or task.default_dataset_size
            ds, source = resolve_dataset(task, user, size, root=root)
            task.check_trainable(ds, task.dv_schedule)
            if user:  # every node reads it where the driver put it, checked by its content hash
                return DatasetRef.shared(task, ds, source, root)
            return DatasetRef.of(task, ds, source, size)

        start = time.perf_counter()
        fresh = not args.resume and not out.exists()
        try:
            study = run_sweep(opts, ensure_dataset, echo=lambda line: print(line, flush=True))
        except MddError:
            if fresh and not any(p.is_dir() for p in (out / "trials").glob("*")):
                import shutil

                shutil.rmtree(out, ignore_errors=True)  # refused before any trial: leave nothing behind
            raise
        wall = time.perf_counter() - start
        from mdd.sweep.results import trial_seconds

        trained = len(trial_seconds(study))
        print(f"\n{args.domain} sweep ({len(study.trials)} trials in the study, {trained} trained in {wall:.0f} s: "
              f"{3600 * trained / max(wall, 1e-9):.1f} trials per hour) -> {out}")
        rows = ranked(study)
        print(format_table(rows))
        told = verdict(rows)
        if told:
            print(told)
        failures = failed_trials(study)
        if failures:
            print(f"{len(failures)} trial(s) failed:")
            for number, schedule, error in failures:
                print(f"  trial {number:>3} {schedule:<24} {error[:160]}")
        if opts.track:
            from mdd import tracking

            command, page = tracking.dashboard("mdd-sweep")
            print(f"dashboard: {command}, then open {page}" if command else f"dashboard: {page}")
        if not rows:
            print(f"mdd-sweep: no trial finished ({len(failures)} failed)", file=sys.stderr)
            return 1
        return 0

    return _run("mdd-sweep", body, parser, argv)


# -- mdd-report ---------------------------------------------------------------------------------
def report_main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="mdd-report", description="Rebuild the paper's tables and figures from the MLflow store.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    tab = sub.add_parser("tables", help="Tables 1 and 2 (Markdown, LaTeX, CSV) and figures")
    tab.add_argument("--out", type=Path, default=None,
                     help="output folder (default: reports/ with --ledger; runs/report/ from an MLflow store, so the "
                          "committed reports/ are rebuilt only from the committed ledger unless --out says so)")
    tab.add_argument("--store", default=None, help="MLflow tracking URI (default: MLFLOW_TRACKING_URI, else the project's)")
    tab.add_argument("--sweep", type=Path, action="append", default=None,
                     help="a sweep folder, or the snapshot a report wrote of one (sweep-NAME.json): its best schedules "
                          "against DV and the hand-picked ones at seeds it never trained, and its figures (repeatable; "
                          "default: runs/sweeps/*, and the snapshots in --out of sweeps not there)")
    tab.add_argument("--top", type=int, default=3, help="a sweep's best schedules in its table (default 3)")
    tab.add_argument("--ledger", type=Path, default=None,
                     help="read a results ledger (e.g. reports/runs.jsonl) instead of the MLflow store")
    tab.add_argument("--no-figures", action="store_true", help="tables and CSVs only")
    exp = sub.add_parser("export", help="append the MLflow store's evaluated runs to a results ledger")
    exp.add_argument("--store", default=None, help="MLflow tracking URI (default: MLFLOW_TRACKING_URI, else the project's)")
    exp.add_argument("--ledger", type=Path, default=Path("reports") / "runs.jsonl",
                     help="ledger file (default: reports/runs.jsonl)")
    abl = sub.add_parser("ablations", help="train and evaluate the runs Tables 1 and 2 still lack, seed by seed")
    abl.add_argument("--domain", required=True, help=f"the domain whose table runs to complete: {_domains()}")
    abl.add_argument("--profile", default=None, choices=_profiles(),
                     help="named settings (mdd/config.py; default: cpu, with --sweep the sweep's)")
    abl.add_argument("--tasks", default=None, help="comma-separated tasks of the domain (default: all of them)")
    abl.add_argument("--seeds", type=int, default=1,
                     help="training seeds per run, train.seed FIRST..FIRST+N-1 (default 1)")
    abl.add_argument("--first-seed", type=int, default=None, metavar="FIRST",
                     help="the first training seed (default 0; with --sweep, the first seed the sweep never trained)")
    abl.add_argument("--sweep", type=Path, default=None, metavar="DIR",
                     help="re-measure a sweep: its best --top schedules, DV's and --schedule's on the sweep's tasks, "
                          "profile and overrides (--set adds to them), at seeds it never trained")
    abl.add_argument("--top", type=int, default=3, help="with --sweep: how many of its best schedules (default 3)")
    abl.add_argument("--schedule", action="append", default=[],
                     help="a schedule to run beside DV's, the paper's and the DV-J ablations (repeatable; e.g. "
                          "Table 1's MDD row where the paper states none)")
    abl.add_argument("--only", action="append", default=[], metavar="SCHEDULE",
                     help="run only these of the table's schedules (repeatable; 'bc' for the BC baseline)")
    abl.add_argument("--bc", action="store_true", help="the BC baseline too (Table 1's BC row)")
    abl.add_argument("--episodes", type=int, default=None, help="evaluation episodes (default: the profile's)")
    abl.add_argument("--dataset", action="append", default=[], metavar="[TASK=]FILE|minari:ID",
                     help="train and evaluate on your own data instead of the generated default (repeatable)")
    abl.add_argument("--set", action="append", metavar="KEY=VALUE", default=[], help="config override (repeatable)")
    abl.add_argument("--out", type=Path, default=Path("runs") / "ablations",
                     help="run folders, OUT/TASK/SCHEDULE/HASH/seedN, HASH that of the run's settings (the ledger's "
                          "config_hash; default: runs/ablations); an unfinished one resumes, "
                          "and processes given the same request share its runs (each claims a run under a lock)")
    abl.add_argument("--dry-run", action="store_true", help="list what is missing and stop")
    abl.add_argument("--ledger", type=Path, default=None,
                     help="what has been measured: a results ledger (e.g. reports/runs.jsonl) instead of the MLflow store; "
                          "each new evaluation is appended to it")
    abl.add_argument("--no-mlflow", action="store_true", help="do not track the runs in MLflow")
    abl.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_device(abl, "where to train and evaluate")
    ret = sub.add_parser("retire", help="mark ledger records as superseded: kept in the ledger, left out of the tables")
    ret.add_argument("ids", nargs="+", help="record ids (the ledger's id field, e.g. RUN@2000)")
    ret.add_argument("--why", required=True, help="the reason, kept in each record (e.g. 're-run at recipe 2')")
    ret.add_argument("--ledger", type=Path, default=Path("reports") / "runs.jsonl", help="the results ledger")

    def retire_body(args: argparse.Namespace) -> int:
        from mdd.report import ledger

        marked = ledger.retire(args.ledger, args.ids, args.why)
        print(f"retired {marked} record(s) in {args.ledger} ({len(set(args.ids)) - marked} already retired)")
        return 0

    def tables_body(args: argparse.Namespace) -> int:
        from mdd.report.build import build

        if args.ledger is not None and args.store is not None:
            raise MddError("--ledger and --store are two sources: give one")
        out = args.out or (Path("reports") if args.ledger is not None else Path("runs") / "report")
        if args.top < 1:
            raise MddError(f"--top {args.top}: show at least 1 schedule")
        markdown, paths = build(out, args.store, args.sweep, with_figures=not args.no_figures,
                                ledger_path=args.ledger, top=args.top)
        print(markdown)
        print(f"wrote {len(paths)} files under {out}/: " + ", ".join(p.name for p in paths))
        return 0

    def ablations_body(args: argparse.Namespace) -> int:
        from mdd.report import ablations

        _device(args.device)  # CUDA asked for where there is none: one line
        request = ablations.request_from_args(args)
        todo = request.missing(ablations.measured(args.ledger))
        for run in todo:
            data = request.data(run.task)
            print(f"missing: {run.name} ({request.profile}" + (f", on {data}" if data != "generated" else "") + ")")
        if args.dry_run or not todo:
            print(f"{len(todo)} runs missing" if todo else "the tables have every run asked for")
            return 0
        done, left = ablations.run_missing(request, todo, args.out, args.ledger, track=not args.no_mlflow,
                                           progress=not args.quiet)
        print(f"{done} runs measured here" + (f", {left} left to the processes that hold them" if left else ""))
        return 0

    def export_body(args: argparse.Namespace) -> int:
        from mdd.report import ledger
        from mdd.report.build import store_uri

        if args.ledger.exists():
            ledger.read(args.ledger)  # a malformed ledger is refused before the store is read
        records = ledger.from_store(store_uri(args.store), progress=True)
        added = ledger.append(args.ledger, records)
        print(f"{args.ledger}: {added} new records ({len(records) - added} already there)")
        return 0

    def body(args: argparse.Namespace) -> int:
        return {"tables": tables_body, "export": export_body, "ablations": ablations_body, "retire": retire_body}[args.command](args)

    return _run("mdd-report", body, parser, argv)
