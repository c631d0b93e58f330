"""The places where mdd computes DV's recipe the way DV's code does, pinned on hand-built cases.

Each expected value is written out from the formula, so the textbook variants (residual stream
kept before attention, affine norms and a norm in the critic's head, DDPM noise levels that
stop at sigma 0.17, temperature on every step) cannot come back unnoticed.
"""

import math

import pytest
import torch

from mdd.diffusion import DDPM
from mdd.models import DiTPlanner, HorizonCritic
from mdd.models.critic import CriticBlock
from mdd.models.dit import DiTBlock
from mdd.schedule import Schedule

GELU_1, GELU_M1 = 0.8411920, -0.1588080  # tanh-approximate GELU at +1 and -1


def _identity_attention_and_mlp(block, d: int = 2) -> None:
    """V = identity, output projection = identity; MLP = identity into GELU into identity."""
    with torch.no_grad():
        for p in block.parameters():
            p.zero_()
        block.attn.qkv.weight[2 * d:3 * d] = torch.eye(d)
        block.attn.proj.weight.copy_(torch.eye(d))
        block.mlp[0].weight[:d] = torch.eye(d)
        block.mlp[2].weight[:, :d] = torch.eye(d)


def test_dit_block_replaces_the_stream_with_the_modulated_norm():
    block = DiTBlock(2, heads=1)
    _identity_attention_and_mlp(block)
    # shift1 0, scale1 1 (doubles), gate1 1; shift2 0, scale2 0, gate2 1.
    with torch.no_grad():
        block.ada[-1].bias.copy_(torch.tensor([0, 0, 1, 1, 1, 1, 0, 0, 0, 0, 1, 1], dtype=torch.float))
    x = torch.tensor([[[1.0, 3.0]]])  # one token: norm -> [-1, 1]
    out = block(x, torch.zeros(1, 2))
    # DV: x = 2 * norm(x) = [-2, 2]; x + attn(x) = [-4, 4]; + mlp(norm([-4, 4])) = + gelu([-1, 1]).
    expected = torch.tensor([[[-4.0 + GELU_M1, 4.0 + GELU_1]]])
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)
    # The textbook DiT would keep the stream: [1, 3] + [-2, 2] = [-1, 5], then + mlp(...).


def test_critic_block_replaces_the_stream_with_the_norm():
    block = CriticBlock(2, heads=1)
    _identity_attention_and_mlp(block)
    out = block(torch.tensor([[[1.0, 3.0]]]))
    # norm -> [-1, 1]; + attn -> [-2, 2]; + mlp(norm([-2, 2])) = + gelu([-1, 1]).
    torch.testing.assert_close(out, torch.tensor([[[-2.0 + GELU_M1, 2.0 + GELU_1]]]), atol=1e-5, rtol=0)


def test_critic_norms_have_no_affine_and_the_value_is_a_linear_read_of_token_zero():
    offsets = torch.as_tensor(Schedule.parse("2x3").offsets)
    critic = HorizonCritic(3, offsets, d_model=64, depth=2)
    norms = [m for m in critic.modules() if isinstance(m, torch.nn.LayerNorm)]
    assert len(norms) == 4 and all(n.weight is None and n.eps == 1e-6 for n in norms)
    assert isinstance(critic.head, torch.nn.Linear) and critic.head.out_features == 1
    plan = torch.randn(5, 4, 3)
    hidden = critic.blocks(critic.inp(plan) + critic.pos[None])
    full = critic.head(hidden[:, 0]).squeeze(-1)
    value = critic(plan)  # its last block computes token 0 alone: the same value and gradients
    torch.testing.assert_close(value, full)
    params = list(critic.parameters())
    for fast, slow in zip(torch.autograd.grad(value.sum(), params), torch.autograd.grad(full.sum(), params)):
        torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-4)


def test_dit_noise_embedding_is_dvs():
    offsets = torch.as_tensor(Schedule.parse("15x31").offsets)
    dit = DiTPlanner(4, offsets, d_model=256, depth=2, cond_dim=128)
    assert dit.noise_emb.freqs.shape == (16,)  # cond_dim / 8 Fourier frequencies
    assert dit.noise_emb.mlp[0].in_features == 32 and dit.noise_emb.mlp[-1].out_features == 128
    assert [type(m).__name__ for m in dit.cond_map] == ["Linear", "Mish", "Linear", "Mish"]
    assert dit.cond_map[0].in_features == 128 and dit.cond_map[2].out_features == 256
    assert dit.blocks[0].ada[-1].in_features == 256  # adaLN reads the d_model-wide condition
    assert abs(dit.cond_map[0].weight.std().item() - 0.02) < 0.003  # N(0, 0.02), not xavier
    bound = math.sqrt(6 / (256 + 768))  # xavier-uniform bound of the fused QKV (768 x 256)
    assert dit.blocks[0].attn.qkv.weight.abs().max() <= bound
    assert dit.blocks[0].attn.qkv.weight.abs().max() > 0.95 * bound
    assert torch.count_nonzero(dit.blocks[0].attn.qkv.bias) == 0


