"""Precision and compilation: configuration, agreement with the eager fp32 path, clean fallback."""

import platform
import subprocess
import sys

import pytest
import torch

from conftest import MACHINE_SKIP
from mdd import accel
from mdd.config import resolve
from mdd.errors import ConfigError
from mdd.models import DiTPlanner
from mdd.schedule import Schedule


def test_precision_resolution(monkeypatch):
    assert accel.compute_dtype("fp32", "cpu") is None
    assert accel.compute_dtype("bf16", "cpu") is torch.bfloat16
    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: True)
    assert accel.compute_dtype("auto", "cpu") is torch.bfloat16
    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: False)
    assert accel.compute_dtype("auto", "cpu") is None
    with pytest.raises(ConfigError):
        accel.compute_dtype("fp16", "cpu")
    with pytest.raises(ConfigError, match="train.precision"):
        resolve("smoke", overrides={"train.precision": "half"})
    with pytest.raises(ConfigError, match="plan.solver"):
        resolve("smoke", overrides={"plan.solver": "euler"})


def test_forced_bf16_on_a_cpu_without_bf16_units_warns_once(monkeypatch, caplog):
    """Without AMX or AVX-512-bf16 a bf16 matmul falls back to code that is slower than fp32
    (6.5x on a Zen 3 EPYC for a DiT-sized Linear): asked for anyway, it runs, with one warning."""
    accel._warn_slow_bf16.cache_clear()
    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: False)
    with caplog.at_level("WARNING", logger="mdd.accel"):
        assert accel.compute_dtype("bf16", "cpu") is torch.bfloat16
        assert accel.compute_dtype("bf16", "cpu") is torch.bfloat16
    assert len(caplog.records) == 1
    assert "without bf16 units" in caplog.text and "auto picks fp32" in caplog.text
    caplog.clear()
    accel._warn_slow_bf16.cache_clear()
    monkeypatch.setattr(accel, "cpu_has_bf16_units", lambda: True)
    with caplog.at_level("WARNING", logger="mdd.accel"):
        accel.compute_dtype("bf16", "cpu")
    assert not caplog.records


def _tiny_planner():
    torch.manual_seed(0)
    model = DiTPlanner(3, torch.as_tensor(Schedule.parse("2x5").offsets), d_model=32, depth=1, cond_dim=16)
    for p in model.parameters():  # adaLN-Zero starts at zero output: give every layer weight
        torch.nn.init.normal_(p, std=0.1)
    return model


@pytest.mark.slow
def test_compiled_networks_match_eager_in_training_and_inference():
    model = _tiny_planner()
    x, t = torch.randn(4, 6, 3), torch.rand(4)
    train_fn = accel.Compiled(model, enabled=True, device="cpu")
    assert train_fn.is_compiled
    out = train_fn(x, t)
    out.square().mean().backward()
    grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    reference = model(x, t)
    reference.square().mean().backward()
    torch.testing.assert_close(out, reference, atol=1e-5, rtol=1e-4)
    for g, p in zip(grads, model.parameters()):
        torch.testing.assert_close(g, p.grad, atol=1e-5, rtol=1e-4)
    assert train_fn.is_compiled and train_fn.compiled_calls == 1  # the compiled graph answered, no fallback

    frozen = accel.Compiled(model.eval(), enabled=True, device="cpu", inference=True)
    with torch.no_grad():
        torch.testing.assert_close(frozen(x, t), model(x, t), atol=1e-5, rtol=1e-4)
        reference = model(x, t)
        with accel.autocast(torch.bfloat16, "cpu"):  # bf16 compute, close to fp32
            torch.testing.assert_close(frozen(x, t).float(), reference, atol=0.05, rtol=0.05)
    assert frozen.frozen and frozen.compiled_calls == 2


