"""Mixture policies: normalised, sampled as they score, and the appendix's tabular gradients."""

import math

import numpy as np
import pytest
import torch

from mixcvar_ros.core.models.policies import (CategoricalMixturePolicy, GaussianMixturePolicy,
                                              GaussianMLPPolicy, TabularMixturePolicy,
                                              TabularSoftmaxPolicy)

torch.manual_seed(0)


def normal_cdf(x):
    """Return the standard normal CDF at x."""
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def random_neutral(rng, n_states, n_actions):
    """Return a random row-stochastic table."""
    return rng.dirichlet(np.ones(n_actions), size=n_states)


def test_tabular_mixture_normalises_and_matches_its_probs():
    rng = np.random.default_rng(0)
    policy = TabularMixturePolicy(6, 4, random_neutral(rng, 6, 4))
    with torch.no_grad():
        policy.theta1.normal_()
        policy.theta2.normal_()
    states = torch.arange(6).repeat_interleave(4)
    actions = torch.arange(4).repeat(6)
    probs = policy.log_prob(states, actions).exp().view(6, 4)
    np.testing.assert_allclose(probs.sum(1).detach().numpy(), 1.0, atol=1e-12)
    np.testing.assert_allclose(probs.detach().numpy(),
                               policy.probs(torch.arange(6)).detach().numpy(), atol=1e-12)


def test_tabular_gradients_match_the_appendix_closed_forms():
    rng = np.random.default_rng(1)
    neutral = random_neutral(rng, 3, 4)
    policy = TabularMixturePolicy(3, 4, neutral)
    with torch.no_grad():
        policy.theta1.copy_(torch.as_tensor(rng.normal(size=(3, 4))))
        policy.theta2.copy_(torch.as_tensor(rng.normal(size=3)))
    theta1 = policy.theta1.detach().numpy()
    theta2 = policy.theta2.detach().numpy()
    for s in range(3):
        for a in range(4):
            policy.zero_grad()
            policy.log_prob(torch.tensor([s]), torch.tensor([a])).sum().backward()
            adj = np.exp(theta1[s]) / np.exp(theta1[s]).sum()
            w = 1.0 / (1.0 + np.exp(-theta2[s]))
            pi = w * adj[a] + (1 - w) * neutral[s, a]
            # grad_theta1 log pi = w pi'(a|s) grad log pi'(a|s) / pi, grad log pi' = e_a - pi'.
            expected1 = np.zeros((3, 4))
            expected1[s] = w * adj[a] * (np.eye(4)[a] - adj) / pi
            # grad_theta2 log pi = (pi'(a|s) - pi_n(a|s)) w (1 - w) / pi, at the state's entry.
            expected2 = np.zeros(3)
            expected2[s] = (adj[a] - neutral[s, a]) * w * (1 - w) / pi
            np.testing.assert_allclose(policy.theta1.grad.numpy(), expected1, atol=1e-12)
            np.testing.assert_allclose(policy.theta2.grad.numpy(), expected2, atol=1e-12)


def test_categorical_mixture_normalises_and_sampling_matches():
    policy = CategoricalMixturePolicy(3, 4, hidden=(16, 16))
    for p in policy.neutral.parameters():
        p.data.normal_()
    obs = torch.randn(1, 3)
    with torch.no_grad():
        probs = torch.stack([policy.log_prob(obs, torch.tensor([a])) for a in range(4)]).exp()
    assert float(probs.sum()) == pytest.approx(1.0, abs=1e-6)
    gen = torch.Generator().manual_seed(0)
    n = 100_000
    draws = policy.sample(obs.expand(n, 3), gen)
    freq = torch.bincount(draws, minlength=4).double() / n
    # 4-sigma binomial tolerance per action.
    tol = 4 * torch.sqrt(probs.squeeze().double() * (1 - probs.squeeze().double()) / n)
    assert torch.all((freq - probs.squeeze().double()).abs() < tol)


def test_gaussian_mixture_integrates_to_one_and_sampling_matches():
    policy = GaussianMixturePolicy(2, 1, hidden=(16, 16), action_low=[-3.0], action_high=[3.0])
    with torch.no_grad():
        policy.neutral.net[-1].bias.fill_(0.8)     # separate the two component means
        policy.adjustable.policy_head.bias.fill_(-0.8)
        policy.adjustable.weight_head.bias.fill_(0.4)
        policy.log_std.fill_(-0.7)
        policy.neutral.log_std.fill_(-0.2)
    obs = torch.zeros(1, 2)
    grid = torch.linspace(-12, 12, 24001).unsqueeze(-1)
    with torch.no_grad():
        density = policy.log_prob(obs.expand(len(grid), 2), grid).exp()
    assert float(torch.trapezoid(density, grid.squeeze())) == pytest.approx(1.0, abs=1e-4)

    gen = torch.Generator().manual_seed(1)
    n = 200_000
    with torch.no_grad():
        draws = policy.sample(obs.expand(n, 2), gen).squeeze(-1)
    with torch.no_grad():
        w = float(policy.mixture_weight(obs))
        mean_adj = float(torch.tanh(policy.adjustable(obs)[0]) * 3.0)
        mean_n = float(policy.neutral.mean(obs))
    std_adj, std_n = np.exp(-0.7), np.exp(-0.2)
    for x in (-3.0, -1.5, 0.0, 1.0, 2.5):
        cdf = w * normal_cdf((x - mean_adj) / std_adj) + (1 - w) * normal_cdf((x - mean_n) / std_n)
        # The empirical CDF's std is <= 0.5 / sqrt(n) ~ 0.0011.
        assert float((draws <= x).double().mean()) == pytest.approx(cdf, abs=0.006)


