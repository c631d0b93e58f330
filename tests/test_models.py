import torch

from mdd.models import DiTPlanner, HorizonCritic, InverseDynamicsMLP
from mdd.schedule import Schedule


def test_shapes():
    offsets = torch.as_tensor(Schedule.parse("4x3,6x4").offsets)
    dit = DiTPlanner(5, offsets, d_model=64, depth=2, cond_dim=32)
    critic = HorizonCritic(5, offsets, d_model=64, depth=1)
    inv = InverseDynamicsMLP(2, 10, hidden=32, layers=3, emb_dim=16)
    x = torch.randn(3, 8, 5)
    assert dit(x, torch.rand(3)).shape == (3, 8, 5)
    assert critic(x).shape == (3,)
    assert inv(torch.randn(3, 2), torch.tensor([0, 3, 9]), torch.randn(3, 10)).shape == (3, 2)


def test_one_noise_level_broadcasts_like_a_per_plan_copy():
    """The sampler passes its step's noise level once, (1,): the same numbers as (B,) copies of it."""
    torch.manual_seed(0)
    offsets = torch.as_tensor(Schedule.parse("4x3,6x4").offsets)
    dit = DiTPlanner(5, offsets, d_model=64, depth=2, cond_dim=32)
    for block in dit.blocks:  # past adaLN-Zero's start, so the modulation matters
        torch.nn.init.normal_(block.ada[-1].weight, std=0.1)
    torch.nn.init.normal_(dit.out.weight, std=0.1)
    x = torch.randn(6, 8, 5)
    once = dit(x, torch.tensor([0.37]))
    torch.testing.assert_close(once, dit(x, torch.full((6,), 0.37)), rtol=1e-6, atol=1e-6)
    assert once.abs().max() > 0


def test_adaln_zero_starts_at_zero_output():
    offsets = torch.as_tensor(Schedule.parse("2x5").offsets)
    dit = DiTPlanner(3, offsets, d_model=32, depth=2, cond_dim=16)
    assert torch.count_nonzero(dit(torch.randn(2, 6, 3), torch.rand(2))) == 0


def test_offset_time_embedding_sees_the_real_spacing():
    offsets = torch.as_tensor(Schedule.parse("1x2,9x2").offsets)  # 0, 1, 2, 11, 20
    by_index = HorizonCritic(3, offsets, d_model=32, depth=1, time_embedding="index")
    by_offset = HorizonCritic(3, offsets, d_model=32, depth=1, time_embedding="offset")
    uniform = HorizonCritic(3, torch.as_tensor(Schedule.parse("1x4").offsets), d_model=32, depth=1,
                            time_embedding="offset")
    assert torch.equal(by_index.pos, uniform.pos)  # for K=1 the index is the offset
    assert not torch.equal(by_offset.pos, by_index.pos)
    assert torch.equal(by_offset.pos[:3], by_index.pos[:3])
    dv = HorizonCritic(3, offsets, d_model=32, depth=1, time_embedding="dv")
    assert torch.count_nonzero(dv.pos[:, 1:16]) == 0  # one frequency survives DV's integer cast
