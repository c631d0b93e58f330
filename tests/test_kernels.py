"""mdd's own CPU kernels: the tanh GELU (the same function as F.gelu, forward and backward, to
fp32's or bf16's precision) and short-plan attention, and where compiled graphs use them."""

import math
import os
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from conftest import MACHINE_SKIP
from mdd import accel, kernels
from mdd.models.layers import SelfAttention, TanhGELU, mlp

@pytest.fixture
def built():
    """The kernels, built (or loaded from the cache): a CPU that should run them and cannot fails."""
    if os.environ.get("MDD_NO_KERNELS"):
        pytest.skip("MDD_NO_KERNELS is set")
    if not kernels.worthwhile():
        pytest.skip(f"{MACHINE_SKIP}mdd.kernels run only on x86 CPUs with AVX-512, or AVX2 and FMA")
    assert kernels.prepare(), "mdd.kernels did not build on a CPU that should run them (see the warning)"


needs_kernels = pytest.mark.usefixtures("built")


def _gelu64(x: torch.Tensor) -> torch.Tensor:
    return F.gelu(x.double(), approximate="tanh")


def _gelu64_sigmoid(x: torch.Tensor) -> torch.Tensor:
    """The same function as x sigmoid(2z): in double, 1 + tanh(z) cancels for z below about -15
    (x < -7), where the bf16 path's error is measured relative to tiny values."""
    x = x.double()
    return x * torch.sigmoid(2 * math.sqrt(2 / math.pi) * (x + 0.044715 * x**3))


def _bf16_inputs() -> torch.Tensor:
    torch.manual_seed(1)
    return torch.cat([4 * torch.randn(200_003), torch.linspace(-12, 12, 48_001)]).bfloat16()  # 4 in the scalar tail


def _assert_within_4_fp32_ulp(y: torch.Tensor, ref: torch.Tensor) -> None:
    ulp = torch.finfo(torch.float32).eps * ref.abs().clamp_min(1.0)
    assert ((y.double() - ref).abs() <= 4 * ulp).all()


def _inputs(dtype: torch.dtype) -> torch.Tensor:
    torch.manual_seed(0)
    x = 4 * torch.randn(10_007)  # not a multiple of 16: the scalar tail runs too
    x[:6] = torch.tensor([0.0, -30.0, 30.0, -100.0, 100.0, 1e-30])  # saturated ends, a tiny value
    return x.to(dtype)


def test_a_machine_that_cannot_build_the_kernels_keeps_inductors_code(monkeypatch, caplog):
    def no_compiler():
        raise OSError("gcc: not found")

    monkeypatch.setattr(kernels, "worthwhile", lambda: True)
    monkeypatch.setattr(kernels, "_build", no_compiler)
    monkeypatch.delenv("MDD_NO_KERNELS", raising=False)
    with caplog.at_level("WARNING"):
        assert kernels.prepare.__wrapped__() is False
    assert "did not build (OSError: gcc: not found)" in caplog.text
    monkeypatch.setenv("MDD_NO_KERNELS", "1")
    assert kernels.prepare.__wrapped__() is False


@needs_kernels
def test_forward_is_gelu_to_a_few_fp32_ulp():
    x = _inputs(torch.float32)
    y = kernels.gelu_tanh(x)
    _assert_within_4_fp32_ulp(y, _gelu64(x))


@needs_kernels
def test_the_bf16_path_is_within_one_bf16_step_and_mostly_rounds_exactly():
    """bf16 in, bf16 out: computed to about 1.4e-4 relative before rounding (half the instructions
    of the fp32 path), so the result is the correctly rounded GELU, or its neighbour where the
    exact value lies within that error of a rounding boundary."""
    x = _bf16_inputs()
    exact = _gelu64_sigmoid(x)
    rounded = exact.float().bfloat16().double()
    y = kernels.gelu_tanh(x).double()
    normal = rounded.abs() > 1e-36  # below, denormals flush to zero (test_the_kernels_flush_denormals_to_zero)
    steps = ((y - rounded).abs() / (torch.finfo(torch.bfloat16).eps * rounded.abs()))[normal]
    assert steps.max() <= 1.0
    assert (steps == 0).float().mean() >= 0.99  # measured 0.993


