"""Figures that more than one layer draws (matplotlib, headless): a schedule's planned states.

A sweep's trial logs its schedule's diagram, and the report draws every schedule's: both import it
from here, so the sweep never reaches up into the report layer.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from mdd.schedule import Schedule  # noqa: E402


def schedule_diagram(schedules: dict[str, Schedule | str], path: str | Path, title: str | None = None,
                     formats: tuple[str, ...] = (".png", ".pdf")) -> list[Path]:
    """Where along the horizon each schedule's planned states fall, and its jump K_i per position.

    Writes PNG and PDF (``formats``) next to each other; returns their paths.
    """
    items = {label: Schedule.parse(s) for label, s in schedules.items()}
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 1.2 + 0.9 * len(items) + 2.2), height_ratios=[len(items), 3])
    for row, (label, s) in enumerate(items.items()):
        top.scatter(s.offsets, [row] * s.horizon, s=14, marker="|" if s.horizon > 60 else "o")
        bottom.step(range(1, s.horizon), s.jumps, where="mid", label=f"{label}: {s} (span {s.span})")
    top.set_yticks(range(len(items)), list(items))
    top.invert_yaxis()
    top.set_xlabel("environment steps ahead of the current state")
    top.grid(axis="x", alpha=0.3)
    bottom.set_xlabel("jump index i")
    bottom.set_ylabel("K_i")
    bottom.legend(fontsize=8, loc="best")
    bottom.grid(alpha=0.3)
    if title:
        top.set_title(title)
    fig.tight_layout()
    return save(fig, path, formats)


def save(fig, path: str | Path, formats: tuple[str, ...] = (".png", ".pdf")) -> list[Path]:
    """PNG and PDF (``formats``) of ``fig`` beside each other (cropped to its contents); returns their paths."""
    path = Path(path).with_suffix("")
    path.parent.mkdir(parents=True, exist_ok=True)
    out = [path.with_suffix(suffix) for suffix in formats]
    for p in out:
        fig.savefig(p, dpi=130, bbox_inches="tight", metadata=_metadata(p))
    plt.close(fig)
    return out


def _metadata(path: Path) -> dict:
    """No creation date in a PDF, so rebuilding the reports from the same ledger changes no file."""
    return {"CreationDate": None} if path.suffix == ".pdf" else {}
