"""DRL-mkv and DRL-lim: k recursion, exploration, targets, risky bandits and resuming."""

import math

import numpy as np
import pytest
import torch

from mixcvar_ros.core.runs.checkpoint import load_into, to_bytes
from mixcvar_ros.core.algorithms.drl import DRLAgent, DRLConfig
from mixcvar_ros.core.errors import CoreInputError, NonFiniteUpdateError
from mixcvar_ros.core.algorithms.quantile import cvar_from_quantiles, quantile_levels, w_value
from mixcvar_ros.core.data.ring_buffer import ReplayBatch


pytestmark = pytest.mark.usefixtures('one_torch_thread')


def naive_loss(pred, target, taus):
    """Return the pairwise quantile Huber loss (kappa 1) written out, for direct checks."""
    u = target.unsqueeze(-2) - pred.unsqueeze(-1)
    huber = torch.where(u.abs() <= 1.0, 0.5 * u ** 2, u.abs() - 0.5)
    return ((taus.view(-1, 1) - (u < 0).float()).abs() * huber).mean()


def train(agent, data, steps, batch=128, seed=1):
    """Apply `steps` updates on minibatches drawn uniformly from a fixed replay."""
    g = torch.Generator().manual_seed(seed)
    n = len(data.rewards)
    for _ in range(steps):
        idx = torch.randint(0, n, (batch,), generator=g)
        agent.update(ReplayBatch(*[column[idx] for column in data]))


def risky_bandit(n=4000, seed=0):
    """One-step episodes, constant obs: arm 0 pays 0; arm 1 pays +2, or -20 with prob 0.05.

    Arm 1's mean is 0.9 > 0 but its 0.1-CVaR is (-20 + 2) / 2 = -9 (half the tail crashes).
    """
    g = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, 2, (n,), generator=g)
    crash = torch.rand(n, generator=g) < 0.05
    rewards = torch.where(actions == 1, torch.where(crash, -20.0, 2.0), 0.0)
    obs = torch.ones(n, 1)
    return ReplayBatch(obs, actions, rewards, obs.clone(), torch.ones(n), torch.zeros(n))


def random_batch(n, obs_dim, actions, seed=0, terminated=None):
    """Return a batch of random transitions with the given actions."""
    g = torch.Generator().manual_seed(seed)
    done = (torch.rand(n, generator=g) < 0.5).float() if terminated is None else terminated
    return ReplayBatch(torch.randn(n, obs_dim, generator=g), actions,
                       torch.randn(n, generator=g) * 2, torch.randn(n, obs_dim, generator=g),
                       done, torch.randn(n, generator=g) * 3)


