"""The sweep's Ray layer: the cluster, the long-lived trial workers and the reporter the study hears from.

Trials run on Ray actors (``TrialWorker``), one per worker slot, each serving trial after trial in
a process that lives as long as the sweep; ``RayExecutor`` hands them trials, waits for results and
runs a trial again when its worker or node is lost. ``mdd.sweep.runner`` drives them.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable


from mdd import device as devices, tracking
from mdd.errors import ConfigError, MddError
from mdd.paths import data_dir, default_tracking_uri
from mdd.sweep import prewarm
from mdd.sweep.trial import NodeUnfit, TrialResult, TrialSpec, run_trial

RETRY_DELAYS = (10.0, 30.0, 60.0)  # seconds before a trial whose worker was lost runs again, per loss
PENDING_TIMEOUT = 900.0  # seconds a trial may wait for its worker to be placed (--pending-timeout)


class WorkerLost(MddError):
    """A trial's worker or node died and its retries are spent: the trial did not fail on its own."""


class Unplaced(WorkerLost):
    """No node had room for a trial's worker within the pending timeout."""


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
        if self.address:
            _check_reachable(self.address)
        try:
            with _stderr_kept_on_success():
                ray.init(**kwargs)
        except Exception as exc:  # noqa: BLE001 (every way of not joining is the user's to fix)
            raise MddError(connect_error(self.address, exc)) from None

    worker_resources = "its CPUs"  # what one worker holds, set by check_capacity

    def nodes(self) -> list[dict]:
        return [n for n in self.ray.nodes() if n.get("Alive")]

    def available(self) -> str:
        free = self.ray.available_resources()
        return ", ".join(f"{free.get(k, 0):g} {k}" for k in ("CPU", "GPU") if k == "CPU" or free.get(k))

    def check_capacity(self, count: int, cpus: int, gpus: float, wait: float = 0.0,
                       echo: Callable[[str], None] = print, every: float = 15.0) -> None:
        """Refuse, before any trial, ``count`` workers of ``cpus`` CPUs and ``gpus`` GPUs each that the
        cluster cannot hold; with ``wait`` (a cluster that grows), wait that long for nodes, saying so."""
        self.worker_resources = f"{cpus} CPU" + (f" and {gpus:g} GPU" if gpus else "")
        need = {"CPU": count * cpus, "GPU": count * gpus}
        deadline = time.monotonic() + wait
        while True:
            total = self.ray.cluster_resources()
            short = {k: v for k, v in need.items() if v > 0 and total.get(k, 0) + 1e-9 < v}
            if not short:
                return
            have = ", ".join(f"{total.get(k, 0):g} {k}s" for k in short)
            missing = " and ".join(f"{v:g} {k}s" for k, v in short.items())
            left = deadline - time.monotonic()
            if left <= 0:
                hint = "; or share GPUs with --set train.gpus=0.5" if "GPU" in short else ""
                waited = f" after waiting {wait:.0f} s for nodes" if wait else ""
                raise ConfigError(f"--workers {count} need {missing} ({self.worker_resources} each); the cluster has "
                                  f"{have}{waited}: lower --workers{hint}, or add nodes (--wait-for-nodes SECONDS)")
            echo(f"waiting for {missing}: the cluster has {have} ({left:.0f} s left of --wait-for-nodes)")
            time.sleep(min(every, max(left, 0.1)))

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


AUTH_FIX = ("give this driver the cluster's token: RAY_AUTH_TOKEN_PATH=FILE (the file every node was started "
            "with) or RAY_AUTH_TOKEN; `ray get-auth-token` on the head node prints it")


def connect_error(address: str | None, exc: BaseException) -> str:
    """One line for a failed ``ray.init``: what went wrong and what fixes it (never the token itself)."""
    first = (str(exc).strip().splitlines() or [exc.__class__.__name__])[0]
    where = f"the Ray cluster at {address}" if address else "a local Ray instance"
    chain, seen = [], exc  # older Rays raise a bare ConnectionError from the AuthenticationError
    while seen is not None and len(chain) < 8:
        chain.append(seen)
        seen = seen.__cause__ or seen.__context__
    text = " ".join(str(e) for e in chain)
    if any(e.__class__.__name__ == "AuthenticationError" for e in chain) or "InvalidAuthToken" in text:
        why = "the cluster refused this driver's token" if "InvalidAuthToken" in text else "this driver has no token"
        return f"cannot authenticate to {where} ({why}): {AUTH_FIX}"
    return f"cannot connect to {where} ({exc.__class__.__name__}: {first[:160]})"


