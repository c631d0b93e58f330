"""Train planner, critic and inverse dynamics together, with atomic checkpoints and resume.

One iteration samples one batch of window starts and takes one Adam step on each network
(the planner's denoising loss, the critic's MSE to the normalized value, the inverse
dynamics' DDPM loss). The three losses are one module, so that torch.compile builds one
forward and one backward graph for the iteration rather than three of each. All randomness
after initialization flows from one torch.Generator whose state is checkpointed, so a resumed
run ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.optim.lr_scheduler import CosineAnnealingLR, LambdaLR
from tqdm.auto import tqdm

from mdd import accel, atomic, checkpoint, provenance, tracking
from mdd.agent import Agent
from mdd.config import Config
from mdd.data.storage import Dataset
from mdd.data.windows import Normalizer, WindowDataset
from mdd.errors import CheckpointError
from mdd.schedule import Schedule
from mdd.tasks.base import Task

RUN_FILE = "run.json"


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    losses: dict[str, float]
    seconds: float
    mlflow_run_id: str | None


def _set_threads(cfg: Config) -> None:
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)


def _adam(params, lr: float, device: str) -> torch.optim.Adam:
    """Fused Adam where this torch has it for the device (one kernel for all parameters), else foreach."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


Batch = tuple[torch.Tensor, ...]


class IterationLosses(nn.Module):
    """One iteration's losses, each network's from its own batch; a batch given as None is skipped.

    planner: (plans, t, noise); critic: (plans, values); invdyn: (actions, cond, *its randomness:
    DDPM steps and noise, none for a regression inverse dynamics). The
    randomness is drawn outside (eagerly, in the generator's order), so the compiled graph holds
    only deterministic work: the noising, the three networks and their MSEs. The networks'
    parameters are disjoint, so one backward of the summed losses gives each its own gradient.
    """

    def __init__(self, agent: Agent):
        super().__init__()
        self.planner, self.critic, self.invdyn = agent.planner, agent.critic, agent.invdyn
        self.sde, self.action_process = agent.sde, agent.action_process

    def forward(self, planner: Batch | None, critic: Batch | None, invdyn: Batch | None) -> dict[str, torch.Tensor]:
        out = {}
        if planner is not None:
            out["loss/planner"] = self.sde.denoising_loss(self.planner, *planner)
        if critic is not None:
            plans, values = critic
            out["loss/critic"] = F.mse_loss(self.critic(plans).float(), values)
        if invdyn is not None:
            actions, cond, *randomness = invdyn
            out["loss/invdyn"] = self.action_process.denoising_loss(self.invdyn, actions, cond, *randomness)
        return out


