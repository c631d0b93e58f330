"""The sweep driver: Optuna asks for schedules, Ray workers train and evaluate them.

Study state lives in Optuna storage in the sweep directory (SQLite by default, any Optuna
storage URL accepted), so ``--resume`` continues a killed sweep: finished trials are kept,
trials that were running when the driver died are marked failed ("interrupted") and their
schedules re-enqueued to continue from their checkpoints.

On a cluster of several nodes (``--address``) every trial may run anywhere: the study and the
MLflow store must be servers every node reaches, and the trials' directories (checkpoints,
eval.json, datasets) live under ``--storage-path``, a directory every node mounts. Trials run on
long-lived workers (Ray actors, ``RayExecutor``); a trial whose worker or node dies runs again on
the worker Ray restarts, from its last checkpoint in the same MLflow run; one whose retries are
spent is marked failed by the driver and its schedule re-enqueued (Optuna's heartbeat does not
cover ask/tell studies).
"""

from __future__ import annotations

import json
import os
import secrets
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import optuna

from mdd import atomic, device as devices, tracking
from mdd.config import resolve
from mdd.errors import ConfigError, MddError
from mdd.paths import default_tracking_uri
from mdd.redact import PASSWORD_ENV, redact, with_password, without_password
from mdd.schedule import Schedule
from mdd.sweep import prewarm
from mdd.sweep.lease import Lease
from mdd.sweep.space import ConstraintViolation, SearchSpace
from mdd.sweep.study_storage import open_storage
from mdd.sweep.results import (Heartbeat, counted_trials, expected_remaining, format_table, proposal_only, ranked,
                                verdict, warm_interval)
from mdd.sweep.trial import TrialResult, TrialSpec, run_trial
from mdd.sweep.workers import (PENDING_TIMEOUT, RayCluster, RayExecutor, WorkerLost, start_workers,
                                trial_device)
from mdd.tasks import domain_tasks

SWEEP_FILE = "sweep.json"
MARKER_FILE = ".sweep"  # in the trial root: the sweep's id
MAX_RESAMPLES = 200  # consecutive constraint violations before the space is declared impossible
MAX_REPEATS = 100  # consecutive proposals of measured schedules before the space is taken as exhausted
MAX_REQUEUES = 2  # times a schedule whose worker was lost (its retries spent) is enqueued again


@dataclass
class SweepOptions:
    domain: str
    trials: int
    space: SearchSpace
    out: Path
    workers: int = 1
    seeds: int = 1
    resume: bool = False
    address: str | None = None
    storage: str | None = None
    use_ray: bool = True
    seed: int = 0
    track: bool = True
    overrides: dict[str, Any] = field(default_factory=dict)
    tasks: list[str] | None = None  # a subset of the domain's tasks (default: all of them)
    storage_path: Path | None = None  # a directory every node mounts: trial dirs and datasets live there
    datasets: dict[str, str] = field(default_factory=dict)  # task -> the user's dataset (--dataset)
    wait_for_nodes: float = 0.0  # seconds to wait for a cluster to grow to --workers' resources
    pending_timeout: float = PENDING_TIMEOUT  # seconds a trial may wait for its worker to be placed

    def domain_tasks(self):
        tasks = domain_tasks(self.domain)
        if not self.tasks:
            return tasks
        unknown = sorted(set(self.tasks) - {t.name for t in tasks})
        if unknown:
            raise MddError(f"task {unknown[0]!r} is not a {self.domain} task: choose from {', '.join(t.name for t in tasks)}")
        return [t for t in tasks if t.name in self.tasks]


def _sampler(space: SearchSpace, seed: int) -> optuna.samplers.BaseSampler:
    if space.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=5)


def _pruner(space: SearchSpace) -> optuna.pruners.BasePruner:
    if space.pruner == "none" or space.rungs < 2:
        return optuna.pruners.NopPruner()
    if space.pruner == "wilcoxon":  # the trials report every rung episode (TrialSpec.paired)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.pruners.WilcoxonPruner(p_threshold=0.1)
    if space.pruner == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=1, max_resource=space.rungs - 1)
    return optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=0)


