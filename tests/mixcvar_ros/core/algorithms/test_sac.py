"""SAC's update against a direct computation, its targets, squashed actor and resume."""

import copy
import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from mixcvar_ros.core.errors import CoreInputError, NonFiniteUpdateError
from mixcvar_ros.core.data.ring_buffer import ReplayBatch, ReplayBuffer
from mixcvar_ros.core.runs.runstate import load_state, save_state
from mixcvar_ros.core.algorithms.sac import SAC, SACConfig, SquashedGaussianActor

OBS, ACT = 3, 2
LOW, HIGH = [-1.0, -2.0], [1.0, 3.0]


pytestmark = pytest.mark.usefixtures('one_torch_thread')


def make_batch(n=32, seed=0, terminated=None):
    """Return a fixed random batch of n transitions."""
    g = torch.Generator().manual_seed(seed)
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    return ReplayBatch(
        obs=torch.randn(n, OBS, generator=g),
        actions=low + (high - low) * torch.rand(n, ACT, generator=g),
        rewards=torch.randn(n, generator=g),
        next_obs=torch.randn(n, OBS, generator=g),
        terminated=(torch.rand(n, generator=g) < 0.3).float() if terminated is None
        else torch.full((n,), float(terminated)),
        k=torch.zeros(n))


def make_sac(seed=0, **overrides):
    """Return a small SAC with fixed initial weights."""
    torch.manual_seed(seed)
    config = SACConfig(**{'hidden': (16, 16), 'lr': 1e-3, **overrides})
    return SAC(OBS, ACT, LOW, HIGH, config, seed=seed)


def mlp_forward(linears, x):
    """Return the Linear-ReLU-...-Linear output written out from the layers' weights."""
    for i, layer in enumerate(linears):
        x = F.linear(x, layer.weight, layer.bias)
        if i < len(linears) - 1:
            x = torch.relu(x)
    return x


def direct_sample(actor, obs, generator):
    """Return (action, log-prob) of the squashed Gaussian, from the actor's weights."""
    trunk = [m for m in actor.trunk if isinstance(m, torch.nn.Linear)]
    h = obs
    for layer in trunk:
        h = torch.relu(F.linear(h, layer.weight, layer.bias))
    mean = F.linear(h, actor.mean_head.weight, actor.mean_head.bias)
    raw = torch.tanh(F.linear(h, actor.log_std_head.weight, actor.log_std_head.bias))
    log_std = -5.0 + 3.5 * (raw + 1.0)
    u = mean + log_std.exp() * torch.randn(mean.shape, generator=generator)
    scale = (torch.tensor(HIGH) - torch.tensor(LOW)) / 2
    bias = (torch.tensor(HIGH) + torch.tensor(LOW)) / 2
    log_prob = torch.distributions.Normal(mean, log_std.exp()).log_prob(u)
    log_prob = (log_prob - torch.log(scale * (1 - torch.tanh(u) ** 2) + 1e-6)).sum(-1)
    return torch.tanh(u) * scale + bias, log_prob


def q_forward(q_net, obs, actions):
    """Return Q(s, a) written out from the Q net's weights."""
    linears = [m for m in q_net.net if isinstance(m, torch.nn.Linear)]
    return mlp_forward(linears, torch.cat([obs, actions], -1)).squeeze(-1)


def test_update_reports_the_losses_of_a_direct_computation():
    sac = make_sac(policy_frequency=1)
    batch = make_batch()
    cfg = sac.config
    actor, q1, q2 = (copy.deepcopy(m) for m in (sac.actor, sac.q1, sac.q2))
    q1_t, q2_t = copy.deepcopy(sac.q1_target), copy.deepcopy(sac.q2_target)
    log_alpha = sac.temperature.log_alpha.detach().clone().requires_grad_(True)
    g = torch.Generator()
    g.set_state(sac.generator.get_state())
    stats = sac.update(batch)

    # Q step: soft target from the target nets, both Q nets regressed on it.
    alpha = log_alpha.detach().exp()
    with torch.no_grad():
        next_a, next_logp = direct_sample(actor, batch.next_obs, g)
        soft = torch.min(q_forward(q1_t, batch.next_obs, next_a),
                         q_forward(q2_t, batch.next_obs, next_a)) - alpha * next_logp
        y = batch.rewards + cfg.gamma * (1 - batch.terminated) * soft
    q_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=cfg.lr)
    q1_sa, q2_sa = q_forward(q1, batch.obs, batch.actions), q_forward(q2, batch.obs, batch.actions)
    q_loss = ((q1_sa - y) ** 2).mean() + ((q2_sa - y) ** 2).mean()
    q_opt.zero_grad()
    q_loss.backward()
    q_opt.step()
    assert stats['q_loss'] == pytest.approx(q_loss.item(), rel=1e-5)
    assert stats['q_mean'] == pytest.approx(((q1_sa + q2_sa) / 2).mean().item(), rel=1e-5)
    assert stats['entropy'] == pytest.approx(-next_logp.mean().item(), rel=1e-5)

    # Actor step against the Q nets just updated.
    actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    pi, logp = direct_sample(actor, batch.obs, g)
    actor_loss = (alpha * logp - torch.min(q_forward(q1, batch.obs, pi),
                                           q_forward(q2, batch.obs, pi))).mean()
    actor_opt.zero_grad()
    actor_loss.backward()
    actor_opt.step()
    assert stats['actor_loss'] == pytest.approx(actor_loss.item(), rel=1e-4)

    # Temperature step on fresh actions of the updated actor.
    with torch.no_grad():
        _, logp = direct_sample(actor, batch.obs, g)
    alpha_loss = (-log_alpha.exp() * (logp + sac.target_entropy)).mean()
    alpha_opt = torch.optim.Adam([log_alpha], lr=cfg.lr)
    alpha_loss.backward()
    alpha_opt.step()
    assert stats['alpha_loss'] == pytest.approx(alpha_loss.item(), rel=1e-4)
    assert stats['alpha'] == pytest.approx(log_alpha.exp().item(), rel=1e-6)
    assert stats['alpha'] != pytest.approx(1.0, abs=1e-5)   # alpha did move

    # The fused Adam steps land on the same weights as torch's default Adam.
    for mine, theirs in ((sac.actor, actor), (sac.q1, q1), (sac.q2, q2)):
        for p, r in zip(mine.parameters(), theirs.parameters()):
            assert torch.allclose(p, r, atol=1e-6)


