"""Where a result came from: the code's commit and the machine it ran on."""

from __future__ import annotations

import functools
import platform
import subprocess
from pathlib import Path

import mdd

# What a run computes, versioned: bumped by every change to the data, windows, networks, losses,
# training or planning that changes results, so that a table never pools runs of different
# computations (mdd/report/tables.py groups by it). Runs recorded before it existed carry none.
#   2: goal paths start outside the goal, as DV segments them (676765b)
#   3: Maze2D and AntMaze evaluations plan only for the episodes still running (the planner's
#      random draws follow the shrinking batch), in batches padded to halvings of the largest
RECIPE = 3


def clean(commit_text: str) -> bool:
    """A commit that names its code exactly: a clean git checkout, not +dirty, a bare version or none."""
    return bool(commit_text) and not commit_text.endswith("+dirty") and not commit_text.startswith("mdd ")


@functools.cache
def commit() -> str:
    """The git commit of this checkout (``+dirty`` with uncommitted changes to tracked files),
    else the package version (an installed wheel has no history)."""
    root = Path(mdd.__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "diff", "--quiet", "HEAD", "--", "mdd"],
                               capture_output=True, timeout=10).returncode != 0
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return f"mdd {mdd.__version__}"


@functools.cache
def machine() -> str:
    """CPU model (with its family, model number and bf16 units: a cloud's "AMD EPYC" is a Zen 3
    without bf16 units or a Zen 4 with them), logical core count, and the GPU when torch sees one."""
    import os

    model, fields = platform.processor() or platform.machine(), {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
            if key.strip() == "flags":
                break  # the first processor's
    except OSError:
        pass
    model = fields.get("model name", model)
    detail = [f"family {fields['cpu family']} model {fields['model']}"] if "cpu family" in fields and "model" in fields else []
    detail += [f for f in ("amx_bf16", "avx512_bf16") if f in fields.get("flags", "").split()]
    if detail:
        model += f" ({', '.join(detail)})"
    text = f"{model}, {os.cpu_count()} cores"
    try:
        import torch

        if torch.cuda.is_available():
            text += f", {torch.cuda.get_device_name(0)}"
    except Exception:  # a broken CUDA install must not stop a record
        pass
    return text
