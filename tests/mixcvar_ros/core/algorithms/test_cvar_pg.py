"""The CVaR-PG surrogate: its gradient is exactly Eq. 5, and it vanishes on a flat tail."""

import numpy as np
import pytest
import torch

from mixcvar_ros.core.algorithms.cvar_pg import cvar_pg_surrogate
from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.models.policies import TabularSoftmaxPolicy

N_STATES, N_ACTIONS = 5, 4


def random_batch(rng, n_episodes):
    """Return random (states, actions) per episode."""
    batch = []
    for _ in range(n_episodes):
        t = int(rng.integers(1, 8))
        batch.append((rng.integers(0, N_STATES, t), rng.integers(0, N_ACTIONS, t)))
    return batch


def surrogate_gradient(policy, batch, returns, alpha):
    """Return minus the autograd gradient of the surrogate w.r.t. theta (the ascent direction)."""
    log_prob_sums = torch.stack([
        policy.log_prob(torch.as_tensor(s), torch.as_tensor(a)).sum() for s, a in batch])
    out = cvar_pg_surrogate(returns, log_prob_sums, alpha)
    policy.zero_grad()
    out.loss.backward()
    return -policy.theta.grad.numpy().copy(), out


def eq5_by_hand(theta, batch, returns, alpha):
    """Eq. 5 with the appendix's grad log pi = zeta(s, a) - E_b zeta(s, b) (one-hot zeta)."""
    n = len(returns)
    k = int(np.ceil(alpha * n - 1e-9))
    q = np.sort(returns)[k - 1]
    probs = np.exp(theta) / np.exp(theta).sum(axis=1, keepdims=True)
    grad = np.zeros_like(theta)
    for (states, actions), r in zip(batch, returns):
        if r > q:
            continue
        score = np.zeros_like(theta)
        for s, a in zip(states, actions):
            score[s, a] += 1.0
            score[s] -= probs[s]
        grad += (r - q) * score
    return grad / (alpha * n)


@pytest.mark.parametrize('seed', range(5))
@pytest.mark.parametrize('alpha', [0.1, 0.25, 0.5])
def test_autograd_gradient_equals_eq5_by_hand(seed, alpha):
    rng = np.random.default_rng(seed)
    policy = TabularSoftmaxPolicy(N_STATES, N_ACTIONS)
    with torch.no_grad():
        policy.theta.copy_(torch.as_tensor(rng.normal(size=(N_STATES, N_ACTIONS))))
    batch = random_batch(rng, 20)
    returns = rng.normal(size=20) * 10
    grad, out = surrogate_gradient(policy, batch, returns, alpha)
    expected = eq5_by_hand(policy.theta.detach().numpy(), batch, returns, alpha)
    np.testing.assert_allclose(grad, expected, rtol=1e-10, atol=1e-12)
    assert out.n_tail == int(np.ceil(alpha * 20 - 1e-9))
    assert np.linalg.norm(expected) > 0


def test_flat_lower_tail_gives_exactly_zero_gradient():
    rng = np.random.default_rng(0)
    policy = TabularSoftmaxPolicy(N_STATES, N_ACTIONS)
    batch = random_batch(rng, 50)
    # Like the maze under a random policy: most episodes time out with the same return.
    returns = np.full(50, -100.0)
    returns[:3] = [5.0, -3.0, 2.0]
    grad, out = surrogate_gradient(policy, batch, returns, alpha=0.1)
    assert out.q_alpha == -100.0
    assert out.n_tail == 47 and out.n_contributing == 0
    assert np.linalg.norm(grad) == 0.0


def test_alpha_one_is_reinforce_with_mean_baseline():
    rng = np.random.default_rng(1)
    policy = TabularSoftmaxPolicy(N_STATES, N_ACTIONS)
    batch = random_batch(rng, 12)
    returns = rng.normal(size=12)
    grad, out = surrogate_gradient(policy, batch, returns, alpha=1.0)
    np.testing.assert_allclose(out.coefficients, (returns - returns.mean()) / 12)
    assert out.q_alpha == pytest.approx(returns.mean())
    log_prob_sums = torch.stack([
        policy.log_prob(torch.as_tensor(s), torch.as_tensor(a)).sum() for s, a in batch])
    policy.zero_grad()
    (-(torch.as_tensor(returns - returns.mean()) * log_prob_sums).mean()).backward()
    np.testing.assert_allclose(grad, -policy.theta.grad.numpy(), atol=1e-12)


def test_bad_inputs_name_the_argument():
    lp = torch.zeros(3, requires_grad=True)
    with pytest.raises(CoreInputError, match='alpha'):
        cvar_pg_surrogate([1.0, 2.0, 3.0], lp, 0.0)
    with pytest.raises(CoreInputError, match='returns'):
        cvar_pg_surrogate([], torch.zeros(0), 0.5)
    with pytest.raises(CoreInputError, match='returns'):
        cvar_pg_surrogate([1.0, float('nan'), 3.0], lp, 0.5)
    with pytest.raises(CoreInputError, match='log_prob_sums'):
        cvar_pg_surrogate([1.0, 2.0], lp, 0.5)
    with pytest.raises(CoreInputError, match='log_prob_sums'):
        cvar_pg_surrogate([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], 0.5)
