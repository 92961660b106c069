"""V-RACER loss: autograd gradients equal the spec's analytic per-sample rules (both KL directions), far-policy
masking, schedules, beta both ways, and TorchRL key conventions."""

import math

import pytest
import torch
from tensordict import TensorDict

from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import ActorCriticNet
from navrl.vracer.refer import (
    ReFERSchedule,
    annealed,
    c_max_schedule,
    far_policy_mask,
    gaussian_kl,
    log_importance_weight,
    update_beta,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_c_max_and_lr_schedules_by_hand():
    assert c_max_schedule(0) == 5.0
    assert c_max_schedule(2_000_000) == pytest.approx(3.0)  # 1 + 4 / (1 + 5e-7 * 2e6)
    assert c_max_schedule(6_000_000, clip=0.71) == pytest.approx(1 + 0.71 / 4)
    assert annealed(1e-4, 1_000_000, 5e-7) == pytest.approx(1e-4 / 1.5)
    schedule = ReFERSchedule()
    assert schedule.c_max == 5.0
    schedule.step = 2_000_000
    assert schedule.c_max == pytest.approx(3.0)


def test_far_policy_mask_at_given_rho_and_c_max():
    rho = torch.tensor([0.1, 0.2, 0.21, 1.0, 4.9, 5.0, 5.1])
    assert far_policy_mask(rho, 5.0).tolist() == [True, False, False, False, False, False, True]
    # c_max per row broadcasts (e.g. one per stacked seed)
    rows = far_policy_mask(torch.tensor([[0.6, 1.9], [0.6, 1.9]]), torch.tensor([[2.0], [1.5]]))
    assert rows.tolist() == [[False, False], [True, True]]


def test_beta_update_both_ways():
    assert update_beta(0.5, far_fraction=0.2, tolerance=0.1, eta=1e-4) == pytest.approx(0.5 * (1 - 1e-4))
    assert update_beta(0.5, far_fraction=0.05, tolerance=0.1, eta=1e-4) == pytest.approx(0.5 * (1 - 1e-4) + 1e-4)
    assert update_beta(0.5, far_fraction=0.1, tolerance=0.1, eta=1e-4) > 0.5  # exactly D is not "too far"
    stacked = update_beta(torch.tensor([0.5, 0.5]), torch.tensor([0.2, 0.05]), 0.1, 1e-4)
    torch.testing.assert_close(stacked, torch.tensor([0.5 * (1 - 1e-4), 0.5 * (1 - 1e-4) + 1e-4]))
    schedule = ReFERSchedule(beta=0.5)
    schedule.advance(0.3)
    schedule.advance(0.0)
    assert schedule.step == 2 and schedule.beta == pytest.approx((0.5 * (1 - 1e-4)) * (1 - 1e-4) + 1e-4)


def test_kl_and_importance_weight():
    p = (torch.randn(7, 3), torch.rand(7, 3) + 0.2)
    q = (torch.randn(7, 3), torch.rand(7, 3) + 0.2)
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(*p), torch.distributions.Normal(*q)).sum(-1)
    torch.testing.assert_close(gaussian_kl(*p, *q), ref)
    action = torch.randn(7, 3)
    _, log_rho = log_importance_weight(action, *p, *q)
    lp = torch.distributions.Normal(*p).log_prob(action).sum(-1)
    lq = torch.distributions.Normal(*q).log_prob(action).sum(-1)
    torch.testing.assert_close(log_rho, (lp - lq).clamp(-7, 7))
    _, clipped = log_importance_weight(torch.full((1, 1), 30.0), torch.zeros(1, 1), torch.ones(1, 1),
                                       torch.zeros(1, 1), torch.full((1, 1), 100.0))
    assert clipped.item() == -7.0


def _batch(net, n=128, seed=0, c_max=1.6, beta=0.7):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, net.obs_dim, generator=g)
    with torch.no_grad():
        loc, scale, _ = net(obs)
    mu_loc = loc + 0.3 * torch.randn(loc.shape, generator=g)
    mu_scale = scale * torch.exp(0.3 * torch.randn(scale.shape, generator=g))
    action = mu_loc + mu_scale * torch.randn(loc.shape, generator=g)
    return TensorDict({
        "observation": obs, "action": action, "loc": mu_loc, "scale": mu_scale,
        "retrace_target": torch.randn(n, generator=g), "refer_beta": torch.full((n,), beta),
        "refer_c_max": torch.full((n,), c_max)}, [n])