@needs_kernels
def test_the_bf16_backward_is_the_derivative_to_bf16_rounding():
    """Measured against |grad| 2^-8, bf16's rounding step: the bf16 path's error equals the fp32
    path's rounded to bf16 (1.12 steps at the worst input; the derivative crosses zero near -0.75,
    so relative to its own value neither is bounded)."""
    x = _bf16_inputs()
    g = torch.randn(x.shape).bfloat16()
    x64 = x.double().requires_grad_()
    (ref,) = torch.autograd.grad(_gelu64_sigmoid(x64), x64, g.double())
    scale = g.double().abs() * 2**-8
    fast = torch.ops.mdd.gelu_tanh_backward(g, x).double()
    accurate = torch.ops.mdd.gelu_tanh_backward(g.float(), x.float()).bfloat16().double()
    for out in (fast, accurate):
        assert ((out - ref).abs() <= 1.15 * scale + 1e-30).all()


@needs_kernels
def test_backward_is_the_derivative_of_gelu():
    x = _inputs(torch.float32)
    g = torch.randn_like(x)
    x64 = x.double().requires_grad_()
    (ref,) = torch.autograd.grad(_gelu64(x64), x64, g.double())
    torch.testing.assert_close(torch.ops.mdd.gelu_tanh_backward(g, x).double(), ref, atol=1e-5, rtol=1e-5)
    xr = x.clone().requires_grad_()
    kernels.gelu_tanh(xr).backward(g)  # through the registered autograd formula
    torch.testing.assert_close(xr.grad.double(), ref, atol=1e-5, rtol=1e-5)


@needs_kernels
def test_the_op_registration_passes_torch_opcheck():
    for x in (torch.randn(3, 17), torch.randn(3, 17, requires_grad=True), torch.randn(4, 33).bfloat16(),
              torch.randn(8, 6).t()):  # a non-contiguous input
        torch.library.opcheck(torch.ops.mdd.gelu_tanh.default, (x,))


@needs_kernels
def test_the_in_place_kernel_overwrites_its_input_with_the_same_values():
    x = _inputs(torch.bfloat16).view(1, -1)
    expected = kernels.gelu_tanh(x)
    y = x.clone()
    kernels.gelu_tanh_(y)
    assert torch.equal(y, expected)
    strided = torch.randn(12, 40)[:, ::2]  # not contiguous: computed apart, written back
    expected = kernels.gelu_tanh(strided)
    kernels.gelu_tanh_(strided)
    assert torch.equal(strided, expected)


def _graph_targets(module: torch.nn.Module, x: torch.Tensor, train: bool) -> set[str]:
    seen = []

    def capture(gm, example_inputs):
        seen.append({str(node.target) for node in gm.graph.nodes if node.op == "call_function"})
        return gm.forward

    torch._dynamo.reset()
    compiled = torch.compile(module, backend=capture)
    if train:
        compiled(x).sum().backward()
    else:
        with torch.no_grad():
            torch.testing.assert_close(compiled(x), module(x), atol=1e-6, rtol=1e-5)
    return seen[-1]


@needs_kernels
def test_compiled_graphs_use_the_kernel_in_training_and_in_place_in_inference():
    x = torch.randn(5, 16)
    assert "mdd.gelu_tanh" in _graph_targets(mlp(16), x, train=True)
    inference = _graph_targets(mlp(16), x, train=False)
    assert "mdd.gelu_tanh_" in inference and "mdd.gelu_tanh" not in inference
    # a GELU not allowed to overwrite its input keeps inductor's own code in inference graphs
    assert not any("mdd" in t for t in _graph_targets(TanhGELU(), x, train=False))


@needs_kernels
def test_a_frozen_inference_graph_runs_the_in_place_kernel_like_eager():
    torch.manual_seed(0)
    net = mlp(32).eval()
    x = torch.randn(3, 7, 32)
    fn = accel.Compiled(net, enabled=True, device="cpu", inference=True, autotune=False)
    from torch._inductor.utils import run_and_get_code  # the code inductor generated for the call

    with torch.no_grad():
        got, code = run_and_get_code(fn, x)
        torch.testing.assert_close(got, net(x), atol=1e-5, rtol=1e-4)
        with accel.autocast(torch.bfloat16, "cpu"):
            (out, bf16_code), ref = run_and_get_code(fn, x), net(x)
    assert fn.is_compiled and fn.compiled_calls == 2
    for generated in (code, bf16_code):  # the frozen graph calls the in-place kernel, in fp32 and bf16
        assert "mdd.gelu_tanh_" in " ".join(generated)
    torch.testing.assert_close(out.float(), ref.float(), atol=0.02, rtol=0.02)


