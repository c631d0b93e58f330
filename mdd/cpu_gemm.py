"""Which library runs each fp32 Linear of a frozen CPU inference graph: MKL or oneDNN, timed per shape.

Freezing lets inductor pack every Linear's weight once, and for fp32 it always packs it for MKL
(bf16 weights go to oneDNN). Which of the two runs a shape faster depends on the shape, the
thread count and the CPU, so ``plan.gemm``:

- ``timed`` (the default): where ``plan.autotune`` is off, time both on each Linear's shape the
  first time a graph compiles with it, at the thread count it will run with (0.1-0.5 s per large
  shape, once per process), and pack the weight for the faster, oneDNN only where it is at least
  3% faster. With ``plan.autotune`` on, inductor's autotuner picks among its GEMM templates and
  MKL as it would without mdd (oneDNN is not among its choices);
- ``mkl``: inductor's own choice; ``onednn``: every fp32 Linear through oneDNN.

Measured on an AMD EPYC Zen 3 (fp32, whole MCSS decisions, A/B in one process, 10-12 rounds):
at the cpu profile (10,240 tokens, d_model 128, no autotuning) ``timed`` took 0.94 and 0.83 of
MKL's time at 1 and 2 threads (``onednn`` 0.92 and 0.84); at the paper config without autotuning
(1,600 tokens, d_model 256, 2 threads) 0.95 (``onednn`` 1.00). With autotuning on, which took the
paper config's decisions from about 1,060 to 860 ms, forcing ``onednn`` cost 8-11%.

This wraps two methods of inductor's CPU weight-packing pass (``torch._inductor.fx_passes.
mkldnn_fusion.CpuMkldnnDeviceOp``); a torch that lays them out differently keeps its own choice,
with one warning.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import statistics
import time
from typing import Callable, Iterator

import torch

log = logging.getLogger(__name__)

_MARGIN = 0.97  # oneDNN's median time must be below this fraction of MKL's to be chosen
_active = "mkl"  # the plan.gemm of the graph compiling now (set around each compiled call)
chosen: dict[tuple[int, int, int, int], str] = {}  # (tokens, in, out, threads) -> the library timed faster


@contextlib.contextmanager
def library(name: str) -> Iterator[None]:
    """Graphs compiled inside this block pack their fp32 Linears as ``name`` says."""
    global _active
    previous, _active = _active, name
    try:
        yield
    finally:
        _active = previous


@functools.lru_cache(maxsize=1)
def install() -> bool:
    """Wrap inductor's fp32 weight packing (once per process); False where this torch cannot be wrapped."""
    try:
        from torch._inductor.fx_passes import mkldnn_fusion

        device_op = mkldnn_fusion.CpuMkldnnDeviceOp
        pack_weight, pack_linear = device_op.pack_linear_weight, device_op.pack_linear
        onednn_pack = torch.ops.mkldnn._reorder_linear_weight
        torch.ops.mkl._mkl_linear  # noqa: B018 (the MKL op must exist for there to be a choice)
    except (ImportError, AttributeError, RuntimeError) as exc:
        log.warning("plan.gemm: this torch's inductor packs weights differently (%s); MKL stays its fp32 choice", exc)
        return False

    def pack_linear_weight(self, graph, is_lp_weight, transpose_weight_node, batch_size):
        if not is_lp_weight and _wants_onednn(transpose_weight_node, batch_size):
            is_lp_weight = True  # the flag only picks the op: fp32 weights stay fp32 in oneDNN's packing
        return pack_weight(self, graph, is_lp_weight, transpose_weight_node, batch_size)

    def pack_linear_node(self, graph, is_lp_weight, batch_size, input, packed_weight_node, bias):
        onednn = is_lp_weight or packed_weight_node.target == onednn_pack
        return pack_linear(self, graph, onednn, batch_size, input, packed_weight_node, bias)

    _originals.update(pack_linear_weight=pack_weight, pack_linear=pack_linear)
    device_op.pack_linear_weight, device_op.pack_linear = pack_linear_weight, pack_linear_node
    return True


_originals: dict = {}


def uninstall() -> None:
    """Give inductor back its own weight packing (tests confine the wrap to themselves)."""
    if _originals:
        from torch._inductor.fx_passes import mkldnn_fusion

        for name, fn in _originals.items():
            setattr(mkldnn_fusion.CpuMkldnnDeviceOp, name, fn)
        _originals.clear()
    install.cache_clear()


def _wants_onednn(transpose_weight_node, batch_size) -> bool:
    if _active == "mkl":
        return False
    weight = transpose_weight_node.args[0].meta.get("val")  # the matmul's (in, out) operand
    if weight is None or weight.dtype != torch.float32 or weight.device.type != "cpu" or weight.dim() != 2:
        return False
    if not isinstance(batch_size, int):  # a symbolic batch: inductor takes oneDNN there itself
        return False
    if _active == "onednn":
        return True
    k, n = (int(s) for s in weight.shape)
    return faster_library(batch_size, k, n) == "onednn"


def faster_library(m: int, k: int, n: int, threads: int | None = None) -> str:
    """"mkl" or "onednn", whichever ran (m, k) x (k, n) + bias faster here (cached per shape and thread count)."""
    key = (m, k, n, threads or torch.get_num_threads())
    if key not in chosen:
        times = _time_libraries(m, k, n)
        chosen[key] = "onednn" if times["onednn"] < _MARGIN * times["mkl"] else "mkl"
        log.debug("plan.gemm: %s x %s x %s at %d threads: MKL %.3f ms, oneDNN %.3f ms -> %s", m, k, n, key[3],
                  1e3 * times["mkl"], 1e3 * times["onednn"], chosen[key])
    return chosen[key]


def _time_libraries(m: int, k: int, n: int, rounds: int = 9, round_s: float = 0.008) -> dict[str, float]:
    """Median seconds per call of each library's packed Linear, timed in alternating rounds."""
    from torch._subclasses.fake_tensor import unset_fake_temporarily

    with unset_fake_temporarily(), torch.no_grad(), torch.autocast("cpu", enabled=False):
        gen = torch.Generator().manual_seed(0)
        x, w, b = (torch.randn(*shape, generator=gen) for shape in ((m, k), (n, k), (n,)))
        mkl_weight = torch.ops.mkl._mkl_reorder_linear_weight(w, m)
        onednn_weight = torch.ops.mkldnn._reorder_linear_weight(w, m)
        calls: dict[str, Callable[[], torch.Tensor]] = {
            "mkl": lambda: torch.ops.mkl._mkl_linear(x, mkl_weight, w, b, m),
            "onednn": lambda: torch.ops.mkldnn._linear_pointwise(x, onednn_weight, b, "none", [], ""),
        }
        for call in calls.values():  # first calls: caches, oneDNN's primitive
            call()
        start = time.perf_counter()
        for call in calls.values():
            call()
        reps = max(1, min(100, round(2 * round_s / max(time.perf_counter() - start, 1e-7))))
        samples: dict[str, list[float]] = {name: [] for name in calls}
        for _ in range(rounds):
            for name, call in calls.items():
                start = time.perf_counter()
                for _ in range(reps):
                    call()
                samples[name].append((time.perf_counter() - start) / reps)
    return {name: statistics.median(s) for name, s in samples.items()}
