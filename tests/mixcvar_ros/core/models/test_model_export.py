"""The exported graph: sampled actions from noise inputs, SAC and DRL actors, the metadata."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from mixcvar_ros.core.algorithms.drl import DRLAgent, DRLConfig
from mixcvar_ros.core.algorithms.sac import SAC, SACConfig
from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.models.export import ExportedPolicy, TorchPolicy, compare, export_onnx
from mixcvar_ros.core.models.policies import (CategoricalMixturePolicy, GaussianMixturePolicy,
                                              GaussianMLPPolicy)
from mixcvar_ros.deploy.policy import Layout, OnnxPolicy


def randomised(module):
    """Give a module's parameters random values (a fresh one is too symmetric to test)."""
    torch.manual_seed(1)
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0.0, 0.5)
    return module


def obs_batch(n: int, width: int) -> np.ndarray:
    return np.random.default_rng(0).normal(size=(n, width)).astype(np.float32)


def torch_noise(seed: int, rows: int, act_dim: int, uniform: bool) -> dict[str, np.ndarray]:
    """Draw noise as the torch policies' sample() does: rand(B) first, then randn(B, d)."""
    generator = torch.Generator().manual_seed(seed)
    out = {}
    if uniform:
        out['uniform'] = torch.rand(rows, generator=generator).numpy()[:, None]
    out['normal'] = torch.randn((rows, act_dim), generator=generator).numpy()
    return out