@needs_kernels
def test_a_compiled_training_step_with_the_kernel_matches_eager_in_bf16():
    torch.manual_seed(0)
    net = mlp(32)
    x = torch.randn(64, 32)
    fn = accel.Compiled(net, enabled=True, device="cpu")
    with accel.autocast(torch.bfloat16, "cpu"):
        out = fn(x)
    out.float().square().mean().backward()
    grads = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    with accel.autocast(torch.bfloat16, "cpu"):
        ref = net(x)
    ref.float().square().mean().backward()
    torch.testing.assert_close(out.float(), ref.float(), atol=0.02, rtol=0.02)
    for g, p in zip(grads, net.parameters()):
        torch.testing.assert_close(g, p.grad, atol=0.02, rtol=0.05)


@needs_kernels
def test_the_kernels_flush_denormals_to_zero():
    # GELU's tails underflow (x < -9.2 puts sigmoid below 1.2e-38); the kernels flush those values
    # to 0 rather than compute with denormals, whose microcode assists made wide inputs 10-20x slower.
    x = torch.linspace(-12.0, 12.0, 4801)
    tiny = torch.finfo(torch.float32).tiny
    for out in (kernels.gelu_tanh(x), torch.ops.mdd.gelu_tanh_backward(torch.full_like(x, 1e-3), x),
                kernels.gelu_tanh(x.bfloat16()).float()):
        assert not ((out != 0) & (out.abs() < tiny)).any()
    _assert_within_4_fp32_ulp(kernels.gelu_tanh(x), _gelu64(x))
    assert (torch.tensor([1e-39]) * 1.0).item() != 0  # the caller's floating-point mode is restored