def test_a_failing_compiler_falls_back_to_eager_once(monkeypatch, caplog):
    from torch._dynamo.exc import BackendCompilerFailed

    calls = []

    def broken(*args, **kwargs):
        calls.append(1)
        raise BackendCompilerFailed("inductor", RuntimeError("no C compiler"), None)

    model = _tiny_planner()
    fn = accel.Compiled(model, enabled=True, device="cpu")
    assert fn.options == accel.cpu_wrapper()  # a CPU training graph: tested below, dropped first
    fn.options = {}
    fn.compiled = broken
    x, t = torch.randn(2, 6, 3), torch.rand(2)
    torch.testing.assert_close(fn(x, t), model(x, t))
    assert not fn.is_compiled and "running DiTPlanner eagerly" in caplog.text
    fn(x, t)
    assert len(calls) == 1  # never retried


def test_a_failing_cpp_wrapper_is_dropped_before_eager(caplog):
    from torch._dynamo.exc import BackendCompilerFailed

    model = _tiny_planner().eval()
    fn = accel.Compiled(model, enabled=True, device="cpu", inference=True, autotune=False)
    assert fn.config["cpp_wrapper"]  # every CPU graph starts with the C++ wrapper

    def broken(*args, **kwargs):
        raise BackendCompilerFailed("inductor", RuntimeError("C++ wrapper did not build"), None)

    fn.compiled = broken
    x, t = torch.randn(2, 6, 3), torch.rand(2)
    with torch.no_grad():
        torch.testing.assert_close(fn(x, t), model(x, t), atol=1e-5, rtol=1e-4)
    assert fn.is_compiled and fn.config == {"freezing": True}  # compiled again, with the Python wrapper
    assert "retrying DiTPlanner without it" in caplog.text and "eagerly" not in caplog.text


def test_cpu_graphs_build_their_cpp_wrapper_in_two_parts():
    """The wrapper at -O1 and the kernels at -O3, where torch has the option (2.13 and 2.14 do)."""
    assert accel.cpu_wrapper() == {"cpp_wrapper": True, "cpp_wrapper_build_separate": True}
    assert accel.cpu_wrapper() is not accel.cpu_wrapper()  # each graph's own, dropped on failure


@pytest.mark.slow
def test_an_unfrozen_inference_graph_with_the_cpp_wrapper_matches_eager():
    model = _tiny_planner().eval()
    fn = accel.Compiled(model, enabled=True, device="cpu", inference=True, autotune=False, freeze=False)
    # as compile options, not a config patch around every call (that costs about 1 ms a decision)
    assert fn.options == accel.cpu_wrapper() and not fn.config and not fn.frozen
    x, t = torch.randn(4, 6, 3), torch.rand(4)
    with torch.no_grad():
        torch.testing.assert_close(fn(x, t), model(x, t), atol=1e-5, rtol=1e-4)
    assert fn.is_compiled  # built, not fallen back to eager


def test_compile_can_be_switched_off():
    assert not accel.Compiled(_tiny_planner(), enabled=False, device="cpu").is_compiled
    assert resolve("paper").train.compile and not resolve("smoke").train.compile


@pytest.mark.slow
def test_inference_autotuning_is_a_switch():
    model = _tiny_planner().eval()
    tuned = accel.Compiled(model, enabled=True, device="cpu", inference=True)
    plain = accel.Compiled(model, enabled=True, device="cpu", inference=True, autotune=False)
    assert tuned.config["freezing"] and tuned.config["max_autotune"] and tuned.config["cpp_wrapper"]
    assert plain.config == {"freezing": True, **accel.cpu_wrapper()}  # frozen weights, no GEMM autotuning
    x, t = torch.randn(4, 6, 3), torch.rand(4)
    with torch.no_grad():
        torch.testing.assert_close(plain(x, t), model(x, t), atol=1e-5, rtol=1e-4)
    assert resolve("paper").plan.autotune and not resolve("cpu").plan.autotune and not resolve("quick").plan.autotune