@pytest.mark.parametrize('mixture', [False, True])
def test_sampled_action_is_the_torch_policys_draw_from_the_same_noise(tmp_path, mixture):
    cls = GaussianMixturePolicy if mixture else GaussianMLPPolicy
    policy = randomised(cls(5, 2, (16,), [-1.0, -3.0], [1.0, 3.0]))
    path = export_onnx(policy, tmp_path / 'p.onnx', {'version': 3})
    runtime = OnnxPolicy(path)
    assert runtime.sampling and set(runtime.input_widths) == (
        {'obs', 'uniform', 'normal'} if mixture else {'obs', 'normal'})
    obs = obs_batch(500, 5)
    noise = torch_noise(4, 500, 2, mixture)
    got = runtime.outputs(obs, noise=noise, names=['sampled_action'])['sampled_action']
    with torch.no_grad():
        want = policy.sample(torch.as_tensor(obs), torch.Generator().manual_seed(4)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert runtime.has_neutral == mixture


def test_sac_actor_exports_its_squashed_mean_and_draw(tmp_path):
    sac = SAC(4, 2, [-1.0, -2.0], [1.0, 2.0], SACConfig(hidden=(16, 16)), seed=0)
    actor = randomised(sac.actor)
    path = export_onnx(ExportedPolicy(actor), tmp_path / 'sac.onnx', {'version': 9})
    runtime = OnnxPolicy(path)
    assert runtime.kind == 'squashed_gaussian' and runtime.version == 9
    obs = obs_batch(300, 4)
    with torch.no_grad():
        mode = actor.act(torch.as_tensor(obs), True).numpy()
        drawn = actor.act(torch.as_tensor(obs), False, torch.Generator().manual_seed(2)).numpy()
    np.testing.assert_allclose(runtime.act(obs, deterministic=True), mode, atol=1e-5)
    noise = {'normal': torch.randn((300, 2), generator=torch.Generator().manual_seed(2)).numpy()}
    got = runtime.outputs(obs, noise=noise, names=['sampled_action'])['sampled_action']
    np.testing.assert_allclose(got, drawn, atol=1e-5)
    assert np.all(np.abs(got) <= [1.0, 2.0])       # inside the box, by the squash
    assert max(compare(path, ExportedPolicy(actor), obs).values()) < 1e-5


@pytest.mark.parametrize('gradient', ['likelihood', 'dpg'])
def test_drl_lim_continuous_takes_k_and_gives_k0(tmp_path, gradient):
    torch.manual_seed(0)
    agent = DRLAgent(4, DRLConfig(variant='lim', hidden=(16, 16), n_quantiles=8,
                                  actor_gradient=gradient, k_scale=0.1),
                     act_dim=2, action_low=[-1.0, -1.0], action_high=[1.0, 1.0])
    randomised(agent.acting)
    path = export_onnx(ExportedPolicy(agent), tmp_path / 'lim.onnx', {'version': 1})
    runtime = OnnxPolicy(path)
    assert runtime.tracks_k and runtime.kind == 'quantile_continuous'
    obs = obs_batch(200, 4)
    obs_t = torch.as_tensor(obs)
    k0 = agent.initial_k(obs_t).numpy()
    np.testing.assert_allclose(runtime.initial_k(obs), k0, rtol=1e-5, atol=1e-5)
    k = k0 + np.random.default_rng(1).normal(size=200).astype(np.float32)
    want = agent.act(obs_t, torch.as_tensor(k), 0, True, None).numpy()
    np.testing.assert_allclose(runtime.act(obs, deterministic=True, k=k), want, atol=1e-5)
    drawn = agent.act(obs_t, torch.as_tensor(k), 0, False, torch.Generator().manual_seed(5))
    noise = {'normal': torch.randn((200, 2), generator=torch.Generator().manual_seed(5)).numpy()}
    got = runtime.outputs(obs, k, noise, names=['sampled_action'])['sampled_action']
    np.testing.assert_allclose(got, drawn.numpy(), atol=1e-5)
    with pytest.raises(CheckpointError, match='tracking variable k'):
        runtime.act(obs, deterministic=True)
    docs = json.loads(runtime.metadata['inputs'])
    assert "k' = (k - r) / gamma" in docs['k']


@pytest.mark.parametrize('variant', ['mkv', 'lim'])
def test_drl_discrete_greedy_and_epsilon_greedy(tmp_path, variant):
    torch.manual_seed(0)
    agent = DRLAgent(6, DRLConfig(variant=variant, hidden=(16,), n_quantiles=10), n_actions=3)
    randomised(agent.acting)
    module = ExportedPolicy(agent, epsilon=0.3)
    path = export_onnx(module, tmp_path / 'drl.onnx', {'version': 2})
    runtime = OnnxPolicy(path)
    obs = obs_batch(400, 6)
    k = np.linspace(-2, 2, 400).astype(np.float32) if variant == 'lim' else None
    want = agent.act(torch.as_tensor(obs), None if k is None else torch.as_tensor(k), 0, True,
                     None).numpy()
    assert np.array_equal(runtime.act(obs, deterministic=True, k=k), want)
    # epsilon-greedy: a draw leaves the greedy action about epsilon * (1 - 1/3) of the time.
    one = np.repeat(obs[:1], 20000, axis=0)
    kk = None if k is None else np.repeat(k[:1], 20000)
    drawn = runtime.act(one, rng=np.random.default_rng(0), k=kk)
    greedy = runtime.act(one[:1], deterministic=True, k=None if kk is None else kk[:1])[0]
    assert abs(np.mean(drawn != greedy) - 0.2) < 0.015
    assert runtime.metadata['epsilon'] == '0.3'


def test_categorical_mixture_draws_follow_the_probabilities(tmp_path):
    policy = randomised(CategoricalMixturePolicy(8, 4, (16,)))
    runtime = OnnxPolicy(export_onnx(policy, tmp_path / 'c.onnx', {'version': 0}))
    obs = np.repeat(obs_batch(1, 8), 40000, axis=0)
    draws = runtime.act(obs, rng=np.random.default_rng(1))
    probs = runtime.outputs(obs[:1], names=['probs'])['probs'][0]
    assert np.abs(np.bincount(draws, minlength=4) / len(draws) - probs).max() < 0.01


def test_layout_metadata_and_a_file_without_sampling(tmp_path):
    policy = randomised(GaussianMixturePolicy(4, 1, (16,), [-3.0], [3.0]))
    layout = Layout(('slider.position', 'hinge.position', 'slider.velocity', 'hinge.velocity'),
                    ('slide',), (-3.0,), (3.0,))
    module = ExportedPolicy(policy, sampling=False)
    runtime = OnnxPolicy(export_onnx(module, tmp_path / 'p.onnx',
                                     {'version': 5, 'run': '/runs/ip'}, layout))
    assert runtime.layout == layout and runtime.metadata['run'] == '/runs/ip'
    assert set(runtime.input_widths) == {'obs'} and not runtime.sampling
    outputs = json.loads(runtime.metadata['outputs'])
    assert list(outputs) == ['action', 'w', 'adj_mean', 'adj_log_std', 'neutral_mean',
                             'neutral_log_std']
    with pytest.raises(CheckpointError, match='without sampling'):
        runtime.act(obs_batch(2, 4))
    decision = runtime.decide(obs_batch(1, 4)[0], deterministic=True)
    twin = TorchPolicy(module, layout).decide(obs_batch(1, 4)[0], deterministic=True)
    np.testing.assert_allclose(decision.action, twin.action, atol=1e-6)
    assert decision.w == pytest.approx(twin.w, abs=1e-6) and 0.0 < decision.w < 1.0
    props = {p.key for p in onnx.load(str(tmp_path / 'p.onnx')).metadata_props}
    assert {'mixcvar_ros.format', 'mixcvar_ros.observation_names', 'mixcvar_ros.action_low',
            'mixcvar_ros.inputs', 'mixcvar_ros.version'} <= props


def test_a_foreign_onnx_file_is_refused_by_name(tmp_path):
    model = onnx.helper.make_model(onnx.helper.make_graph(
        [onnx.helper.make_node('Identity', ['x'], ['y'])], 'g',
        [onnx.helper.make_tensor_value_info('x', onnx.TensorProto.FLOAT, [1])],
        [onnx.helper.make_tensor_value_info('y', onnx.TensorProto.FLOAT, [1])]))
    onnx.save(model, str(tmp_path / 'other.onnx'))
    with pytest.raises(CheckpointError, match='not a mixcvar_ros policy export'):
        OnnxPolicy(tmp_path / 'other.onnx')
    (tmp_path / 'junk.onnx').write_bytes(b'not a model')
    with pytest.raises(CheckpointError, match='not an ONNX model'):
        OnnxPolicy(tmp_path / 'junk.onnx')
