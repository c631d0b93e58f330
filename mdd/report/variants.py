"""A run's variant: the settings of its config that differ from its profile's (with its task's
adjustments), which the ledger records and the tables group by."""

from __future__ import annotations

from mdd.config import PROFILES, resolve
from mdd.errors import MddError
from mdd.tasks import get_task

# What a variant ignores: how a run was executed and logged, its length (a group's own key),
# and the sections the other method does not use.
_NOT_VARIANT = {"train.seed", "train.threads", "train.device", "train.gpus", "train.log_every",
                "train.checkpoint_every", "train.steps", "train.compile", "plan.compile", "plan.autotune",
                "plan.num_envs", "eval.episodes", "eval.rung_episodes", "bc.steps"}
_METHOD_SECTIONS = {"mdd": {"data", "planner", "critic", "invdyn", "train", "plan"}, "bc": {"data", "bc", "train"}}


def variant_of(config: dict | None, profile: str, task: str, method: str) -> str:
    """``config``'s settings that differ from ``profile``'s as it is now (with the task's adjustments)."""

    if not config or profile not in PROFILES:
        return ""
    try:
        base = resolve(profile, get_task(task).overrides_for(profile)).to_dict()
    except MddError:
        return ""
    sections = _METHOD_SECTIONS.get(method, set(base))
    diffs = [f"{s}.{k}={v}" for s, sec in sorted(config.items()) if s in sections for k, v in sorted(sec.items())
             if f"{s}.{k}" not in _NOT_VARIANT and base.get(s, {}).get(k, v) != v]
    return " ".join(diffs)
