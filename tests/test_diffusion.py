import torch
import pytest

from mdd.diffusion import DDPM, EMA, VPSDE


class Spy(torch.nn.Module):
    """Records what the denoiser is fed and predicts noise that would move token 0."""

    def __init__(self):
        super().__init__()
        self.inputs = []
        self.scale = torch.nn.Parameter(torch.tensor(1.0))

    def forward(self, x, t):
        self.inputs.append(x.detach().clone())
        return torch.ones_like(x) * self.scale


def test_training_input_clamps_first_state_exactly():
    spy = Spy()
    x0 = torch.randn(8, 5, 3)
    VPSDE().loss(spy, x0, torch.Generator().manual_seed(0))
    fed = spy.inputs[0]
    assert torch.equal(fed[:, 0], x0[:, 0])
    assert not torch.allclose(fed[:, 1:], x0[:, 1:])


def test_training_loss_ignores_first_token():
    class Perfect(torch.nn.Module):
        def forward(self, x, t):
            out = self.noise.clone()
            out[:, 0] = 1e3  # wrong on token 0 only
            return out

    sde, x0 = VPSDE(), torch.randn(4, 6, 2)
    g = torch.Generator().manual_seed(1)
    model = Perfect()
    # Reproduce the noise the loss will draw: t first, then the noise.
    g_copy = torch.Generator().manual_seed(1)
    torch.rand(4, generator=g_copy)
    model.noise = torch.randn(x0.shape, generator=g_copy)
    assert sde.loss(model, x0, g).item() == 0.0


def test_sampling_keeps_first_state_exactly_at_every_step():
    spy = Spy()
    first = torch.randn(6, 3)
    out = VPSDE().sample(spy, first, horizon=7, steps=5, generator=torch.Generator().manual_seed(0))
    assert len(spy.inputs) == 5
    for x in spy.inputs:
        assert torch.equal(x[:, 0], first)
    assert torch.equal(out[:, 0], first)
    assert out.shape == (6, 7, 3)


def test_sampling_is_reproducible_with_a_seeded_generator():
    spy = Spy()
    first = torch.zeros(2, 2)
    a = VPSDE().sample(spy, first, 4, 3, generator=torch.Generator().manual_seed(5))
    b = VPSDE().sample(spy, first, 4, 3, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)


def test_vp_marginals_are_variance_preserving():
    alpha, sigma = VPSDE().alpha_sigma(torch.linspace(0.001, 1, 50))
    torch.testing.assert_close(alpha**2 + sigma**2, torch.ones(50))
    assert alpha[-1] < 0.01 and alpha[0] > 0.999


def test_ddpm_actions_are_clipped_and_shaped():
    class Huge(torch.nn.Module):
        def forward(self, a, k, cond):
            return torch.full_like(a, 1e3)  # would throw the action far out without DV's clipping

    ddpm = DDPM(steps=10)
    a = ddpm.sample(Huge(), torch.zeros(16, 4), act_dim=2, temperature=0.5, generator=torch.Generator().manual_seed(0))
    assert a.shape == (16, 2) and a.abs().max() <= 1.0 and torch.isfinite(a).all()


def test_sampler_solvers_agree_on_a_model_that_knows_the_answer():
    """A denoiser that predicts the exact noise of a fixed clean plan: every solver lands on it."""
    sde, target = VPSDE(), torch.randn(1, 6, 2)

    class Oracle(torch.nn.Module):
        def forward(self, x, t):
            alpha, sigma = sde.alpha_sigma(t)
            return (x - alpha[:, None, None] * target) / sigma[:, None, None]

    first = target[:, 0]
    for solver in ("ddim", "dpm++2m"):
        out = sde.sample(Oracle(), first, 6, 5, generator=torch.Generator().manual_seed(0), solver=solver)
        torch.testing.assert_close(out, target, atol=1e-4, rtol=1e-4)