@contextlib.contextmanager
def _stderr_kept_on_success():
    """Hold back what Ray's C++ core writes to stderr while it connects (a warning per refused
    handshake): its warnings and errors replayed if the connection succeeds (its info lines, such as
    Ray 2.52's "Loaded authentication token from file", dropped), all of it dropped when it fails,
    where the sweep's one line says what to fix."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        held.seek(0)  # reached only when the connection succeeded
        text = held.read()
    kept = worth_showing(text.decode(errors="replace"))
    if kept:
        sys.stderr.write(kept)


def worth_showing(ray_stderr: str) -> str:
    """What Ray's core wrote while a connection that succeeded was made, less its INFO lines and the
    warning of a registration it retried (a busy machine's raylet slow to register), which the
    success has answered: left in, it made a one-line refusal two lines."""
    return "".join(line for line in ray_stderr.splitlines(keepends=True) if not _RAY_ANSWERED.match(line))


_RAY_ANSWERED = re.compile(r"^\[[0-9-]+ [0-9:,]+ (I \d+ \d+\] |W \d+ \d+\] global_state_accessor\.cc:\d+: "
                           r"Some processes that the driver needs to connect to have not registered)")


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail in seconds, not after Ray's minute of retries, when nothing listens at ``HOST:PORT``."""
    import socket

    if address == "auto" or "://" in address or ":" not in address:
        return  # Ray resolves these itself (the local cluster's file, Ray Client)
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except ValueError:
        raise MddError(f"--address {address!r} is not HOST:PORT") from None
    except OSError as exc:
        raise MddError(f"no Ray cluster answers at {address} ({exc.__class__.__name__}): start its head with "
                       "`ray start --head --port PORT` or fix --address / RAY_ADDRESS") from None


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


def _head_node(ray) -> str | None:
    """The id of the cluster's head node (the one with Ray's head resource), if Ray names one."""
    for n in ray.nodes():
        if n.get("Alive") and "node:__internal_head__" in n.get("Resources", {}):
            return n["NodeID"]
    return None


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

    def __init__(self, cluster: RayCluster, reporter, workers: list, echo: Callable[[str], None] = print,
                 spawn: Callable[[set], Any] | None = None, pending_timeout: float = PENDING_TIMEOUT):
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        ray = self.ray = cluster.ray
        self.echo = echo
        self.cluster = cluster
        self.spawn = spawn  # a replacement worker kept off the given nodes
        self.pending_timeout = pending_timeout
        self.unfit: set[str] = set()  # nodes that failed a trial's node check (NodeUnfit)
        self.slots = len(workers)  # workers alive or restartable; one never placed is given up
        self.pings: dict[int, tuple[Any, float]] = {}  # id(worker) -> (its ping, when asked): placed yet?
        self.local_reporter = reporter  # the driver's: it alone talks to the study's storage
        # On the head node: its loss ends the cluster anyway. Not simply the driver's node: Ray 2.52 may
        # attach a driver to another node's raylet on the same machine, whose loss then took the mailbox.
        node = _head_node(ray) or ray.get_runtime_context().get_node_id()
        self.reporter = ray.remote(num_cpus=0, max_concurrency=1000)(ReportMailbox).options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=False)).remote()
        self.mail = self.reporter.take.remote()
        self.answered: set[int] = set()  # the mailbox keys of reports already told to the study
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
        # Placed yet? Asked first: an actor runs its calls in order, so a ping sent after a prewarm
        # longer than pending_timeout (a cold compile on a busy node) would give up a placed worker.
        for handle in self.idle:
            self._ping(handle)
        self.prewarms = [handle.prewarm.remote(spec) for handle, spec in zip(self.idle, specs)]
        self.barrier = [ref for ref, spec in zip(self.prewarms, specs) if spec is not None and spec.part == "train"]

    def _call(self, spec: TrialSpec, handle, losses: int) -> None:
        after = self.barrier if id(handle) not in self.started else []
        self.started.add(id(handle))
        if id(handle) not in self.pings or losses:  # a new or restarted worker: is it placed?
            self._ping(handle)
        self.refs[handle.run.remote(spec, self.reporter, *after)] = (spec, handle, losses)

    def _ping(self, handle) -> None:
        self.pings[id(handle)] = (handle.ping.remote(), time.monotonic())

    def _unplaced(self) -> list:
        """Trials whose worker no node has had room for within ``pending_timeout``: given up, each
        with the resources it waits for and what the cluster has free, so the sweep ends, not hangs."""
        out = []
        for ref, (spec, handle, losses) in list(self.refs.items()):
            ping, since = self.pings.get(id(handle), (None, 0.0))
            if ping is None:
                continue
            ready, _ = self.ray.wait([ping], num_returns=1, timeout=0)
            if ready:
                self.pings[id(handle)] = (None, 0.0)
                continue
            waited = time.monotonic() - since
            if waited < self.pending_timeout:
                continue
            self.refs.pop(ref)
            self.ray.kill(handle, no_restart=True)
            self.slots -= 1
            free = self.cluster.available()
            why = (f"its worker waited {waited:.0f} s for a node with {self.cluster.worker_resources} free "
                   f"(free now: {free}); {self.slots} worker(s) left")
            self.echo(f"trial {spec.number:>3} {spec.schedule:<24} not placed: {why}")
            out.append((spec.number, Unplaced(why)))
        return out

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
        done, _ = self.ray.wait([*self.refs, self.mail], num_returns=1, timeout=5.0)
        if self.mail in done:
            self._answer(self._take())
            self.mail = self.reporter.take.remote()
        out = self._unplaced()
        for ref in (r for r in done if r in self.refs):
            spec, handle, losses = self.refs.pop(ref)
            try:
                out.append((spec.number, self.ray.get(ref)))
            except RayTaskError as exc:  # the trial's own error
                cause = getattr(exc, "cause", None) or exc
                if isinstance(cause, NodeUnfit):
                    out.append((spec.number, self._retire(spec, handle, cause)))
                    continue
                out.append((spec.number, cause))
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

    def _retire(self, spec: TrialSpec, handle, unfit: "NodeUnfit") -> WorkerLost:
        """A worker on a node that cannot serve this sweep: it takes no more trials; a replacement is
        started off every such node, and the trial runs again (re-enqueued, not counted)."""
        self.ray.kill(handle, no_restart=True)
        self.unfit.add(unfit.node)
        self.echo(f"trial {spec.number:>3} {spec.schedule:<24} refused by its node: {unfit}; that node takes no "
                  "more trials of this sweep")
        if self.spawn is not None:
            self.idle.append(self.spawn(self.unfit))
        else:
            self.slots -= 1
        return WorkerLost(f"node {unfit.node} cannot serve this sweep: {unfit.why}")

    def _take(self) -> list:
        """The mailbox's waiting reports. Ray 2.52 fails a call in flight to a live actor with
        ActorUnavailableError when another node dies: the call is made again (the mailbox hands out
        every unanswered report until it is answered, so none is lost with a reply)."""
        from ray.exceptions import ActorUnavailableError, RayActorError

        try:
            return self.ray.get(self.mail)
        except ActorUnavailableError:
            return []
        except RayActorError as exc:
            raise MddError(f"the sweep's report mailbox on the head node was lost ({exc.__class__.__name__}): "
                           "restart the cluster's head, then --resume") from None

    def _answer(self, requests: list) -> None:
        """The trials' intermediate reports, told to the study here; each trial hears whether to stop."""
        for key, number, values in requests:
            if key in self.answered:  # handed out again before its answer arrived
                continue
            self.answered.add(key)
            try:
                prune = bool(self.local_reporter.report_values(number, values))
            except Exception as exc:  # noqa: BLE001 (a report the study refuses stops nothing)
                self.echo(f"trial {number:>3}: its report could not be recorded ({exc.__class__.__name__}: {exc})")
                prune = False
            self.reporter.decide.remote(key, prune)

    def shutdown(self) -> None:
        lost = [h for _, _, h, _ in self.waiting]
        for handle in [*self.idle, *(h for _, h, _ in self.refs.values()), *lost, self.reporter]:
            if handle is not None:
                self.ray.kill(handle)  # on a cluster that outlives the sweep, free the workers' CPUs and GPUs
        self.idle, self.refs, self.waiting, self.reporter = [], {}, [], None