def perturb(module, seed=0):
    """Move every parameter of a (target) module by noise, so it differs from the online net."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))


def test_k_recursion_over_a_few_steps():
    gamma, k = 0.9, 10.0
    ks = [k]
    for r in (1.0, 2.0, -3.0):
        ks.append(DRLAgent.next_k(ks[-1], r, gamma))
    # (10 - 1)/.9 = 10;  (10 - 2)/.9 = 8.888...;  (8.888... + 3)/.9 = 13.209...
    assert ks[1:] == pytest.approx([10.0, 8.0 / 0.9, (8.0 / 0.9 + 3.0) / 0.9])
    # Unrolled: k_T = (k_0 - sum_t gamma^t r_t) / gamma^T, the return still "owed" to k_0.
    assert ks[3] == pytest.approx((10.0 - (1.0 + 0.9 * 2.0 - 0.81 * 3.0)) / 0.9 ** 3)
    as_numpy = DRLAgent.next_k(np.array([10.0, 0.0]), np.array([1.0, 1.0]), gamma)
    as_torch = DRLAgent.next_k(torch.tensor([10.0, 0.0]), torch.tensor([1.0, 1.0]), gamma)
    assert as_numpy.tolist() == pytest.approx([10.0, -1.0 / 0.9])
    assert as_torch.tolist() == pytest.approx([10.0, -1.0 / 0.9])


def test_epsilon_schedule_and_epsilon_greedy_acting():
    agent = DRLAgent(2, DRLConfig(eps_start=1.0, eps_end=0.05, eps_steps=100, hidden=(8,),
                                  n_quantiles=5), n_actions=3)
    assert [agent.epsilon(t) for t in (0, 50, 100, 10_000)] == pytest.approx(
        [1.0, 0.525, 0.05, 0.05])
    obs = torch.zeros(3000, 2)   # one state: the greedy action is the same for every row
    greedy = agent.act(obs, None, 0, True, None)
    assert len(set(greedy.tolist())) == 1 and greedy.dtype == torch.long
    explored = agent.act(obs, None, 0, False, torch.Generator().manual_seed(0))
    counts = torch.bincount(explored, minlength=3).float() / 3000
    assert counts.tolist() == pytest.approx([1 / 3] * 3, abs=0.04)   # epsilon 1: uniform
    again = agent.act(obs, None, 0, False, torch.Generator().manual_seed(0))
    assert torch.equal(explored, again)                               # reproducible
    late = agent.act(obs, None, 10_000, False, torch.Generator().manual_seed(0))
    assert (late != greedy).float().mean().item() == pytest.approx(0.05 * 2 / 3, abs=0.02)
    flat = DRLAgent(2, DRLConfig(eps_steps=0, eps_end=0.2, hidden=(8,), n_quantiles=5),
                    n_actions=3)
    assert flat.epsilon(0) == 0.2


@pytest.mark.parametrize('field, value', [
    ('variant', 'cvar'), ('alpha', 0.0), ('gamma', 1.5), ('lr', 0.0), ('actor_lr', -1.0),
    ('hidden', ()), ('n_quantiles', 0), ('batch_size', 0), ('target_every', 0), ('tau', 0.0),
    ('eps_start', 1.5), ('eps_end', -0.1), ('eps_steps', -1), ('k0_mode', 'mean'),
    ('actor_gradient', 'sac'), ('explore_std', -0.1), ('k_scale', 0.0),
])
def test_config_names_the_wrong_field(field, value):
    with pytest.raises(CoreInputError, match=field):
        DRLConfig(**{field: value})


def test_agent_needs_exactly_one_action_kind():
    with pytest.raises(CoreInputError, match='exactly one'):
        DRLAgent(2, DRLConfig())
    with pytest.raises(CoreInputError, match='exactly one'):
        DRLAgent(2, DRLConfig(), n_actions=2, act_dim=1)
    with pytest.raises(CoreInputError, match='k'):
        DRLAgent(2, DRLConfig(variant='lim', hidden=(8,)), n_actions=2).act(
            torch.zeros(1, 2), None, 0, True, None)


def bandit_agent(variant, alpha):
    """Return an agent trained on the risky bandit's fixed replay."""
    torch.manual_seed(0)
    agent = DRLAgent(1, DRLConfig(variant=variant, alpha=alpha, lr=3e-3, hidden=(32,),
                                  n_quantiles=40), n_actions=2)
    train(agent, risky_bandit(), 500)
    return agent


def test_mkv_prefers_the_safe_arm_and_a_risk_neutral_critic_the_risky_one():
    averse, neutral = bandit_agent('mkv', 0.1), bandit_agent('mkv', 1.0)
    s0 = torch.ones(1, 1)
    with torch.no_grad():
        z = averse.acting.critic(s0)[0]   # (2 arms, 40 sorted quantiles)
    # Truth: CVaR_0.1 = (0, -9) and mean = (0, 0.9); the 0.05 tail is 2 of 40 quantiles.
    cvar, mean = cvar_from_quantiles(z, 0.1), z.mean(-1)
    assert abs(cvar[0].item()) < 0.1 and cvar[1].item() < -3.0
    assert abs(mean[0].item()) < 0.1 and 0.5 < mean[1].item() < 1.3
    assert averse.act(s0, None, 10 ** 9, True, None).item() == 0
    assert neutral.act(s0, None, 10 ** 9, True, None).item() == 1