def test_a_backward_graph_that_fails_to_build_falls_back_to_eager(umaze_dataset_path, caplog):
    """A training graph's backward compiles at the first backward call, outside the forward's
    fallback: the trainer recovers there too, and the step is the eager step."""
    from torch._dynamo.exc import BackendCompilerFailed

    from mdd.data import storage
    from mdd.tasks import get_task
    from mdd.train import Trainer

    class FailingBackward(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            return x.clone()

        @staticmethod
        def backward(ctx, grad):
            raise BackendCompilerFailed("inductor", RuntimeError("backward did not build"), None)

    task, ds = get_task("maze2d-umaze"), storage.load(umaze_dataset_path)
    cfg = resolve("smoke", overrides={"train.precision": "fp32"})
    trainer, reference = (Trainer(task, Schedule.parse("2x10,4x21"), cfg, ds) for _ in range(2))
    fn = trainer.losses_fn
    fn.compiled = lambda *batches: {k: FailingBackward.apply(v) for k, v in fn.module(*batches).items()}
    out, expected = trainer.train_step(), reference.train_step()
    assert not fn.is_compiled and "running IterationLosses eagerly" in caplog.text
    assert {k: v.item() for k, v in out.items()} == {k: v.item() for k, v in expected.items()}
    for p, q in zip(trainer.agent.planner.parameters(), reference.agent.planner.parameters()):
        torch.testing.assert_close(p, q, atol=0, rtol=0)


def test_inference_graphs_freeze_their_weights(monkeypatch):
    # torch.compile's own ``options`` would not do: dynamo reads ``freezing`` while it traces,
    # before those apply, so the graphs would keep their weights as inputs (and cast them each call)
    import torch._inductor.config as inductor_config
    import torch._inductor.freezing as freezing

    frozen = []
    freeze = freezing.freeze
    monkeypatch.setattr(freezing, "freeze", lambda *a, **k: (frozen.append(1), freeze(*a, **k))[1])
    model = _tiny_planner().eval()
    fn = accel.Compiled(model, enabled=True, device="cpu", inference=True, autotune=False)
    x, t = torch.randn(4, 6, 3), torch.rand(4)
    with torch.no_grad():
        torch.testing.assert_close(fn(x, t), model(x, t), atol=1e-5, rtol=1e-4)
    assert frozen == [1] and not inductor_config.freezing  # patched for the call only


_REUSE_PROBE = """
import ctypes, resource, sys
from mdd import accel
if sys.argv[1] == "keep":
    assert accel.keep_freed_memory()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
n = 20 << 20  # an activation-sized block, under glibc's 32 MiB mmap ceiling
def use_and_free():
    p = libc.malloc(n); ctypes.memset(p, 1, n); libc.free(p)
use_and_free()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    use_and_free()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not (sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"), reason=MACHINE_SKIP + "glibc only")
def test_kept_heap_memory_is_reused_without_fresh_page_faults():
    def faults(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", _REUSE_PROBE, mode], capture_output=True, text=True, check=True)
        return int(out.stdout.split()[-1])

    pages = 5 * (20 << 20) // 4096
    assert faults("default") > pages // 10  # glibc hands the block back and faults it in again
    assert faults("keep") < 100


def test_training_keeps_freed_memory_unless_told_not_to(umaze_dataset_path, monkeypatch):
    from mdd.data import storage
    from mdd.tasks import get_task
    from mdd.train import Trainer

    calls = []
    monkeypatch.setattr(accel, "keep_freed_memory", lambda: calls.append(1) or True)
    task, ds = get_task("maze2d-umaze"), storage.load(umaze_dataset_path)
    for keep in (True, False):
        Trainer(task, Schedule.parse("2x10,4x21"), resolve("smoke", overrides={"train.keep_freed_memory": keep}), ds)
    assert calls == [1]


def test_evaluation_keeps_freed_memory_unless_told_not_to(umaze_dataset_path, monkeypatch):
    from mdd.data import storage
    from mdd.planner import MCSSPlanner
    from mdd.tasks import get_task
    from mdd.train import Trainer

    task, ds = get_task("maze2d-umaze"), storage.load(umaze_dataset_path)
    trainer = Trainer(task, Schedule.parse("2x10,4x21"), resolve("smoke", overrides={"plan.compile": False}), ds)
    calls = []
    monkeypatch.setattr(accel, "keep_freed_memory", lambda: calls.append(1) or True)
    for keep in (True, False):
        trainer.agent.cfg.plan.keep_freed_memory = keep
        MCSSPlanner(trainer.agent, trainer.normalizer)
    assert calls == [1]