def references(tasks) -> dict[str, Schedule]:
    """DV's uniform stride and, where the paper gives one, its MDD schedule."""
    refs = {"DV": tasks[0].dv_schedule}
    if tasks[0].paper_schedule:
        refs["MDD (paper)"] = Schedule.parse(tasks[0].paper_schedule)
    return refs


class LocalReporter:
    def __init__(self, study: optuna.Study):
        self.study = study
        self.trials: dict[int, optuna.trial.Trial] = {}

    def report(self, number: int, value: float, step: int) -> bool:
        return self.report_values(number, {step: value})

    def report_values(self, number: int, values: dict[int, float]) -> bool:
        trial = self.trials[number]
        for step, value in values.items():
            trial.report(value, step)
        return trial.should_prune()


class Executor(Protocol):
    """Runs trial specs; ``poll`` returns finished (number, result-or-exception) pairs; ``slots``
    is how many trials it can hold at once (workers given up on leave it)."""

    slots: int

    def submit(self, spec: TrialSpec) -> None: ...

    def poll(self) -> list[tuple[int, TrialResult | BaseException]]: ...

    def shutdown(self) -> None: ...


class InProcessExecutor:
    """Sequential, in the driver's process: for debugging and tests (``--no-ray``)."""

    def __init__(self, reporter: LocalReporter, slots: int = 1):
        self.reporter, self.pending, self.slots = reporter, [], slots

    def submit(self, spec: TrialSpec) -> None:
        self.pending.append(spec)

    def poll(self):
        if not self.pending:
            return []
        spec = self.pending.pop(0)
        try:
            return [(spec.number, run_trial(spec, self.reporter))]
        except Exception as exc:  # a failing trial is recorded; the sweep goes on
            return [(spec.number, exc)]

    def shutdown(self) -> None:
        pass


def _local_url(url: str) -> bool:
    """A store URL that names a file of this machine (SQLite, a file store, a bare path)."""
    return url.startswith(("sqlite:", "file:")) or "://" not in url


def check_cluster(opts: SweepOptions, cluster: RayCluster) -> None:
    """On a cluster of several nodes, refuse stores and paths that only this machine has, before any trial."""
    nodes = cluster.nodes()
    if len(nodes) < 2:
        return
    n = len(nodes)
    storage, storage_path = opts.storage, opts.storage_path
    meta_path = opts.out / SWEEP_FILE
    if opts.resume and meta_path.exists():  # a resumed sweep keeps the stores it was started with
        meta = json.loads(meta_path.read_text())
        storage = meta["storage"]
        storage_path = Path(meta["storage_path"]) if meta.get("storage_path") else None
    if storage is None or _local_url(storage):
        what = "the default SQLite file in --out" if storage is None else redact(storage)
        raise ConfigError(f"a sweep on {n} nodes needs an Optuna storage every node reaches, not {what}: "
                          "pass --storage postgresql://USER@HOST/DB")
    uri = default_tracking_uri()
    if opts.track and _local_url(uri):
        raise ConfigError(f"a sweep on {n} nodes needs an MLflow server every node reaches, not "
                          f"MLFLOW_TRACKING_URI={uri}: set MLFLOW_TRACKING_URI=http://HOST:PORT "
                          "(mlflow server), or pass --no-mlflow")
    if storage_path is None:
        raise ConfigError(f"a sweep on {n} nodes needs --storage-path DIR, a directory every node mounts "
                          "(trial directories, checkpoints, datasets)")
    probe = storage_path / ".mdd-probe" / secrets.token_hex(8)
    probe.parent.mkdir(parents=True, exist_ok=True)
    probe.write_text("mdd")
    try:
        missing = cluster.unreached(probe)
    finally:
        probe.unlink(missing_ok=True)
    if missing:
        raise ConfigError(f"--storage-path {storage_path} is not visible on node(s) {', '.join(missing)}: "
                          "mount it on every node at the same path")


