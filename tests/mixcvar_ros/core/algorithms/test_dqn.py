"""DQN for the pre-trained pi_neutral: Q values, softmax(Q/T) as the actor, state, refusals."""

import numpy as np
import pytest
import torch

from mixcvar_ros.core.algorithms.dqn import DQN, DQNConfig
from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.algorithms.iql import TransitionBatch

pytestmark = pytest.mark.usefixtures('one_torch_thread')


def sampler(arrays, seed=0):
    rng = np.random.default_rng(seed)

    def sample(k):
        rows = rng.integers(0, len(arrays['obs']), k)
        return TransitionBatch.from_arrays({key: v[rows] for key, v in arrays.items()}, True)
    return sample


@pytest.mark.parametrize('target', ['max', 'double'])
def test_the_chain_gets_its_q_values_by_max_backups_and_no_bootstrap_at_a_terminal(target):
    # s0 --a0--> terminal, r = 0.5;  s0 --a1--> s1, r = 0;  s1 --a0--> terminal, r = 1;
    # s1 --a1--> terminal, r = 0. DQN's max backup: Q(s0, a1) = gamma * max Q(s1, .) = 0.9;
    # double Q's backup converges to the same values.
    s0, s1, end = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
    rows = [(s0, 0, 0.5, end, 1), (s0, 1, 0.0, s1, 0), (s1, 0, 1.0, end, 1), (s1, 1, 0.0, end, 1)]
    keys = ('obs', 'actions', 'rewards', 'next_obs', 'terminals')
    arrays = {key: np.array([row[i] for row in rows] * 50) for i, key in enumerate(keys)}
    torch.manual_seed(0)
    dqn = DQN(3, 2, DQNConfig(gamma=0.9, temperature=0.05, lr=3e-3, hidden=(32, 32),
                              batch_size=64, tau=0.05, target=target))
    stats = dqn.train(sampler(arrays), num_transitions=64 * 1500)
    assert stats.steps == 1500 and dqn.gradient_steps == 1500
    with torch.no_grad():
        q = dqn.q_net.net(torch.tensor([s0, s1]))
        probs = dqn.actor.log_probs(torch.tensor([s0, s1])).exp()
    assert q.flatten().tolist() == pytest.approx([0.5, 0.9, 1.0, 0.0], abs=0.05)
    assert probs[0, 1] > 0.9 and probs[1, 0] > 0.99       # T = 0.05: near greedy


def test_double_q_values_the_online_argmax_with_the_target_network():
    rng = np.random.default_rng(3)
    batch = TransitionBatch.from_arrays({
        'obs': rng.normal(size=(64, 4)), 'actions': rng.integers(0, 3, 64),
        'rewards': rng.normal(size=64), 'next_obs': rng.normal(size=(64, 4)),
        'terminals': rng.random(64) < 0.2}, True)
    losses = {}
    for target in ('max', 'double'):
        torch.manual_seed(2)
        dqn = DQN(4, 3, DQNConfig(gamma=0.9, hidden=(8,), target=target))
        with torch.no_grad():
            for p in dqn.q_target.parameters():
                p.add_(torch.randn_like(p))           # a target network unlike the online one
            online, later = dqn.q_net.net(batch.next_obs), dqn.q_target.net(batch.next_obs)
            picked = (later.gather(-1, online.argmax(-1, keepdim=True)).squeeze(-1)
                      if target == 'double' else later.max(-1).values)
            expected = torch.nn.functional.smooth_l1_loss(
                dqn.q_net(batch.obs, batch.actions),
                batch.rewards + 0.9 * (1.0 - batch.terminals) * picked)
        losses[target] = dqn.gradient_step(batch)['q_loss']
        assert losses[target] == pytest.approx(float(expected), rel=1e-6)
    assert losses['double'] != pytest.approx(losses['max'], rel=1e-3)    # they differ here


@pytest.mark.parametrize('temperature', [0.3, 1.0, 4.0])
def test_the_actor_is_softmax_of_q_over_the_temperature(temperature):
    torch.manual_seed(1)
    dqn = DQN(8, 4, DQNConfig(temperature=temperature, hidden=(16, 16), activation='tanh'))
    obs = torch.randn(50, 8)
    with torch.no_grad():
        expected = torch.log_softmax(dqn.q_net.net(obs) / temperature, dim=-1)
        got = dqn.actor.log_probs(obs)
    assert torch.allclose(got, expected, atol=1e-5)
    assert dqn.actor.architecture() == {'class': 'CategoricalActor', 'obs_dim': 8,
                                        'n_actions': 4, 'hidden': [16, 16],
                                        'activation': 'tanh'}


def test_a_state_continues_exactly():
    arrays = {'obs': np.random.default_rng(0).normal(size=(300, 4)),
              'actions': np.arange(300) % 3, 'rewards': np.linspace(-1, 1, 300),
              'next_obs': np.random.default_rng(1).normal(size=(300, 4)),
              'terminals': np.arange(300) % 7 == 0}
    cfg = dict(hidden=(16,), batch_size=32, transitions_per_update=320)
    torch.manual_seed(0)
    a = DQN(4, 3, DQNConfig(**cfg))
    a.train(sampler(arrays, 0))
    b = DQN(4, 3, DQNConfig(**cfg, lr=1.0))
    b.load_state(a.state())
    assert b.config.lr == a.config.lr
    a.train(sampler(arrays, 5))
    b.train(sampler(arrays, 5))
    assert all(torch.equal(x, y) for x, y in zip(a.q_net.parameters(), b.q_net.parameters()))
    assert all(torch.equal(x, y) for x, y in zip(a.q_target.parameters(),
                                                 b.q_target.parameters()))


@pytest.mark.parametrize('field, value', [('gamma', 0.0), ('tau', 1.5), ('temperature', 0.0),
                                          ('lr', -1.0), ('batch_size', 0),
                                          ('max_grad_norm', 0.0), ('target', 'triple')])
def test_bad_settings_are_refused_by_name(field, value):
    with pytest.raises(CoreInputError, match=field):
        DQNConfig(**{field: value})
