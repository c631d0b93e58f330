"""Hand-written CPU kernels that inductor's generated code cannot match, built once per machine.

- The tanh-approximated GELU, forward, backward and in place (``gelu_tanh.cpp``). Inductor writes
  it with a 1-ULP library exp and an IEEE divide per element; it is the widest elementwise op of
  every DiT and critic block, and on an AVX-512 or AVX2 CPU the kernel here computes it at well under
  inductor's cost, as precisely as the tensor's dtype keeps: a few fp32 ULP from the exact value
  for float32, one bf16 rounding step at most (and usually none) for bfloat16; it flushes its
  denormal tails to zero, which would otherwise cost a microcode assist per vector. Training
  graphs call it forward and backward, inference graphs in place on the matmul's output.
- Self-attention of short plans, for inference graphs (``attention.cpp``): one task per plan and
  head, held in cache, from the fused QKV projection's output to the output projection's input,
  on AMX tiles where the CPU has them. Inductor runs the same as transposes, two batched matmuls
  and a softmax, each a pass over memory.

Both are opaque ops to torch.compile, used only where they win (x86 with AVX-512, or AVX2 and FMA:
on an AMD Zen 3, 0.96 of a cpu-profile decision, A/B in one process) and only under
torch.compile; eager code keeps PyTorch's ops (``simd.h`` holds their shared vector math).

The sources are compiled by torch.utils.cpp_extension at the first ``prepare()`` and cached on
disk (TORCH_EXTENSIONS_DIR). The build is four translation units that ninja compiles side by side
(the attention kernels of each dtype in their own, ``attention_heads.h`` shared), and on a CPU
without AVX-512 it leaves those paths out (``build_name()``): on an AMD Zen 3 with 2 cores, 37-40 s
became 20-21 s (benchmarks/RESULTS.md). A machine that cannot build them (no compiler) keeps
inductor's own code, with one warning; ``MDD_NO_KERNELS=1`` turns the kernels off.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import platform
from pathlib import Path

import torch

log = logging.getLogger(__name__)

_SOURCES = [Path(__file__).with_name(name) for name in (
    "gelu_tanh.cpp", "attention.cpp", "attention_f32.cpp", "attention_bf16.cpp")]
_loaded = False  # read by TanhGELU's forward while dynamo traces it: a plain global, guarded as a constant


@functools.lru_cache(maxsize=1)
def parse_cpu_flags(cpuinfo: str) -> frozenset[str]:
    """The first processor's feature flags in a /proc/cpuinfo text (its "flags" line; x86 only)."""
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == "flags":
            return frozenset(value.split())
    return frozenset()


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """This CPU's feature flags (Linux /proc/cpuinfo; empty elsewhere)."""
    try:
        return parse_cpu_flags(Path("/proc/cpuinfo").read_text())
    except OSError:
        return frozenset()


def has_avx512(flags: frozenset[str] | None = None) -> bool:
    return {"avx512f", "avx512bw", "avx512dq"} <= (cpu_flags() if flags is None else flags)


def build_name() -> str:
    """The extension's name, by the vector units it is built for: a CPU without AVX-512 gets a
    build without those paths (most of the compile time), and a home directory shared by
    machines of both kinds keeps one of each."""
    return "mdd_kernels" if has_avx512() else "mdd_kernels_avx2"


def worthwhile(flags: frozenset[str] | None = None, machine: str | None = None) -> bool:
    """The kernels beat inductor's code with AVX-512, or AVX2 and FMA (the scalar fallback is for
    correctness): on this CPU, or on the given ``flags`` and ``machine`` (platform.machine())."""
    flags = cpu_flags() if flags is None else flags
    machine = platform.machine() if machine is None else machine
    return machine in ("x86_64", "AMD64") and (has_avx512(flags) or {"avx2", "fma"} <= flags)