def test_dpm_solver_2m_takes_its_second_order_step_worked_by_hand():
    """A denoiser whose clean estimate moves between steps (x0_hat = t + x / 2, one state, one token
    after the clamped first): the three steps of DPM-Solver++(2M) from x_T = 0, written out here from
    the method's formulas (Lu et al. 2022, data prediction), one first-order step, then one second-
    order, then the clean estimate reported. DDIM (first order throughout) lands elsewhere."""
    import math

    sde = VPSDE()

    def x0_hat(x, t):
        return t + 0.5 * x

    class Moving(torch.nn.Module):
        def forward(self, x, t):
            alpha, sigma = sde.alpha_sigma(t)
            return (x - alpha[:, None, None] * x0_hat(x, t[:, None, None])) / sigma[:, None, None]

    steps = 3
    ts = [1.0 - (1.0 - sde.t_eps) * i / steps for i in range(steps + 1)]
    a = [sde._scalar_alpha_sigma(t)[0] for t in ts]
    s = [sde._scalar_alpha_sigma(t)[1] for t in ts]
    lam = [math.log(a_ / s_) for a_, s_ in zip(a, s)]
    h0, h1 = lam[1] - lam[0], lam[2] - lam[1]
    x = 0.0
    d0 = x0_hat(x, ts[0])
    x1 = (s[1] / s[0]) * x - a[1] * math.expm1(-h0) * d0  # DPM-Solver++ 1 (= DDIM)
    d1 = x0_hat(x1, ts[1])
    r = h0 / h1
    d = (1 + 1 / (2 * r)) * d1 - (1 / (2 * r)) * d0  # the 2M correction
    x2 = (s[2] / s[1]) * x1 - a[2] * math.expm1(-h1) * d
    want = x0_hat(x2, ts[2])  # the last step reports the clean estimate
    first = torch.zeros(1, 1)
    got = sde.sample(Moving(), first, 2, steps, temperature=0.0, solver="dpm++2m")
    assert got[0, 1, 0].item() == pytest.approx(want, rel=1e-5)
    x2_ddim = (s[2] / s[1]) * x1 - a[2] * math.expm1(-h1) * d1
    ddim = sde.sample(Moving(), first, 2, steps, temperature=0.0, solver="ddim")
    assert ddim[0, 1, 0].item() == pytest.approx(x0_hat(x2_ddim, ts[2]), rel=1e-5)
    assert abs(want - x0_hat(x2_ddim, ts[2])) > 1e-3  # the second-order term is not zero here


def test_ddim_is_the_x0_form_of_dvs_update():
    """The sampler's one scaled add per step equals DDIM written through the clean estimate."""
    sde, first = VPSDE(), torch.randn(3, 2)

    class Wobbly(torch.nn.Module):  # any deterministic eps(x, t), per plan
        def forward(self, x, t):
            return torch.sin(3 * x) * t[:, None, None] + 0.1 * x

    out = sde.sample(Wobbly(), first, 5, 6, generator=torch.Generator().manual_seed(2))
    x = torch.randn((3, 5, 2), generator=torch.Generator().manual_seed(2))
    x[:, 0] = first
    times = sde.time_grid(6)
    for i, t in enumerate(times[:-1]):
        (a, s), (a_next, s_next) = (sde._scalar_alpha_sigma(u) for u in (t, times[i + 1]))
        eps = Wobbly()(x, torch.full((3,), t))
        x0 = (x - s * eps) / a
        x = x0 if i == 5 else a_next * x0 + s_next * eps
        x[:, 0] = first
    torch.testing.assert_close(out, x, rtol=1e-5, atol=1e-5)


def test_ema_warms_up_then_tracks():
    model = torch.nn.Linear(1, 1, bias=False)
    ema = EMA(model, decay=0.9999)
    w0 = ema.model.weight.item()
    with torch.no_grad():
        model.weight.fill_(1.0)
    ema.update(model)  # the first update decays by (1 + 1) / (10 + 1), not 0.9999
    expected = w0 + (1 - 2 / 11) * (1.0 - w0)
    assert abs(ema.model.weight.item() - expected) < 1e-6
    for _ in range(200):
        ema.update(model)
    assert abs(ema.model.weight.item() - 1.0) < 1e-3
    state = ema.state_dict()
    other = EMA(torch.nn.Linear(1, 1, bias=False), decay=0.9999)
    other.load_state_dict(state)
    assert other.updates == 201 and torch.equal(other.model.weight, ema.model.weight)