# -- the driver ------------------------------------------------------------------------------
def _settings(opts: SweepOptions) -> dict[str, Any]:
    """What a resumed sweep must share with its start: the space's content, the trials' config
    overrides, seeds and tasks (the device, trial count and workers may change)."""
    space = {k: v for k, v in asdict(opts.space).items() if k != "source"}
    overrides = {k: str(v) for k, v in opts.overrides.items() if k not in ("train.device", "train.gpus")}
    settings = {"space": space, "overrides": overrides, "seeds": opts.seeds,
                "tasks": sorted(opts.tasks) if opts.tasks else None}
    if opts.datasets:
        settings["datasets"] = dict(sorted(opts.datasets.items()))
    return json.loads(json.dumps(settings, default=str))


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k in sorted(set(old) | set(new)) for d in _differences(old.get(k), new.get(k), f"{prefix}{k}.")]
    shown = ["unset" if v is None else v for v in (old, new)]
    return [] if old == new else [f"{prefix.rstrip('.')} {shown[0]} -> {shown[1]}"]


def _prepare_dir(opts: SweepOptions) -> tuple[dict, str]:
    out = opts.out
    meta_path = out / SWEEP_FILE
    if opts.resume:
        if not meta_path.exists():
            raise MddError(f"nothing to resume: {out} holds no sweep (no {SWEEP_FILE})")
        meta = json.loads(meta_path.read_text())
        if meta["domain"] != opts.domain:
            raise MddError(f"{out} holds a {meta['domain']} sweep, not {opts.domain}")
        changed = _differences(meta["settings"], _settings(opts)) if "settings" in meta else []
        if changed:
            raise MddError(f"--resume continues {out}'s sweep as it was started; these differ: {'; '.join(changed)}")
        meta.setdefault("work_root", str((out / "trials").resolve()))
        # sweep.json holds the URL without its password: given again with --storage, or found where
        # the store's driver looks (PGPASSWORD, ~/.pgpass) or in MDD_STORAGE_PASSWORD
        given = opts.storage if opts.storage and without_password(opts.storage) == meta["storage"] else None
        return meta, given or with_password(meta["storage"])
    if meta_path.exists():
        raise MddError(f"{out} already holds a sweep: pass --resume to continue it, or another --out")
    out.mkdir(parents=True, exist_ok=True)
    storage = opts.storage or f"sqlite:///{(out / 'study.db').resolve()}"
    created = time.strftime("%Y-%m-%dT%H:%M:%S")
    # On shared storage each sweep gets its own folder, so two sweeps with one --storage-path never mix.
    work_root = (opts.storage_path / "trials" / f"{opts.domain}-{created.replace(':', '')}-{secrets.token_hex(3)}"
                 if opts.storage_path else out / "trials")
    meta = {"domain": opts.domain, "study_name": f"mdd-{opts.domain}", "storage": without_password(storage),
            "space": opts.space.source, "profile": opts.space.profile, "seeds": opts.seeds, "settings": _settings(opts),
            "created": created, "mlflow_run_id": None, "work_root": str(work_root.resolve()),
            "storage_path": str(opts.storage_path.resolve()) if opts.storage_path else None,
            "sweep_id": secrets.token_hex(8)}
    return meta, storage


def _write_meta(out: Path, meta: dict) -> None:
    atomic.write_json(out / SWEEP_FILE, meta, indent=2)


