"""Shared building blocks: embeddings, self-attention, the transformer MLP, DV's initialization."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from mdd import kernels


def sinusoidal(positions: torch.Tensor, dim: int, max_period: float = 10_000.0,
               integer_frequencies: bool = False) -> torch.Tensor:
    """[cos, sin] of positions at frequencies max_period^(-j/half): (...,) -> (..., dim).

    DV's "positional" embedding, used for the inverse dynamics' DDPM step. DV feeds it the step
    as an int64 tensor and casts the frequencies to that dtype; ``integer_frequencies`` does
    the same, which leaves the one frequency 1 (cos k, sin k) and constant dims.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=positions.device) / half)
    if integer_frequencies:
        freqs = freqs.floor()
    angles = positions.float()[..., None] * freqs
    emb = torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)
    return F.pad(emb, (0, dim % 2))


def token_sinusoidal(positions: torch.Tensor, dim: int, integer_frequencies: bool = False) -> torch.Tensor:
    """[sin, cos] at frequencies 10000^(-j/(half-1)): DV's embedding of token positions.

    ``integer_frequencies`` reproduces what DV's code actually computes: it embeds
    ``torch.arange(H)``, an int64 tensor, and casts the frequencies to its dtype, so they truncate
    to [1, 0, 0, ...]: one frequency of 1 rad per token survives, every other dim is constant
    (sin 0 = 0, cos 0 = 1).
    """
    half = dim // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=positions.device) / (half - 1))
    if integer_frequencies:
        freqs = freqs.floor()
    angles = positions.float()[..., None] * freqs
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


def token_embedding(offsets: torch.Tensor, mode: str, dim: int) -> torch.Tensor:
    """(H, dim) position embedding of a plan's tokens.

    "dv": the token index, as DV's code embeds it (integer-truncated frequencies, see above);
    "index": the token index with the full sinusoid; "offset": each token's real time offset
    (the cumulative jump) with the full sinusoid.
    """
    if mode == "offset":
        return token_sinusoidal(offsets.float(), dim)
    index = torch.arange(len(offsets), device=offsets.device).float()
    return token_sinusoidal(index, dim, integer_frequencies=mode == "dv")


class FourierEmbedding(nn.Module):
    """DV's noise-level embedding: dim/8 random frequencies (scale 16), [cos, sin], then an MLP to dim."""

    def __init__(self, dim: int, scale: float = 16.0):
        super().__init__()
        self.register_buffer("freqs", 2 * math.pi * torch.randn(dim // 8) * scale)
        self.mlp = nn.Sequential(nn.Linear(2 * (dim // 8), dim), nn.Mish(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = t[:, None] * self.freqs[None]
        return self.mlp(torch.cat([angles.cos(), angles.sin()], dim=-1))


class SelfAttention(nn.Module):
    """Multi-head self-attention with one fused QKV projection."""

    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.heads = heads
        self.register_buffer("scale", torch.tensor((d_model // heads) ** -0.5), persistent=False)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, queries: int | None = None) -> torch.Tensor:
        """(B, n, d) -> (B, n, d); with ``queries``, only the first ``queries`` tokens' outputs
        (B, queries, d), every token still a key and value: the same numbers, without the rest's
        query rows."""
        b, n, d = x.shape
        h, dh = self.heads, d // self.heads
        if queries is None and _inference_kernel(x):
            return self.proj(kernels.attention(self.qkv(x), h))
        if queries is None:
            q, k, v = self.qkv(x).view(b, n, 3, h, dh).permute(2, 0, 3, 1, 4)
        else:  # the fused projection's rows are [W_q; W_k; W_v]: project queries and keys/values apart
            w, bias = self.qkv.weight, self.qkv.bias
            q = F.linear(x[:, :queries], w[:d], bias[:d]).view(b, queries, h, dh).transpose(1, 2)
            k, v = F.linear(x, w[d:], bias[d:]).view(b, n, 2, h, dh).permute(2, 0, 3, 1, 4)
        # Plans are short (H <= 40 tokens): explicit attention is a few small batched matmuls, and
        # in bf16 on CPU it runs several times faster than PyTorch's flash kernel (whose backward
        # dominated a training step). The scale is a buffer, not a Python float, so that inductor's
        # pattern matcher does not rewrite this back into that kernel. It scales the queries
        # (exactly, in any precision, when the head width is a power of 4), not the scores: with
        # scaled scores inductor writes its softmax with a sign and finiteness check per row,
        # 4-6% of a compiled MCSS decision.
        scores = (q * self.scale) @ k.transpose(-2, -1)
        scores = (scores - scores.amax(dim=-1, keepdim=True)).exp()
        out = (scores / scores.sum(dim=-1, keepdim=True)) @ v
        return self.proj(out.transpose(1, 2).reshape(b, -1, d))


def _kernels_apply(x: torch.Tensor) -> bool:
    """Whether the graph being compiled can call mdd's CPU kernels (mdd.kernels) on ``x``."""
    return (torch.compiler.is_compiling() and kernels.loaded() and x.device.type == "cpu"
            and x.dtype in (torch.float32, torch.bfloat16))


def _inference_kernel(x: torch.Tensor) -> bool:
    """Whether a compiled inference graph runs mdd's attention kernel: one task per plan and head
    held in cache, instead of inductor's transposes, two batched matmuls and a softmax, each a pass
    over memory. Training keeps SelfAttention's own code, which autograd differentiates."""
    return _kernels_apply(x) and not torch.is_grad_enabled()


class TanhGELU(nn.Module):
    """GELU, tanh approximation (DV's), the widest activation of every block.

    Eager, it is ``F.gelu``. Compiled on an AVX-512 or AVX2 CPU it is mdd's own kernel (mdd.kernels),
    forward and backward; with ``inplace`` (like nn.ReLU's, a permission to overwrite the input,
    which the block's matmul output allows) inference graphs run it in place, where its fresh
    output buffer would cost more than its faster arithmetic saves. Elsewhere it is
    x * sigmoid(2z), the same function (0.5 (1 + tanh z) = sigmoid(2z)), for which inductor's
    CPU code is about twice as fast as for its tanh. (Left as F.gelu, inductor fuses it into
    oneDNN's matmul as a tanh post-op, which measured slower still.)"""

    def __init__(self, inplace: bool = False):
        super().__init__()
        self.inplace = inplace

    def extra_repr(self) -> str:
        return "inplace=True" if self.inplace else ""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.compiler.is_compiling():
            return F.gelu(x, approximate="tanh")
        if _kernels_apply(x):
            if torch.is_grad_enabled():
                return kernels.gelu_tanh(x)
            if self.inplace:
                kernels.gelu_tanh_(x)
                return x
        return x * torch.sigmoid(_GELU_2C * (x + 0.044715 * x * x * x))


_GELU_2C = 2 * math.sqrt(2 / math.pi)


def mlp(d_model: int, ratio: int = 4) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_model, ratio * d_model), TanhGELU(inplace=True),
                         nn.Linear(ratio * d_model, d_model))


def plain_norm(d_model: int) -> nn.LayerNorm:
    """LayerNorm without affine parameters, eps 1e-6 (every norm in DV's DiT and critic)."""
    return nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)


def xavier_init(module: nn.Module) -> None:
    """DV's initialization of every Linear: xavier-uniform weights, zero biases.

    The fused QKV matrix (3d, d) gets the same xavier bound as nn.MultiheadAttention's in_proj.
    """
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def heads_for(d_model: int) -> int:
    """DV uses d_model/64 heads; narrow CPU models keep at least one."""
    return max(1, d_model // 64)