@pytest.fixture(scope='module')
def lim_bandit_state():
    """Return the state of a DRL-lim agent trained on the risky bandit (k0_mode is free)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    state = bandit_agent('lim', 0.1).state()
    torch.set_num_threads(before)
    return state


@pytest.mark.parametrize('k0_mode', ['var', 'cvar'])
def test_lim_with_its_k0_rule_picks_the_safe_arm(k0_mode, lim_bandit_state):
    # a0 = argmax CVaR = arm 0, whose return is 0 surely, so VaR = CVaR = k0 = 0. Then
    # W(k=0) is 0 for arm 0 but -mean((0 - Z)^+) ~ -2 * 20 / 40 = -1 for arm 1.
    agent = DRLAgent(1, DRLConfig(variant='lim', alpha=0.1, hidden=(32,), n_quantiles=40,
                                  k0_mode=k0_mode), n_actions=2)
    agent.load_state(lim_bandit_state)
    s0 = torch.ones(1, 1)
    k0 = agent.initial_k(s0)
    assert k0.shape == (1,) and abs(k0.item()) < 0.1
    with torch.no_grad():
        w = w_value(agent.acting.critic(s0)[0], k0)
    assert w[0].item() > -0.05 and w[1].item() < -0.4
    assert agent.act(s0, k0, 10 ** 9, True, None).item() == 0


@pytest.mark.parametrize('variant', ['mkv', 'lim'])
def test_discrete_target_uses_the_target_net_and_stops_at_termination(variant):
    torch.manual_seed(0)
    cfg = DRLConfig(variant=variant, alpha=0.25, gamma=0.9, hidden=(16,), n_quantiles=8)
    agent = DRLAgent(3, cfg, n_actions=3)
    perturb(agent.target)
    done = torch.tensor([0.0, 1.0, 0.0, 1.0, 0.0, 0.0])
    batch = random_batch(6, 3, torch.tensor([0, 1, 2, 2, 1, 0]), terminated=done)
    taus = quantile_levels(8)
    rows = torch.arange(6)

    def expected(net, mask, k_next):
        with torch.no_grad():
            theta = net(batch.next_obs)                                # (6, 3, 8), sorted
            score = (cvar_from_quantiles(theta, 0.25) if variant == 'mkv'
                     else w_value(theta, k_next.unsqueeze(-1)))
            z_next = theta[rows, score.argmax(-1)]
            target = batch.rewards[:, None] + 0.9 * mask[:, None] * z_next
            pred = agent.acting.critic(batch.obs)[rows, batch.actions]
        return naive_loss(pred, target, taus).item()

    k_next = (batch.k - batch.rewards) / 0.9
    right = expected(agent.target.critic, 1.0 - done, k_next)
    wrong_net = expected(agent.acting.critic, 1.0 - done, k_next)
    no_mask = expected(agent.target.critic, torch.ones(6), k_next)
    stats = agent.update(batch)
    assert stats['critic_loss'] == pytest.approx(right, rel=1e-5)
    assert abs(right - wrong_net) > 1e-3 and abs(right - no_mask) > 1e-3
    assert math.isnan(stats['actor_loss']) and stats['epsilon'] == 1.0


def test_continuous_lim_target_uses_the_target_actor_at_the_next_k():
    torch.manual_seed(0)
    cfg = DRLConfig(variant='lim', actor_gradient='dpg', gamma=0.9, hidden=(16,),
                    n_quantiles=8, k_scale=0.5)
    agent = DRLAgent(3, cfg, act_dim=2, action_low=[-2.0, 0.0], action_high=[2.0, 1.0])
    perturb(agent.target)
    done = torch.tensor([0.0, 1.0, 0.0, 0.0])
    batch = random_batch(4, 3, torch.rand(4, 2), terminated=done)
    k_next = (batch.k - batch.rewards) / 0.9
    with torch.no_grad():
        actor, critic = agent.target.actor, agent.target.critic
        a_next = actor.mean(torch.cat([batch.next_obs, 0.5 * k_next[:, None]], dim=-1))
        z_next = critic(batch.next_obs, a_next)
        target = batch.rewards[:, None] + 0.9 * (1 - done)[:, None] * z_next
        pred = agent.acting.critic(batch.obs, batch.actions)
    stats = agent.update(batch)
    assert stats['critic_loss'] == pytest.approx(naive_loss(pred, target, quantile_levels(8))
                                                 .item(), rel=1e-5)
    assert math.isfinite(stats['actor_loss']) and math.isnan(stats['epsilon'])


def continuous_bandit(n=4000, seed=0):
    """One step, a in [-1, 1], r = a/2 + (a + 1) eps, eps ~ N(0, 1).

    The mean a/2 is best at a = 1; CVaR_0.2 ~ a/2 - 1.4 (a + 1) is best at a = -1.
    """
    g = torch.Generator().manual_seed(seed)
    actions = torch.rand(n, 1, generator=g) * 2 - 1
    rewards = 0.5 * actions[:, 0] + (actions[:, 0] + 1) * torch.randn(n, generator=g)
    obs = torch.ones(n, 1)
    return ReplayBatch(obs, actions, rewards, obs.clone(), torch.ones(n), torch.zeros(n))


@pytest.mark.parametrize('actor_gradient', ['dpg', 'likelihood'])
def test_continuous_mkv_moves_toward_the_better_cvar_region(actor_gradient):
    data, s0 = continuous_bandit(), torch.ones(1, 1)
    means = {}
    for alpha in (0.2, 1.0):
        torch.manual_seed(0)
        agent = DRLAgent(1, DRLConfig(alpha=alpha, lr=3e-3, actor_lr=1e-3, hidden=(32, 32),
                                      n_quantiles=20, actor_gradient=actor_gradient),
                         act_dim=1)
        start = agent.act(s0, None, 0, True, None).item()
        train(agent, data, 250)
        means[alpha] = agent.act(s0, None, 0, True, None).item()
        assert abs(start) < 0.5
    assert means[0.2] < -0.5 < 0.5 < means[1.0]


def same_stats(a, b):
    """Return whether two lists of update() dicts are equal, nan matching nan."""
    return [{k: ('nan' if math.isnan(v) else v) for k, v in row.items()} for row in a] == [
        {k: ('nan' if math.isnan(v) else v) for k, v in row.items()} for row in b]


def make_agents(discrete):
    """Return two agents of one architecture but different initial weights."""
    cfg = dict(variant='lim', hidden=(16,), n_quantiles=8, lr=1e-3)
    kw = dict(n_actions=3) if discrete else dict(act_dim=1, action_low=[-3.0],
                                                 action_high=[3.0])
    torch.manual_seed(0)
    first = DRLAgent(2, DRLConfig(**cfg), **kw)
    torch.manual_seed(1)
    second = DRLAgent(2, DRLConfig(**cfg), **kw)
    return first, second


@pytest.mark.parametrize('discrete', [True, False])
def test_state_and_load_state_continue_identically(discrete):
    first, second = make_agents(discrete)
    batches = [random_batch(32, 2, torch.randint(0, 3, (32,)) if discrete
                            else torch.rand(32, 1) * 6 - 3, seed=i) for i in range(6)]
    for batch in batches[:3]:
        first.update(batch)
    state = first.state()
    expected = [first.update(batch) for batch in batches[3:]]
    second.load_state(state)
    got = [second.update(batch) for batch in batches[3:]]
    assert same_stats(got, expected)   # the likelihood actor's samples continue too
    for name, module in first.modules().items():
        for a, b in zip(module.state_dict().values(), second.modules()[name].state_dict()
                        .values()):
            assert torch.equal(a, b), name
    assert first.updates == second.updates == 6
    # state() is a copy: the updates after it did not change it.
    third = make_agents(discrete)[1]
    third.load_state(state)
    assert same_stats([third.update(batch) for batch in batches[3:]], expected)


def test_non_finite_loss_raises_and_leaves_the_parameters():
    torch.manual_seed(0)
    agent = DRLAgent(2, DRLConfig(hidden=(8,), n_quantiles=4, actor_gradient='dpg'), act_dim=1)
    before = {k: v.clone() for k, v in agent.acting.state_dict().items()}
    batch = random_batch(8, 2, torch.zeros(8, 1))
    rewards = batch.rewards.clone()
    rewards[3] = math.nan
    bad = batch._replace(rewards=rewards)
    with pytest.raises(NonFiniteUpdateError):
        agent.update(bad)
    after = agent.acting.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before) and agent.updates == 0


def test_acting_module_travels_as_one_blob_and_continuous_actions_stay_in_the_box():
    torch.manual_seed(0)
    cfg = DRLConfig(variant='lim', hidden=(8,), n_quantiles=4)
    learner = DRLAgent(2, cfg, act_dim=1, action_low=[-3.0], action_high=[3.0])
    policy = DRLAgent(2, DRLConfig(variant='lim', hidden=(8,), n_quantiles=4), act_dim=1,
                      action_low=[-3.0], action_high=[3.0])
    arch = learner.acting.architecture()
    assert arch['variant'] == 'lim' and arch['critic']['class'] == 'ContinuousQuantileNet'
    load_into(policy.acting, to_bytes(learner.acting, 'drl_acting', 7), 'drl_acting')
    obs = torch.randn(500, 2)
    k0 = policy.initial_k(obs)
    assert k0.shape == (500,) and bool(torch.isfinite(k0).all())
    torch.testing.assert_close(k0, learner.initial_k(obs))
    actions = policy.act(obs, k0, 0, False, torch.Generator().manual_seed(0))
    assert actions.shape == (500, 1) and bool(((actions >= -3) & (actions <= 3)).all())
    mkv = DRLAgent(2, DRLConfig(hidden=(8,), n_quantiles=4), n_actions=2)
    assert mkv.initial_k(obs).tolist() == [0.0] * 500
    assert set(mkv.modules()) == {'critic', 'critic_target'}
    assert set(learner.modules()) == {'critic', 'critic_target', 'actor', 'actor_target'}


def test_set_learning_rate_and_hard_target_copies():
    torch.manual_seed(0)
    agent = DRLAgent(2, DRLConfig(hidden=(8,), n_quantiles=4, tau=1.0, target_every=2),
                     act_dim=1)
    agent.set_learning_rate(1e-2)
    assert agent.critic_optimizer.param_groups[0]['lr'] == 1e-2
    assert agent.actor_optimizer.param_groups[0]['lr'] == 1e-2     # actor_lr 0: follows
    batch = random_batch(16, 2, torch.zeros(16, 1))
    agent.update(batch)
    online, target = agent.acting.state_dict(), agent.target.state_dict()
    assert not all(torch.equal(online[k], target[k]) for k in online)  # 1 of 2: no copy yet
    agent.update(batch)
    online, target = agent.acting.state_dict(), agent.target.state_dict()
    assert all(torch.equal(online[k], target[k]) for k in online)      # hard copy at 2