def run_sweep(opts: SweepOptions, ensure_dataset: Callable, echo: Callable[[str], None] = print) -> optuna.Study:
    """Run (or ``opts.resume``) the sweep. ``ensure_dataset(task, root)`` makes the task's dataset
    available before any trial (generated into ``root`` when that is given) and returns its DatasetRef."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    space, tasks = opts.space, opts.domain_tasks()
    if space.domain != opts.domain:
        raise ConfigError(f"{space.source}: domain {space.domain!r} does not match the sweep's {opts.domain!r}")
    if space.horizon != tasks[0].horizon:
        raise ConfigError(f"{space.source}: horizon {space.horizon} is not the {opts.domain} horizon {tasks[0].horizon}")
    if opts.trials < 1 or opts.workers < 1 or opts.seeds < 1:
        raise ConfigError("--trials, --workers and --seeds must be >= 1")
    profile_cfg = resolve(space.profile, tasks[0].overrides_for(space.profile), {**space.overrides, **opts.overrides})
    _stop_on_sigterm()
    cpus = max(1, profile_cfg.train.threads)
    if opts.use_ray and not (opts.address or os.environ.get("RAY_ADDRESS")):
        _start_kernel_build(profile_cfg)
    cluster = RayCluster(opts.address, max(opts.workers * cpus, os.cpu_count() or 1), cpus) if opts.use_ray else None
    _stop_on_sigterm()  # again: ray.init installs a C++ handler that aborts the driver on SIGTERM
    try:
        if cluster is not None:
            check_cluster(opts, cluster)
        device, gpus = trial_device(profile_cfg, cluster)
        if cluster is not None:
            cluster.check_capacity(opts.workers, cpus, gpus, opts.wait_for_nodes, echo)
        return _run_study(opts, ensure_dataset, echo, profile_cfg, cluster, cpus, device, gpus)
    finally:
        if cluster is not None:
            cluster.shutdown()


class Stopped(KeyboardInterrupt):
    """SIGTERM: stop as Ctrl-C does (running trials failed and re-enqueued, open runs KILLED)."""


def _stop_on_sigterm() -> None:
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return

    def handler(signum, frame):
        raise Stopped()

    signal.signal(signal.SIGTERM, handler)


def _start_kernel_build(cfg) -> None:
    """On a local cluster of CPU workers, build mdd's CPU kernels (cold: about 35 s on 2 cores) in
    this process while Ray and the workers start; each worker's warm-up then waits on the build's
    lock and loads the result instead of starting the build itself."""
    import threading

    if devices.resolve(cfg.train.device) != "cpu" or not (cfg.train.compile or cfg.plan.compile):
        return

    def build():
        try:
            from mdd import kernels

            kernels.prepare()
        except Exception:  # noqa: BLE001 (the workers build, or report, it themselves)
            pass

    threading.Thread(target=build, name="mdd-kernel-build", daemon=True).start()


def _run_study(opts, ensure_dataset, echo, profile_cfg, cluster, cpus, device, gpus) -> optuna.Study:
    space = opts.space
    meta, storage = _prepare_dir(opts)
    try:
        study = optuna.create_study(study_name=meta["study_name"], storage=open_storage(storage, echo),
                                    direction="maximize",
                                    sampler=_sampler(space, opts.seed), pruner=_pruner(space),
                                    load_if_exists=opts.resume)
    except optuna.exceptions.DuplicatedStudyError:
        raise MddError(f"storage {redact(storage)} already has a study {meta['study_name']}: pass --resume") from None
    except Exception as exc:
        hint = (f": its password goes in PGPASSWORD, ~/.pgpass or {PASSWORD_ENV}"
                if "password" in str(exc).lower() else "")
        raise MddError(f"cannot open Optuna storage {redact(storage)} ({exc.__class__.__name__}){hint}") from None

    with Lease(study):  # before anything touches the study's trials
        return _run_leased(opts, ensure_dataset, echo, profile_cfg, cluster, cpus, device, gpus, study, meta)


def _run_leased(opts, ensure_dataset, echo, profile_cfg, cluster, cpus, device, gpus, study, meta) -> optuna.Study:
    space, tasks = opts.space, opts.domain_tasks()
    refs = references(tasks)
    if opts.resume:  # a restarted seeded sampler would replay the proposals it made before the kill
        study.sampler = _sampler(space, opts.seed + len(study.trials))
    if not opts.resume:
        for label, sched in refs.items():
            study.enqueue_trial(space.params_for(sched), user_attrs={"reference": label, "schedule": str(sched)},
                                skip_if_exists=True)
    else:
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
            optuna.trial.Trial(study, t._trial_id).set_user_attr("interrupted", True)
            study.tell(t.number, state=optuna.trial.TrialState.FAIL)
            _requeue(study, t)
            echo(f"trial {t.number} ({t.user_attrs.get('schedule', '?')}) was interrupted: re-enqueued")

    # The trials check, on their nodes, that their root is this one (mdd.sweep.trial.check_node).
    meta.setdefault("sweep_id", secrets.token_hex(8))  # sweeps started before the check had none
    marker = Path(meta["work_root"]) / MARKER_FILE
    atomic.write_text(marker, meta["sweep_id"])
    root = Path(meta["storage_path"]) / "datasets" if meta.get("storage_path") else None
    datasets = {t.name: ensure_dataset(t, root) for t in tasks}
    # Started now (not before the datasets exist: a generation holds no cluster resources), they warm
    # up while the driver starts its MLflow run.
    compiled_on_cpu = device == "cpu" and (profile_cfg.train.compile or profile_cfg.plan.compile)
    workers = start_workers(cluster, opts.workers, cpus, gpus, compiled_on_cpu, opts.track) if cluster is not None else []
    meta.update({"trials": opts.trials, "workers": opts.workers, "device": device, "gpus_per_trial": gpus})
    overrides = {**space.overrides, **opts.overrides, "train.device": device}
    with tracking.run("mdd-sweep", run_name=f"sweep {opts.domain}", run_id=meta.get("mlflow_run_id"),
                      params={"domain": opts.domain, "trials": opts.trials, "profile": space.profile,
                              "seeds": opts.seeds, "space": space.source, "workers": opts.workers},
                      tags={"mdd.kind": "sweep", "mdd.domain": opts.domain}, enabled=opts.track) as parent:
        meta["mlflow_run_id"] = parent.run_id
        _write_meta(opts.out, meta)
        reporter = LocalReporter(study)
        compiled = compiled_on_cpu
        executor: Executor = (RayExecutor(cluster, reporter, workers, echo,
                                          spawn=lambda exclude: start_workers(cluster, 1, cpus, gpus, compiled,
                                                                              opts.track, exclude)[0],
                                          pending_timeout=opts.pending_timeout)
                              if cluster is not None
                              else InProcessExecutor(reporter, opts.workers))
        if cluster is not None:
            first = tasks[0]
            executor.prewarm(prewarm.plan(
                opts.workers, len(cluster.nodes()), device, profile_cfg, task=first.name,
                dataset=datasets[first.name], profile=space.profile, schedule=str(refs["DV"]),
                overrides=overrides, episodes=(space.rung_episodes or profile_cfg.eval.rung_episodes) if space.rungs > 1
                else (space.episodes or profile_cfg.eval.episodes)))
        running: dict[int, tuple[optuna.trial.Trial, str, float]] = {}
        try:
            _drive(study, space, opts, executor, reporter, running, datasets, overrides, parent, echo,
                   profile_cfg, Path(meta["work_root"]), meta["sweep_id"])
        except KeyboardInterrupt:  # Ctrl-C, or SIGTERM (Stopped)
            executor.shutdown()
            _stop_running(study, running, parent.run_id if opts.track else None, echo)
            raise
        finally:
            executor.shutdown()
        _summary_metrics(study, parent, opts.domain)
    return study


def _stop_running(study, running: dict, parent_run_id: str | None, echo) -> None:
    """A driver told to stop: its running trials FAIL (re-enqueued, to continue from their checkpoints
    on --resume) and their MLflow runs KILLED, rather than left RUNNING."""
    for number, (trial, schedule, _) in list(running.items()):
        trial.set_user_attr("interrupted", True)
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        _requeue(study, study.get_trials(deepcopy=False)[number])
    killed = tracking.kill_open_runs(parent_run_id) if parent_run_id else 0
    echo(f"stopped: {len(running)} running trial(s) marked failed and re-enqueued for --resume, "
         f"{killed} MLflow run(s) marked KILLED")
    running.clear()


def _requeue(study: optuna.Study, t) -> None:
    """Enqueue ``t``'s schedule again, to continue from its checkpoints in its directory."""
    attrs = {k: v for k, v in t.user_attrs.items() if k in ("reference", "schedule")}
    attrs["resume_dir"] = t.user_attrs.get("work_dir", "")
    attrs["requeues"] = int(t.user_attrs.get("requeues", 0)) + 1
    study.enqueue_trial(t.params, user_attrs=attrs)


