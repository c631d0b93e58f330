"""Jump schedules: the Mixed-Density Diffuser's one idea.

A plan of H states is x_t, x_{t+K_1}, x_{t+K_1+K_2}, ...: H-1 jumps K_1..K_{H-1}, each a
positive number of environment steps. Diffusion Veteran (DV) is the special case where every
jump equals one stride K.

Specs are written compactly as comma-separated runs ``KxN`` (jump K repeated N times) or
single jumps ``K``: ``4x10,6x21`` is the paper's Kitchen schedule (H=32, span 166),
``15x31`` is DV with stride 15 and H=32, and ``4,4,6`` is an explicit list.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from itertools import groupby

import numpy as np

from mdd.errors import ScheduleError

_RUN = re.compile(r"^\s*(\d+)\s*(?:[xX*]\s*(\d+))?\s*$")


@dataclass(frozen=True)
class Schedule:
    jumps: tuple[int, ...]

    def __post_init__(self) -> None:
        if not self.jumps:
            raise ScheduleError("schedule is empty: it needs at least one jump")
        for k in self.jumps:
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
                raise ScheduleError(f"schedule jump {k!r} is not an integer")
            if k < 1:
                raise ScheduleError(f"schedule jump {k} is below 1: every jump K_i must be >= 1")
        object.__setattr__(self, "jumps", tuple(int(k) for k in self.jumps))

    @classmethod
    def parse(cls, spec: "str | Schedule | list[int] | tuple[int, ...]") -> "Schedule":
        if isinstance(spec, Schedule):
            return spec
        if isinstance(spec, (list, tuple)):
            return cls(tuple(spec))
        if not isinstance(spec, str) or not spec.strip():
            raise ScheduleError("schedule is empty: write it as e.g. '4x10,6x21' or '15x31'")
        jumps: list[int] = []
        for token in spec.split(","):
            match = _RUN.match(token)
            if match is None:
                raise ScheduleError(
                    f"schedule token {token.strip()!r} in {spec!r} is not 'K' or 'KxN' "
                    "with positive integers"
                )
            k, n = int(match.group(1)), int(match.group(2) or 1)
            if n < 1:
                raise ScheduleError(f"schedule token {token.strip()!r} repeats a jump {n} times")
            jumps.extend([k] * n)
        return cls(tuple(jumps))

    @classmethod
    def uniform(cls, stride: int, horizon: int) -> "Schedule":
        if horizon < 2:
            raise ScheduleError(f"horizon {horizon} is below 2: a plan needs at least one jump")
        return cls((stride,) * (horizon - 1))

    @property
    def horizon(self) -> int:
        """Number of planned states H (jumps + 1)."""
        return len(self.jumps) + 1

    @property
    def span(self) -> int:
        """Environment steps between the first and the last planned state."""
        return sum(self.jumps)

    @property
    def offsets(self) -> np.ndarray:
        """Time offset of each planned state from the current one: 0, K_1, K_1+K_2, ..."""
        return np.concatenate([[0], np.cumsum(self.jumps)]).astype(np.int64)

    @property
    def is_uniform(self) -> bool:
        return len(set(self.jumps)) == 1

    @property
    def first_jump(self) -> int:
        """K_1: the inverse dynamics model maps (s_t, s_{t+K_1}) to a_t."""
        return self.jumps[0]

    def validate(self, horizon: int | None = None, max_span: int | None = None) -> "Schedule":
        """Check the schedule against a task; returns self so calls can chain."""
        if horizon is not None and self.horizon != horizon:
            raise ScheduleError(
                f"schedule {self} plans {self.horizon} states but the task's horizon is "
                f"{horizon} (it needs {horizon - 1} jumps, got {len(self.jumps)})"
            )
        if max_span is not None and self.span > max_span:
            raise ScheduleError(
                f"schedule {self} spans {self.span} steps, longer than the task's limit of "
                f"{max_span} steps"
            )
        return self

    def __str__(self) -> str:
        runs = []
        for k, group in groupby(self.jumps):
            n = len(list(group))
            runs.append(f"{k}x{n}" if n > 1 else str(k))
        return ",".join(runs)

    def __repr__(self) -> str:
        return f"Schedule('{self}', H={self.horizon}, span={self.span})"
