"""Quantile Huber loss, sorted quantile critics and the CVaR / VaR / W functionals."""

import pytest
import torch

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.algorithms.quantile import (ContinuousQuantileNet, DiscreteQuantileNet,
                                                  cvar_from_quantiles, cvar_unsorted,
                                                  quantile_huber_loss, quantile_levels, tail_count,
                                                  var_from_quantiles, w_value)


def naive_loss(pred, target, taus, kappa=1.0):
    """SB3-contrib's formula written pair by pair with autograd (the loss's specification)."""
    u = target.unsqueeze(-2) - pred.unsqueeze(-1)
    huber = torch.where(u.abs() <= kappa, 0.5 * u ** 2, kappa * (u.abs() - 0.5 * kappa))
    return ((taus.view(-1, 1) - (u.detach() < 0).float()).abs() * huber).mean()


def test_levels_are_the_midpoints():
    assert quantile_levels(4).tolist() == [0.125, 0.375, 0.625, 0.875]
    assert quantile_levels(80)[0].item() == pytest.approx(1 / 160)
    with pytest.raises(CoreInputError, match='n'):
        quantile_levels(0)


def test_loss_on_a_2x2_example_by_hand():
    # taus = (0.25, 0.75), kappa = 1, u_ij = target_j - pred_i.
    # i=1 (pred 0, tau .25): u = 1 -> .25 * .5;      u = 3 -> .25 * (3 - .5)   => 0.75
    # i=2 (pred 2, tau .75): u = -1 -> (1-.75) * .5; u = 1 -> .75 * .5        => 0.5
    # mean over the 4 pairs: 1.25 / 4 = 0.3125
    loss = quantile_huber_loss(torch.tensor([[0.0, 2.0]]), torch.tensor([[1.0, 3.0]]),
                               quantile_levels(2))
    assert loss.item() == pytest.approx(0.3125)


def test_loss_on_a_2x3_example_by_hand():
    # pred (0, 1), target (-2, 0.5, 1), taus (0.25, 0.75):
    # i=1: u=-2 -> .75 * 1.5 = 1.125; u=.5 -> .25 * .125 = .03125; u=1 -> .25 * .5 = .125
    # i=2: u=-3 -> .25 * 2.5 = .625;  u=-.5 -> .25 * .125 = .03125; u=0 -> 0
    # sum 1.9375 over 6 pairs = 0.3229166...
    loss = quantile_huber_loss(torch.tensor([[0.0, 1.0]]), torch.tensor([[-2.0, 0.5, 1.0]]),
                               quantile_levels(2))
    assert loss.item() == pytest.approx(1.9375 / 6)


@pytest.mark.parametrize('kappa', [0.3, 1.0, 2.5])
def test_loss_and_gradient_match_the_pairwise_formula(kappa):
    g = torch.Generator().manual_seed(0)
    pred = (2 * torch.randn(5, 7, generator=g)).requires_grad_()
    target = 2 * torch.randn(5, 9, generator=g)
    taus = quantile_levels(7)
    ours = quantile_huber_loss(pred, target, taus, kappa)
    (grad_ours,) = torch.autograd.grad(ours, pred)
    ref = naive_loss(pred, target, taus, kappa)
    (grad_ref,) = torch.autograd.grad(ref, pred)
    assert ours.item() == pytest.approx(ref.item(), rel=1e-6)
    torch.testing.assert_close(grad_ours, grad_ref, rtol=1e-5, atol=1e-8)
    # Called twice (the scratch buffers are reused), the same value again.
    assert quantile_huber_loss(pred, target, taus, kappa).item() == ours.item()


def test_kappa_switches_between_quadratic_and_linear():
    # One quantile (tau 0.5), prediction 0: the loss is 0.5 * H_kappa(target).
    def loss(u, kappa):
        return quantile_huber_loss(torch.zeros(1, 1), torch.tensor([[u]]), quantile_levels(1),
                                   kappa).item()
    assert loss(0.5, 1.0) == pytest.approx(0.5 * 0.5 * 0.25)      # quadratic: u^2 / 2
    assert loss(3.0, 1.0) == pytest.approx(0.5 * (3.0 - 0.5))     # linear: kappa (|u| - kappa/2)
    assert loss(3.0, 4.0) == pytest.approx(0.5 * 0.5 * 9.0)       # quadratic again, kappa 4
    assert loss(-3.0, 2.0) == pytest.approx(0.5 * 2.0 * (3.0 - 1.0))
    # Continuous at |u| = kappa, and the linear part's slope is kappa (times the weight).
    assert loss(2.0 - 1e-4, 2.0) == pytest.approx(loss(2.0 + 1e-4, 2.0), abs=1e-3)
    pred = torch.zeros(1, 1, requires_grad=True)
    quantile_huber_loss(pred, torch.tensor([[3.0]]), quantile_levels(1), 1.0).backward()
    assert pred.grad.item() == pytest.approx(-0.5)