def _analytic_output_gradients(td, loc, scale, value, direction):
    """The spec's per-sample rules, by hand, as gradients of the (batch-mean) loss w.r.t. m, sigma and V."""
    a, m_mu, s_mu = td["action"], td["loc"], td["scale"]
    q, beta, c = td["retrace_target"], td["refer_beta"], td["refer_c_max"]
    n = q.shape[0]
    log_pi = (-0.5 * ((a - loc) / scale) ** 2 - scale.log()).sum(-1)
    log_mu = (-0.5 * ((a - m_mu) / s_mu) ** 2 - s_mu.log()).sum(-1)
    rho = (log_pi - log_mu).clamp(-7, 7).exp()
    near = ((rho <= c) & (rho >= 1 / c)).float()
    adv = q - value
    rl = (beta * near * rho * adv).unsqueeze(-1)
    # ascent on beta rho A grad log pi; descent on (1 - beta) KL; descent on 0.5 beta rho_bar (Q - V)^2
    dlogpi_dm = (a - loc) / scale**2
    dlogpi_ds = -1 / scale + (a - loc) ** 2 / scale**3
    if direction == "behavior_current":  # KL(mu || pi) as a function of pi's (m, s)
        dkl_dm = (loc - m_mu) / scale**2
        dkl_ds = 1 / scale - (s_mu**2 + (m_mu - loc) ** 2) / scale**3
    else:  # KL(pi || mu)
        dkl_dm = (loc - m_mu) / s_mu**2
        dkl_ds = -1 / scale + scale / s_mu**2
    w_kl = (1 - beta).unsqueeze(-1)
    d_m = (-rl * dlogpi_dm + w_kl * dkl_dm) / n
    d_s = (-rl * dlogpi_ds + w_kl * dkl_ds) / n
    d_v = (-beta * near * rho.clamp(max=1) * adv / n).unsqueeze(-1)
    return d_m, d_s, d_v, rho, near


@pytest.mark.numerics
@pytest.mark.parametrize("direction", ["behavior_current", "current_behavior"])
def test_autograd_equals_per_sample_rule(direction):
    torch.manual_seed(0)
    net = ActorCriticNet(5, 2, activation="tanh", output_init_scale=1.0)
    td = _batch(net)
    loss = VRACERLoss(net, kl_direction=direction)
    out = loss(td)
    total = out["loss_policy"] + out["loss_value"] + out["loss_kl"]
    params = list(net.parameters())
    autograd = torch.autograd.grad(total, params)
    loc, scale, value = net(td["observation"])
    d_m, d_s, d_v, rho, near = _analytic_output_gradients(td, loc.detach(), scale.detach(),
                                                          value.detach().squeeze(-1), direction)
    analytic = torch.autograd.grad((loc, scale, value), params, grad_outputs=(d_m, d_s, d_v))
    for g_auto, g_rule in zip(autograd, analytic, strict=True):
        torch.testing.assert_close(g_auto, g_rule, rtol=1e-4, atol=1e-6)
    # the batch really mixes near and far samples, and the loss wrote back what the memory stores
    assert 0.1 < float(near.mean()) < 0.9
    torch.testing.assert_close(td["importance_weight"], rho)
    torch.testing.assert_close(td["state_value"], value.detach().squeeze(-1))
    torch.testing.assert_close(out["far_fraction"], 1 - near.mean())
    torch.testing.assert_close(out["importance_weight"], rho.mean())


def test_far_samples_only_feel_the_trust_region():
    torch.manual_seed(1)
    net = ActorCriticNet(3, 1, output_init_scale=1.0)
    td = _batch(net, n=64, c_max=1.0 + 1e-6, beta=0.6)  # (almost) everything far-policy
    out = VRACERLoss(net)(td)
    assert out["far_fraction"].item() == 1.0
    assert out["loss_policy"].item() == 0.0 and out["loss_value"].item() == 0.0
    assert out["loss_kl"].item() > 0.0
    # beta = 1: no trust-region gradient; on-policy data (mu = pi): KL and its gradient vanish
    td = _batch(net, n=64, c_max=5.0, beta=1.0)
    with torch.no_grad():
        td["loc"], td["scale"], _ = net(td["observation"])
    out = VRACERLoss(net)(td)
    assert out["loss_kl"].item() == 0.0 and out["kl"].abs().item() < 1e-6
    torch.testing.assert_close(out["importance_weight"], torch.tensor(1.0))


def test_set_keys_and_accepted_keys():
    net = ActorCriticNet(3, 1)
    loss = VRACERLoss(net)
    td = _batch(net, n=8)
    td.rename_key_("observation", ("agent", "obs"))
    td.rename_key_("retrace_target", "q_ret")
    loss.set_keys(observation=("agent", "obs"), retrace_target="q_ret", importance_weight="rho")
    assert ("agent", "obs") in loss.in_keys and "q_ret" in loss.in_keys
    out = loss(td)
    assert "rho" in td.keys() and set(loss.out_keys) == set(out.keys())
    assert math.isfinite(out["loss_policy"].item())
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")
    with pytest.raises(ValueError):
        VRACERLoss(net, kl_direction="sideways")