def start_workers(cluster: RayCluster, count: int, cpus: int, gpus: float, cpu_kernels: bool, track: bool,
                  exclude: set | frozenset = frozenset()) -> list:
    """``count`` TrialWorker actors, each holding ``cpus`` CPUs and ``gpus`` GPUs, on no node in ``exclude``;
    Ray restarts one whose process dies (with the same placement rule)."""
    options: dict[str, Any] = {}
    if exclude:
        from ray.util.scheduling_strategies import NodeLabelSchedulingStrategy, NotIn

        options["scheduling_strategy"] = NodeLabelSchedulingStrategy(hard={"ray.io/node-id": NotIn(*sorted(exclude))})
    worker = cluster.ray.remote(num_cpus=cpus, num_gpus=gpus, max_restarts=-1, max_task_retries=0)(TrialWorker)
    return [worker.options(**options).remote(cpu_kernels, track) for _ in range(count)]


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

    def ping(self) -> str:
        """This worker's node: answered once Ray has placed it (the executor's placement check)."""
        import ray

        return ray.get_runtime_context().get_node_id()

    def prewarm(self, spec: prewarm.Prewarm | None) -> str:
        return prewarm.run(spec) if spec is not None else ""

    def run(self, spec: TrialSpec, reporter_handle, *after) -> TrialResult:
        # ``after``: the prewarms this worker's first trial waits for (Ray resolves them before the call)
        try:
            return run_trial(spec, _ActorReporter(reporter_handle))
        finally:
            from mdd import accel

            accel.release_after_trial(spec.overrides.get("train.device"))