def test_delayed_actor_steps_are_compensated():
    sac = make_sac(policy_frequency=2)
    batch = make_batch()
    first, second, third = (sac.update(batch) for _ in range(3))
    assert math.isfinite(first['actor_loss']) and math.isfinite(first['alpha_loss'])
    assert math.isnan(second['actor_loss']) and math.isnan(second['alpha_loss'])
    assert math.isfinite(third['actor_loss'])
    assert sac.updates == 3
    # Two actor steps on update 0 and two on update 2: Adam counted four.
    step = sac.actor_optimizer.state_dict()['state'][0]['step']
    assert float(step) == 4.0
    assert float(sac.q_optimizer.state_dict()['state'][0]['step']) == 3.0


def test_fixed_temperature_is_not_learnt():
    sac = make_sac(autotune=False, alpha=0.05, policy_frequency=1)
    stats = sac.update(make_batch())
    assert stats['alpha'] == pytest.approx(0.05)
    assert math.isnan(stats['alpha_loss'])
    assert float(sac.temperature.log_alpha.detach()) == 0.0


def test_targets_move_by_exactly_tau_toward_the_online_nets():
    sac = make_sac(tau=0.1, target_frequency=2)
    batch = make_batch()
    before = [p.clone() for p in sac.q1_target.parameters()]
    before += [p.clone() for p in sac.q2_target.parameters()]
    sac.update(batch)
    online = [*sac.q1.parameters(), *sac.q2.parameters()]
    after = [*sac.q1_target.parameters(), *sac.q2_target.parameters()]
    for old, new, net in zip(before, after, online):
        assert torch.allclose(new, old + 0.1 * (net - old), atol=1e-7)
        assert not torch.equal(new, old)
    held = [p.clone() for p in after]
    sac.update(batch)   # update 1: target_frequency 2 skips the Polyak step
    assert all(torch.equal(p, h) for p, h in zip(after, held))
    assert not all(p.requires_grad for p in after)


def test_termination_stops_bootstrapping_and_truncation_does_not():
    sac = make_sac()
    terminal = make_batch(terminated=1.0)
    target, _ = sac.td_target(terminal)
    assert torch.equal(target, terminal.rewards)
    # terminated = 0 (truncated or running): r + gamma * soft value of s'.
    running = make_batch(terminated=0.0)
    g = torch.Generator()
    g.set_state(sac.generator.get_state())
    target, _ = sac.td_target(running)
    with torch.no_grad():
        a, logp = direct_sample(sac.actor, running.next_obs, g)
        soft = torch.min(q_forward(sac.q1_target, running.next_obs, a),
                         q_forward(sac.q2_target, running.next_obs, a)) - logp
    assert torch.allclose(target, running.rewards + 0.99 * soft, atol=1e-5)
    assert (target - running.rewards).abs().min() > 1e-4


def test_log_prob_matches_a_numerical_change_of_variables():
    torch.manual_seed(1)
    actor = SquashedGaussianActor(OBS, ACT, (16, 16), LOW, HIGH).double()
    obs = torch.randn(500, OBS, dtype=torch.float64)
    g = torch.Generator().manual_seed(2)
    actions, log_prob, mean_action = actor.sample(obs, g)
    mean, log_std = actor(obs)
    low, high = torch.tensor(LOW, dtype=torch.float64), torch.tensor(HIGH, dtype=torch.float64)
    scale, bias = (high - low) / 2, (high + low) / 2
    u = torch.atanh((actions - bias) / scale)

    def squash(x):
        return torch.tanh(x) * scale + bias

    h = 1e-5
    jacobian = (squash(u + h) - squash(u - h)) / (2 * h)   # diagonal: per dimension
    expected = (torch.distributions.Normal(mean, log_std.exp()).log_prob(u)
                - torch.log(jacobian)).sum(-1)
    # Only CleanRL's 1e-6 inside the log separates the two (|log(x + 1e-6) - log x| < 1e-4).
    assert torch.allclose(log_prob, expected, atol=1e-4)
    assert torch.allclose(mean_action, squash(mean))


