"""A sweep's results as its study holds them: which trials count, their ranking and intervals, the
time left, and the lines the driver prints while trials run."""

from __future__ import annotations

import functools
import time

import optuna


def proposal_only(t: optuna.trial.FrozenTrial) -> bool:
    """A proposal never trained: it broke the space's constraints, or repeated a measured schedule."""
    return "constraint" in t.user_attrs or "duplicate_of" in t.user_attrs


def counted_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """Trials that count towards --trials: complete, pruned by the pruner, or failed on their own."""
    out = []
    for t in study.get_trials(deepcopy=False):
        if proposal_only(t):
            continue
        if t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED):
            out.append(t)
        elif t.state == optuna.trial.TrialState.FAIL and "interrupted" not in t.user_attrs:
            out.append(t)
    return out


def trial_seconds(study: optuna.Study, finished: list | None = None) -> list[float]:
    """Wall times of the trials this study trained (repeated and resampled schedules cost nothing)."""
    return [float(t.user_attrs["seconds"]) for t in (counted_trials(study) if finished is None else finished)
            if "seconds" in t.user_attrs and not proposal_only(t)]


def expected_remaining(study: optuna.Study, trials: int, workers: int, running: list[float] = ()) -> str:
    """How long the rest of the sweep should take, from the measured per-trial times: each running
    trial (``running``: the seconds each has run so far) needs the mean less what it has had, and
    the trials not started yet queue on the workers as they free up."""
    finished = counted_trials(study)
    done, seconds = len(finished), trial_seconds(study, finished)
    left = max(trials - done, 0)
    if not seconds or not left:
        return f"    {done} of {trials} trials done"
    mean = sum(seconds) / len(seconds)
    free = sorted([max(mean - ran, 0.0) for ran in running][:workers] + [0.0] * max(workers - len(running), 0))
    for _ in range(max(left - len(running), 0)):  # the next trial starts on the worker free first
        free[0] += mean
        free.sort()
    eta = max(free)
    when = f"{eta:.0f} s" if eta < 90 else f"{eta / 60:.0f} min" if eta < 5400 else f"{eta / 3600:.1f} h"
    return (f"    {done} of {trials} trials done; about {when} left "
            f"({mean:.0f} s per trial measured, {workers} worker{'s' if workers > 1 else ''})")