def _drive(study, space, opts, executor, reporter, running, datasets, overrides, parent, echo,
           profile_cfg, work_root: Path, sweep_id: str) -> None:
    """Keep ``opts.workers`` trials in flight until ``opts.trials`` have finished."""
    tasks = [t.name for t in opts.domain_tasks()]
    resamples = repeats = 0
    heartbeat = Heartbeat(echo, paired=space.pruner == "wilcoxon")
    finished: list = []
    while True:
        while (repeats < MAX_REPEATS and len(counted_trials(study)) + len(running) < opts.trials
               and len(running) < executor.slots):
            trial = study.ask()
            try:
                # References (DV, the paper's MDD) are trained whatever the space's constraints say.
                schedule = space.sample(trial, enforce="reference" not in trial.user_attrs)
                for t in opts.domain_tasks():
                    t.validate_schedule(schedule)
            except (ConstraintViolation, MddError) as exc:
                trial.set_user_attr("constraint", str(exc))
                study.tell(trial, state=optuna.trial.TrialState.PRUNED)
                # Every trial number gets a line; this one is not trained and not counted in --trials.
                echo(f"trial {trial.number:>3} breaks the space's constraints ({str(exc)[:120]}): resampled, "
                     "not counted")
                resamples += 1
                if resamples >= MAX_RESAMPLES:
                    raise MddError(f"{MAX_RESAMPLES} schedules in a row broke the space's constraints "
                                   f"(last: {exc}): widen the space") from None
                continue
            resamples = 0
            trial.set_user_attr("schedule", str(schedule))
            done = _completed_schedule(study, str(schedule))
            twin = next((n for n, r in running.items() if r[1] == str(schedule)), None)
            if (done is not None or twin is not None) and "resume_dir" not in trial.user_attrs:
                # Measured already, or being measured (TPE proposes a good schedule again): not trained and
                # not counted in --trials, which counts schedules trained. Pruned, so that TPE, which reads
                # a pruned trial as a poor one, turns to schedules not yet measured; the measured one keeps
                # its score.
                trial.set_user_attr("duplicate_of", done.number if done is not None else twin)
                study.tell(trial, state=optuna.trial.TrialState.PRUNED)
                echo(f"trial {trial.number:>3} {str(schedule):<24} repeats trial "
                     + (f"{done.number} ({done.value:.1f})" if done is not None else f"{twin} (running)")
                     + ": not trained, not counted")
                repeats += 1
                if repeats >= MAX_REPEATS:
                    echo(f"{MAX_REPEATS} proposals in a row repeated measured schedules: the space looks exhausted, "
                         f"the sweep ends with {len(counted_trials(study)) + len(running)} of {opts.trials} trials")
                continue
            repeats = 0
            work_dir = trial.user_attrs.get("resume_dir") or str(work_root / f"{trial.number:04d}")
            trial.set_user_attr("work_dir", work_dir)
            spec = TrialSpec(number=trial.number, schedule=str(schedule), tasks=tasks, datasets=datasets,
                             profile=space.profile, overrides=overrides, seeds=list(range(opts.seeds)),
                             rungs=space.rungs, rung_episodes=space.rung_episodes or profile_cfg.eval.rung_episodes,
                             paired=space.pruner == "wilcoxon",
                             episodes=space.episodes or profile_cfg.eval.episodes,
                             work_dir=work_dir, experiment="mdd-sweep", parent_run_id=parent.run_id,
                             track=opts.track, sweep_id=sweep_id, marker=str(work_root / MARKER_FILE))
            reporter.trials[trial.number] = trial
            running[trial.number] = (trial, str(schedule), time.perf_counter())
            executor.submit(spec)
        for scores in finished:  # after the next trials are handed out, while they run
            warm_interval(scores)
        finished = []
        if not running:
            if executor.slots < 1 and len(counted_trials(study)) < opts.trials:
                echo("no worker could be placed on the cluster: the sweep stops here with its trials recorded "
                     "(those not placed are re-enqueued); --resume once the cluster has room")
            return
        results = executor.poll()
        for number, outcome in results:
            trial, schedule, _ = running.pop(number)
            _record(study, trial, schedule, outcome, echo)
            if isinstance(outcome, TrialResult) and not outcome.pruned:  # what the ranking shows
                finished.append(outcome.scores)
            _echo_best(study, echo)
            now = time.perf_counter()
            echo(expected_remaining(study, opts.trials, opts.workers, [now - r[2] for r in running.values()]))
        if running and not results:
            heartbeat.tick(study, running)


