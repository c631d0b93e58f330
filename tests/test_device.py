"""One device setting, honoured everywhere: checked here without a GPU.

The smoke train + evaluate path runs with the configured device "cpu" while torch's default
device is "meta". A module or tensor that mdd makes without naming the configured device then
lands on meta, exactly as it would land on the CPU in a CUDA run, and the test fails naming it.
"""

import traceback

import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

from conftest import MACHINE_SKIP
from mdd import device
from mdd.cli import eval_main, train_main
from mdd.config import resolve
from mdd.data import storage
from mdd.errors import ConfigError
from mdd.sweep.workers import trial_device
from mdd.tasks import get_task


class OffDevice(TorchFunctionMode):
    """Records every torch call that returns a tensor off ``expected``, with the mdd frame that made it."""

    def __init__(self, expected: str):
        super().__init__()
        self.expected, self.hits = torch.device(expected), []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor) and t.device != self.expected:
                frames = [f"{f.filename.split('/mdd/')[-1]}:{f.lineno}" for f in traceback.extract_stack()[:-1]
                          if "/mdd/" in f.filename and "/tests/" not in f.filename]
                self.hits.append(f"{getattr(func, '__name__', func)} -> {t.device} at {frames[-1:] or '?'}")
        return out


def _networks(policy):
    agent = getattr(policy, "agent", None)
    if agent is None:
        return [policy.net]
    return [agent.planner, agent.critic, agent.invdyn, agent.planner_ema.model, agent.invdyn_ema.model]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["mdd", "bc"])
def test_train_and_evaluate_make_nothing_off_the_configured_device(tmp_path, umaze_dataset_path, method):
    from mdd.diagnose import diagnose_run
    from mdd.evaluate import evaluate, load_policy
    from mdd.train import train

    task = get_task("maze2d-umaze")
    ds = storage.load(umaze_dataset_path)
    cfg = resolve("smoke", task.overrides_for("smoke"), {"train.device": "cpu", "bc.steps": 20})
    run = tmp_path / "run"
    watch = OffDevice("cpu")
    with torch.device("meta"), watch:
        schedule = task.dv_schedule if method == "mdd" else None
        train(task, schedule, cfg, ds, run, track=False, progress=False, method=method,
              dataset_source=str(umaze_dataset_path))
        result = evaluate(run, 2, num_envs=2, progress=False, track=False)
        policy, state, _ = load_policy(run)
        if method == "mdd":
            diagnose_run(run, samples=8)
    assert watch.hits == [], "made off the configured device:\n" + "\n".join(sorted(set(watch.hits)))
    assert result.episodes == 2
    for net in _networks(policy):
        assert device.of_module(net) == {"cpu"}
    assert __import__("json").loads(state["config"])["train"]["device"] == "cpu"  # the device it really ran on


def test_the_watch_catches_a_tensor_made_on_the_default_device():
    watch = OffDevice("cpu")
    with torch.device("meta"), watch:
        torch.zeros(3)
        torch.nn.Linear(2, 2)
    assert len(watch.hits) >= 3 and all("meta" in h for h in watch.hits)


