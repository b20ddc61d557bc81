"""IQL recovers the better action from small hand-made offline datasets."""

import numpy as np
import pytest
import torch

from mixcvar_ros.core.data.episodes import Episode, episode_transitions
from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.algorithms.iql import IQL, IQLConfig, TransitionBatch, expectile_loss


def sampler(arrays, discrete, seed=0):
    """Return sample(k): k transitions drawn uniformly with replacement."""
    full = TransitionBatch.from_arrays(arrays, discrete)
    gen = torch.Generator().manual_seed(seed)
    n = len(full.rewards)

    def sample(k):
        idx = torch.randint(0, n, (k,), generator=gen)
        return TransitionBatch(*[t[idx] for t in full])
    return sample


def test_expectile_at_one_half_is_half_the_mse():
    u = torch.randn(1000, generator=torch.Generator().manual_seed(0))
    assert float(expectile_loss(u, 0.5)) == pytest.approx(0.5 * float(u.pow(2).mean()))
    # eta > 0.5 weighs positive residuals more.
    assert float(expectile_loss(torch.tensor([1.0]), 0.9)) == pytest.approx(0.9)
    assert float(expectile_loss(torch.tensor([-1.0]), 0.9)) == pytest.approx(0.1)


def test_discrete_chain_recovers_the_better_actions_and_masks_terminals():
    # s0 --a0--> terminal, r = 0.5;  s0 --a1--> s1, r = 0
    # s1 --a0--> terminal, r = 1.0;  s1 --a1--> terminal, r = 0
    # The behaviour data are uniform, so the best path (a1 then a0, value 0.99) must be
    # found by bootstrapping through V(s1) while terminal transitions do not bootstrap.
    s0, s1, end = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
    rows = [(s0, 0, 0.5, end, 1), (s0, 1, 0.0, s1, 0), (s1, 0, 1.0, end, 1), (s1, 1, 0.0, end, 1)]
    keys = ('obs', 'actions', 'rewards', 'next_obs', 'terminals')
    arrays = {key: np.array([row[i] for row in rows] * 50) for i, key in enumerate(keys)}
    torch.manual_seed(0)
    # AWR gives pi ~ behaviour * exp(beta A): with A(s0, a1) - A(s0, a0) ~ 0.4, beta = 10
    # makes the better action ~98% likely.
    iql = IQL(3, IQLConfig(gamma=0.99, expectile=0.9, beta=10.0, lr=3e-3, hidden=(32, 32),
                           batch_size=64), n_actions=2)
    stats = iql.train(sampler(arrays, discrete=True), num_transitions=64 * 1500)
    assert stats.steps == 1500
    with torch.no_grad():
        probs = iql.actor.log_probs(torch.tensor([s0, s1])).exp()
        q_term = float(torch.min(*[q(torch.tensor([s0]), torch.tensor([0]))
                                   for q in iql.q_nets]))
        v_s1 = float(iql.value(torch.tensor([s1])))
    assert probs[0, 1] > 0.9 and probs[1, 0] > 0.9
    assert q_term == pytest.approx(0.5, abs=0.05)      # r only: no bootstrap at a terminal
    assert v_s1 == pytest.approx(0.9, abs=0.12)        # upper expectile of {1, 0} at eta 0.9


def test_continuous_bandit_moves_the_actor_mean_to_the_best_action():
    rng = np.random.default_rng(0)
    n = 4000
    actions = rng.uniform(-1, 1, size=(n, 1))
    arrays = {'obs': np.zeros((n, 2)), 'actions': actions,
              'rewards': -4.0 * (actions[:, 0] - 0.5) ** 2, 'next_obs': np.zeros((n, 2)),
              'terminals': np.ones(n)}
    torch.manual_seed(0)
    iql = IQL(2, IQLConfig(beta=10.0, lr=3e-3, hidden=(32, 32), batch_size=256), act_dim=1)
    iql.train(sampler(arrays, discrete=False), num_transitions=256 * 800)
    with torch.no_grad():
        mean = float(iql.actor.mean(torch.zeros(1, 2)))
    assert mean == pytest.approx(0.5, abs=0.1)


def test_steps_per_update_follows_the_docstring_reading():
    assert IQLConfig(transitions_per_update=200_000, batch_size=256).steps_per_update == 782


@pytest.mark.parametrize('field, value', [('expectile', 1.0), ('beta', 0.0), ('lr', -1.0),
                                          ('gamma', 1.5), ('batch_size', 0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(CoreInputError, match=field):
        IQLConfig(**{field: value})


def test_only_a_terminal_state_stops_the_bootstrap_not_the_horizon():
    # LunarLander's hovering policies end at the 500-step horizon: their last transition must
    # bootstrap V(s') in IQL's target (Eq. 6), a crash's or a landing's must not.
    obs = np.arange(12.0).reshape(3, 4)
    for terminated in (True, False):
        episode = Episode(obs, np.zeros(3, dtype=np.int64), np.ones(3), np.full(4, 9.0),
                          terminated)
        got = episode_transitions(episode)
        assert got['terminals'].tolist() == [False, False, terminated]
        assert got['next_obs'][-1].tolist() == [9.0] * 4
    # A transition with terminals 0 bootstraps in Eq. 6: the chain test above checks it.