class ReportMailbox:
    """Ray actor (async) between the trials and the driver: a trial's ``report_values`` waits here
    until the driver, which alone holds the study (and its storage's credentials), has told the
    study and answered whether to prune. The driver collects the waiting reports with ``take``."""

    def __init__(self):
        import asyncio

        self.asyncio = asyncio
        self.pending: list[tuple[int, int, dict[int, float]]] = []
        self.answers: dict[int, Any] = {}
        self.arrived = asyncio.Event()
        self.next_key = 0

    async def report_values(self, number: int, values: dict[int, float]) -> bool:
        key, self.next_key = self.next_key, self.next_key + 1
        answer = self.answers[key] = self.asyncio.get_running_loop().create_future()
        self.pending.append((key, number, values))
        self.arrived.set()
        try:
            return await answer
        finally:
            self.answers.pop(key, None)
            self.pending = [p for p in self.pending if p[0] != key]

    async def take(self, timeout: float = 30.0) -> list:
        """Every report still waiting for its answer (after at most ``timeout`` s, possibly none). A report
        stays here until it is answered, so a reply lost on its way to the driver costs nothing."""
        try:
            await self.asyncio.wait_for(self.arrived.wait(), timeout)
        except self.asyncio.TimeoutError:
            pass
        self.arrived.clear()
        return list(self.pending)

    def decide(self, key: int, prune: bool) -> None:
        self.pending = [p for p in self.pending if p[0] != key]
        if key in self.answers and not self.answers[key].done():
            self.answers[key].set_result(prune)


class _ActorReporter:
    def __init__(self, handle):
        self.handle = handle

    def report(self, number: int, value: float, step: int) -> bool:
        return self.report_values(number, {step: value})

    def report_values(self, number: int, values: dict[int, float]) -> bool:
        import ray

        return ray.get(self.handle.report_values.remote(number, values))
