"""Ray Tune on bench_scale's stub work (the comparison baseline; Ray Tune is no mdd dependency).

    python benchmarks/tune_stub.py '{"address": ..., "workers": 16, "trials": 48, "prune": false,
                                     "length": 60, "experiment": ..., "storage_path": ..., "reuse": false}'

The same trials as bench_scale's mdd runs: a schedule from mdd's Maze2D space proposed by
``OptunaSearch`` (TPE, the same seed and start-up trials as mdd's sampler), trained by a stub that
sleeps the trial's length over the same steps and reports the same losses every ``LOG_EVERY``
steps and a score at each rung, ``MLflowLoggerCallback`` logging every report and the config to the
same MLflow server, ASHA (two rungs) for the pruning mix. Writes ``counts.json`` in storage_path.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "stub"))
sys.path.insert(0, str(HERE))

from bench_scale import EPISODES, LOG_EVERY, RUNG_EPISODES, STEPS  # noqa: E402


def trial(config: dict) -> None:
    from ray import tune

    import mdd_stub_trial as stub

    jumps, seconds = config["jumps"], float(os.environ.get(stub.SECONDS_ENV, "5"))
    per_step = seconds / STEPS
    rungs = [STEPS // 2, STEPS] if config["prune"] else [STEPS]
    here = Path(os.getcwd())
    slept, piece_start, score = 0.0, time.time(), float("nan")
    for step in range(LOG_EVERY, STEPS + 1, LOG_EVERY):
        time.sleep(LOG_EVERY * per_step)
        slept += LOG_EVERY * per_step
        decay = 1.0 / (1.0 + step / 1000)
        metrics = {"loss/planner": 0.5 * decay, "loss/critic": 0.2 * decay, "loss/invdyn": 0.3 * decay,
                   "lr": 3e-4, "step": step}
        if step in rungs:
            episodes = EPISODES if step == STEPS else RUNG_EPISODES
            score = sum(stub.score(jumps, k, 1000) for k in range(episodes)) / episodes
            (here / f"eval-step{step}.json").write_text(json.dumps({"step": step, "score": score}))
            # the piece of work is recorded before the report: ASHA may stop the trial at it
            stub._record("train", here, piece_start, slept, step=step)
            piece_start, slept = time.time(), 0.0
        # OptunaSearch reads the score from every report: the latest evaluation's (NaN before the first)
        tune.report({**metrics, "score": score})


class Define:
    """OptunaSearch's define-by-run space: a schedule from mdd's Maze2D space (picklable: Tune saves it)."""

    def __init__(self, prune: bool):
        self.prune = prune

    def __call__(self, trial):
        from mdd.sweep.space import space_for

        schedule = space_for("maze2d").sample(trial, enforce=False)
        return {"jumps": list(schedule.jumps), "schedule": str(schedule), "prune": self.prune}


def main() -> int:
    spec = json.loads(sys.argv[1])
    import optuna
    import ray
    from ray import tune
    from ray.air.integrations.mlflow import MLflowLoggerCallback
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler
    from ray.tune.search.optuna import OptunaSearch

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    search = OptunaSearch(space=Define(spec["prune"]), metric="score", mode="max",
                          sampler=optuna.samplers.TPESampler(seed=0, n_startup_trials=5))
    scheduler = (ASHAScheduler(time_attr="step", metric="score", mode="max", grace_period=STEPS // 2, max_t=STEPS,
                               reduction_factor=2) if spec["prune"] else FIFOScheduler())
    ray.init(address=spec["address"], log_to_driver=False, configure_logging=False)
    tuner = tune.Tuner(
        tune.with_resources(trial, {"cpu": 1}),
        tune_config=tune.TuneConfig(search_alg=search, scheduler=scheduler, num_samples=spec["trials"],
                                    max_concurrent_trials=spec["workers"], reuse_actors=spec["reuse"]),
        run_config=tune.RunConfig(name=spec["experiment"], storage_path=spec["storage_path"], verbose=0,
                                  callbacks=[MLflowLoggerCallback(tracking_uri=os.environ["MLFLOW_TRACKING_URI"],
                                                                  experiment_name=spec["experiment"],
                                                                  save_artifact=True)]))
    results = tuner.fit()
    counts = {"complete": 0, "pruned": 0, "failed": 0, "other": 0}
    for r in results:
        if r.error:
            counts["failed"] += 1
        elif (r.metrics or {}).get("step") == STEPS:
            counts["complete"] += 1
        else:
            counts["pruned"] += 1
    Path(spec["storage_path"], "counts.json").write_text(json.dumps(counts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