def test_loss_rejects_bad_shapes_and_kappa():
    taus = quantile_levels(3)
    with pytest.raises(CoreInputError, match='taus'):
        quantile_huber_loss(torch.zeros(2, 3), torch.zeros(2, 3), quantile_levels(4))
    with pytest.raises(CoreInputError, match='pred and target'):
        quantile_huber_loss(torch.zeros(2, 3), torch.zeros(3, 3), taus)
    with pytest.raises(CoreInputError, match='kappa'):
        quantile_huber_loss(torch.zeros(2, 3), torch.zeros(2, 3), taus, kappa=0.0)


def test_nets_output_sorted_quantiles_and_gradients_reach_every_parameter():
    torch.manual_seed(0)
    discrete = DiscreteQuantileNet(3, 4, (16, 16), n_quantiles=10)
    continuous = ContinuousQuantileNet(3, 2, (16, 16), n_quantiles=10)
    obs, actions = torch.randn(64, 3), torch.rand(64, 2) * 2 - 1
    z_discrete, z_continuous = discrete(obs), continuous(obs, actions)
    assert z_discrete.shape == (64, 4, 10) and z_continuous.shape == (64, 10)
    assert bool((z_discrete.diff(dim=-1) >= 0).all() and (z_continuous.diff(dim=-1) >= 0).all())
    # The raw outputs cross, so the sort is doing the work.
    assert bool((discrete.unsorted(obs).diff(dim=-1) < 0).any())
    taus = quantile_levels(10)
    target = torch.randn(64, 10)
    loss = (quantile_huber_loss(z_discrete[:, 1], target, taus)
            + quantile_huber_loss(z_continuous, target, taus))
    loss.backward()
    for net in (discrete, continuous):
        for name, param in net.named_parameters():
            assert param.grad is not None and bool(param.grad.abs().sum() > 0), name
    assert discrete.architecture() == {'class': 'DiscreteQuantileNet', 'obs_dim': 3,
                                       'n_actions': 4, 'hidden': [16, 16], 'n_quantiles': 10}


def test_cvar_var_and_w_on_the_quantiles_1_to_80():
    theta = torch.arange(1, 81, dtype=torch.float32)
    assert cvar_from_quantiles(theta, 0.1).item() == pytest.approx(4.5)    # mean(1..8)
    assert var_from_quantiles(theta, 0.1).item() == 8.0                     # 8th of 80
    assert var_from_quantiles(theta, 0.05).item() == 4.0
    assert cvar_from_quantiles(theta, 1.0).item() == pytest.approx(40.5)   # the mean
    assert var_from_quantiles(theta, 1.0).item() == 80.0
    assert cvar_from_quantiles(theta, 1e-3).item() == 1.0                  # at least one
    assert var_from_quantiles(theta, 1e-3).item() == 1.0
    # W(10) = -mean((10 - theta)^+) = -(9 + 8 + ... + 1) / 80 = -45 / 80
    assert w_value(theta, 10.0).item() == pytest.approx(-45 / 80)
    assert w_value(theta, 0.0).item() == 0.0
    # The partial sort gives the same CVaR on shuffled quantiles.
    shuffled = theta[torch.randperm(80, generator=torch.Generator().manual_seed(0))]
    assert cvar_unsorted(shuffled, 0.1).item() == pytest.approx(4.5)
    assert cvar_unsorted(shuffled, 1.0).item() == pytest.approx(40.5)


def test_counts_survive_float_rounding_and_k_broadcasts_per_state():
    assert tail_count(100, 0.29) == 29         # 0.29 * 100 = 28.999999999999996
    assert var_from_quantiles(torch.arange(1.0, 101.0), 0.29).item() == 29.0
    theta = torch.arange(1, 81, dtype=torch.float32).expand(2, 3, 80)
    w = w_value(theta, torch.tensor([[10.0], [0.0]]))   # (B, 1): one k per state
    assert w.shape == (2, 3)
    assert w[0].tolist() == pytest.approx([-45 / 80] * 3) and w[1].tolist() == [0.0] * 3
    with pytest.raises(CoreInputError, match='alpha'):
        cvar_from_quantiles(theta, 0.0)
    with pytest.raises(CoreInputError, match='alpha'):
        var_from_quantiles(theta, 1.5)
