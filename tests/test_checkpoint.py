import math

import pytest
import torch

from mdd import checkpoint
from mdd.config import resolve
from mdd.data import storage
from mdd.errors import CheckpointError, ConfigError
from mdd.schedule import Schedule
from mdd.tasks import get_task
from mdd.train import train


def test_atomic_save_keeps_the_old_checkpoint_when_a_write_fails(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    checkpoint.save({"step": 1}, path)

    def broken_save(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        checkpoint.save({"step": 2}, path)
    monkeypatch.undo()
    assert checkpoint.load(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def test_load_rejects_foreign_and_corrupt_files(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        checkpoint.load(tmp_path / "missing.pt")
    (tmp_path / "corrupt.pt").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="cannot be read"):
        checkpoint.load(tmp_path / "corrupt.pt")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not an mdd checkpoint"):
        checkpoint.load(tmp_path / "foreign.pt")


def _weights(run_dir):
    return checkpoint.load(run_dir / checkpoint.NAME)["agent"]


def _assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    else:
        assert a == b


def test_resumed_run_ends_with_the_same_weights(tmp_path, umaze_dataset_path):
    task = get_task("maze2d-umaze")
    ds = storage.load(umaze_dataset_path)
    schedule = Schedule.parse("2x10,4x21")
    cfg = lambda: resolve("smoke", overrides={"train.steps": 8, "train.checkpoint_every": 3})
    straight = train(task, schedule, cfg(), ds, tmp_path / "straight", progress=False, track=False)
    assert straight.step == 8

    partial = train(task, schedule, cfg(), ds, tmp_path / "resumed", progress=False, track=False, stop_after=5)
    assert partial.step == 5
    assert checkpoint.load(tmp_path / "resumed")["step"] == 5
    resumed = train(task, schedule, cfg(), ds, tmp_path / "resumed", resume=True, progress=False, track=False)
    assert resumed.step == 8
    _assert_same(_weights(tmp_path / "straight"), _weights(tmp_path / "resumed"))
    state = checkpoint.load(tmp_path / "resumed")
    _assert_same(state["optim"], checkpoint.load(tmp_path / "straight")["optim"])


def test_a_run_dir_is_never_silently_overwritten_or_resumed_with_another_schedule(tmp_path, umaze_dataset_path):
    task = get_task("maze2d-umaze")
    ds = storage.load(umaze_dataset_path)
    cfg = resolve("smoke", overrides={"train.steps": 2})
    train(task, task.dv_schedule, cfg, ds, tmp_path / "run", progress=False, track=False)
    with pytest.raises(CheckpointError, match="already holds a run"):
        train(task, task.dv_schedule, cfg, ds, tmp_path / "run", progress=False, track=False)
    with pytest.raises(CheckpointError, match="schedule 15x31, not 4x31"):
        train(task, Schedule.parse("4x31"), cfg, ds, tmp_path / "run", resume=True, progress=False, track=False)
    with pytest.raises(CheckpointError, match="task maze2d-umaze, not maze2d-medium"):
        train(get_task("maze2d-medium"), task.dv_schedule, cfg, ds, tmp_path / "run", resume=True,
              progress=False, track=False)


def test_the_critic_stops_after_its_steps_on_a_cosine_schedule(tmp_path, umaze_dataset_path):
    from mdd.train import Trainer

    task = get_task("maze2d-umaze")
    cfg = resolve("smoke", overrides={"train.steps": 6, "critic.steps": 3, "critic.lr_schedule": "cosine"})
    trainer = Trainer(task, Schedule.parse("2x10,4x21"), cfg, storage.load(umaze_dataset_path))
    seen = []
    for _ in range(6):
        out = trainer.train_step()
        seen.append("loss/critic" in out)
        if trainer.step == 3:
            frozen = {k: v.clone() for k, v in trainer.agent.critic.state_dict().items()}
    assert seen == [True, True, True, False, False, False]
    _assert_same(frozen, trainer.agent.critic.state_dict())
    lr0 = cfg.critic.lr
    assert trainer.sched_critic.get_last_lr()[0] == pytest.approx(lr0 * (1 + math.cos(math.pi * 3 / 6)) / 2)


def test_the_inverse_dynamics_takes_its_own_updates_and_batch(tmp_path, umaze_dataset_path):
    from mdd.train import Trainer

    task = get_task("maze2d-umaze")
    cfg = resolve("smoke", overrides={"train.steps": 4, "invdyn.updates_per_step": 3, "invdyn.batch_size": 40})
    trainer = Trainer(task, Schedule.parse("2x10,4x21"), cfg, storage.load(umaze_dataset_path))
    batches = []
    sample = trainer.windows.sample_policy_starts
    trainer.windows.sample_policy_starts = lambda b, g: batches.append(b) or sample(b, g)
    for _ in range(2):
        trainer.train_step()
    assert batches == [40] * 6
    assert int(trainer.opt_invdyn.state_dict()["state"][0]["step"]) == 6
    assert int(trainer.opt_planner.state_dict()["state"][0]["step"]) == 2
    # the cosine runs over every inverse dynamics update: 6 of 12 is half-way
    lr0 = cfg.invdyn.lr
    assert trainer.sched_invdyn.get_last_lr()[0] == pytest.approx(lr0 / 2)
    with pytest.raises(ConfigError, match="invdyn.updates_per_step=0 must be >= 1"):
        resolve("smoke", overrides={"invdyn.updates_per_step": 0})
    with pytest.raises(ConfigError, match="invdyn.batch_size=-1 must be >= 0"):
        resolve("smoke", overrides={"invdyn.batch_size": -1})


@pytest.mark.parametrize("compiled", [False, True])
def test_one_backward_of_the_summed_losses_is_three_separate_updates(umaze_dataset_path, compiled):
    """The iteration's losses run as one module with one backward: the same weights as one
    update per network, each drawing its randomness from the generator in the same order."""
    import torch.nn.functional as F

    from mdd.train import Trainer

    task = get_task("maze2d-umaze")
    cfg = resolve("smoke", overrides={"train.compile": compiled, "train.precision": "fp32",
                                      "invdyn.updates_per_step": 2})
    ds = storage.load(umaze_dataset_path)
    merged, separate = (Trainer(task, Schedule.parse("2x10,4x21"), cfg, ds) for _ in range(2))
    initial = {net: torch.cat([p.detach().flatten().clone() for p in getattr(separate.agent, net).state_dict().values()])
               for net in ("planner", "critic", "invdyn")}
    for _ in range(2):
        out = merged.train_step()
        a, g, w = separate.agent, separate.generator, separate.windows
        plans, values = w.planner_batch(w.sample_starts(cfg.train.batch_size, g))
        for loss, opt, sched in ((lambda: a.sde.loss(a.planner, plans, g), separate.opt_planner, separate.sched_planner),
                                 (lambda: F.mse_loss(a.critic(plans), values), separate.opt_critic, separate.sched_critic)):
            opt.zero_grad()
            loss().backward()
            opt.step()
            sched.step()
        for _ in range(2):
            cond, actions = w.inverse_dynamics_batch(w.sample_policy_starts(cfg.train.batch_size, g))
            separate.opt_invdyn.zero_grad()
            loss_invdyn = a.action_process.loss(a.invdyn, actions, cond, g)
            loss_invdyn.backward()
            separate.opt_invdyn.step()
            separate.sched_invdyn.step()
        torch.testing.assert_close(out["loss/invdyn"], loss_invdyn.detach(), atol=1e-5, rtol=1e-4)
    # Eager, the merged update is bitwise the separate ones. Compiled, float noise in gradients
    # that are zero in exact arithmetic (the key biases under softmax) is normalized by Adam into
    # steps up to the learning rate, so there the two updates are compared as a whole: each
    # network's weight change agrees with the separate updates' to 2% of its size (measured: 0.3% for the critic, 1e-7 for the others), and that
    # change is far from nothing (an update that moved no weight fails both ways).
    for net in ("planner", "critic", "invdyn"):
        pairs = list(zip(getattr(merged.agent, net).state_dict().items(), getattr(separate.agent, net).state_dict().values()))
        if not compiled:
            for (name, p), q in pairs:
                torch.testing.assert_close(p, q, atol=0, rtol=0, msg=f"{net}.{name}")
        change_merged = torch.cat([p.flatten() for (_, p), _ in pairs]) - initial[net]
        change_separate = torch.cat([q.flatten() for _, q in pairs]) - initial[net]
        size = change_separate.norm()
        assert size > 0, f"{net}: the separate updates moved nothing"
        assert (change_merged - change_separate).norm() <= 0.02 * size, f"{net}: the merged update differs"


def test_a_run_killed_before_its_first_checkpoint_starts_again_in_its_run_logging_no_step_twice(
        tmp_path, umaze_dataset_path, monkeypatch):
    from mdd import tracking
    from mdd.train import Trainer

    task = get_task("maze2d-umaze")
    ds = storage.load(umaze_dataset_path)
    schedule = Schedule.parse("2x10,4x21")
    cfg = lambda: resolve("smoke", overrides={"train.steps": 8, "train.checkpoint_every": 100, "train.log_every": 2})
    run_dir, experiment = tmp_path / "run", f"killed-{tmp_path.name}"
    real_step = Trainer.train_step

    def dies_at_step_5(self):
        if self.step == 5:
            raise KeyboardInterrupt  # a SIGTERM'd worker; a SIGKILLed one leaves the same files
        return real_step(self)

    monkeypatch.setattr(Trainer, "train_step", dies_at_step_5)
    with pytest.raises(KeyboardInterrupt):
        train(task, schedule, cfg(), ds, run_dir, progress=False, experiment=experiment)
    assert not (run_dir / checkpoint.NAME).exists()
    monkeypatch.setattr(Trainer, "train_step", real_step)
    result = train(task, schedule, cfg(), ds, run_dir, progress=False, experiment=experiment)

    client = tracking.client()
    runs = client.search_runs([tracking.experiment_id(experiment)])
    assert [r.info.run_id for r in runs] == [result.mlflow_run_id]
    for key in ("lr", "loss/planner", "params/planner"):
        steps = [m.step for m in client.get_metric_history(result.mlflow_run_id, key)]
        assert len(steps) == len(set(steps)), (key, steps)
    assert sorted(m.step for m in client.get_metric_history(result.mlflow_run_id, "lr")) == [2, 4, 6, 8]


def test_a_run_killed_between_checkpoints_loses_only_unsent_losses_and_its_resume_logs_each_step_once(
        tmp_path, umaze_dataset_path, monkeypatch):
    """Losses go to MLflow in one call per checkpoint: a SIGKILLed worker loses the ones gathered since
    its last checkpoint, and the resumed run computes and logs exactly those, so no step is missing
    or logged twice."""
    from mdd import tracking
    from mdd.train import Trainer

    task = get_task("maze2d-umaze")
    ds = storage.load(umaze_dataset_path)
    schedule = Schedule.parse("2x10,4x21")
    cfg = lambda: resolve("smoke", overrides={"train.steps": 12, "train.checkpoint_every": 4, "train.log_every": 1})
    run_dir, experiment = tmp_path / "run", f"between-{tmp_path.name}"
    real_step, real_flush = Trainer.train_step, tracking.MetricBuffer.flush
    batches = []

    def counted_flush(self):
        batches.append(len(self.pending))
        real_flush(self)

    def killed_at_step_7(self):
        if self.step == 7:
            # SIGKILL: nothing runs after it, so the losses of steps 5-7 are never sent
            monkeypatch.setattr(tracking.MetricBuffer, "flush", lambda buffer: buffer.pending.clear())
            raise KeyboardInterrupt
        return real_step(self)

    monkeypatch.setattr(tracking.MetricBuffer, "flush", counted_flush)
    monkeypatch.setattr(Trainer, "train_step", killed_at_step_7)
    with pytest.raises(KeyboardInterrupt):
        train(task, schedule, cfg(), ds, run_dir, progress=False, experiment=experiment)
    assert checkpoint.load(run_dir / checkpoint.NAME)["step"] == 4
    assert batches == [16]  # steps 1-4, four metrics each, in one call
    monkeypatch.setattr(tracking.MetricBuffer, "flush", real_flush)
    monkeypatch.setattr(Trainer, "train_step", real_step)
    result = train(task, schedule, cfg(), ds, run_dir, resume=True, progress=False, experiment=experiment)

    client = tracking.client()
    for key in ("lr", "loss/planner", "loss/critic", "loss/invdyn"):
        steps = sorted(m.step for m in client.get_metric_history(result.mlflow_run_id, key))
        assert steps == list(range(1, 13)), (key, steps)


def test_a_metric_buffer_sends_what_waited_its_interval_and_the_rest_when_flushed(monkeypatch):
    from mdd import tracking

    sent = []

    class Client:
        def log_batch(self, run_id, metrics):
            sent.append((run_id, [(m.key, m.value, m.step) for m in metrics]))

    monkeypatch.setattr(tracking, "client", lambda: Client())
    now = [0.0]
    buffer = tracking.MetricBuffer(tracking.Tracker("run"), seconds=10.0, clock=lambda: now[0])
    buffer.add({"loss": 1.0}, step=1)
    now[0] = 9.0
    buffer.add({"loss": 0.5}, step=2)
    assert sent == []
    now[0] = 10.5
    buffer.add({"loss": 0.25}, step=3)  # the first has waited 10.5 s: all three go in one call
    assert sent == [("run", [("loss", 1.0, 1), ("loss", 0.5, 2), ("loss", 0.25, 3)])]
    buffer.add({"loss": 0.125, "lr": 1e-4}, step=4)
    buffer.flush()
    buffer.flush()  # nothing left: no call
    assert sent[1:] == [("run", [("loss", 0.125, 4), ("lr", 1e-4, 4)])]
    off = tracking.MetricBuffer(tracking.Tracker(None))
    off.add({"loss": 1.0}, step=1)
    off.flush()
    assert len(sent) == 2 and off.pending == []
