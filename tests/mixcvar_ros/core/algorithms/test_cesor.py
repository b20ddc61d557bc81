"""SoR schedule, IS weights, underlying quantile, CeSoR's loss and the CE sampler, by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mixcvar_ros.core.runs import runstate
from mixcvar_ros.core.algorithms.cesor import (CESamplerConfig, counts_from_infos,
                                               CrossEntropySampler, cvar_threshold_and_selection,
                                               importance_weight, LAB_LEADER_PROBS,
                                               soft_risk_alpha, SoftRiskConfig,
                                               underlying_quantile, weighted_cvar_pg_loss)
from mixcvar_ros.core.errors import CoreInputError

P1 = (0.3, 0.2, 0.3, 0.1, 0.1)


# ----------------------------------------------------------------------------- soft risk

@pytest.mark.parametrize('update, expected', [
    (0, 1.0), (100, 1 - 100 / 400 * 0.95), (200, 1 - 200 / 400 * 0.95),
    (399, 1 - 399 / 400 * 0.95), (400, 0.05), (499, 0.05)])
def test_soft_risk_cesor_code_reading(update, expected):
    assert soft_risk_alpha(update, 500, 0.05) == pytest.approx(expected, abs=1e-12)
    assert soft_risk_alpha(200, 500, 0.05) == pytest.approx(0.525, abs=1e-12)


@pytest.mark.parametrize('update, expected', [
    (0, 0.8), (200, 0.8 - 200 / 400 * 0.75), (400, 0.05), (499, 0.05)])
def test_soft_risk_paper_text_reading(update, expected):
    config = SoftRiskConfig.from_reading('paper_text', 0.05, 500)
    assert (config.start_alpha, config.fraction) == (0.8, 0.8)
    assert config.alpha(update) == pytest.approx(expected, abs=1e-12)
    assert soft_risk_alpha(update, 500, 0.05, start_alpha=0.8) == pytest.approx(expected)


def test_soft_risk_default_is_cesor_code_and_warmup_and_off():
    default = SoftRiskConfig(0.05, 500)
    assert (default.start_alpha, default.fraction, default.warmup) == (1.0, 0.8, 0)
    assert SoftRiskConfig.from_reading('cesor_code', 0.05, 500) == default
    # Warm-up 100: held at 1 until update 100, then 1 -> 0.05 over updates 100..400.
    assert soft_risk_alpha(50, 500, 0.05, warmup=100) == 1.0
    assert soft_risk_alpha(100, 500, 0.05, warmup=100) == 1.0
    assert soft_risk_alpha(250, 500, 0.05, warmup=100) == pytest.approx(1 - 150 / 300 * 0.95)
    assert soft_risk_alpha(400, 500, 0.05, warmup=100) == 0.05
    # fraction 0 switches SoR off: the target from the first update.
    assert soft_risk_alpha(0, 500, 0.05, fraction=0.0) == 0.05


@pytest.mark.parametrize('kwargs, field', [
    ({'target_alpha': 0.0}, 'alpha'), ({'start_alpha': 0.01}, 'start_alpha'),
    ({'total_updates': 0}, 'total_updates'), ({'warmup': -1}, 'warmup'),
    ({'fraction': 1.5}, 'fraction'), ({'total_updates': 2.5}, 'total_updates')])
def test_soft_risk_config_rejects_bad_fields(kwargs, field):
    args = {'target_alpha': 0.05, 'total_updates': 500, **kwargs}
    with pytest.raises(CoreInputError, match=field):
        SoftRiskConfig(**args)
    with pytest.raises(CoreInputError, match='update'):
        SoftRiskConfig(0.05, 500).alpha(-1)


# ------------------------------------------------------------------- importance weights

def test_importance_weight_by_hand_and_clipping():
    counts = np.array([[2, 1, 0, 0, 1], [0, 0, 1, 0, 0]])
    w = importance_weight(counts, LAB_LEADER_PROBS, P1)
    expected = [(0.35 / 0.3) ** 2 * (0.30 / 0.2) * (0.10 / 0.1), 0.248 / 0.3]
    np.testing.assert_allclose(w, expected, rtol=1e-12)
    np.testing.assert_allclose(w, [2.0416666666666665, 0.8266666666666667], rtol=1e-12)
    # (0.3/0.2)^20 = 3325 clips to 5; (0.002/0.1)^2 = 4e-4 clips to 1/5.
    extreme = np.array([[0, 20, 0, 0, 0], [18, 0, 0, 2, 0]])
    np.testing.assert_allclose(importance_weight(extreme, LAB_LEADER_PROBS, P1), [5.0, 0.2])
    assert importance_weight(extreme, LAB_LEADER_PROBS, P1, clip=None)[0] == \
        pytest.approx(1.5 ** 20)


def test_importance_weight_is_exactly_one_at_p0():
    counts = np.array([[5, 4, 6, 1, 4], [20, 0, 0, 0, 0]])
    assert importance_weight(counts, LAB_LEADER_PROBS, LAB_LEADER_PROBS).tolist() == [1.0, 1.0]
    # A zero probability in p0 is fine for actions never drawn.
    sim = (0.3, 0.3, 0.3, 0.0, 0.1)
    assert importance_weight(np.array([[5, 5, 5, 0, 5]]), sim, sim).tolist() == [1.0]
    with pytest.raises(CoreInputError, match='counts'):
        importance_weight(np.ones((2, 4)), LAB_LEADER_PROBS, P1)
    with pytest.raises(CoreInputError, match='clip'):
        importance_weight(counts, LAB_LEADER_PROBS, P1, clip=0.5)


# ------------------------------------------------------------------ underlying quantile

@pytest.mark.parametrize('n, alpha, expected', [
    (400, 0.05, 20.05), (80, 0.05, 4.05), (80, 0.01, 1.0), (16, 0.05, 1.0)])
def test_underlying_quantile_derived_examples(n, alpha, expected):
    returns = np.random.default_rng(3).permutation(np.arange(1.0, n + 1))
    assert underlying_quantile(returns, alpha) == pytest.approx(expected, abs=1e-9)
    # Equal weights read the same value.
    assert underlying_quantile(returns, alpha, np.full(n, 2.5)) == pytest.approx(expected)


def test_underlying_quantile_weighted_by_hand():
    # Mid-cumulative weights of (3, 1, 1): 1.5, 3.5, 4.5 -> positions 0, 2/3, 1.
    # Level at alpha 0.4, n 3: (0.4 * 4 - 1) / 2 = 0.3 -> 1 + 0.3 / (2/3) = 1.45.
    assert underlying_quantile([3.0, 1.0, 2.0], 0.4, [1.0, 3.0, 1.0]) == pytest.approx(1.45)
    assert underlying_quantile([3.0, 1.0, 2.0], 0.4) == pytest.approx(1.6)
    assert underlying_quantile([7.0], 0.05) == 7.0
    assert underlying_quantile([1.0, 2.0, 3.0], 1.0) == 3.0
    with pytest.raises(CoreInputError, match='weights'):
        underlying_quantile([1.0, 2.0], 0.5, [1.0, -1.0])


# ---------------------------------------------------------------------- threshold, loss

def test_threshold_reference_and_weighted_and_alpha_one():
    returns = np.array([5.0, 1.0, 3.0, -4.0, 0.0, 2.0])
    # n_reference 3: the underlying quantile of (5, 1, 3) at 0.5 is the median 3.
    q, s = cvar_threshold_and_selection(returns, 0.5, np.full(6, 9.0), n_reference=3)
    assert q == pytest.approx(3.0)
    assert s.tolist() == [False, True, False, True, True, True]
    # No reference: all 6 returns, weighted (equal weights here): level (3.5 - 1) / 5 = 0.5.
    q, s = cvar_threshold_and_selection(returns, 0.5, np.ones(6))
    assert q == pytest.approx(1.5)
    assert s.tolist() == [False, True, False, True, True, False]
    q, s = cvar_threshold_and_selection(returns, 1.0, np.full(6, 3.0), n_reference=3)
    assert q == pytest.approx(returns.mean())
    assert s.all()


def test_weighted_loss_value_and_gradient_by_hand():
    rng = np.random.default_rng(0)
    m = 8
    returns = rng.normal(size=m)
    weights = rng.uniform(0.2, 5.0, size=m)
    x = rng.normal(size=m)
    theta = torch.zeros(m, dtype=torch.float64, requires_grad=True)
    log_probs = (theta + 1.0) * torch.as_tensor(x)        # d logP_i / d theta_i = x_i
    q = float(np.sort(returns)[3])
    loss = weighted_cvar_pg_loss(torch.as_tensor(returns), log_probs,
                                 torch.as_tensor(weights), q)
    loss.backward()
    s = (returns < q).astype(float)
    assert s.sum() == 3
    expected = -np.sum(s * weights * (returns - q) * x) / np.sum(s * weights)
    assert loss.item() == pytest.approx(expected, rel=1e-12)
    grad = -s * weights * (returns - q) * x / np.sum(s * weights)
    np.testing.assert_allclose(theta.grad.numpy(), grad, rtol=1e-12)


def test_weighted_loss_alpha_one_is_reinforce_with_mean_baseline():
    returns = np.array([1.0, 2.0, 6.0, -1.0])
    log_probs = torch.tensor([-1.0, -2.0, -0.5, -3.0], requires_grad=True)
    q, s = cvar_threshold_and_selection(returns, 1.0)
    loss = weighted_cvar_pg_loss(torch.as_tensor(returns), log_probs, torch.ones(4), q, s)
    assert q == 2.0
    expected = -np.mean((returns - 2.0) * np.array([-1.0, -2.0, -0.5, -3.0]))
    assert loss.item() == pytest.approx(expected)
    loss.backward()
    np.testing.assert_allclose(log_probs.grad.numpy(), -(returns - 2.0) / 4, rtol=1e-6)
    # Without s the strict rule would drop the episodes at or above the mean.
    strict = weighted_cvar_pg_loss(torch.as_tensor(returns), log_probs.detach(), torch.ones(4), q)
    assert float(strict) == pytest.approx(-((1 - 2) * -1.0 + (-1 - 2) * -3.0) / 2)


def test_weighted_loss_nothing_selected_is_zero():
    log_probs = torch.tensor([-1.0, -2.0], requires_grad=True)
    loss = weighted_cvar_pg_loss(torch.tensor([3.0, 4.0]), log_probs, torch.ones(2), 3.0)
    assert loss.item() == 0.0
    loss.backward()
    assert log_probs.grad.tolist() == [0.0, 0.0]


# --------------------------------------------------------------------------- CE sampler

def sampler_at(probs, config=None, seed=0):
    """Return a sampler whose current distribution is probs."""
    sampler = CrossEntropySampler(config, seed=seed)
    state = sampler.state()
    state['probs'] = np.asarray(probs)
    sampler.load_state(state)
    return sampler


def synthetic_batch():
    """Return (returns, counts) of 10 episodes of 20 leader actions; the first 2 reference."""
    returns = np.array([-5.0, 0.0, -10.0, -8.0, -6.0, 1.0, 2.0, 3.0, 4.0, -1.0])
    counts = np.array([
        [7, 6, 5, 0, 2], [7, 6, 5, 0, 2],
        [10, 4, 4, 0, 2], [8, 2, 6, 2, 2], [5, 3, 7, 0, 5],
        [20, 0, 0, 0, 0], [0, 20, 0, 0, 0], [0, 0, 20, 0, 0], [0, 0, 0, 0, 20],
        [4, 4, 4, 4, 4]])
    return returns, counts


def test_sampler_update_by_hand():
    sampler = sampler_at(P1)
    returns, counts = synthetic_batch()
    is_ref = sampler.reference_mask(10)
    assert is_ref.tolist() == [True, True] + [False] * 8
    new = sampler.update(returns, counts, is_ref, target_alpha=0.05)
    # alpha_int = 0.2 (1 - 2/10) = 0.16; q_int: position 0.16 * 9 = 1.44 in the sorted
    # returns -> -8 + 0.44 * 2 = -7.12; q_ref: n = 2, level 0 -> min(-5, 0) = -5; q = -5.
    info = sampler.last_update
    assert info.q_int == pytest.approx(-7.12)
    assert info.q_ref == -5.0 and info.q == -5.0
    assert info.n_selected == 3                         # returns -10, -8, -6
    w = np.array([
        (0.35 / 0.3) ** 10 * (0.3 / 0.2) ** 4 * (0.248 / 0.3) ** 4,
        (0.35 / 0.3) ** 8 * (0.3 / 0.2) ** 2 * (0.248 / 0.3) ** 6 * (0.002 / 0.1) ** 2,
        (0.35 / 0.3) ** 5 * (0.3 / 0.2) ** 3 * (0.248 / 0.3) ** 7])
    assert w[0] > 5 and w[1] < 0.2 and 0.2 < w[2] < 5
    w[:2] = 5.0, 0.2                                    # clipped to [1/5, 5]
    f = counts[2:5] / 20.0
    p_hat = (w[:, None] * f).sum(axis=0) / w.sum()
    expected = np.append(0.9 * p_hat[:4] + 0.1 / 5, 0.0)
    expected[4] = 1.0 - expected[:4].sum()
    # The new p is kept in parts per 1e9 (what the graph carries and the envs draw from).
    np.testing.assert_allclose(new, expected, rtol=0, atol=1e-9)
    assert np.all(np.rint(new * 1e9) == new * 1e9) and new.sum() == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(expected[4], 0.9 * p_hat[4] + 0.02, rtol=1e-12)
    assert new.sum() == pytest.approx(1.0) and np.all(new >= 0.02 - 1e-15)
    assert new[3] == pytest.approx(0.9 * p_hat[3] + 0.02) and new[3] > 0.02
    np.testing.assert_allclose(sampler.probs, new)
    # The weights it used: 1 for the reference episodes, the clipped IS weights otherwise.
    np.testing.assert_allclose(sampler_at(P1).weights(counts, is_ref)[:5], [1, 1, *w])


def test_sampler_floor_when_a_category_is_never_selected():
    sampler = CrossEntropySampler(seed=0)
    returns = np.array([-9.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0])
    counts = np.tile([10, 10, 0, 0, 0], (10, 1))
    new = sampler.update(returns, counts, np.zeros(10, dtype=bool), 0.05)
    # q_int = percentile 20: position 1.8 -> 5.8; episodes -9 and 5 are selected (w = 1).
    assert sampler.last_update.q == pytest.approx(5.8)
    assert sampler.last_update.n_selected == 2
    np.testing.assert_allclose(new, [0.47, 0.47, 0.02, 0.02, 0.02], rtol=1e-12)


def test_sampler_fills_ties_with_its_own_rng():
    config = CESamplerConfig(reference_fraction=0.0)
    returns = np.array([0.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0])
    counts = np.array([[20, 0, 0, 0, 0], [0, 20, 0, 0, 0], [0, 0, 20, 0, 0], [0, 0, 0, 20, 0],
                       *[[0, 0, 0, 0, 20]] * 6])
    sampler = CrossEntropySampler(config, seed=7)
    new = sampler.update(returns, counts, np.zeros(10, dtype=bool), 0.05)
    # alpha_int = 0.2: q = percentile 20 = 0; nothing is < 0, so 2 of the 4 ties are drawn.
    assert sampler.last_update.q == 0.0 and sampler.last_update.q_ref == -math.inf
    assert sampler.last_update.n_selected == 2
    chosen = np.random.default_rng(7).choice(np.arange(4), size=2, replace=False)
    p_hat = np.zeros(5)
    p_hat[chosen] = 0.5
    expected = 0.9 * p_hat + 0.02
    np.testing.assert_allclose(new, expected, rtol=1e-12)
    # Same seed, same draw; another seed may choose other ties but always 2 of them.
    again = CrossEntropySampler(config, seed=7)
    np.testing.assert_allclose(again.update(returns, counts, np.zeros(10, bool), 0.05), new)
    other = CrossEntropySampler(config, seed=8)
    other.update(returns, counts, np.zeros(10, bool), 0.05)
    assert other.last_update.n_selected == 2
    assert sorted(other.probs.round(12).tolist()) == [0.02, 0.02, 0.02, 0.47, 0.47]
    assert other.state()['rng'] != CrossEntropySampler(config, seed=8).state()['rng']


def test_sampler_keeps_p_when_nothing_is_selected():
    sampler = sampler_at(P1)
    # M = 5: n_orig 1, alpha_int 0.16, int(0.8) = 0 places; equal returns select nothing.
    before = sampler.probs
    new = sampler.update(np.full(5, 2.0), np.tile([4, 4, 4, 4, 4], (5, 1)),
                         sampler.reference_mask(5), 0.05)
    assert sampler.last_update.n_selected == 0
    np.testing.assert_array_equal(new, before)
    assert sampler.updates == 1


def test_contexts_split_reference_and_current():
    sampler = sampler_at(P1)
    contexts = sampler.contexts(10)
    assert len(contexts) == 10 and sampler.n_reference(10) == 2
    assert [c['leader_probs'] for c in contexts[:2]] == [list(LAB_LEADER_PROBS)] * 2
    assert all(c['leader_probs'] == list(P1) for c in contexts[2:])
    assert sampler.n_reference(400) == 80 and sampler.n_reference(80) == 16
    assert sampler.n_reference(4) == 0
    fresh = CrossEntropySampler()
    assert all(c == {'leader_probs': list(LAB_LEADER_PROBS)} for c in fresh.contexts(5))


def test_contexts_drive_the_driving_env_and_counts_come_back():
    from sim_bridge.envs.driving import DrivingGameEnv, LAB_LEADER_PROBS as ENV_PROBS
    assert LAB_LEADER_PROBS == ENV_PROBS
    env = DrivingGameEnv()
    sampler = sampler_at(P1)
    infos = [env.reset(seed=i, options=c)[1] for i, c in enumerate(sampler.contexts(3))]
    counts = counts_from_infos(infos)
    assert counts.shape == (3, 5) and counts.sum(axis=1).tolist() == [20, 20, 20]
    assert tuple(env.context.leader_probs) == P1
    with pytest.raises(CoreInputError, match='leader_accelerate'):
        counts_from_infos([{'leader_nothing': 1}])


def test_state_load_state_continues_identically(tmp_path):
    config = CESamplerConfig(reference_fraction=0.0)
    returns = np.array([0.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0])
    rng = np.random.default_rng(1)
    counts = rng.integers(0, 6, size=(10, 5)) + 1
    none = np.zeros(10, dtype=bool)
    first = CrossEntropySampler(config, seed=11)
    first.update(returns, counts, none, 0.05)
    runstate.save_state(tmp_path / 'ce.safetensors', 'cesor', first.state())
    first.update(returns, counts, none, 0.05)

    resumed = CrossEntropySampler(config, seed=99)
    resumed.load_state(runstate.load_state(tmp_path / 'ce.safetensors', 'cesor'))
    assert resumed.updates == 1
    resumed.update(returns, counts, none, 0.05)
    np.testing.assert_array_equal(resumed.probs, first.probs)
    assert resumed.state()['rng'] == first.state()['rng']
    assert resumed.updates == first.updates == 2


@pytest.mark.parametrize('kwargs, field', [
    ({'original_probs': (0.5, 0.5, 0.5, 0.0, 0.0)}, 'original_probs'),
    ({'ce_alpha': 1.0}, 'ce_alpha'), ({'w_clip': 0.5}, 'w_clip'),
    ({'reference_fraction': 1.0}, 'reference_fraction'), ({'ref_alpha': 0.0}, 'ref_alpha'),
    ({'uniform_mix': -0.1}, 'uniform_mix')])
def test_sampler_config_rejects_bad_fields(kwargs, field):
    with pytest.raises(CoreInputError, match=field):
        CESamplerConfig(**kwargs)


def test_sampler_defaults_and_ref_alpha():
    cfg = CESamplerConfig()
    assert cfg.original_probs == LAB_LEADER_PROBS
    assert (cfg.ce_alpha, cfg.w_clip, cfg.reference_fraction, cfg.ref_alpha,
            cfg.uniform_mix) == (0.2, 5.0, 0.2, None, 0.1)
    # ref_alpha 0.5 on the reference returns (-5, 0): level (1.5 - 1) / 1 = 0.5 -> -2.5.
    sampler = sampler_at(P1, CESamplerConfig(ref_alpha=0.5))
    returns, counts = synthetic_batch()
    sampler.update(returns, counts, sampler.reference_mask(10), 0.05)
    assert sampler.last_update.q_ref == pytest.approx(-2.5)
    assert sampler.last_update.n_selected == 4          # -10, -8, -6, -5
