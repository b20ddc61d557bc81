"""Episodic learners on a one-step risky bandit: CVaR-PG and MIX avoid risk, REINFORCE does not.

Action 0 pays 2 + 10 N(0, 1) (better mean, CVaR_0.1 ~ -15.5); action 1 pays 0.5 surely.
"""

import numpy as np
import pytest
import torch

from mixcvar_ros.core.data.episodes import Episode
from mixcvar_ros.core.errors import CoreInputError, NonFiniteUpdateError
from mixcvar_ros.core.models.networks import TabularValue
from mixcvar_ros.core.algorithms.pg import EpisodicPGLearner, PGConfig
from mixcvar_ros.core.models.policies import TabularMixturePolicy, TabularSoftmaxPolicy


def bandit_batch(policy, rng, gen, n=50):
    """Sample n one-step episodes of the risky bandit."""
    with torch.no_grad():
        actions = policy.sample(torch.zeros(n, dtype=torch.long), gen).numpy()
    rewards = np.where(actions == 0, 2.0 + 10.0 * rng.normal(size=n), 0.5)
    return [Episode(np.zeros(1, dtype=np.int64), actions[i:i + 1], rewards[i:i + 1],
                    np.zeros((), dtype=np.int64), True) for i in range(n)]


def train(policy, config, updates=150, value_net=None):
    """Run updates on fresh batches; return the final probability of the safe action."""
    rng = np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)
    learner = EpisodicPGLearner(policy, config, value_net)
    for _ in range(updates):
        stats = learner.update(bandit_batch(policy, rng, gen))
    with torch.no_grad():
        p_safe = float(policy.log_prob(torch.tensor([0]), torch.tensor([1])).exp())
    return p_safe, stats


def test_cvar_pg_learns_the_safe_arm():
    p_safe, stats = train(TabularSoftmaxPolicy(1, 2), PGConfig('cvar_pg', alpha=0.1, lr=0.1,
                                                               optimizer='sgd'))
    assert p_safe > 0.9
    assert np.isnan(stats.mean_w)


def test_reinforce_learns_the_risky_arm():
    p_safe, stats = train(TabularSoftmaxPolicy(1, 2),
                          PGConfig('reinforce', lr=0.02, value_lr=0.2, optimizer='sgd'),
                          value_net=TabularValue(1))
    assert p_safe < 0.2
    assert np.isfinite(stats.value_loss)


def test_mix_overrides_a_risk_neutral_component_and_leaves_it_fixed():
    neutral = np.array([[0.95, 0.05]])                  # the risk-neutral choice: the risky arm
    policy = TabularMixturePolicy(1, 2, neutral)
    p_safe, stats = train(policy, PGConfig('mix', alpha=0.1, lr=0.1, optimizer='sgd'))
    assert p_safe > 0.9
    assert stats.mean_w > 0.9                           # w moved to the adjustable policy
    np.testing.assert_array_equal(policy.neutral_probs.numpy(), neutral)


def test_bad_batches_are_refused_and_nan_parameters_never_stepped():
    policy = TabularSoftmaxPolicy(1, 2)
    learner = EpisodicPGLearner(policy, PGConfig('cvar_pg', alpha=0.5, lr=0.1))
    with pytest.raises(CoreInputError, match='empty'):
        learner.update([])
    bad = Episode(np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), np.array([np.nan]),
                  np.zeros((), dtype=np.int64), True)
    with pytest.raises(CoreInputError, match='rewards'):
        learner.update([bad])
    with pytest.raises(CoreInputError, match='disagree'):
        Episode(np.zeros(2), np.zeros(1), np.zeros(1), np.zeros(()), True)
    with torch.no_grad():
        policy.theta[0, 0] = float('nan')
    before = policy.theta.detach().clone()
    batch = [Episode(np.zeros(1, dtype=np.int64), np.array([a]), np.array([r]),
                     np.zeros((), dtype=np.int64), True) for a, r in ((0, 1.0), (1, 0.0))]
    with pytest.raises(NonFiniteUpdateError):
        learner.update(batch)
    assert torch.equal(policy.theta.isnan(), before.isnan())
    assert policy.theta[0, 1] == before[0, 1]


@pytest.mark.parametrize('kwargs, field', [({'algorithm': 'ppo'}, 'algorithm'),
                                           ({'alpha': 0.0}, 'alpha'),
                                           ({'lr': 0.0}, 'lr'),
                                           ({'optimizer': 'rmsprop'}, 'optimizer')])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(CoreInputError, match=field):
        PGConfig(**kwargs)


def test_live_learning_rate_change_applies_to_the_optimizer():
    learner = EpisodicPGLearner(TabularSoftmaxPolicy(1, 2), PGConfig('cvar_pg', lr=0.1))
    learner.set_learning_rate(0.05)
    assert learner.optimizer.param_groups[0]['lr'] == 0.05