@functools.lru_cache(maxsize=1)
def prepare() -> bool:
    """Build (or load from the cache) and register the kernels; True if compiled graphs should use them."""
    global _loaded
    if os.environ.get("MDD_NO_KERNELS") or not worthwhile():
        return False
    try:
        _build()
    except Exception as exc:  # no compiler, no ninja, a read-only cache dir: inductor's code still works
        log.warning("mdd's CPU kernels did not build (%s: %s); using inductor's code instead",
                    type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")
        return False
    _loaded = True
    return True


def loaded() -> bool:
    return _loaded


STALE_BUILD_LOCK_S = 600  # a build takes about 25 s; a lock this old was left by a killed builder


def _build_directory() -> Path | None:
    try:  # where load() builds; a torch without this helper only loses the cleanup
        from torch.utils.cpp_extension import _get_build_directory

        return Path(_get_build_directory(build_name(), verbose=False))
    except Exception:
        return None


@contextlib.contextmanager
def _builder_lock(directory: Path | None):
    """mdd's processes build one at a time under an flock, which the OS drops when its holder dies.
    Yields True when held: any lock file of torch's found then was left by a killed builder."""
    try:
        import fcntl
    except ImportError:  # no flock here: only the age rule below applies
        fcntl = None
    if fcntl is None or directory is None:
        yield False
        return
    with open(directory / "mdd-build.flock", "a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _clear_stale_build_lock(directory: Path | None = None, *, any_age: bool = False) -> None:
    """torch.utils.cpp_extension waits, forever, for the lock file of a build whose process was
    killed (a sweep worker SIGKILLed mid-build leaves one): every later process then hangs at its
    first compiled call. Such a lock is removed, with a warning: at any age while this process holds
    the builder lock, otherwise only once it is far older than any build."""
    import time

    directory = directory or _build_directory()
    if directory is None:
        return
    lock = directory / "lock"
    try:
        age = time.time() - lock.stat().st_mtime
    except OSError:
        return
    if any_age or age > STALE_BUILD_LOCK_S:
        log.warning("removing a stale kernel build lock %s (%.0f s old; its builder died)", lock, age)
        lock.unlink(missing_ok=True)


def _build() -> None:
    from torch.utils.cpp_extension import load

    if not hasattr(torch.ops.mdd, "attention"):
        directory = _build_directory()
        with _builder_lock(directory) as exclusive:
            _clear_stale_build_lock(directory, any_age=exclusive)
            load(name=build_name(), sources=[str(p) for p in _SOURCES],
                 extra_cflags=["-O3", "-fopenmp", f"-DMDD_WITH_AVX512={int(has_avx512())}"],
                 extra_ldflags=["-fopenmp"], is_python_module=False, verbose=False)
    _register_python_side()


@functools.lru_cache(maxsize=1)
def _register_python_side() -> None:
    @torch.library.register_fake("mdd::gelu_tanh")
    def _(x):
        return torch.empty_like(x, memory_format=torch.contiguous_format)

    @torch.library.register_fake("mdd::gelu_tanh_")
    def _(x):
        return None

    @torch.library.register_fake("mdd::gelu_tanh_backward")
    def _(grad, x):
        return torch.empty_like(x, memory_format=torch.contiguous_format)

    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(inputs[0])

    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return torch.ops.mdd.gelu_tanh_backward(grad, x)

    torch.library.register_autograd("mdd::gelu_tanh", backward, setup_context=setup_context)

    @torch.library.register_fake("mdd::attention")
    def _(qkv, heads):
        b, n, width = qkv.shape
        return qkv.new_empty((b, n, width // 3))


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    """GELU (tanh approximation) through the kernel; needs ``prepare()`` to have returned True."""
    return torch.ops.mdd.gelu_tanh(x)


def gelu_tanh_(x: torch.Tensor) -> None:
    """The same, overwriting ``x``; no autograd formula, for inference graphs."""
    torch.ops.mdd.gelu_tanh_(x)


def attention(qkv: torch.Tensor, heads: int) -> torch.Tensor:
    """softmax(q k^T / sqrt(dh)) v per plan and head, from the fused projection's (B, n, 3d) output
    to (B, n, d), heads side by side; no autograd formula, for inference graphs."""
    return torch.ops.mdd.attention(qkv, heads)
