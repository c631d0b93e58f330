"""The one device setting (``train.device``, ``--device``) that training, evaluation, BC, diagnose,
the sweep's trials and the benchmarks all honour.

``auto`` is CUDA when torch sees a GPU, else the CPU. Naming CUDA where there is none is the
user's mistake, reported as such: nothing falls back to the CPU quietly.
"""

from __future__ import annotations

import re

import torch

from mdd.errors import ConfigError

CHOICES = ("auto", "cpu", "cuda", "cuda:N")
_FORM = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check(spec: str) -> str:
    """``spec`` if it is one of auto, cpu, cuda, cuda:N (else ConfigError); nothing is probed."""
    if not isinstance(spec, str) or not _FORM.match(spec.strip()):
        raise ConfigError(f"device {spec!r}: use one of {', '.join(CHOICES)}")
    return spec.strip()


def resolve(spec: str) -> str:
    """The concrete device for ``spec`` on this machine: "cpu", "cuda" or "cuda:N"."""
    spec = check(spec)
    if spec == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if spec == "cpu":
        return spec
    if not torch.cuda.is_available():
        why = "this torch build has no CUDA" if torch.version.cuda is None else "torch sees no GPU here"
        raise ConfigError(f"device {spec!r} asked for, but {why}: use --device cpu (or auto)")
    index = int(spec.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise ConfigError(f"device {spec!r}: this machine has {torch.cuda.device_count()} GPU(s)")
    return spec


def of_module(module: torch.nn.Module) -> set[str]:
    """Every device that ``module``'s parameters and buffers are on, as strings."""
    tensors = list(module.parameters()) + list(module.buffers())
    return {str(t.device) for t in tensors}