def test_device_names_are_checked_and_cuda_is_never_a_quiet_fallback():
    assert device.resolve("cpu") == "cpu"
    assert device.resolve("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("gpu", "cuda:x", "", "CPU0"):
        with pytest.raises(ConfigError, match="use one of auto, cpu, cuda, cuda:N"):
            device.check(bad)
    with pytest.raises(ConfigError, match="use one of"):
        resolve("smoke", None, {"train.device": "tpu"})
    if not torch.cuda.is_available():
        for spec in ("cuda", "cuda:0", "cuda:3"):
            with pytest.raises(ConfigError, match="use --device cpu"):
                device.resolve(spec)


@pytest.mark.skipif(torch.cuda.is_available(), reason=MACHINE_SKIP + "it has CUDA; this test needs a machine without")
def test_cli_refuses_cuda_without_one_line_and_exit_2(tmp_path, umaze_dataset_path, capsys):
    args = ["maze2d-umaze", "--profile", "smoke", "--dataset", str(umaze_dataset_path), "--no-mlflow", "--quiet",
            "--out", str(tmp_path / "run")]
    assert train_main(args + ["--device", "cuda"]) == 2
    assert not (tmp_path / "run").exists()  # refused before any work
    assert train_main(args + ["--set", "train.device=cuda"]) == 2
    assert train_main(args + ["--device", "cpu"]) == 0
    capsys.readouterr()
    assert eval_main([str(tmp_path / "run"), "--device", "cuda", "--no-mlflow", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cuda" in err[0] and "Traceback" not in err[0]
    assert eval_main([str(tmp_path / "run"), "--device", "cuda:1", "--diagnose"]) == 2
    assert eval_main([str(tmp_path / "run"), "--episodes", "1", "--num-envs", "1", "--device", "auto",
                      "--no-mlflow", "--quiet"]) == 0


class _Cluster:
    def __init__(self, gpus):
        self._gpus = gpus

    def gpus(self):
        return self._gpus


def test_sweep_trials_get_their_device_and_gpu_share_from_the_cluster():
    cfg = lambda **kw: resolve("smoke", None, {f"train.{k}": v for k, v in kw.items()})
    assert trial_device(cfg(device="auto"), _Cluster(0)) == ("cpu", 0.0)
    assert trial_device(cfg(device="auto"), _Cluster(8)) == ("cuda", 1.0)  # a whole GPU per trial by default
    assert trial_device(cfg(device="cuda", gpus=0.5), _Cluster(1)) == ("cuda", 0.5)  # two trials share one
    assert trial_device(cfg(device="cpu"), _Cluster(8)) == ("cpu", 0.0)
    with pytest.raises(ConfigError, match="has no GPU"):
        trial_device(cfg(device="cuda"), _Cluster(0))
    with pytest.raises(ConfigError, match="get their GPU from Ray"):
        trial_device(cfg(device="cuda:1"), _Cluster(2))
    with pytest.raises(ConfigError, match="reserves GPUs"):
        trial_device(cfg(device="cpu", gpus=1), _Cluster(2))
    assert trial_device(cfg(device="cpu"), None) == ("cpu", 0.0)  # --no-ray: this machine


def test_auto_precision_on_cuda_takes_bf16_only_where_it_is_native(monkeypatch):
    """torch says bf16 is supported on a V100 or T4 (emulated, several times slower than fp32); auto
    must take fp32 there and bf16 from compute capability 8 (Ampere) on."""
    import torch

    from mdd import accel

    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    for capability, want in (((7, 0), None), ((7, 5), None), ((8, 0), torch.bfloat16), ((9, 0), torch.bfloat16)):
        monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None, c=capability: c)
        assert accel.compute_dtype("auto", "cuda") is want, capability
        assert accel.compute_dtype("bf16", "cuda") is torch.bfloat16  # asked for explicitly: given
        assert accel.compute_dtype("fp32", "cuda") is None


def test_a_resumed_run_trains_where_it_is_told_not_where_its_checkpoint_did(tmp_path, umaze_dataset_path):
    """A sweep resumed with another --device: the trial's checkpoint names the old device, the resumed
    training runs on, and records, the sweep's current one."""
    import json


    from mdd import checkpoint
    from mdd.config import resolve
    from mdd.data import storage
    from mdd.tasks import get_task
    from mdd.train import train

    task = get_task("maze2d-umaze")
    ds = storage.load(umaze_dataset_path)
    cfg = resolve("smoke", overrides={"train.steps": 20, "train.checkpoint_every": 10})
    run = tmp_path / "run"
    train(task, task.dv_schedule, cfg, ds, run, progress=False, track=False, stop_after=10)
    state = checkpoint.load(run)
    config = json.loads(state["config"])
    config["train"]["device"] = "cuda:3"  # as if it had trained on a GPU node
    state["config"] = json.dumps(config)
    checkpoint.save(state, run / checkpoint.NAME)
    result = train(task, task.dv_schedule, cfg, ds, run, resume=True, progress=False, track=False,
                   device_override="cpu")
    assert result.step == 20
    assert json.loads(checkpoint.load(run)["config"])["train"]["device"] == "cpu"
