"""The report's figures (matplotlib, written headless): scores, sweeps, learning curves; the
schedule diagram, which a sweep's trials draw too, lives in mdd.plots."""

from __future__ import annotations

from pathlib import Path

from mdd.plots import plt, save, schedule_diagram  # noqa: F401 (schedule_diagram: the report's too)


def score_intervals(scores: dict[str, dict[str, list[float]]], path: str | Path, title: str,
                    reps: int = 2000, seed: int = 0) -> list[Path]:
    """Mean and IQM with 95% stratified-bootstrap intervals (rliable) per row of a domain.

    ``scores``: row label -> task -> per-episode normalized scores. Episodes act as rliable's
    runs (each task keeps as many as the row's smallest task has), tasks as its strata.
    """
    import numpy as np
    from rliable import library as rly
    from rliable import metrics

    matrices = {}
    for label, per_task in scores.items():
        n = min(len(v) for v in per_task.values())
        if n:
            matrices[label] = np.stack([np.asarray(v[:n], float) for v in per_task.values()], axis=1)
    if not matrices:
        return []
    np.random.seed(seed)  # rliable's bootstrap draws from numpy's global generator
    point, interval = rly.get_interval_estimates(
        matrices, lambda x: np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)]), reps=reps)
    labels = list(matrices)
    width = 6 + 0.065 * max(len(label) for label in labels)  # room for the labels beside two panels
    title_lines = title.count("\n") + 2  # and the line on the intervals
    # constrained layout keeps the title, the panels' names and the axis label apart at any row count
    fig, axes = plt.subplots(1, 2, figsize=(width, 1.0 + 0.22 * title_lines + 0.45 * len(labels)), sharey=True,
                             layout="constrained")
    for k, (ax, name) in enumerate(zip(axes, ("Mean", "IQM"))):
        for row, label in enumerate(labels):
            lo, hi = interval[label][0][k], interval[label][1][k]
            ax.barh(row, hi - lo, left=lo, height=0.6, alpha=0.6)
            ax.plot([point[label][k]] * 2, [row - 0.3, row + 0.3], color="k", lw=1.5)
        ax.set_title(name)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(labels)), labels)
    axes[0].invert_yaxis()
    fig.supxlabel("normalized score")
    fig.suptitle(f"{title}\n95% stratified-bootstrap CIs ({reps} resamples)")
    return save(fig, path)


def sweep_figures(study, path_prefix: str | Path) -> list[Path]:
    """Optuna's optimization history and parameter importances for one sweep study."""
    import optuna
    from optuna.visualization import matplotlib as ovm

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    out: list[Path] = []
    if not done:
        return out
    ax = ovm.plot_optimization_history(study)
    out += save(ax.figure, f"{path_prefix}-history")
    if len(done) >= 2 and len({tuple(sorted(t.params.items())) for t in done}) >= 2:
        try:
            ax = ovm.plot_param_importances(study)
            out += save(ax.figure, f"{path_prefix}-importances")
        except (RuntimeError, ValueError):  # e.g. every parameter constant across the trials
            plt.close("all")
    return out


def learning_figure(curve, path: str | Path) -> list[Path]:
    """Normalized score against training steps per series (error bars: the 95% interval over
    seeds, else the episodes' s.e.), BC's level as a dashed line with its band."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for s in curve.series:
        steps = sorted(s.points)
        means = [s.points[k].mean for k in steps]
        lo = [m - (s.points[k].ci[0] if s.points[k].ci else m - s.points[k].se) for k, m in zip(steps, means)]
        hi = [(s.points[k].ci[1] if s.points[k].ci else m + s.points[k].se) - m for k, m in zip(steps, means)]
        ax.errorbar(steps, means, yerr=[lo, hi], marker="o", capsize=3, label=s.label)
    for i, (label, c) in enumerate(curve.bc.items()):
        low, high = c.ci if c.ci else (c.mean - c.se, c.mean + c.se)
        ax.axhline(c.mean, ls="--", color=f"C{len(curve.series) + i}", label=f"BC ({label})")
        ax.axhspan(low, high, color=f"C{len(curve.series) + i}", alpha=0.15)
    ax.set_xlabel("training steps")
    ax.set_ylabel("normalized score")
    ax.set_title(f"{curve.task}: learning curve")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return save(fig, path)