def rung_means(values: dict[int, float], paired: bool) -> dict[int, float]:
    """A trial's intermediate values as one score per rung: a paired pruner's trials report every
    rung episode (``episode_steps``: the rung is step // 100000), the others one mean per rung."""
    if not paired:
        return dict(values)
    by_rung: dict[int, list[float]] = {}
    for step, value in values.items():
        by_rung.setdefault(step // 100_000, []).append(value)
    return {r: sum(v) / len(v) for r, v in by_rung.items()}


class Heartbeat:
    """A line every ``every`` seconds while trials run: which, for how long, their rung scores so far."""

    def __init__(self, echo, every: float = 60.0, paired: bool = False):
        self.echo, self.every, self.last, self.paired = echo, every, time.perf_counter(), paired

    def tick(self, study, running) -> None:
        now = time.perf_counter()
        if now - self.last < self.every:
            return
        self.last = now
        values = {t.number: t.intermediate_values for t in study.get_trials(deepcopy=False) if t.number in running}
        parts = []
        for number, (_, schedule, started) in sorted(running.items()):
            minutes, seconds = divmod(int(now - started), 60)
            rungs = ", ".join(f"rung {k + 1}: {v:.1f}" for k, v in sorted(rung_means(values.get(number, {}), self.paired).items()))
            parts.append(f"trial {number} {schedule} {minutes}:{seconds:02d}" + (f" ({rungs})" if rungs else ""))
        self.echo("    running: " + "; ".join(parts))


def ranked(study: optuna.Study) -> list[dict]:
    """Completed trials best first, one row per schedule, with the difference from DV."""
    complete = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    dv = next((t.value for t in complete if t.user_attrs.get("reference") == "DV"), None)
    best: dict[str, optuna.trial.FrozenTrial] = {}
    for t in complete:
        s = t.user_attrs["schedule"]
        if s not in best or t.value > best[s].value:
            best[s] = t
    rows = []
    for rank, t in enumerate(sorted(best.values(), key=lambda t: -t.value), 1):
        scores = t.user_attrs.get("scores") or {}
        rows.append({"rank": rank, "schedule": t.user_attrs["schedule"], "score": t.value,
                     "se": t.user_attrs.get("se", 0.0), "vs_dv": None if dv is None else t.value - dv,
                     "reference": t.user_attrs.get("reference", ""), "trial": t.number,
                     "scores": scores, "ci": _interval(scores)})
    return rows


def _interval(scores: dict[str, dict]) -> tuple[float, float] | None:
    """95% stratified-bootstrap interval (rliable) of the mean over tasks, episodes as runs."""
    per_task = [s.get("normalized") for s in scores.values()]
    if not per_task or not all(per_task) or min(len(v) for v in per_task) < 2:
        return None
    n = min(len(v) for v in per_task)
    return _bootstrap(tuple(tuple(float(x) for x in v[:n]) for v in per_task))


@functools.lru_cache(maxsize=4096)
def _bootstrap(per_task: tuple[tuple[float, ...], ...]) -> tuple[float, float]:
    """Remembered: a sweep ranks its trials twice at its end (its MLflow run's summary, the printed
    table) at about 80 ms a trial, and ``warm_interval`` computes each one's as it finishes."""
    import numpy as np
    from rliable import library as rly
    from rliable import metrics

    matrix = np.asarray(per_task, float).T
    np.random.seed(0)  # rliable draws from numpy's global generator
    _, ci = rly.get_interval_estimates({"t": matrix}, lambda x: np.array([metrics.aggregate_mean(x)]), reps=2000)
    return float(ci["t"][0][0]), float(ci["t"][1][0])


def warm_interval(scores: dict[str, dict] | None) -> None:
    """Compute (and remember) a finished trial's interval now, so that the ranking at the sweep's end
    does not compute every trial's at once (45 trials: 3.4 s of the driver's tail). Never fails a
    sweep: an interval that cannot be computed fails the ranking, where it is reported."""
    if scores:
        try:
            _interval(scores)
        except Exception:
            pass


def failed_trials(study: optuna.Study) -> list[tuple[int, str, str]]:
    """(number, schedule, error) of every trial that failed on its own (not interrupted by a dead driver)."""
    return [(t.number, t.user_attrs.get("schedule", "?"), t.user_attrs.get("error", "unknown error"))
            for t in study.get_trials(deepcopy=False)
            if t.state == optuna.trial.TrialState.FAIL and "interrupted" not in t.user_attrs]


def format_table(rows: list[dict]) -> str:
    lines = [f"{'rank':>4}  {'schedule':<28} {'score':>14}  {'95% interval':>16}  {'vs DV':>7}  note",
             f"{'-' * 4}  {'-' * 28} {'-' * 14}  {'-' * 16}  {'-' * 7}  ----"]
    for r in rows:
        vs = "" if r["vs_dv"] is None else f"{r['vs_dv']:+7.1f}"
        ci = r.get("ci")
        interval = f"[{ci[0]:6.1f}, {ci[1]:6.1f}]" if ci else ""
        lines.append(f"{r['rank']:>4}  {r['schedule']:<28} {r['score']:7.1f} ± {r['se']:4.1f}  {interval:>16}  {vs:>7}  "
                     f"{r['reference']}")
    lines.append("score: mean normalized score ± s.e. over episodes; interval: 95% stratified bootstrap (rliable)")
    return "\n".join(lines)


FLOOR = 5.0  # normalized score (random 0, expert 100) at or below which a reference has learned nothing


def verdict(rows: list[dict]) -> str | None:
    """One plain line when the ranking carries no information (and what to raise), else None:
    DV's reference at the floor, or no schedule whose 95% interval lies apart from DV's."""
    dv = next((r for r in rows if r.get("reference") == "DV"), None)
    if dv is None:
        return None
    if dv["score"] <= FLOOR:
        return (f"this ranking carries no information: DV's reference scores {dv['score']:.1f}, at the floor, so "
                "nothing learned at this budget; raise the training budget (--profile, --set train.steps=N) first")
    others = [r for r in rows if r is not dv and r.get("ci")]
    if not dv.get("ci") or not others:
        return None
    low, high = dv["ci"]
    if not any(r["ci"][0] > high or r["ci"][1] < low for r in others):
        return ("this ranking carries no information: no schedule's 95% interval separates from DV's "
                f"[{low:.1f}, {high:.1f}]; raise --episodes or --seeds (or the training budget) before reading an "
                "order into it")
    return None
