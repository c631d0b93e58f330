"""plan.gemm: which library runs the fp32 Linears of frozen CPU inference graphs (mdd.cpu_gemm)."""

import pytest
import torch
import torch.nn as nn
from torch._inductor.utils import run_and_get_code

from mdd import accel, cpu_gemm
from mdd.config import resolve
from mdd.errors import ConfigError
from conftest import MACHINE_SKIP

WRAPPED_TORCH = ("2.13.", "2.14.", "2.15.", "2.16.")  # the torch versions whose inductor cpu_gemm is tested to wrap


@pytest.fixture
def wrapped():
    """cpu_gemm's wrap of inductor for this test only (never at collection, for the whole session)."""
    if not torch.__version__.startswith(WRAPPED_TORCH):
        pytest.skip(f"{MACHINE_SKIP}torch {torch.__version__} is not a version cpu_gemm wraps")
    assert cpu_gemm.install(), f"cpu_gemm could not wrap torch {torch.__version__}'s inductor"
    yield
    cpu_gemm.uninstall()


needs_wrapping = pytest.mark.usefixtures("wrapped")


def test_the_wrap_is_confined_to_the_tests_that_ask_for_it():
    import subprocess
    import sys
    from pathlib import Path

    from torch._inductor.fx_passes import mkldnn_fusion

    tests = Path(__file__).parent
    probe = ("import sys; sys.path.insert(0, sys.argv[1]); import test_cpu_gemm; "
             "from torch._inductor.fx_passes import mkldnn_fusion as m; print(m.CpuMkldnnDeviceOp.pack_linear_weight.__module__)")
    collected = subprocess.run([sys.executable, "-c", probe, str(tests)], capture_output=True, text=True, check=True)
    assert collected.stdout.split()[-1].startswith("torch."), "collecting this module wrapped inductor"
    op = mkldnn_fusion.CpuMkldnnDeviceOp
    cpu_gemm.uninstall()  # evaluation graphs compiled by earlier tests install it, as they should
    own = op.pack_linear_weight
    assert own.__module__.startswith("torch.")
    assert cpu_gemm.install() and op.pack_linear_weight.__module__ == "mdd.cpu_gemm"
    cpu_gemm.uninstall()
    assert op.pack_linear_weight is own


def _libraries_in_graph(gemm: str) -> set[str]:
    """The libraries a frozen graph of two Linears (64 tokens) calls, after checking its output against eager."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(32, 96), nn.ReLU(), nn.Linear(96, 32)).eval()
    x = torch.randn(64, 32)
    compiled = accel.Compiled(net, True, "cpu", inference=True, autotune=False, gemm=gemm)
    with torch.no_grad():
        out, code = run_and_get_code(lambda: compiled(x))
        torch.testing.assert_close(out, net(x), atol=1e-5, rtol=1e-5)
    src = "\n".join(code)
    return {name for name, op in (("mkl", "mkl_linear"), ("onednn", "_linear_pointwise")) if op in src}


@needs_wrapping
def test_each_choice_packs_the_frozen_linears_for_its_library_and_computes_the_same():
    assert _libraries_in_graph("mkl") == {"mkl"}
    assert _libraries_in_graph("onednn") == {"onednn"}


@needs_wrapping
def test_timed_packs_each_shape_for_the_library_measured_faster(monkeypatch):
    # the first Linear (64 x 32 -> 96) times faster on oneDNN, the second (64 x 96 -> 32) on MKL
    def fake_times(m, k, n):
        return {"mkl": 1.0, "onednn": 0.5} if (k, n) == (32, 96) else {"mkl": 1.0, "onednn": 0.99}

    monkeypatch.setattr(cpu_gemm, "_time_libraries", fake_times)
    monkeypatch.setattr(cpu_gemm, "chosen", {})
    assert _libraries_in_graph("timed") == {"mkl", "onednn"}
    threads = torch.get_num_threads()
    assert cpu_gemm.chosen == {(64, 32, 96, threads): "onednn", (64, 96, 32, threads): "mkl"}


def test_a_library_must_be_clearly_faster_and_each_shape_is_timed_once(monkeypatch):
    calls = []

    def fake_times(m, k, n):
        calls.append((m, k, n))
        return {"mkl": 1.0, "onednn": 0.98 if m == 8 else 0.9}  # 2% is within the margin, 10% is not

    monkeypatch.setattr(cpu_gemm, "_time_libraries", fake_times)
    monkeypatch.setattr(cpu_gemm, "chosen", {})
    assert cpu_gemm.faster_library(8, 4, 4, threads=1) == "mkl"
    assert cpu_gemm.faster_library(16, 4, 4, threads=1) == "onednn"
    assert cpu_gemm.faster_library(16, 4, 4, threads=1) == "onednn"
    assert cpu_gemm.faster_library(16, 4, 4, threads=2) == "onednn"  # another thread count is timed again
    assert calls == [(8, 4, 4), (16, 4, 4), (16, 4, 4)]


def test_timing_measures_both_libraries_on_real_tensors():
    times = cpu_gemm._time_libraries(16, 8, 12, rounds=2)
    assert set(times) == {"mkl", "onednn"} and all(t > 0 for t in times.values())


@needs_wrapping
def test_with_autotuning_timed_leaves_the_choice_to_inductor(monkeypatch):
    def never(*args):
        raise AssertionError("timed while inductor autotunes")

    monkeypatch.setattr(cpu_gemm, "_time_libraries", never)
    monkeypatch.setattr(cpu_gemm, "chosen", {})
    net = nn.Linear(8, 8).eval()
    assert accel.Compiled(net, True, "cpu", inference=True, autotune=True, gemm="timed").gemm == "mkl"
    assert accel.Compiled(net, True, "cpu", inference=True, autotune=True, gemm="onednn").gemm == "onednn"
    assert accel.Compiled(net, True, "cpu", inference=False, gemm="onednn").gemm == "mkl"  # training: no packing


def test_an_unknown_library_is_a_config_error():
    with pytest.raises(ConfigError, match="plan.gemm='blas': use one of timed, mkl, onednn"):
        resolve("smoke", overrides={"plan.gemm": "blas"})