def _completed_schedule(study, schedule: str):
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)):
        if t.user_attrs.get("schedule") == schedule:
            return t
    return None


def _record(study, trial, schedule: str, outcome, echo) -> None:
    if isinstance(outcome, WorkerLost) and int(trial.user_attrs.get("requeues", 0)) < MAX_REQUEUES:
        # Not the schedule's fault: the trial is failed, not counted, and its schedule runs again
        # from its checkpoints (Optuna's heartbeat, which would do this, does not work with ask/tell).
        trial.set_user_attr("error", str(outcome)[:2000])
        trial.set_user_attr("interrupted", True)
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        _requeue(study, study.get_trials(deepcopy=False)[trial.number])
        echo(f"trial {trial.number:>3} {schedule:<24} lost its worker ({str(outcome)[:120]}): re-enqueued")
        return
    if isinstance(outcome, BaseException):
        trial.set_user_attr("error", f"{outcome.__class__.__name__}: {outcome}"[:2000])
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        echo(f"trial {trial.number:>3} {schedule:<24} FAILED: {outcome.__class__.__name__}: {str(outcome)[:200]}")
        return
    trial.set_user_attr("scores", outcome.scores)
    trial.set_user_attr("se", outcome.se)
    trial.set_user_attr("seconds", outcome.seconds)
    if outcome.run_id:
        trial.set_user_attr("mlflow_run_id", outcome.run_id)
    if outcome.pruned:
        study.tell(trial, state=optuna.trial.TrialState.PRUNED)
        echo(f"trial {trial.number:>3} {schedule:<24} pruned at rung {outcome.rung + 1}: {outcome.value:6.1f} "
             f"({outcome.seconds:.0f} s)")
    else:
        study.tell(trial, outcome.value)
        echo(f"trial {trial.number:>3} {schedule:<24} score {outcome.value:6.1f} ± {outcome.se:4.1f} "
             f"({outcome.seconds:.0f} s)")


