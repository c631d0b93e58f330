"""Console scripts: mdd-data, mdd-train, mdd-eval.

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

from mdd.errors import MddError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line instead of usage + message
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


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
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def _add_size(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", "--episodes", dest="size", type=int, default=None,
                   help="dataset size (environment steps for mazes, demonstrations for Kitchen); default: the task's")


def resolve_dataset(task, source: str | None, size: int | None = None, seed: int = 0, progress: bool = True):
    """Load ``source``, or the task's default dataset, generating it into MDD_DATA_DIR on first use."""
    from mdd.data import loaders, storage

    if source:
        ds = loaders.load_dataset(source)
        return ds.validate(f"dataset {source}", task.obs_dim, task.act_dim), source
    size = size or task.default_dataset_size
    path = task.default_dataset_path()
    if size != task.default_dataset_size or seed:
        path = path.with_name(f"{task.name}-{size}-s{seed}.hdf5")
    if not path.exists():
        print(f"generating {task.name} dataset ({size}) into {path}", file=sys.stderr)
        storage.save(task.generate_dataset(size, seed=seed, progress=progress), path)
    ds = loaders.load_dataset(str(path))
    return ds.validate(f"dataset {path}", task.obs_dim, task.act_dim), str(path)


# -- mdd-data -----------------------------------------------------------------------------------
def data_main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="mdd-data", description="Generate and inspect offline datasets.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    gen = sub.add_parser("generate", help="generate a task's dataset")
    gen.add_argument("task")
    _add_size(gen)
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--out", type=Path, default=None, help="output HDF5 file (default: in MDD_DATA_DIR)")
    gen.add_argument("--quiet", action="store_true")
    info = sub.add_parser("info", help="summarize a dataset file")
    info.add_argument("path")
    sub.add_parser("tasks", help="list the registered tasks")

    def body(args: argparse.Namespace) -> int:
        from mdd.data import loaders, storage
        from mdd.tasks import get_task, task_names

        if args.command == "tasks":
            print("\n".join(task_names()))
            return 0
        if args.command == "info":
            ds = loaders.load_dataset(args.path)
            print(json.dumps({"steps": len(ds), "obs_dim": ds.obs_dim, "act_dim": ds.act_dim,
                              "reward_sum": float(ds.rewards.sum()), "timeouts": int(ds.timeouts.sum()),
                              "terminals": int(ds.terminals.sum()), "meta": ds.meta}, indent=2, default=str))
            return 0
        task = get_task(args.task)
        size = args.size or task.default_dataset_size
        if size < 1:
            raise MddError(f"dataset size {size} must be >= 1")
        out = args.out or task.default_dataset_path()
        start = time.perf_counter()
        ds = task.generate_dataset(size, seed=args.seed, progress=not args.quiet)
        storage.save(ds, out)
        print(f"wrote {out}: {len(ds)} steps in {time.perf_counter() - start:.1f} s")
        return 0

    return _run("mdd-data", body, parser, argv)


# -- mdd-train ----------------------------------------------------------------------------------
def train_main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="mdd-train", description="Train a mixed-density planner on one task.")
    parser.add_argument("task")
    parser.add_argument("--schedule", default=None, help="jumps, e.g. 4x10,6x21 (default: the task's DV stride)")
    parser.add_argument("--profile", default="cpu", help="smoke, cpu or paper (default: cpu)")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                        help="override any config value, e.g. --set train.steps=2000 (repeatable)")
    parser.add_argument("--dataset", default=None, help="HDF5 file or minari:<id> (default: generated)")
    parser.add_argument("--dataset-size", type=int, default=None, help="size of a generated default dataset")
    parser.add_argument("--out", type=Path, default=None, help="run directory (default: runs/<task>/<schedule>)")
    parser.add_argument("--resume", action="store_true", help="continue from the run directory's checkpoint")
    parser.add_argument("--no-mlflow", action="store_true", help="do not track the run in MLflow")
    parser.add_argument("--quiet", action="store_true")

    def body(args: argparse.Namespace) -> int:
        from mdd.config import parse_set_args, resolve
        from mdd.tasks import get_task
        from mdd.train import train

        task = get_task(args.task)
        schedule = task.validate_schedule(args.schedule or task.dv_schedule)
        cfg = resolve(args.profile, task.overrides_for(args.profile), parse_set_args(args.set))
        run_dir = args.out or Path("runs") / task.name / str(schedule).replace(",", "_")
        ds, source = resolve_dataset(task, args.dataset, args.dataset_size, progress=not args.quiet)
        result = train(task, schedule, cfg, ds, run_dir, resume=args.resume, profile=args.profile,
                       dataset_source=source, progress=not args.quiet, track=not args.no_mlflow)
        print(f"trained {task.name} {schedule} to step {result.step} in {result.seconds:.0f} s -> {result.run_dir}")
        return 0

    return _run("mdd-train", body, parser, argv)


# -- mdd-eval -----------------------------------------------------------------------------------
def eval_main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="mdd-eval", description="Evaluate a trained run under its task's protocol.")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=None, help="environments stepped in parallel")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                        help="override planning settings, e.g. --set plan.candidates=32")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--no-mlflow", action="store_true")
    parser.add_argument("--quiet", action="store_true")

    def body(args: argparse.Namespace) -> int:
        from dataclasses import asdict

        from mdd.config import parse_set_args
        from mdd.evaluate import evaluate

        if args.episodes < 1:
            raise MddError(f"--episodes {args.episodes} must be >= 1")
        if args.num_envs is not None and args.num_envs < 1:
            raise MddError(f"--num-envs {args.num_envs} must be >= 1")
        result = evaluate(args.run_dir, args.episodes, args.seed, args.num_envs, parse_set_args(args.set),
                          progress=not (args.quiet or args.json), track=not args.no_mlflow)
        print(json.dumps(asdict(result), indent=2) if args.json else result.summary())
        return 0

    return _run("mdd-eval", body, parser, argv)
