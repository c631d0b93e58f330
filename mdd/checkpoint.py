"""Atomic checkpoints, loaded with ``torch.load(weights_only=True)``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from mdd import atomic
from mdd.errors import CheckpointError

FORMAT = "mdd-checkpoint"
VERSION = 2  # 2: DV-form DiT, critic and inverse dynamics (issue 13); version-1 weights do not fit
NAME = "checkpoint.pt"


def save(state: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write through a temporary file of this writer's own beside ``path`` (mdd.atomic)."""
    path = Path(path)
    with atomic.replacing(path) as tmp, open(tmp, "wb") as f:
        torch.save({"format": FORMAT, "version": VERSION, **state}, f)
    return path


def load(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        path = path / NAME
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise CheckpointError(f"checkpoint {path} cannot be read ({exc.__class__.__name__})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an mdd checkpoint")
    if state.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {path} has version {state.get('version')}, this mdd reads {VERSION}")
    return state
