"""A cold sweep's first compilation, split between the workers of one node.

Every trial of a sweep compiles the same graphs (their shapes follow the horizon, state size and
widths, not the jumps): the training iteration's forward and backward, and the planner's
evaluation graphs at each batch size an evaluation meets. With cold caches, every worker's first
trial compiled all of them, the workers side by side, each on its own core, in about 2.5 minutes
(quick profile). Here, before the first trials, one worker compiles the training graphs and another
the evaluation graphs, into inductor's on-disk cache that every process of the node reads; every
first trial waits for the training graphs (``RayExecutor``'s barrier: it needs them at once, the
evaluation graphs a rung later) and loads what its worker did not compile.

It is worth this only where the graphs can be shared: workers on one node (one cache), evaluation
graphs that take the weights as inputs (frozen ones hold a trial's weights), compiled on the CPU
(on CUDA it is untested here). A prewarm never fails a sweep: an error only costs its time, and the
trial then compiles what it needs itself.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mdd.data.defaults import DatasetRef

PARTS = ("train", "evaluate")


@dataclass
class Prewarm:
    part: str  # "train" (one training iteration) or "evaluate" (decisions at every batch size)
    task: str
    dataset: DatasetRef
    profile: str
    schedule: str  # any schedule of the space: the graphs do not depend on the jumps
    episodes: int  # the first evaluation's episodes: its batch sizes
    overrides: dict = field(default_factory=dict)


def plan(workers: int, nodes: int, device: str, cfg, **spec) -> list[Prewarm | None]:
    """One entry per worker (None: nothing to compile first), or [] where splitting cannot help."""
    from mdd.planner import frozen_graphs

    compiled = cfg.train.compile and cfg.plan.compile
    if workers < 2 or nodes != 1 or device != "cpu" or not compiled or frozen_graphs(cfg.plan):
        return []
    return [Prewarm(part=PARTS[i], **spec) if i < len(PARTS) else None for i in range(workers)]


def batch_sizes(num_envs: int, episodes: int) -> list[int]:
    """The batch sizes an evaluation of ``episodes`` in batches of ``num_envs`` can plan in, largest
    first (``MCSSPlanner.act`` pads a shrinking batch to the largest and its halvings)."""
    from mdd.planner import padded_size

    largest = min(num_envs, episodes)
    return sorted({padded_size(n, largest) for n in range(1, largest + 1)}, reverse=True)


def run(spec: Prewarm) -> str:
    """Compile ``spec.part``'s graphs in this process; a line saying what it did (never raises)."""
    start = time.perf_counter()
    try:
        _compile(spec)
    except Exception as exc:  # noqa: BLE001 (see the module docstring)
        return f"prewarm {spec.part} failed after {time.perf_counter() - start:.0f} s ({exc.__class__.__name__}: {exc})"
    return f"prewarm {spec.part}: {time.perf_counter() - start:.0f} s"


def _compile(spec: Prewarm) -> None:
    import torch

    from mdd.config import resolve
    from mdd.schedule import Schedule
    from mdd.tasks import get_task

    task = get_task(spec.task)
    schedule = Schedule.parse(spec.schedule)
    cfg = resolve(spec.profile, task.overrides_for(spec.profile), spec.overrides).on_device()
    dataset = spec.dataset.open(task)
    if spec.part == "train":
        from mdd.train import Trainer

        Trainer(task, schedule, cfg, dataset).train_step()
        return
    from mdd.agent import Agent
    from mdd.data.windows import Normalizer
    from mdd.planner import MCSSPlanner

    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)  # as an evaluation sets them (mdd.evaluate)
    state_dim = task.state_dim(cfg.data.state)
    agent = Agent(cfg, schedule, state_dim, task.act_dim, device=cfg.train.device)
    normalizer = Normalizer(torch.zeros(state_dim), torch.ones(state_dim), 0.0, 1.0)
    planner = MCSSPlanner(agent, normalizer, task.rebase_dims, 0, cfg.train.device,
                          state_dims=task.state_dims(cfg.data.state))
    sizes = batch_sizes(cfg.plan.num_envs, spec.episodes)  # largest first
    obs = np.asarray(dataset.observations[: sizes[0]], np.float32)
    for size in sizes:
        planner(obs[:size])
    planner.close()