def test_a_risk_batch_steps_along_cesors_weighted_gradient():
    """With RiskBatch the step is minus the gradient of CeSoR's loss (plain SGD, lr 1)."""
    from mixcvar_ros.core.algorithms.cesor import (cvar_threshold_and_selection,
                                                   weighted_cvar_pg_loss)
    from mixcvar_ros.core.algorithms.pg import RiskBatch
    rng = np.random.default_rng(3)
    gen = torch.Generator().manual_seed(3)
    policy = TabularSoftmaxPolicy(1, 2)
    with torch.no_grad():
        policy.theta.copy_(torch.tensor([[0.3, -0.2]], dtype=policy.theta.dtype))
    batch = bandit_batch(policy, rng, gen, n=20)
    returns = np.array([e.total_reward for e in batch])
    weights = np.concatenate([np.ones(4), rng.uniform(0.2, 5.0, 16)])
    risk = RiskBatch(alpha=0.3, weights=weights, n_reference=4)
    threshold = cvar_threshold_and_selection(returns, 0.3, weights, 4)
    log_probs = policy.log_prob(torch.zeros(20, dtype=torch.long),
                                torch.as_tensor([int(e.actions[0]) for e in batch]))
    expected = torch.autograd.grad(weighted_cvar_pg_loss(
        returns, log_probs, weights, threshold.q, threshold.selected), policy.theta)[0]
    before = policy.theta.detach().clone()
    learner = EpisodicPGLearner(policy, PGConfig(algorithm='cvar_pg', alpha=0.05, lr=1.0,
                                                 optimizer='sgd', gamma=1.0))
    stats = learner.update(batch, risk)
    torch.testing.assert_close(policy.theta.detach() - before, -expected)
    assert stats.q_alpha == threshold.q
    assert stats.n_tail == int(threshold.selected.sum()) == int((returns < threshold.q).sum())
    # The plain update (no RiskBatch) is Eq. 5 at the config's alpha, a different step.
    policy.theta.data.copy_(before)
    learner.update(batch)
    assert not torch.allclose(policy.theta.detach() - before, -expected)


def gaussian_batch(policy, rng, n=20):
    """Sample n one-step episodes of a 2-d Gaussian policy; reward -|a|^2 plus noise."""
    with torch.no_grad():
        actions = policy.sample(torch.zeros(n, 3)).numpy()
    rewards = -(actions ** 2).sum(1) + rng.normal(size=n)
    return [Episode(np.zeros((1, 3), dtype=np.float32), actions[i:i + 1], rewards[i:i + 1],
                    np.zeros(3, dtype=np.float32), True) for i in range(n)]


@pytest.mark.parametrize('kind', ['plain', 'mixture'])
def test_the_trained_gaussian_reports_its_log_std_and_the_step_adam_took(kind):
    from mixcvar_ros.core.models.policies import GaussianMixturePolicy, GaussianMLPPolicy
    torch.manual_seed(0)
    make = GaussianMLPPolicy if kind == 'plain' else GaussianMixturePolicy
    policy = make(3, 2, (8,), [-1.0, -1.0], [1.0, 1.0], init_log_std=-0.5)
    with torch.no_grad():
        policy.trained_log_std().copy_(torch.tensor([-0.5, 0.25]))
    learner = EpisodicPGLearner(policy, PGConfig('cvar_pg', alpha=0.5, lr=0.01))
    stats = learner.update(gaussian_batch(policy, np.random.default_rng(0)))
    after = policy.trained_log_std().detach().double()
    assert (stats.log_std_mean, stats.log_std_min, stats.log_std_max) == \
        pytest.approx((-0.125, -0.5, 0.25))
    # Adam's first step moves every coordinate with a gradient by lr (1e-8 epsilon aside).
    step = (after - torch.tensor([-0.5, 0.25], dtype=torch.float64)).abs()
    assert stats.log_std_step == pytest.approx(float(step.mean())) == pytest.approx(0.01, rel=1e-4)
    assert stats.entropy_policy == pytest.approx(-0.25 + 1.0 * (1.0 + np.log(2 * np.pi)))
    if kind == 'mixture':
        assert stats.entropy_policy == pytest.approx(stats.entropy_adj)


def test_a_tabular_policy_has_no_log_std_statistics():
    learner = EpisodicPGLearner(TabularSoftmaxPolicy(1, 2), PGConfig('cvar_pg', alpha=0.5))
    stats = learner.update(bandit_batch(learner.policy, np.random.default_rng(0),
                                        torch.Generator().manual_seed(0)))
    assert np.isnan([stats.log_std_mean, stats.log_std_step, stats.entropy_policy]).all()