def test_token_positions_are_dvs_sinusoid():
    offsets = torch.as_tensor(Schedule.parse("3x3").offsets)  # 0, 3, 6, 9
    p = torch.arange(4.0)[:, None]
    # half = 2 frequencies 10000^(-j / (half - 1)) = 1, 1e-4; [sin, cos].
    full = torch.cat([(p * torch.tensor([1.0, 1e-4])).sin(), (p * torch.tensor([1.0, 1e-4])).cos()], dim=-1)
    by_index = HorizonCritic(1, offsets, d_model=4, depth=1, time_embedding="index").pos
    torch.testing.assert_close(by_index, full)
    # DV's code embeds an int64 arange, which truncates the frequencies to [1, 0]:
    dv = DiTPlanner(1, offsets, d_model=4, depth=1, cond_dim=16, time_embedding="dv").pos
    torch.testing.assert_close(dv, torch.cat([p.sin(), torch.zeros_like(p), p.cos(), torch.ones_like(p)], dim=-1))
    assert torch.equal(HorizonCritic(1, offsets, d_model=4, depth=1).pos, dv)  # the default, in both networks


def test_ddpm_noise_levels_are_dvs():
    ddpm = DDPM(steps=10)
    # t = linspace(1e-3, 1, 10) on the cosine schedule: sigma from ~0.0064 up to ~1.
    assert ddpm.sigma[0].item() == pytest.approx(0.006425, rel=1e-3)
    assert ddpm.alpha[-1].item() == pytest.approx(0.008416, rel=1e-3)  # t clipped at 0.9946
    torch.testing.assert_close(ddpm.alpha**2 + ddpm.sigma**2, torch.ones(10))
    assert ddpm.sample_grid(10) == [0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
    assert ddpm.sample_grid(5) == [0, 1, 3, 5, 7, 9]


def test_ddpm_sampling_is_dvs_update_with_temperature_on_the_initial_noise_only():
    """Two levels, a model that predicts zero noise: the whole sampler written out by hand."""
    ddpm = DDPM(steps=2)
    a0, s0 = ddpm.alpha[0].item(), ddpm.sigma[0].item()
    a1, s1 = ddpm.alpha[1].item(), ddpm.sigma[1].item()

    class Zero(torch.nn.Module):
        def forward(self, a, k, cond):
            return torch.zeros_like(a)

    def clipped_zero(a, alpha, sigma):  # DV clips eps so that the implied clean action is in [-1, 1]
        return torch.zeros_like(a).clamp((a - alpha) / sigma, (a + alpha) / sigma)

    g = torch.Generator().manual_seed(3)
    out = ddpm.sample(Zero(), torch.zeros(4, 1), act_dim=3, temperature=0.5, generator=g)
    draws = torch.Generator().manual_seed(3)
    x = 0.5 * torch.randn((4, 3), generator=draws)
    z = torch.randn((4, 3), generator=draws)  # the one step's noise: not scaled by the temperature
    std = s0 / s1 * math.sqrt(1 - (a1 / a0) ** 2)
    eps = clipped_zero(x, a1, s1)  # level 1 -> level 0
    x = (a0 / a1) * (x - s1 * eps) + math.sqrt(s0**2 - std**2 + 1e-8) * eps + std * z
    eps = clipped_zero(x, a0, s0)  # level 0 -> level 0 (DV's grid repeats index 0): no noise
    x = (x - s0 * eps) + math.sqrt(s0**2 + 1e-8) * eps
    torch.testing.assert_close(out, x.clamp(-1, 1), atol=1e-5, rtol=0)


def test_inverse_dynamics_step_embedding_is_dvs():
    from mdd.models.layers import sinusoidal

    k = torch.tensor([0, 3, 9])
    emb = sinusoidal(k, 8, integer_frequencies=True)  # DV casts the frequencies to the step's int64
    kf = k.float()[:, None]
    expected = torch.cat([kf.cos(), torch.ones(3, 3), kf.sin(), torch.zeros(3, 3)], dim=-1)
    torch.testing.assert_close(emb, expected)
