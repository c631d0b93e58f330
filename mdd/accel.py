"""How the core runs fast: the compute precision (bf16 autocast) and torch.compile, chosen from config.

Master weights, optimizer state, losses and EMA stay fp32 whatever the precision: autocast
runs the matmuls (and attention) in bf16 and keeps norms and reductions in fp32.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import logging
import os
import platform
from typing import Callable

import torch
import torch.nn as nn

from mdd import cpu_gemm, kernels
from mdd.config import PRECISIONS
from mdd.errors import ConfigError

log = logging.getLogger(__name__)


def cpu_has_bf16_units() -> bool:
    """AMX-bf16 or AVX-512-bf16: where bf16 matmuls beat fp32 by 2-5x."""
    return bool(kernels.cpu_flags() & {"amx_bf16", "avx512_bf16"})


def precision_name(dtype: torch.dtype | None) -> str:
    """How a network computed, for a run's record: "bf16", "fp16" or "fp32" (``compute_dtype``'s None)."""
    return {torch.bfloat16: "bf16", torch.float16: "fp16"}.get(dtype, "fp32")


def compute_dtype(precision: str, device: str | torch.device) -> torch.dtype | None:
    """The autocast dtype for ``precision`` on ``device``; None means plain fp32."""
    if precision not in PRECISIONS:
        raise ConfigError(f"precision {precision!r}: use one of {', '.join(PRECISIONS)}")
    kind = torch.device(device).type
    if precision == "fp32":
        return None
    if precision == "bf16":
        if kind == "cpu" and not cpu_has_bf16_units():
            _warn_slow_bf16()
        return torch.bfloat16
    if kind == "cuda":
        return torch.bfloat16 if cuda_has_bf16_units(device) else None
    return torch.bfloat16 if kind == "cpu" and cpu_has_bf16_units() else None


def cuda_has_bf16_units(device: str | torch.device = "cuda") -> bool:
    """bf16 computed natively: compute capability 8.0 (Ampere) or later. torch's is_bf16_supported()
    also says yes where bf16 is only emulated (V100, T4: compute capability 7.x), several times
    slower than fp32 there, so auto takes fp32 on those."""
    index = torch.device(device).index
    major, _ = torch.cuda.get_device_capability(torch.cuda.current_device() if index is None else index)
    return major >= 8


@functools.lru_cache(maxsize=1)
def _warn_slow_bf16() -> None:
    # Measured on an AMD EPYC (Zen 3, AVX2 only), 2 threads: 2048^2 bf16 matmuls at 0.3 GFLOP/s
    # against fp32's 119, a [4096, 256] x [256, 1024] Linear under bf16 autocast 6.5x slower.
    log.warning("precision bf16 on a CPU without bf16 units (AMX or AVX-512-bf16): its matmuls run "
                "several times slower than fp32 here; precision auto picks fp32 on this CPU")


def autocast(dtype: torch.dtype | None, device: str | torch.device) -> contextlib.AbstractContextManager:
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=dtype)


def configure_backends(device: str | torch.device, keep_memory: bool = False) -> None:
    """TF32 matmuls on CUDA (fp32 paths only; bf16 paths are unaffected); with ``keep_memory``,
    freed heap memory stays in the process (``keep_freed_memory``)."""
    if keep_memory:
        keep_freed_memory()
    if torch.device(device).type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
_heap_kept = False


def keep_freed_memory() -> bool:
    """Stop glibc handing freed heap memory back to the OS; True once set (process-wide, never undone).

    glibc returns the top of its heap once twice its adaptive mmap threshold lies free there, so
    a training step's multi-megabyte activations come back as fresh pages every step: 1,200-8,500
    page faults per paper-profile step at about 2.6 us each on a KVM guest, 4-11% of the step;
    some evaluating processes fall into 17,000-55,000 faults per cpu-profile decision.
    Fixed thresholds keep that memory in the process, whose RSS stays at the peak it reached
    anyway. Blocks over 32 MiB (glibc's largest mmap threshold) are still mapped per use.
    A no-op returning False away from glibc.
    """
    global _heap_kept
    if not _heap_kept and platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        try:
            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError):
            return False
        _heap_kept = bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20)) and bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))
    return _heap_kept


def _can_compile() -> bool:
    if os.environ.get("MDD_NO_COMPILE"):
        return False
    try:
        import torch._dynamo  # noqa: F401
    except Exception:  # a torch build without dynamo
        return False
    return True


class Compiled:
    """``module``'s forward through torch.compile, falling back to eager if inductor cannot build.

    The fallback is taken once, with a warning, on the first call that fails to compile (a
    missing C compiler, an unsupported platform); a graph with inductor's C++ wrapper first
    retries without it. The module and its weights are untouched, so checkpoints
    never see the compiled wrapper.
    """

    def __init__(self, module: nn.Module, enabled: bool, device: str | torch.device, inference: bool = False,
                 autotune: bool = True, gemm: str = "timed", freeze: bool = True):
        self.module = module
        self.gemm = "mkl"  # inductor's own packing; frozen CPU graphs take ``gemm`` (mdd.cpu_gemm)
        self.compiled: Callable | None = None
        self.config: dict = {}  # inductor options patched around each call (frozen graphs only)
        self.options: dict = {}  # inductor options given to torch.compile
        self.mode: str | None = None
        self.compiled_calls = 0  # calls the compiled graph answered (a fallback to eager stops the count)
        kind = torch.device(device).type
        if enabled and _can_compile():
            if inference and kind == "cpu" and freeze:
                # Fold the weights into the graph (and the bf16 casts with them): an evaluation's
                # networks never change. With frozen weights inductor's own CPU GEMM templates
                # (AMX/AVX-512 micro-kernels, bias and activations fused in) can be autotuned
                # against oneDNN: about 15% off a DiT forward here, for a minute or more of extra cold compiling.
                # Inductor freezes only under its global config (given to torch.compile as an option,
                # it builds an unfrozen graph), so these are patched around the calls: compilation
                # happens at a call, and an inference graph has no backward. Autotuning benchmarks
                # every GEMM's candidates once per shape (cached on disk): ``autotune=False`` keeps
                # freezing and skips that.
                self.config = {"freezing": True, **cpu_wrapper()}
                if cpu_gemm.install():  # with autotuning, inductor's autotuner picks among its own choices
                    self.gemm = "mkl" if gemm == "timed" and autotune else gemm
                if autotune:
                    self.config.update({"max_autotune": True, "max_autotune_gemm_backends": "CPP,ATEN",
                                        "max_autotune_report_choices_stats": False})
                    _quiet_autotune()
            elif kind == "cpu":
                # Other CPU graphs get the C++ wrapper as a compile option: a training graph's
                # backward compiles at the first backward call, outside any patch around the
                # forward (about 3% off a cpu-profile iteration, A/B in one process, 1 thread, none
                # at the paper's), and an unfrozen inference graph skips the patch's cost at every
                # call (about 1 ms of a 27-35 ms decision of bench_sweep's short preset, 16 graphs).
                self.options = cpu_wrapper()
            if kind == "cpu":
                kernels.prepare()  # before tracing: the build must not happen inside dynamo
            self.mode = "reduce-overhead" if inference and kind == "cuda" else None  # CUDA graphs
            self._compile()

    def _compile(self) -> None:
        self.compiled = torch.compile(self.module, dynamic=False, mode=self.mode, options=self.options or None)

    @property
    def frozen(self) -> bool:
        """Compiled with the weights folded in: a graph only these weights can use."""
        return self.compiled is not None and bool(self.config.get("freezing"))

    @property
    def is_compiled(self) -> bool:
        return self.compiled is not None

    def __call__(self, *args):
        while self.compiled is not None:
            try:
                with _inductor_config(self.config), cpu_gemm.library(self.gemm):
                    out = self.compiled(*args)
                self.compiled_calls += 1
                return out
            except Exception as exc:
                if not self.recover(exc):
                    raise
        return self.module(*args)

    def recover(self, exc: Exception) -> bool:
        """After ``exc`` from the compiled graph (its forward here, or a training graph's backward,
        which compiles at the first backward call): True if inductor failed to build and this has
        stepped down, first to the Python wrapper, then to eager, so that the caller can retry."""
        if self.compiled is None or not _is_compile_failure(exc):
            return False
        name = type(self.module).__name__
        wrapped = False
        for options in (self.config, self.options):
            wrapped |= bool(options.pop("cpp_wrapper", False))
            options.pop("cpp_wrapper_build_separate", None)
        if wrapped:
            log.warning("torch.compile failed with the C++ wrapper (%s): retrying %s without it",
                        exc.__class__.__name__, name)
            self._compile()
        else:
            log.warning("torch.compile failed (%s): running %s eagerly", exc.__class__.__name__, name)
            self.compiled = None
        return True


def cpu_wrapper() -> dict:
    """Inductor options for a CPU graph: its C++ wrapper (the graph's kernels called without a Python
    frame each), built as two translation units, the wrapper at -O1 and the kernels at -O3 (both
    on precompiled headers), where torch has that option.

    Built as one unit, everything is compiled at -O3: a cold quick-profile training graph spent
    17 and 23 s in g++ for its forward and backward, against 8 s each split. An unwrapped
    (Python wrapper) inference graph compiles each of its kernels as a module of its own.
    """
    import torch._inductor.config as inductor_config

    options = {"cpp_wrapper": True}
    if hasattr(inductor_config, "cpp_wrapper_build_separate"):
        options["cpp_wrapper_build_separate"] = True
    return options


def _quiet_autotune() -> None:
    """Inductor prints every autotuned GEMM's timings to stderr; an evaluation's output stays clean."""
    try:
        import torch._inductor.select_algorithm as select_algorithm

        select_algorithm.PRINT_AUTOTUNE = False
    except Exception:  # another torch layout: the tables get printed, nothing else changes
        pass


def _inductor_config(options: dict) -> contextlib.AbstractContextManager:
    if not options:
        return contextlib.nullcontext()
    import torch._inductor.config

    return torch._inductor.config.patch(options)


def _is_compile_failure(exc: Exception) -> bool:
    try:
        from torch._dynamo.exc import BackendCompilerFailed, TorchRuntimeError, Unsupported
    except Exception:
        return False
    return isinstance(exc, (BackendCompilerFailed, Unsupported, TorchRuntimeError)) or "inductor" in repr(exc).lower()


def release_after_trial(device: str | None) -> None:
    """What a long-lived sweep worker drops between trials. On CUDA: every compiled graph and the CUDA
    graphs recorded for the last trial's networks (their weights' addresses are gone with the trial, so
    the next trial records its own and none could serve it), then the allocator's cached blocks. On the
    CPU, compiled graphs take the weights as inputs and serve the next trial: only garbage is collected."""
    import gc

    gc.collect()
    if device and torch.device(device).type == "cuda" and torch.cuda.is_available():
        torch.compiler.reset()
        gc.collect()
        torch.cuda.empty_cache()