def test_neutral_is_frozen_and_not_trained():
    for policy in (CategoricalMixturePolicy(3, 2, (8,)),
                   GaussianMixturePolicy(3, 2, (8,))):
        trainable = {id(p) for p in policy.trainable_parameters()}
        assert trainable
        assert not any(id(p) in trainable for p in policy.neutral.parameters())


def test_deterministic_actions_follow_each_policys_mode_rule():
    torch.manual_seed(0)
    states = torch.arange(6)
    table = TabularSoftmaxPolicy(6, 4)
    with torch.no_grad():
        table.theta.normal_()
    assert torch.equal(table.act(states, deterministic=True), table.log_probs(states).argmax(-1))
    mixture = TabularMixturePolicy(6, 4, random_neutral(np.random.default_rng(1), 6, 4))
    with torch.no_grad():
        mixture.theta1.normal_()
        mixture.theta2.normal_()
    assert torch.equal(mixture.act(states, True), mixture.probs(states).argmax(-1))
    obs = torch.randn(32, 5)
    categorical = CategoricalMixturePolicy(5, 3, (16,))
    assert torch.equal(categorical.act(obs, True), categorical.act(obs, True))
    gaussian = GaussianMixturePolicy(5, 2, (16,), [-1.0, -1.0], [1.0, 1.0])
    mean, w_logit = gaussian._adjustable(obs)
    heavier = torch.where((torch.sigmoid(w_logit) >= 0.5).unsqueeze(-1), mean,
                          gaussian.neutral.mean(obs))
    assert torch.equal(gaussian.act(obs, True), heavier)
    plain = GaussianMLPPolicy(5, 2, (16,), [-1.0, -1.0], [1.0, 1.0])
    assert torch.equal(plain.act(obs, True), plain.actor.mean(obs))
    # Not deterministic: the same draws as sample() with the same generator.
    a = gaussian.act(obs, False, torch.Generator().manual_seed(3))
    assert torch.equal(a, gaussian.sample(obs, torch.Generator().manual_seed(3)))


def test_gaussian_mixture_log_prob_and_its_w_gradient_match_a_direct_computation():
    from torch.distributions import Normal

    from mixcvar_ros.core.models.policies import GaussianMixturePolicy
    torch.manual_seed(3)
    policy = GaussianMixturePolicy(3, 2, (16, 16), [-1.0, -2.0], [1.0, 2.0], init_log_std=-0.5)
    with torch.no_grad():
        policy.neutral.log_std.fill_(0.3)
        policy.adjustable.weight_head.bias.fill_(0.4)
    obs = torch.randn(64, 3)
    actions = policy.sample(obs, torch.Generator().manual_seed(1))
    with torch.no_grad():
        mean, w_logit = policy._adjustable(obs)
        w = torch.sigmoid(w_logit)
        p_adj = Normal(mean, policy.log_std.exp()).log_prob(actions).sum(-1).exp()
        p_neutral = Normal(policy.neutral.mean(obs), policy.neutral.log_std.exp()
                           ).log_prob(actions).sum(-1).exp()
    mix = w * p_adj + (1 - w) * p_neutral
    log_prob = policy.log_prob(obs, actions)
    assert torch.allclose(log_prob.detach(), mix.log(), rtol=1e-5, atol=1e-6)
    # d log pi / d(w's bias) = (p_adj - p_neutral) / pi * w (1 - w), summed over the rows.
    bias = policy.adjustable.weight_head.bias
    grad, = torch.autograd.grad(log_prob.sum(), bias)
    direct = ((p_adj - p_neutral) / mix * w * (1 - w)).sum()
    assert torch.allclose(grad[0], direct, rtol=1e-4, atol=1e-6)
    stats = policy.mixture_parts(obs, actions).stats()
    assert stats['w_min'] == pytest.approx(float(w.min())) and stats['w_max'] == \
        pytest.approx(float(w.max()))
    with torch.no_grad():
        entropies = [float(Normal(mean[0], std).entropy().sum())
                     for std in (policy.log_std.exp(), policy.neutral.log_std.exp())]
    assert (stats['entropy_adj'], stats['entropy_neutral']) == pytest.approx(entropies, rel=1e-6)


def test_the_share_of_actions_pi_adj_drew_is_w_on_average():
    from mixcvar_ros.core.models.policies import CategoricalMixturePolicy, GaussianMixturePolicy
    torch.manual_seed(0)
    for policy in (GaussianMixturePolicy(2, 1, (8,), [-3.0], [3.0]),
                   CategoricalMixturePolicy(2, 3, (8,))):
        with torch.no_grad():
            policy.adjustable.weight_head.bias.fill_(-1.0)      # w about 0.27
        obs = torch.full((20000, 2), 0.5)
        actions = policy.sample(obs, torch.Generator().manual_seed(5))
        w = float(policy.mixture_weight(obs[:1]).detach())
        share = policy.mixture_parts(obs, actions).stats()['adj_share']
        assert share == pytest.approx(w, abs=0.01)
