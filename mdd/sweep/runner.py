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

from mdd import device as devices, tracking
from mdd.config import resolve
from mdd.data.defaults import DatasetRef
from mdd.errors import ConfigError, MddError
from mdd.paths import data_dir, default_tracking_uri
from mdd.schedule import Schedule
from mdd.sweep import prewarm
from mdd.sweep.space import ConstraintViolation, SearchSpace
from mdd.sweep.trial import TrialResult, TrialSpec, run_trial
from mdd.tasks import domain_tasks

SWEEP_FILE = "sweep.json"
MAX_RESAMPLES = 200  # consecutive constraint violations before the space is declared impossible
MAX_REQUEUES = 2  # times a schedule whose worker was lost (its retries spent) is enqueued again
RETRY_DELAYS = (10.0, 30.0, 60.0)  # seconds before a trial whose worker was lost runs again, per loss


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
    """Runs trial specs; ``poll`` returns finished (number, result-or-exception) pairs."""

    def submit(self, spec: TrialSpec) -> None: ...

    def poll(self) -> list[tuple[int, TrialResult | BaseException]]: ...

    def shutdown(self) -> None: ...


class InProcessExecutor:
    """Sequential, in the driver's process: for debugging and tests (``--no-ray``)."""

    def __init__(self, reporter: LocalReporter):
        self.reporter, self.pending = reporter, []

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


class WorkerLost(MddError):
    """A trial's worker or node died and its retries are spent: the trial did not fail on its own."""


