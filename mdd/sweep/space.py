"""Search spaces over piecewise-constant jump schedules, read from sweeps/<domain>.yaml (mdd.sweeps).

A candidate is 1..S contiguous segments; segment i has a jump k_i drawn from [jump.low,
jump.high] and a weight w_i in (0, 1]. The weights become integer segment lengths (each >= 1)
that sum to H - 1 by largest-remainder rounding, so every parameter keeps one fixed Optuna
distribution whatever the other values are (TPE needs that).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mdd.errors import ConfigError
from mdd.schedule import Schedule

def default_space_path(domain: str) -> Path:
    """The packaged ``sweeps/<domain>.yaml`` (the checkout's sweeps/ folder, or its copy in a wheel)."""
    from importlib.resources import files

    return Path(str(files("mdd.sweeps") / f"{domain}.yaml"))
WEIGHT_LOW = 0.05
# wilcoxon: a trial stops when its rung episodes are, pair by pair with the best trial's (the same
# episode seeds), worse by a signed-rank test; median and hyperband compare the rungs' means,
# which a few episodes cannot tell apart (5 Maze2D episodes scored 87.5 and 87.6 for two schedules
# whose 20-episode scores were 55.3 and 55.8, and the median pruner stopped a third at 87.5).
PRUNERS = ("wilcoxon", "median", "hyperband", "none")


class ConstraintViolation(Exception):
    """A sampled schedule breaks a constraint of the space; the trial is pruned, not trained."""


@dataclass(frozen=True)
class SearchSpace:
    domain: str
    horizon: int
    min_segments: int = 1
    max_segments: int = 3
    jump_low: int = 1
    jump_high: int = 30
    span_min: int | None = None
    span_max: int | None = None
    profile: str = "cpu"
    rungs: int = 3  # evaluations per trial: rungs - 1 intermediate ones feed the pruner
    rung_episodes: int | None = None  # None: the profile's eval.rung_episodes
    episodes: int | None = None  # None: the profile's eval.episodes
    sampler: str = "tpe"
    pruner: str = "wilcoxon"
    overrides: dict[str, Any] = field(default_factory=dict)
    source: str = "<defaults>"

    # -- parameterization ----------------------------------------------------------------
    def sample(self, trial, enforce: bool = True) -> Schedule:
        """Draw a schedule from an Optuna trial (an enqueued one replays its fixed parameters).

        Raises ConstraintViolation when ``enforce`` and the schedule breaks a constraint.
        """
        n = trial.suggest_int("segments", self.min_segments, self.max_segments)
        jumps = [trial.suggest_int(f"k{i}", self.jump_low, self.jump_high) for i in range(n)]
        weights = [trial.suggest_float(f"w{i}", WEIGHT_LOW, 1.0) for i in range(n)] if n > 1 else [1.0]
        schedule = self.build(jumps, weights)
        if enforce:
            self.check(schedule)
        return schedule

    def build(self, jumps: list[int], weights: list[float]) -> Schedule:
        lengths = segment_lengths(weights, self.horizon - 1)
        return Schedule(tuple(k for k, n in zip(jumps, lengths) for _ in range(n)))

    def check(self, schedule: Schedule) -> None:
        if self.span_min is not None and schedule.span < self.span_min:
            raise ConstraintViolation(f"span {schedule.span} < span.min {self.span_min}")
        if self.span_max is not None and schedule.span > self.span_max:
            raise ConstraintViolation(f"span {schedule.span} > span.max {self.span_max}")

    def params_for(self, schedule: Schedule | str) -> dict[str, float | int]:
        """Optuna parameters that ``sample`` maps back to ``schedule`` (for enqueued references)."""
        schedule = Schedule.parse(schedule)
        if schedule.horizon != self.horizon:
            raise ConfigError(f"reference schedule {schedule} does not have the space's horizon {self.horizon}")
        runs: list[list[int]] = []
        for k in schedule.jumps:
            if runs and runs[-1][0] == k:
                runs[-1][1] += 1
            else:
                runs.append([k, 1])
        params: dict[str, float | int] = {"segments": len(runs)}
        for i, (k, n) in enumerate(runs):
            params[f"k{i}"] = k
            if len(runs) > 1:
                params[f"w{i}"] = n / (self.horizon - 1)
        assert self.build([r[0] for r in runs], [n / (self.horizon - 1) for _, n in runs]) == schedule
        return params

    def in_bounds(self, schedule: Schedule) -> bool:
        runs = len(str(schedule).split(","))
        jumps_ok = all(self.jump_low <= k <= self.jump_high for k in schedule.jumps)
        return self.min_segments <= runs <= self.max_segments and jumps_ok

    def with_overrides(self, **changes: Any) -> "SearchSpace":
        space = replace(self, **{k: v for k, v in changes.items() if v is not None})
        space.validate()
        return space

    def validate(self) -> "SearchSpace":
        if self.horizon < 2:
            raise ConfigError(f"{self.source}: horizon {self.horizon} must be >= 2")
        if not 1 <= self.min_segments <= self.max_segments:
            raise ConfigError(f"{self.source}: segments range [{self.min_segments}, {self.max_segments}] is empty")
        if self.max_segments > self.horizon - 1:
            raise ConfigError(f"{self.source}: segments.max {self.max_segments} exceeds the {self.horizon - 1} jumps")
        if not 1 <= self.jump_low <= self.jump_high:
            raise ConfigError(f"{self.source}: jump range [{self.jump_low}, {self.jump_high}] is empty or below 1")
        lo_span, hi_span = self.jump_low * (self.horizon - 1), self.jump_high * (self.horizon - 1)
        if self.span_min is not None and self.span_max is not None and self.span_min > self.span_max:
            raise ConfigError(f"{self.source}: span range [{self.span_min}, {self.span_max}] is empty")
        if self.span_min is not None and self.span_min > hi_span:
            raise ConfigError(f"{self.source}: span.min {self.span_min} is impossible: the largest span is {hi_span}")
        if self.span_max is not None and self.span_max < lo_span:
            raise ConfigError(f"{self.source}: span.max {self.span_max} is impossible: the smallest span is {lo_span}")
        if self.rungs < 1 or (self.episodes or 1) < 1 or (self.rung_episodes or 1) < 1:
            raise ConfigError(f"{self.source}: fidelity.rungs, episodes and fidelity.episodes must be >= 1")
        if self.sampler not in {"tpe", "random"}:
            raise ConfigError(f"{self.source}: sampler {self.sampler!r} is not 'tpe' or 'random'")
        if self.pruner not in PRUNERS:
            raise ConfigError(f"{self.source}: pruner {self.pruner!r} is not one of {', '.join(PRUNERS)}")
        return self


def segment_lengths(weights: list[float], total: int) -> list[int]:
    """Integer lengths >= 1 summing to ``total``, proportional to ``weights``.

    Largest-remainder rounding of total * w / sum(w), so weights n_i / total give back exactly
    n_i; a segment rounded to 0 takes 1 from the longest.
    """
    w = np.asarray(weights, dtype=float)
    share = w / w.sum() * total
    lengths = np.floor(share + 1e-9).astype(int)
    order = np.argsort(-(share - lengths), kind="stable")
    lengths[order[: total - lengths.sum()]] += 1
    while (lengths < 1).any():
        lengths[np.argmax(lengths)] -= 1
        lengths[np.argmin(lengths)] += 1
    return [int(x) for x in lengths]


_KEYS = {
    "domain": str, "horizon": int, "segments": dict, "jump": dict, "span": dict, "profile": str,
    "fidelity": dict, "episodes": int, "sampler": str, "pruner": str, "overrides": dict,
}
_SUBKEYS = {"segments": {"min", "max"}, "jump": {"low", "high"}, "span": {"min", "max"},
            "fidelity": {"rungs", "episodes"}}


def _int(source: str, key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{source}: key {key} must be an integer, got {value!r}")
    return value


def load_space(path: str | Path) -> SearchSpace:
    path = Path(path)
    source = str(path)
    if not path.exists():
        raise ConfigError(f"search space {source} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of keys")
    for key in ("domain", "horizon"):
        if key not in data:
            raise ConfigError(f"{source}: missing key {key}")
    for key, value in data.items():
        if key not in _KEYS:
            raise ConfigError(f"{source}: unknown key {key} (known: {', '.join(_KEYS)})")
        if not isinstance(value, _KEYS[key]) or isinstance(value, bool):
            raise ConfigError(f"{source}: key {key} must be a {_KEYS[key].__name__}, got {value!r}")
        if key in _SUBKEYS:
            unknown = set(value) - _SUBKEYS[key]
            if unknown:
                raise ConfigError(f"{source}: unknown key {key}.{sorted(unknown)[0]} (known: {', '.join(sorted(_SUBKEYS[key]))})")
    seg, jump, span, fid = (data.get(k, {}) for k in ("segments", "jump", "span", "fidelity"))
    get = lambda d, k, default, name: _int(source, name, d[k]) if k in d else default
    space = SearchSpace(
        domain=data["domain"], horizon=_int(source, "horizon", data["horizon"]),
        min_segments=get(seg, "min", 1, "segments.min"), max_segments=get(seg, "max", 3, "segments.max"),
        jump_low=get(jump, "low", 1, "jump.low"), jump_high=get(jump, "high", 30, "jump.high"),
        span_min=get(span, "min", None, "span.min"), span_max=get(span, "max", None, "span.max"),
        profile=data.get("profile", "cpu"), rungs=get(fid, "rungs", 3, "fidelity.rungs"),
        rung_episodes=get(fid, "episodes", None, "fidelity.episodes"),
        episodes=_int(source, "episodes", data["episodes"]) if "episodes" in data else None,
        sampler=data.get("sampler", "tpe"), pruner=data.get("pruner", "wilcoxon"),
        overrides=dict(data.get("overrides", {})), source=source,
    )
    return space.validate()


def space_for(domain: str, path: str | Path | None = None) -> SearchSpace:
    return load_space(path or default_space_path(domain))