class Trainer:
    """The planner's trainer. One iteration = one Adam step on each network, in ``train.precision``, networks compiled
    with ``train.compile``. Losses stay on the device; ``train_step`` returns them as 0-d tensors
    and nothing in an iteration waits on the host."""

    method = "mdd"

    def __init__(self, task: Task, schedule: Schedule, cfg: Config, dataset: Dataset):
        cfg = cfg.on_device()  # the checkpoint records the device the run really trained on
        self.task, self.schedule, self.cfg = task, schedule, cfg
        _set_threads(cfg)
        torch.manual_seed(cfg.train.seed)
        dev = cfg.train.device
        accel.configure_backends(dev, keep_memory=cfg.train.keep_freed_memory)
        self.dtype = accel.compute_dtype(cfg.train.precision, dev)
        dataset = dataset.with_state(task.state_dims(cfg.data.state))
        self.windows = WindowDataset(dataset, schedule, task.value, task.rebase_dims, device=dev,
                                     target=cfg.planner.target)
        self.agent = Agent(cfg, schedule, dataset.obs_dim, dataset.act_dim, device=dev)
        a = self.agent
        self.losses_fn = accel.Compiled(IterationLosses(a), cfg.train.compile, dev)
        steps = cfg.train.steps
        self.critic_steps = min(cfg.critic.steps or steps, steps)
        self.opt_planner = _adam(a.planner.parameters(), cfg.planner.lr, dev)
        self.opt_critic = _adam(a.critic.parameters(), cfg.critic.lr, dev)
        self.opt_invdyn = _adam(a.invdyn.parameters(), cfg.invdyn.lr, dev)
        self.sched_planner = CosineAnnealingLR(self.opt_planner, T_max=steps)
        self.sched_invdyn = CosineAnnealingLR(self.opt_invdyn, T_max=steps * cfg.invdyn.updates_per_step)
        self.sched_critic = (CosineAnnealingLR(self.opt_critic, T_max=steps) if cfg.critic.lr_schedule == "cosine"
                             else LambdaLR(self.opt_critic, lambda _: 1.0))
        self._optimizers = {"loss/planner": (self.opt_planner, self.sched_planner),
                            "loss/critic": (self.opt_critic, self.sched_critic),
                            "loss/invdyn": (self.opt_invdyn, self.sched_invdyn)}
        self.generator = torch.Generator(device=dev).manual_seed(cfg.train.seed)
        self.step = 0

    @property
    def normalizer(self) -> Normalizer:
        return self.windows.normalizer

    @property
    def total_steps(self) -> int:
        return self.cfg.train.steps

    def lr(self) -> float:
        return self.sched_planner.get_last_lr()[0]

    def parameter_counts(self) -> dict[str, int]:
        return self.agent.parameter_counts()

    def train_step(self) -> dict[str, torch.Tensor]:
        a, g = self.agent, self.generator
        starts = self.windows.sample_starts(self.cfg.train.batch_size, g)
        plans, values = self.windows.planner_batch(starts)
        planner = (plans, *a.sde.draw(plans, g))
        critic = (plans, values) if self.step < self.critic_steps else None
        losses = self._update(planner, critic, self._invdyn_batch())
        a.planner_ema.update(a.planner)
        a.invdyn_ema.update(a.invdyn)
        for _ in range(self.cfg.invdyn.updates_per_step - 1):
            losses |= self._update(None, None, self._invdyn_batch())
            a.invdyn_ema.update(a.invdyn)
        self.step += 1
        return {k: v.detach() for k, v in losses.items()}

    def _invdyn_batch(self) -> Batch:
        g = self.generator
        starts = self.windows.sample_policy_starts(self.cfg.invdyn.batch_size or self.cfg.train.batch_size, g)
        cond, actions = self.windows.inverse_dynamics_batch(starts)
        return (actions, cond, *self.agent.action_process.draw(actions, g))

    def _update(self, *batches: Batch | None) -> dict[str, torch.Tensor]:
        """One Adam step of each network whose batch is given, on its loss."""
        while True:
            with accel.autocast(self.dtype, self.cfg.train.device):
                losses = self.losses_fn(*batches)
            steps = [self._optimizers[name] for name in losses]
            for opt, _ in steps:
                opt.zero_grad(set_to_none=True)
            try:
                sum(losses.values()).backward()
                break
            except Exception as exc:  # the backward graph compiles here, at its first call
                if not self.losses_fn.recover(exc):
                    raise
        for opt, sched in steps:
            opt.step()
            sched.step()
        return losses

    def state_dict(self, extra: dict) -> dict:
        return {
            "task": self.task.name, "schedule": str(self.schedule), "config": self.cfg.to_json(),
            "step": self.step, "agent": self.agent.state_dict(), "normalizer": {k: (v.cpu() if torch.is_tensor(v) else v) for k, v in self.normalizer.state_dict().items()},
            "optim": {"planner": self.opt_planner.state_dict(), "critic": self.opt_critic.state_dict(),
                      "invdyn": self.opt_invdyn.state_dict()},
            "lr_sched": {"planner": self.sched_planner.state_dict(), "critic": self.sched_critic.state_dict(),
                         "invdyn": self.sched_invdyn.state_dict()},
            "rng": self.generator.get_state(), **extra,
        }

    def load_state_dict(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        self.opt_planner.load_state_dict(state["optim"]["planner"])
        self.opt_critic.load_state_dict(state["optim"]["critic"])
        self.opt_invdyn.load_state_dict(state["optim"]["invdyn"])
        self.sched_planner.load_state_dict(state["lr_sched"]["planner"])
        self.sched_critic.load_state_dict(state["lr_sched"]["critic"])
        self.sched_invdyn.load_state_dict(state["lr_sched"]["invdyn"])
        self.generator.set_state(state["rng"])
        self.step = int(state["step"])


def trainer_class(method: str):
    """The trainer of a method: "mdd" (the planner) or "bc" (behaviour cloning)."""
    from mdd.bc import METHOD as BC, BCTrainer

    classes = {Trainer.method: Trainer, BC: BCTrainer}
    if method not in classes:
        raise CheckpointError(f"unknown method {method!r}: use one of {', '.join(classes)}")
    return classes[method]


def check_compatible(state: dict, task: Task, schedule: Schedule | None, where: str, method: str = "mdd") -> None:
    if state["task"] != task.name:
        raise CheckpointError(f"{where} was trained on task {state['task']}, not {task.name}")
    if state.get("method", "mdd") != method:
        raise CheckpointError(f"{where} holds a {state.get('method', 'mdd')} run, not {method}")
    if schedule is not None and state["schedule"] != str(schedule):
        raise CheckpointError(f"{where} was trained with schedule {state['schedule']}, not {schedule}")


def _write_json(path: Path, data: dict) -> None:
    atomic.write_json(path, data, indent=2, sort_keys=True)


def _run_info(run_dir: Path) -> dict:
    """The run.json an earlier start in ``run_dir`` wrote ({} if none)."""
    try:
        return json.loads((run_dir / RUN_FILE).read_text())
    except (OSError, ValueError):
        return {}


def _started_run_id(run_dir: Path) -> str | None:
    """The MLflow run of an earlier start in ``run_dir`` (its run.json), continued rather than duplicated."""
    return _run_info(run_dir).get("mlflow_run_id") or None


def _joined(values: list[str], new: str) -> list[str]:
    """``values`` (empty ones dropped) with ``new`` after them, each once, in order."""
    return list(dict.fromkeys([v for v in values if v] + [new]))


def train(task: Task, schedule: Schedule, cfg: Config, dataset: Dataset, run_dir: str | os.PathLike,
          resume: bool = False, profile: str = "custom", dataset_source: str = "", progress: bool = True,
          track: bool = True, stop_after: int | None = None, experiment: str | None = None,
          parent_run_id: str | None = None, extra_tags: dict[str, str] | None = None,
          method: str = "mdd", device_override: str | None = None) -> TrainResult:
    """Train into ``run_dir``.

    ``stop_after`` ends at that step with a checkpoint (a sweep's rungs, or a test's
    interruption); a later call with ``resume=True`` continues. ``experiment``,
    ``parent_run_id`` and ``extra_tags`` place the MLflow run (a sweep nests it under a trial).
    ``method`` "bc" trains the behaviour-cloning baseline instead (``schedule`` is then unused).
    The run trains on ``device_override`` if given (a resumed run may move), else on its config's
    ``train.device``, resolved here: the checkpoint records the device it really ran on.
    """
    cls = trainer_class(method)
    if cls is not Trainer:
        schedule = None
    run_dir = Path(run_dir)
    ckpt_path = run_dir / checkpoint.NAME
    state = None
    if resume:
        state = checkpoint.load(ckpt_path)
        check_compatible(state, task, schedule, f"checkpoint {ckpt_path}", method)
        cfg = Config.from_dict(json.loads(state["config"]))
    elif ckpt_path.exists():
        raise CheckpointError(f"{run_dir} already holds a run: pass --resume to continue it, or another --out")
    cfg = cfg.on_device(device_override)

    trainer = cls(task, schedule, cfg, dataset)
    mlflow_run_id = _started_run_id(run_dir)  # a start that died before its first checkpoint
    if state is not None:
        trainer.load_state_dict(state)
        mlflow_run_id = state.get("mlflow_run_id") or None
    run_dir.mkdir(parents=True, exist_ok=True)
    seconds_before = float(state.get("train_seconds", 0.0)) if state is not None else 0.0
    label = str(schedule) if schedule is not None else method
    # A resumed run keeps what trained its earlier steps: the first commit, and every commit and
    # compute precision (bf16 where the CPU or GPU has bf16 units under "auto") that trained a part.
    before = _run_info(run_dir) if state is not None else {}
    commits = _joined(before.get("commits") or [before.get("commit", "")], provenance.commit())
    info = {"task": task.name, "schedule": label, "method": method, "profile": profile, "dataset": dataset_source,
            "dataset_generator": str(dataset.meta.get("generator", "user")),
            "dataset_generator_version": str(dataset.meta.get("generator_version", "")),
            "dataset_steps": len(dataset), "commit": commits[0], "commits": commits, "recipe": provenance.RECIPE,
            "precision": "+".join(_joined(before.get("precision", "").split("+"),
                                          accel.precision_name(getattr(trainer, "dtype", None)))),
            "config": cfg.to_dict()}

    params = {"task": task.name, "domain": task.domain, "schedule": label, "method": method,
              "profile": profile, "dataset": dataset_source, **cfg.flat()}
    if schedule is not None:
        params |= {"jumps": json.dumps(list(schedule.jumps)), "horizon": schedule.horizon, "span": schedule.span}
    tags = {"mdd.task": task.name, "mdd.domain": task.domain, "mdd.schedule": label, "mdd.method": method,
            "mdd.profile": profile, "mdd.dataset_generator": info["dataset_generator"],
            "mdd.dataset_generator_version": info["dataset_generator_version"], "mdd.commit": info["commit"],
            "mdd.recipe": str(provenance.RECIPE), "mdd.commits": " ".join(commits), "mdd.precision": info["precision"],
            "mdd.machine": provenance.machine(),
            "mdd.seed": str(cfg.train.seed), **(extra_tags or {})}
    total = trainer.total_steps
    last = min(total, stop_after) if stop_after is not None else total
    start = time.perf_counter()
    losses: dict[str, float] = {}
    with tracking.run(experiment or f"mdd/{task.name}", run_name=f"{task.name} {label}",
                      run_id=mlflow_run_id, params=params, tags=tags, parent_run_id=parent_run_id,
                      enabled=track, unique=("mdd.task", "mdd.seed")) as tracker:
        mlflow_run_id = tracker.run_id
        info["mlflow_run_id"] = mlflow_run_id
        _write_json(run_dir / RUN_FILE, info)
        # A retried run resumes at its checkpoint (or, dead before its first one, starts again in the
        # run it opened), but the attempt that died may have logged steps after it: those steps are
        # computed again (the same numbers) and not logged twice.
        reopened = state is not None or (mlflow_run_id is not None and tracker.run_id == mlflow_run_id)
        logged = tracker.last_step("lr") if reopened else -1
        if state is None and logged < 0:
            counts = trainer.parameter_counts()
            if not reopened or tracker.last_step(next(iter(counts))) < 0:
                tracker.metrics(counts, step=0)
        bar = tqdm(total=total, initial=trainer.step, desc=f"train {task.name} {label}",
                   disable=not progress, mininterval=1.0)
        sums: dict[str, torch.Tensor] = {}
        counts: dict[str, int] = {}
        buffer = tracking.MetricBuffer(tracker)
        try:
            while trainer.step < last:
                for k, v in trainer.train_step().items():
                    sums[k] = sums[k] + v if k in sums else v
                    counts[k] = counts.get(k, 0) + 1
                bar.update(1)
                if trainer.step % cfg.train.log_every == 0 or trainer.step == last:
                    losses = {k: v.item() / counts[k] for k, v in sums.items()}  # the one host sync per interval
                    if trainer.step > logged:
                        buffer.add(losses | {"lr": trainer.lr()}, step=trainer.step)
                    bar.set_postfix({k.split("/")[1]: f"{v:.3f}" for k, v in losses.items()})
                    sums, counts = {}, {}
                if trainer.step % cfg.train.checkpoint_every == 0 or trainer.step == last:
                    buffer.flush()  # before the checkpoint: a resume from it finds every step up to it logged
                    elapsed = seconds_before + time.perf_counter() - start
                    checkpoint.save(trainer.state_dict({"mlflow_run_id": mlflow_run_id or "", "dataset": dataset_source,
                                                        "train_seconds": elapsed}), ckpt_path)
        except BaseException:
            with contextlib.suppress(Exception):  # the losses up to a failure are what its diagnosis reads
                buffer.flush()
            raise
        bar.close()
        losses_fn = getattr(trainer, "losses_fn", None)
        if losses_fn is not None and trainer.step > (int(state["step"]) if state is not None else 0):
            # whether the compiled graph answered this piece's steps (False: eager, or fell back to it)
            info["compiled"] = bool(losses_fn.is_compiled and losses_fn.compiled_calls > 0)
            _write_json(run_dir / RUN_FILE, info)
        seconds = time.perf_counter() - start
        # cumulative over resumed pieces, so a learning curve's points carry their whole cost
        tracker.metrics({"time/train_seconds": seconds_before + seconds}, step=trainer.step)
    return TrainResult(run_dir, trainer.step, losses, seconds, mlflow_run_id)