def test_actions_lie_inside_the_box_even_when_saturated():
    torch.manual_seed(0)
    actor = SquashedGaussianActor(OBS, ACT, (16, 16), LOW, HIGH)
    with torch.no_grad():
        actor.mean_head.bias.copy_(torch.tensor([30.0, -30.0]))
        actor.log_std_head.bias.fill_(5.0)
    obs = torch.randn(5000, OBS)
    g = torch.Generator().manual_seed(0)
    for actions in (actor.act(obs, False, g), actor.act(obs, True, None),
                    actor.sample(obs, g)[0]):
        assert actions.shape == (5000, ACT)
        assert torch.all(actions >= torch.tensor(LOW)) and torch.all(actions <= torch.tensor(HIGH))
    corner = torch.tensor([HIGH[0], LOW[1]]).expand(5000, 2)
    assert torch.allclose(actor.act(obs, True, None), corner)
    assert torch.isfinite(actor.sample(obs, g)[1]).all()
    # A given generator state gives the same actions.
    a = actor.act(obs, False, torch.Generator().manual_seed(5))
    b = actor.act(obs, False, torch.Generator().manual_seed(5))
    assert torch.equal(a, b)


def test_one_step_bandit_mean_action_approaches_the_best_action():
    torch.manual_seed(0)
    sac = SAC(1, 1, [-1.0], [1.0], SACConfig(hidden=(32, 32), lr=3e-3, policy_frequency=1,
                                             batch_size=128), seed=0)
    buffer = ReplayBuffer(2048, 1, 1, seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (2048, 1))
    buffer.add(np.ones((2048, 1)), actions, -(actions[:, 0] - 0.5) ** 2, np.ones((2048, 1)),
               np.ones(2048))
    obs = torch.ones(1, 1)
    start = float(sac.actor.act(obs, True, None))
    for _ in range(400):
        sac.update(buffer.sample(128))
    end = float(sac.actor.act(obs, True, None))
    assert abs(start - 0.5) > 0.3
    assert abs(end - 0.5) < 0.1


def test_state_and_load_state_give_identical_following_updates(tmp_path):
    original = make_sac(seed=0)
    batches = [make_batch(seed=s) for s in range(6)]
    for batch in batches[:3]:
        original.update(batch)
    path = save_state(tmp_path / 'sac.safetensors', 'sac', original.state())
    resumed = make_sac(seed=5)
    resumed.load_state(load_state(path, 'sac'))
    assert resumed.updates == 3
    for batch in batches[3:]:
        a, b = original.update(batch), resumed.update(batch)
        assert a.keys() == b.keys()
        for key in a:
            assert a[key] == b[key] or (math.isnan(a[key]) and math.isnan(b[key])), key
    for name, module in original.modules().items():
        other = resumed.modules()[name]
        for p, q in zip(module.state_dict().values(), other.state_dict().values()):
            assert torch.equal(p, q), name


def test_non_finite_loss_raises_before_any_step():
    sac = make_sac()
    batch = make_batch()
    bad = batch._replace(rewards=torch.full_like(batch.rewards, float('nan')))
    before = [p.clone() for p in sac.q1.parameters()]
    with pytest.raises(NonFiniteUpdateError, match='q_loss'):
        sac.update(bad)
    assert all(torch.equal(p, q) for p, q in zip(before, sac.q1.parameters()))
    assert sac.updates == 0


def test_learning_rate_and_config_validation():
    sac = make_sac()
    sac.set_learning_rate(1e-4)
    for opt in (sac.q_optimizer, sac.actor_optimizer, sac.alpha_optimizer):
        assert opt.param_groups[0]['lr'] == 1e-4
        assert opt.param_groups[0]['fused']
    with pytest.raises(CoreInputError, match='lr'):
        sac.set_learning_rate(0.0)
    for field, value in (('gamma', 0.0), ('tau', 1.5), ('lr', -1.0), ('hidden', ()),
                         ('batch_size', 0), ('policy_frequency', 0), ('target_frequency', 1.5),
                         ('autotune', 1), ('alpha', float('nan'))):
        with pytest.raises(CoreInputError, match=field):
            SACConfig(**{field: value})
    assert set(sac.modules()) == {'actor', 'q1', 'q2', 'q1_target', 'q2_target', 'temperature'}
    assert sac.actor.architecture() == {
        'class': 'SquashedGaussianActor', 'obs_dim': OBS, 'act_dim': ACT, 'hidden': [16, 16],
        'action_low': LOW, 'action_high': HIGH}