def _attention_reference(qkv: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, width = qkv.shape
    q, k, v = qkv.double().view(b, n, 3, heads, width // 3 // heads).permute(2, 0, 3, 1, 4)
    return F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, width // 3)


# (plans, tokens, d_model, heads). Which path each takes: 32 and 64 tokens at head widths 32-128 in
# bf16 go to AMX where the CPU has it; up to 64 tokens at head widths 16-128 to the vector code
# (AVX-512's, or AVX2's with 8 keys per vector); 70 tokens or a head width of 48 to the scalar loop.
_ATTENTION_SHAPES = [(3, 32, 256, 4), (2, 64, 128, 2), (2, 32, 32, 2), (2, 17, 128, 2), (2, 40, 64, 1),
                     (2, 33, 256, 2), (3, 1, 64, 1), (2, 70, 128, 2), (2, 5, 96, 2)]


@needs_kernels
@pytest.mark.parametrize("shape", _ATTENTION_SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_attention_is_softmax_attention_per_plan_and_head(shape):
    b, n, d, heads = shape
    torch.manual_seed(0)
    qkv = torch.randn(b, n, 3 * d) * 1.5
    out = kernels.attention(qkv, heads)
    assert out.shape == (b, n, d) and out.dtype == torch.float32
    torch.testing.assert_close(out.double(), _attention_reference(qkv, heads), atol=1e-5, rtol=1e-5)
    # bf16: fp32 inside, the softmax numerators rounded to bf16 for the second product, the output once
    qkv16 = qkv.bfloat16()
    out16 = kernels.attention(qkv16, heads)
    assert out16.dtype == torch.bfloat16
    torch.testing.assert_close(out16.double(), _attention_reference(qkv16, heads), atol=1e-2, rtol=8e-3)


@needs_kernels
def test_the_attention_op_passes_torch_opcheck():
    for qkv in (torch.randn(2, 32, 192), torch.randn(3, 7, 96).bfloat16(), torch.randn(2, 96, 5).transpose(1, 2)):
        torch.library.opcheck(torch.ops.mdd.attention.default, (qkv, 2 if qkv.shape[-1] == 192 else 1))


@needs_kernels
def test_compiled_inference_graphs_use_the_attention_kernel_and_training_graphs_do_not():
    torch.manual_seed(0)
    attn = SelfAttention(64, 2)
    x = torch.randn(3, 9, 64)
    assert "mdd.attention" in _graph_targets(attn, x, train=False)
    assert "mdd.attention" not in _graph_targets(attn, x, train=True)  # no autograd formula: autograd's path


def test_a_stale_build_lock_of_a_killed_builder_is_removed_and_a_fresh_one_kept(tmp_path, monkeypatch):
    import os
    import time

    from mdd import kernels

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    from torch.utils.cpp_extension import _get_build_directory

    lock = Path(_get_build_directory(kernels.build_name(), verbose=False)) / "lock"
    lock.parent.mkdir(parents=True, exist_ok=True)
    lock.touch()
    kernels._clear_stale_build_lock()
    assert lock.exists()  # a build may be running right now
    old = time.time() - kernels.STALE_BUILD_LOCK_S - 60
    os.utime(lock, (old, old))
    kernels._clear_stale_build_lock()
    assert not lock.exists()


def test_a_fresh_lock_of_a_killed_builder_is_removed_once_the_builder_lock_is_held(tmp_path, monkeypatch):
    """A builder killed seconds ago leaves torch's lock file young; every live mdd builder holds the
    flock, so holding it proves the lock file orphaned (torch would wait on it forever)."""
    import subprocess
    import sys

    from mdd import kernels

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    directory = kernels._build_directory()
    done = tmp_path / "holder-done"
    lock = directory / "lock"
    lock.touch()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, sys, time; f = open(sys.argv[1], 'a+'); fcntl.flock(f, fcntl.LOCK_EX); "
        "print('held', flush=True); time.sleep(1.5); open(sys.argv[2], 'w').close()"),
        str(directory / "mdd-build.flock"), str(done)],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with kernels._builder_lock(directory) as exclusive:
        assert done.exists()  # waited for the live builder to let go
        assert exclusive
        kernels._clear_stale_build_lock(directory, any_age=exclusive)
    assert not lock.exists()
    holder.wait()
    lock.touch()
    kernels._clear_stale_build_lock(directory)  # without the builder lock a young lock is kept
    assert lock.exists()


ZEN3_CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 1
model name\t: AMD EPYC 7B13
flags\t\t: fpu vme de pse tsc msr pae mce cx8 apic sep mtrr sse sse2 ht syscall nx mmxext fxsr_opt pdpe1gb rdtscp lm constant_tsc rep_good nopl pni pclmulqdq ssse3 fma cx16 sse4_1 sse4_2 x2apic movbe popcnt aes xsave avx f16c rdrand hypervisor lahf_lm cmp_legacy cr8_legacy abm sse4a misalignsse 3dnowprefetch osvw topoext ssbd ibrs ibpb stibp vmmcall fsgsbase bmi1 avx2 smep bmi2 erms invpcid rdseed adx smap clflushopt clwb sha_ni xsaveopt xsavec xgetbv1 xsaves clzero xsaveerptr arat npt nrip_save umip vaes vpclmulqdq rdpid fsrm
bugs\t\t: sysret_ss_attrs spectre_v1 spectre_v2

processor\t: 1
flags\t\t: fpu
"""
SAPPHIRE_RAPIDS_FLAGS = ("fpu sse sse2 ssse3 fma sse4_1 sse4_2 avx f16c avx2 avx512f avx512dq avx512cd avx512bw avx512vl "
                         "avx512_bf16 amx_bf16 amx_tile amx_int8")


@pytest.mark.parametrize("text, machine, avx512, worth", [
    (ZEN3_CPUINFO, "x86_64", False, True),  # AVX2 and FMA, no AVX-512: the AVX2 build
    (f"processor\t: 0\nflags\t\t: {SAPPHIRE_RAPIDS_FLAGS}\n", "x86_64", True, True),
    ("processor\t: 0\nflags\t\t: fpu sse sse2 avx\n", "x86_64", False, False),  # no AVX2: inductor's code
    ("processor\t: 0\nFeatures\t: fp asimd evtstrm aes pmull sha1 sha2 crc32\n", "aarch64", False, False),
    (f"processor\t: 0\nflags\t\t: {SAPPHIRE_RAPIDS_FLAGS}\n", "aarch64", True, False),  # flags alone are not enough
    ("", "x86_64", False, False),
])
def test_cpu_flags_and_the_kernels_machine_test_on_sample_cpuinfo(text, machine, avx512, worth):
    """The test that decides whether the kernels build (and whether their tests are a machine-fact skip)."""
    flags = kernels.parse_cpu_flags(text)
    assert kernels.has_avx512(flags) is avx512
    assert kernels.worthwhile(flags, machine) is worth


def test_the_first_processors_flags_are_read():
    flags = kernels.parse_cpu_flags(ZEN3_CPUINFO)
    assert {"avx2", "fma", "sse4_2"} <= flags and "bugs" not in flags and len(flags) > 50
    assert kernels.worthwhile() == kernels.worthwhile(kernels.cpu_flags(), __import__("platform").machine())