class RayCluster:
    """The sweep's Ray: an existing cluster (``--address`` or RAY_ADDRESS), else a local instance
    started here (Ray's ``address="local"``, so a stale ``ray_current_cluster`` file of a cluster
    that is gone is never joined)."""

    def __init__(self, address: str | None, num_cpus: int, threads: int):
        import ray

        self.ray, self.address = ray, address or os.environ.get("RAY_ADDRESS") or None
        env = {"MLFLOW_TRACKING_URI": default_tracking_uri(), "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": str(threads)}
        if not self.address:  # this machine's data directory is the workers' too
            env["MDD_DATA_DIR"] = str(data_dir())
        kwargs: dict[str, Any] = {"runtime_env": {"env_vars": env}, "include_dashboard": False,
                                  "log_to_driver": False, "configure_logging": False}
        if self.address:
            kwargs["address"] = self.address
        else:
            # No idle workers prestarted for the driver: the sweep's actors start their own
            # processes (with the runtime env above), and on a small machine the prestarted ones
            # only compete with them for the cores while they import.
            kwargs.update(address="local", num_cpus=num_cpus,
                          _system_config={"prestart_worker_first_driver": False, "enable_worker_prestart": False})
        self.started_here = not ray.is_initialized()
        try:
            ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise MddError(f"cannot connect to the Ray cluster at {self.address} ({str(exc).splitlines()[0][:160]})") from None

    def nodes(self) -> list[dict]:
        return [n for n in self.ray.nodes() if n.get("Alive")]

    def gpus(self) -> float:
        return float(self.ray.cluster_resources().get("GPU", 0))

    def unreached(self, path: Path) -> list[str]:
        """The nodes on which ``path`` (a file the driver just wrote) does not exist."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        probe = self.ray.remote(num_cpus=0)(os.path.exists)
        nodes = self.nodes()
        refs = [probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                .remote(str(path)) for n in nodes]
        return [n.get("NodeManagerAddress", n["NodeID"]) for n, seen in zip(nodes, self.ray.get(refs, timeout=120))
                if not seen]

    def shutdown(self) -> None:
        if self.started_here:
            self.ray.shutdown()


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
        what = "the default SQLite file in --out" if storage is None else storage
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


def trial_device(cfg, cluster: RayCluster | None) -> tuple[str, float]:
    """The device the trials run on and each trial's GPU share (Ray's num_gpus), from train.device
    and train.gpus: auto is CUDA when the cluster (or, without Ray, this machine) has a GPU."""
    spec, gpus = devices.check(cfg.train.device), cfg.train.gpus
    if cluster is None:
        return devices.resolve(spec), 0.0
    have = cluster.gpus()
    if spec == "auto":
        spec = "cuda" if have > 0 else "cpu"
    if spec.startswith("cuda:"):
        raise ConfigError(f"device {spec!r}: a sweep's trials get their GPU from Ray, use --device cuda")
    if spec == "cuda":
        if have <= 0:
            raise ConfigError("device 'cuda' asked for, but the Ray cluster has no GPU: use --device cpu (or auto)")
        return spec, gpus or 1.0
    if gpus > 0:
        raise ConfigError(f"train.gpus={gpus} reserves GPUs for trials that run on the CPU: add --device cuda")
    return spec, 0.0


class RayExecutor:
    """Trials on long-lived Ray actors, one per worker slot, each serving trial after trial.

    A worker keeps its process, so the graphs torch.compile built for one trial serve the next of
    the same shapes (training graphs, and evaluation graphs that take the weights as inputs): a new
    shape compiles once per worker, not once per trial. (Ray's plain tasks reuse a CPU worker's
    process too, but start a fresh one for every GPU task.) A worker whose process or node dies is
    restarted by Ray, and its trial is run there again after a pause (``RETRY_DELAYS``; until Ray
    has declared a killed node dead, calls to its actors fail at once), continuing from the trial's
    checkpoints; a trial whose retries are spent comes back as WorkerLost for the driver to re-enqueue.
    """

    def __init__(self, cluster: RayCluster, storage_url: str, study_name: str, workers: list,
                 pruner: optuna.pruners.BasePruner, echo: Callable[[str], None] = print):
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        ray = self.ray = cluster.ray
        self.echo = echo
        node = ray.get_runtime_context().get_node_id()
        # The reporter talks to the study's storage, which lives beside the driver.
        self.reporter = ray.remote(num_cpus=0)(_StorageReporter).options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=False)).remote(storage_url, study_name, pruner)
        self.idle = list(workers)  # start_workers' actors
        self.prewarms: list = []  # mdd.sweep.prewarm's results, told once all are in
        self.barrier: list = []  # those that every worker's first trial waits for
        self.started: set = set()  # workers that have had their first trial
        self.refs: dict[Any, tuple[TrialSpec, Any, int]] = {}  # in flight: ref -> (spec, its worker, losses so far)
        self.waiting: list[tuple[float, TrialSpec, Any, int]] = []  # lost, to run again at a time

    def submit(self, spec: TrialSpec) -> None:
        if not self.idle:
            raise MddError("no idle sweep worker: the driver submitted more trials than --workers")
        self._call(spec, self.idle.pop(), 0)

    def prewarm(self, specs: list) -> None:
        """Start ``specs`` (mdd.sweep.prewarm.plan) on the workers. Every worker's first trial waits
        for the training graphs (it needs them at once); the evaluation graphs are needed a rung later."""
        self.prewarms = [handle.prewarm.remote(spec) for handle, spec in zip(self.idle, specs)]
        self.barrier = [ref for ref, spec in zip(self.prewarms, specs) if spec is not None and spec.part == "train"]

    def _call(self, spec: TrialSpec, handle, losses: int) -> None:
        after = self.barrier if id(handle) not in self.started else []
        self.started.add(id(handle))
        self.refs[handle.run.remote(spec, self.reporter, *after)] = (spec, handle, losses)

    def poll(self):
        now = time.monotonic()
        for item in [w for w in self.waiting if w[0] <= now]:
            self.waiting.remove(item)
            self._call(*item[1:])
        if not self.refs:
            if self.waiting:
                time.sleep(min(5.0, max(0.0, min(w[0] for w in self.waiting) - now)))
            return []
        from ray.exceptions import RayTaskError

        if self.prewarms:
            ready, _ = self.ray.wait(self.prewarms, num_returns=len(self.prewarms), timeout=0)
            if len(ready) == len(self.prewarms):
                try:
                    told = "; ".join(filter(None, self.ray.get(self.prewarms)))
                except Exception as exc:  # a worker lost while it compiled: its trial is run again
                    told = f"prewarm lost its worker ({exc.__class__.__name__})"
                self.echo(f"    {told}")
                self.prewarms = []
        done, _ = self.ray.wait(list(self.refs), num_returns=1, timeout=5.0)
        out = []
        for ref in done:
            spec, handle, losses = self.refs.pop(ref)
            try:
                out.append((spec.number, self.ray.get(ref)))
            except RayTaskError as exc:  # the trial's own error
                out.append((spec.number, getattr(exc, "cause", None) or exc))
            except Exception as exc:  # its worker or node was lost
                why = f"{exc.__class__.__name__}: {str(exc).splitlines()[0][:200]}"
                if losses < len(RETRY_DELAYS):
                    delay = RETRY_DELAYS[losses]
                    self.echo(f"trial {spec.number:>3} {spec.schedule:<24} lost its worker ({why[:120]}): "
                              f"running it again in {delay:.0f} s, from its checkpoints")
                    self.waiting.append((time.monotonic() + delay, spec, handle, losses + 1))
                    continue
                out.append((spec.number, WorkerLost(f"{why} (lost {losses + 1} times)")))
            self.idle.append(handle)  # a restarted actor serves the next trial as well
        return out

    def shutdown(self) -> None:
        lost = [h for _, _, h, _ in self.waiting]
        for handle in [*self.idle, *(h for _, h, _ in self.refs.values()), *lost, self.reporter]:
            self.ray.kill(handle)  # on a cluster that outlives the sweep, free the workers' CPUs and GPUs
        self.idle, self.refs, self.waiting = [], {}, []


def start_workers(cluster: RayCluster, count: int, cpus: int, gpus: float, cpu_kernels: bool, track: bool) -> list:
    """``count`` TrialWorker actors, each holding ``cpus`` CPUs and ``gpus`` GPUs; Ray restarts one whose process dies."""
    worker = cluster.ray.remote(num_cpus=cpus, num_gpus=gpus, max_restarts=-1, max_task_retries=0)(TrialWorker)
    return [worker.remote(cpu_kernels, track) for _ in range(count)]


class TrialWorker:
    """Ray actor: runs one trial at a time in a process that lives as long as the sweep.

    It is started before the driver has started its MLflow run and the first trial, and spends that
    time on what every first trial pays otherwise (MLflow's import and store, matplotlib, mdd's CPU
    kernels: about 5 s warm here, the kernels' build cold). A warm-up that fails only costs the
    time: the trial does the same again and reports its own error.
    """

    def __init__(self, cpu_kernels: bool = False, track: bool = False):
        import warnings

        warnings.filterwarnings("ignore")
        try:
            import matplotlib.pyplot  # noqa: F401 (the trial's schedule figure)

            if track:
                tracking.client()
            if cpu_kernels:  # trials compiled on the CPU
                from mdd import kernels

                kernels.prepare()
        except Exception:  # noqa: BLE001 (see the docstring)
            pass

    def prewarm(self, spec: prewarm.Prewarm | None) -> str:
        return prewarm.run(spec) if spec is not None else ""

    def run(self, spec: TrialSpec, reporter_handle, *after) -> TrialResult:
        # ``after``: the prewarms this worker's first trial waits for (Ray resolves them before the call)
        return run_trial(spec, _ActorReporter(reporter_handle))


class _StorageReporter:
    """Ray actor: reports intermediate values to the study and answers should_prune."""

    def __init__(self, storage_url: str, study_name: str, pruner: optuna.pruners.BasePruner):
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        # A loaded study does not keep its pruner (optuna would give it the median pruner).
        self.study = optuna.load_study(study_name=study_name, storage=storage_url, pruner=pruner)
        self.ids: dict[int, int] = {}

    def report(self, number: int, value: float, step: int) -> bool:
        return self.report_values(number, {step: value})

    def report_values(self, number: int, values: dict[int, float]) -> bool:
        if number not in self.ids:
            self.ids[number] = next(t._trial_id for t in self.study.get_trials(deepcopy=False) if t.number == number)
        trial = optuna.trial.Trial(self.study, self.ids[number])
        for step, value in values.items():
            trial.report(value, step)
        return bool(trial.should_prune())


class _ActorReporter:
    def __init__(self, handle):
        self.handle = handle

    def report(self, number: int, value: float, step: int) -> bool:
        return self.report_values(number, {step: value})

    def report_values(self, number: int, values: dict[int, float]) -> bool:
        import ray

        return ray.get(self.handle.report_values.remote(number, values))


# -- the driver ------------------------------------------------------------------------------
def _finished(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """Trials that count towards --trials: complete, pruned by the pruner, or failed on their own."""
    out = []
    for t in study.get_trials(deepcopy=False):
        if t.state == optuna.trial.TrialState.COMPLETE:
            out.append(t)
        elif t.state == optuna.trial.TrialState.PRUNED and "constraint" not in t.user_attrs:
            out.append(t)
        elif t.state == optuna.trial.TrialState.FAIL and "interrupted" not in t.user_attrs:
            out.append(t)
    return out


def _settings(opts: SweepOptions) -> dict[str, Any]:
    """What a resumed sweep must share with its start: the space's content, the trials' config
    overrides, seeds and tasks (the device, trial count and workers may change)."""
    space = {k: v for k, v in asdict(opts.space).items() if k != "source"}
    overrides = {k: str(v) for k, v in opts.overrides.items() if k not in ("train.device", "train.gpus")}
    return json.loads(json.dumps({"space": space, "overrides": overrides, "seeds": opts.seeds,
                                  "tasks": sorted(opts.tasks) if opts.tasks else None}, default=str))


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
        return meta, meta["storage"]
    if meta_path.exists():
        raise MddError(f"{out} already holds a sweep: pass --resume to continue it, or another --out")
    out.mkdir(parents=True, exist_ok=True)
    storage = opts.storage or f"sqlite:///{(out / 'study.db').resolve()}"
    created = time.strftime("%Y-%m-%dT%H:%M:%S")
    # On shared storage each sweep gets its own folder, so two sweeps with one --storage-path never mix.
    work_root = (opts.storage_path / "trials" / f"{opts.domain}-{created.replace(':', '')}-{secrets.token_hex(3)}"
                 if opts.storage_path else out / "trials")
    meta = {"domain": opts.domain, "study_name": f"mdd-{opts.domain}", "storage": storage,
            "space": opts.space.source, "profile": opts.space.profile, "seeds": opts.seeds, "settings": _settings(opts),
            "created": created, "mlflow_run_id": None, "work_root": str(work_root.resolve()),
            "storage_path": str(opts.storage_path.resolve()) if opts.storage_path else None}
    return meta, storage


def _write_meta(out: Path, meta: dict) -> None:
    tmp = out / (SWEEP_FILE + ".partial")
    tmp.write_text(json.dumps(meta, indent=2))
    os.replace(tmp, out / SWEEP_FILE)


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
    cpus = max(1, profile_cfg.train.threads)
    if opts.use_ray and not (opts.address or os.environ.get("RAY_ADDRESS")):
        _start_kernel_build(profile_cfg)
    cluster = RayCluster(opts.address, max(opts.workers * cpus, os.cpu_count() or 1), cpus) if opts.use_ray else None
    try:
        if cluster is not None:
            check_cluster(opts, cluster)
        device, gpus = trial_device(profile_cfg, cluster)
        return _run_study(opts, ensure_dataset, echo, profile_cfg, cluster, cpus, device, gpus)
    finally:
        if cluster is not None:
            cluster.shutdown()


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
    space, tasks = opts.space, opts.domain_tasks()
    meta, storage = _prepare_dir(opts)
    try:
        study = optuna.create_study(study_name=meta["study_name"], storage=storage, direction="maximize",
                                    sampler=_sampler(space, opts.seed), pruner=_pruner(space),
                                    load_if_exists=opts.resume)
    except optuna.exceptions.DuplicatedStudyError:
        raise MddError(f"storage {storage} already has a study {meta['study_name']}: pass --resume") from None
    except Exception as exc:
        raise MddError(f"cannot open Optuna storage {storage} ({exc.__class__.__name__})") from None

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
        executor: Executor = (RayExecutor(cluster, storage, meta["study_name"], workers, study.pruner, echo)
                              if cluster is not None
                              else InProcessExecutor(reporter))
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
                   profile_cfg, Path(meta["work_root"]))
        finally:
            executor.shutdown()
        _summary_metrics(study, parent)
    return study


def _requeue(study: optuna.Study, t) -> None:
    """Enqueue ``t``'s schedule again, to continue from its checkpoints in its directory."""
    attrs = {k: v for k, v in t.user_attrs.items() if k in ("reference", "schedule")}
    attrs["resume_dir"] = t.user_attrs.get("work_dir", "")
    attrs["requeues"] = int(t.user_attrs.get("requeues", 0)) + 1
    study.enqueue_trial(t.params, user_attrs=attrs)


def _drive(study, space, opts, executor, reporter, running, datasets, overrides, parent, echo,
           profile_cfg, work_root: Path) -> None:
    """Keep ``opts.workers`` trials in flight until ``opts.trials`` have finished."""
    tasks = [t.name for t in opts.domain_tasks()]
    resamples = 0
    heartbeat = _Heartbeat(echo, paired=space.pruner == "wilcoxon")
    while True:
        while len(_finished(study)) + len(running) < opts.trials and len(running) < opts.workers:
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
            if done is not None and "resume_dir" not in trial.user_attrs:
                # Parameters differ but the schedule was already measured: reuse, don't retrain.
                trial.set_user_attr("duplicate_of", done.number)
                for key in ("scores", "se"):
                    trial.set_user_attr(key, done.user_attrs.get(key))
                study.tell(trial, done.value)
                echo(f"trial {trial.number:>3} {str(schedule):<24} duplicate of trial {done.number}: {done.value:6.1f}")
                continue
            work_dir = trial.user_attrs.get("resume_dir") or str(work_root / f"{trial.number:04d}")
            trial.set_user_attr("work_dir", work_dir)
            spec = TrialSpec(number=trial.number, schedule=str(schedule), tasks=tasks, datasets=datasets,
                             profile=space.profile, overrides=overrides, seeds=list(range(opts.seeds)),
                             rungs=space.rungs, rung_episodes=space.rung_episodes or profile_cfg.eval.rung_episodes,
                             paired=space.pruner == "wilcoxon",
                             episodes=space.episodes or profile_cfg.eval.episodes,
                             work_dir=work_dir, experiment="mdd-sweep", parent_run_id=parent.run_id,
                             track=opts.track)
            reporter.trials[trial.number] = trial
            running[trial.number] = (trial, str(schedule), time.perf_counter())
            executor.submit(spec)
        if not running:
            return
        results = executor.poll()
        for number, outcome in results:
            trial, schedule, _ = running.pop(number)
            _record(study, trial, schedule, outcome, echo)
            _echo_best(study, echo)
            now = time.perf_counter()
            echo(expected_remaining(study, opts.trials, opts.workers, [now - r[2] for r in running.values()]))
        if running and not results:
            heartbeat.tick(study, running)


def trial_seconds(study: optuna.Study, finished: list | None = None) -> list[float]:
    """Wall times of the trials this study trained (duplicates and resampled schedules cost nothing)."""
    return [float(t.user_attrs["seconds"]) for t in (_finished(study) if finished is None else finished)
            if "seconds" in t.user_attrs and "duplicate_of" not in t.user_attrs]


def expected_remaining(study: optuna.Study, trials: int, workers: int, running: list[float] = ()) -> str:
    """How long the rest of the sweep should take, from the measured per-trial times: each running
    trial (``running``: the seconds each has run so far) needs the mean less what it has had, and
    the trials not started yet queue on the workers as they free up."""
    finished = _finished(study)
    done, seconds = len(finished), trial_seconds(study, finished)
    left = max(trials - done, 0)
    if not seconds or not left:
        return f"    {done} of {trials} trials done"
    mean = sum(seconds) / len(seconds)
    free = sorted([max(mean - ran, 0.0) for ran in running][:workers] + [0.0] * max(workers - len(running), 0))
    for _ in range(max(left - len(running), 0)):  # the next trial starts on the worker free first
        free[0] += mean
        free.sort()
    eta = max(free)
    when = f"{eta:.0f} s" if eta < 90 else f"{eta / 60:.0f} min" if eta < 5400 else f"{eta / 3600:.1f} h"
    return (f"    {done} of {trials} trials done; about {when} left "
            f"({mean:.0f} s per trial measured, {workers} worker{'s' if workers > 1 else ''})")


def rung_means(values: dict[int, float], paired: bool) -> dict[int, float]:
    """A trial's intermediate values as one score per rung: a paired pruner's trials report every
    rung episode (``episode_steps``: the rung is step // 100000), the others one mean per rung."""
    if not paired:
        return dict(values)
    by_rung: dict[int, list[float]] = {}
    for step, value in values.items():
        by_rung.setdefault(step // 100_000, []).append(value)
    return {r: sum(v) / len(v) for r, v in by_rung.items()}


class _Heartbeat:
    """A line every ``every`` seconds while trials run: which, for how long, their rung scores so far."""

    def __init__(self, echo, every: float = 60.0, paired: bool = False):
        self.echo, self.every, self.last, self.paired = echo, every, time.perf_counter(), paired

    def tick(self, study, running) -> None:
        now = time.perf_counter()
        if now - self.last < self.every:
            return
        self.last = now
        values = {t.number: t.intermediate_values for t in study.get_trials(deepcopy=False) if t.number in running}
        parts = []
        for number, (_, schedule, started) in sorted(running.items()):
            minutes, seconds = divmod(int(now - started), 60)
            rungs = ", ".join(f"rung {k + 1}: {v:.1f}" for k, v in sorted(rung_means(values.get(number, {}), self.paired).items()))
            parts.append(f"trial {number} {schedule} {minutes}:{seconds:02d}" + (f" ({rungs})" if rungs else ""))
        self.echo("    running: " + "; ".join(parts))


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


def ranked(study: optuna.Study) -> list[dict]:
    """Completed trials best first, one row per schedule, with the difference from DV."""
    complete = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    dv = next((t.value for t in complete if t.user_attrs.get("reference") == "DV"), None)
    best: dict[str, optuna.trial.FrozenTrial] = {}
    for t in complete:
        s = t.user_attrs["schedule"]
        if s not in best or t.value > best[s].value:
            best[s] = t
    rows = []
    for rank, t in enumerate(sorted(best.values(), key=lambda t: -t.value), 1):
        scores = t.user_attrs.get("scores") or {}
        rows.append({"rank": rank, "schedule": t.user_attrs["schedule"], "score": t.value,
                     "se": t.user_attrs.get("se", 0.0), "vs_dv": None if dv is None else t.value - dv,
                     "reference": t.user_attrs.get("reference", ""), "trial": t.number,
                     "scores": scores, "ci": _interval(scores)})
    return rows


def _interval(scores: dict[str, dict]) -> tuple[float, float] | None:
    """95% stratified-bootstrap interval (rliable) of the mean over tasks, episodes as runs."""
    per_task = [s.get("normalized") for s in scores.values()]
    if not per_task or not all(per_task) or min(len(v) for v in per_task) < 2:
        return None
    import numpy as np
    from rliable import library as rly
    from rliable import metrics

    n = min(len(v) for v in per_task)
    matrix = np.stack([np.asarray(v[:n], float) for v in per_task], axis=1)
    np.random.seed(0)  # rliable draws from numpy's global generator
    _, ci = rly.get_interval_estimates({"t": matrix}, lambda x: np.array([metrics.aggregate_mean(x)]), reps=2000)
    return float(ci["t"][0][0]), float(ci["t"][1][0])


def failed_trials(study: optuna.Study) -> list[tuple[int, str, str]]:
    """(number, schedule, error) of every trial that failed on its own (not interrupted by a dead driver)."""
    return [(t.number, t.user_attrs.get("schedule", "?"), t.user_attrs.get("error", "unknown error"))
            for t in study.get_trials(deepcopy=False)
            if t.state == optuna.trial.TrialState.FAIL and "interrupted" not in t.user_attrs]


def _summary_metrics(study, parent) -> None:
    rows = ranked(study)
    if rows:
        parent.metrics({"best/score": rows[0]["score"], "best/se": rows[0]["se"],
                        "trials/complete": len(rows),
                        "trials/pruned": sum(t.state == optuna.trial.TrialState.PRUNED and "constraint" not in t.user_attrs
                                             for t in study.get_trials(deepcopy=False)),
                        "trials/failed": sum(t.state == optuna.trial.TrialState.FAIL and "interrupted" not in t.user_attrs
                                             for t in study.get_trials(deepcopy=False))})
        parent.tags({"mdd.best_schedule": rows[0]["schedule"]})


def format_table(rows: list[dict]) -> str:
    lines = [f"{'rank':>4}  {'schedule':<28} {'score':>14}  {'95% interval':>16}  {'vs DV':>7}  note",
             f"{'-' * 4}  {'-' * 28} {'-' * 14}  {'-' * 16}  {'-' * 7}  ----"]
    for r in rows:
        vs = "" if r["vs_dv"] is None else f"{r['vs_dv']:+7.1f}"
        ci = r.get("ci")
        interval = f"[{ci[0]:6.1f}, {ci[1]:6.1f}]" if ci else ""
        lines.append(f"{r['rank']:>4}  {r['schedule']:<28} {r['score']:7.1f} ± {r['se']:4.1f}  {interval:>16}  {vs:>7}  "
                     f"{r['reference']}")
    lines.append("score: mean normalized score ± s.e. over episodes; interval: 95% stratified bootstrap (rliable)")
    return "\n".join(lines)