def _echo_best(study, echo) -> None:
    complete = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    if complete:
        best = max(complete, key=lambda t: t.value)
        echo(f"    best so far: {best.user_attrs['schedule']} {best.value:.1f} (trial {best.number})")


def _summary_metrics(study, parent, domain: str) -> None:
    """The ranking on the sweep's own MLflow run, where the dashboard shows it: the best schedule, its
    score and interval, DV's, the trial counts, the verdict; the table and the schedules' figure."""
    rows = ranked(study)
    if not rows or not parent.run_id:
        return
    trials = study.get_trials(deepcopy=False)
    best, dv = rows[0], next((r for r in rows if r["reference"] == "DV"), None)
    metrics = {"best/score": best["score"], "best/se": best["se"], "trials/complete": len(rows),
               "trials/pruned": sum(t.state == optuna.trial.TrialState.PRUNED and not proposal_only(t)
                                    for t in trials),
               "trials/repeats": sum("duplicate_of" in t.user_attrs for t in trials),
               "trials/failed": sum(t.state == optuna.trial.TrialState.FAIL and "interrupted" not in t.user_attrs
                                    for t in trials)}
    for name, row in (("best", best), ("dv", dv)):
        if row is not None:
            metrics[f"{name}/score"], metrics[f"{name}/se"] = row["score"], row["se"]
            if row.get("ci"):
                metrics[f"{name}/ci_low"], metrics[f"{name}/ci_high"] = row["ci"]
    parent.metrics(metrics)
    told = verdict(rows)
    name = f"sweep {domain}: best {best['schedule']} {best['score']:.1f}" + (f" (DV {dv['score']:.1f})" if dv else "")
    parent.tags({"mdd.best_schedule": best["schedule"], "mdd.verdict": told or "a schedule separates from DV",
                 "mlflow.runName": name})
    import tempfile

    from mdd.plots import schedule_diagram

    with tempfile.TemporaryDirectory() as tmp:
        table = Path(tmp) / "ranking.txt"
        table.write_text(format_table(rows) + (f"\n{told}\n" if told else "\n"))
        parent.artifact(str(table))
        shown = {f"{r['rank']}. {r['reference'] or 'trial ' + str(r['trial'])}": r["schedule"] for r in rows[:5]}
        if dv is not None and dv["rank"] > 5:
            shown[f"{dv['rank']}. DV"] = dv["schedule"]
        for fig in schedule_diagram(shown, Path(tmp) / "ranking-schedules", title="the sweep's best schedules"):
            parent.artifact(str(fig))