def test_a_regression_inverse_dynamics_is_one_clipped_forward_pass_trained_by_mse():
    from mdd.diffusion import Regression
    from mdd.models import InverseDynamicsRegressor

    torch.manual_seed(0)
    net = InverseDynamicsRegressor(act_dim=2, cond_dim=4, hidden=32, layers=2)
    reg = Regression()
    cond = torch.randn(256, 4)
    target = torch.tanh(cond[:, :2] - 0.5 * cond[:, 2:])  # a function of the condition alone
    assert reg.draw(target) == ()  # nothing random: the training stream draws nothing for it
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    first = float(reg.loss(net, target, cond))
    for _ in range(300):
        loss = reg.loss(net, target, cond)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.05 * first
    a = reg.sample(net, cond, act_dim=2, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, reg.sample(net, cond, act_dim=2, generator=torch.Generator().manual_seed(2)))
    torch.testing.assert_close(a, net(cond).detach())
    assert a.abs().max() <= 1.0


def test_the_inverse_dynamics_kind_is_a_config_choice():
    from mdd.agent import Agent
    from mdd.config import resolve
    from mdd.diffusion import Regression
    from mdd.errors import ConfigError
    from mdd.models import InverseDynamicsRegressor
    from mdd.schedule import Schedule

    cfg = resolve("smoke", overrides={"invdyn.kind": "regression"})
    agent = Agent(cfg, Schedule.parse("4x3"), 5, 2)
    assert isinstance(agent.invdyn, InverseDynamicsRegressor) and isinstance(agent.action_process, Regression)
    assert isinstance(Agent(resolve("smoke"), Schedule.parse("4x3"), 5, 2).action_process, DDPM)
    with pytest.raises(ConfigError, match="invdyn.kind='flow': use one of diffusion, regression"):
        resolve("smoke", overrides={"invdyn.kind": "flow"})


def test_clipped_sampling_keeps_each_clean_estimate_inside_the_bounds():
    """A denoiser that under-predicts the noise (here: none at all) sends DDIM's few-step sample to
    x_T / alpha(1), 150x the noise; with bounds every step's clean estimate stays inside them."""
    class Silent(torch.nn.Module):
        def forward(self, x, t):
            return torch.zeros_like(x)

    sde = VPSDE()
    first = torch.zeros(64, 3)
    free = sde.sample(Silent(), first, 5, 10, generator=torch.Generator().manual_seed(0))
    assert free[:, 1:].abs().max() > 50
    low, high = torch.tensor([-1.0, -2.0, 0.0]), torch.tensor([1.0, 0.5, 3.0])
    for solver in ("ddim", "dpm++2m"):
        x = sde.sample(Silent(), first, 5, 10, generator=torch.Generator().manual_seed(0), solver=solver,
                       bounds=(low, high))
        assert (x[:, 1:] >= low - 1e-5).all() and (x[:, 1:] <= high + 1e-5).all()
    per_token = (low.expand(5, 3).clone(), high.expand(5, 3).clone())  # (H, D) bounds broadcast too
    per_token[1][2] = 0.1
    x = sde.sample(Silent(), first, 5, 10, generator=torch.Generator().manual_seed(0), bounds=per_token)
    assert (x[:, 2] <= 0.1 + 1e-5).all() and (x[:, 3] <= high + 1e-5).all()


def test_clipping_leaves_a_sample_already_inside_the_bounds_unchanged():
    sde, target = VPSDE(), 0.5 * torch.randn(1, 6, 2).clamp(-1.5, 1.5)

    class Oracle(torch.nn.Module):
        def forward(self, x, t):
            alpha, sigma = sde.alpha_sigma(t)
            return (x - alpha[:, None, None] * target) / sigma[:, None, None]

    wide = (torch.full((2,), -10.0), torch.full((2,), 10.0))
    a = sde.sample(Oracle(), target[:, 0], 6, 8, generator=torch.Generator().manual_seed(3))
    b = sde.sample(Oracle(), target[:, 0], 6, 8, generator=torch.Generator().manual_seed(3), bounds=wide)
    torch.testing.assert_close(a, b)
