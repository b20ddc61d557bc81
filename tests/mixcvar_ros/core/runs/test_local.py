"""The local engine resumes exactly: a run stopped after a checkpoint ends as one that was not."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.experiment import load_experiment
from mixcvar_ros.core.runs.runstate import RunDirError
from mixcvar_ros.core.runs.local import LocalTrainer
from sim_bridge.hooks import ENV_HOOKS

pytestmark = pytest.mark.usefixtures('one_torch_thread')

PENDULUM = {'batch_size': 6, 'iql_every': 2, 'iql_transitions': 512, 'iql_batch_size': 32,
            'hidden_sizes': [32, 32], 'checkpoint_every': 3, 'max_updates': 8}
MAZE = {'batch_size': 10, 'num_envs': 4, 'checkpoint_every': 3, 'max_updates': 8}
# MIX+CeSoR: SoR's level, the sampler's p and its generator must resume as they were.
DRIVING = {'batch_size': 10, 'risk_schedule': 'soft', 'episode_sampler': 'cross_entropy',
           'iql_every': 2, 'iql_transitions': 512, 'iql_batch_size': 32, 'checkpoint_every': 3,
           'max_updates': 8}
# The appendix's pre-trained pi_neutral: DQN alone for 3 batches, then fixed while MIX learns.
LUNAR_DQN = {'batch_size': 20, 'neutral_source': 'dqn', 'neutral_pretrain_episodes': 60,
             'neutral_temperature': 1.0, 'iql_transitions': 256, 'iql_batch_size': 32,
             'hidden_sizes': [32, 32], 'checkpoint_every': 3, 'max_updates': 6}


def rows(run_dir):
    """Return metrics.csv without the wall-clock column."""
    with (run_dir / 'metrics.csv').open() as fh:
        return [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in csv.DictReader(fh)]


@pytest.mark.parametrize('domain, values', [
    ('maze', MAZE), ('inverted_pendulum', PENDULUM), ('driving', DRIVING),
    ('lunar_lander', LUNAR_DQN)])
def test_a_stopped_run_resumes_exactly(tmp_path, domain, values):
    whole = LocalTrainer(load_experiment(domain, {**values, 'run_dir': str(tmp_path / 'a')}),
                         ENV_HOOKS, log=lambda line: None)
    while not whole.done:
        whole.step()
    whole.finish()
    stopped = LocalTrainer(load_experiment(domain, {**values, 'run_dir': str(tmp_path / 'b')}),
                           ENV_HOOKS, log=lambda line: None)
    for _ in range(5):                 # past the checkpoint at 3, then gone without finishing
        stopped.step()
    stopped.env.close()
    with pytest.raises(RunDirError, match='already holds a run'):
        LocalTrainer(load_experiment(domain, {**values, 'run_dir': str(tmp_path / 'b')}),
                     ENV_HOOKS)
    resumed = LocalTrainer(load_experiment(domain, {**values, 'run_dir': str(tmp_path / 'b')}),
                           ENV_HOOKS, log=lambda line: None, resume=True)
    assert resumed.updates == 3 and len(rows(tmp_path / 'b')) == 3
    while not resumed.done:
        resumed.step()
    resumed.finish()
    assert rows(tmp_path / 'b') == rows(tmp_path / 'a')
    if domain == 'inverted_pendulum':
        assert int(rows(tmp_path / 'b')[-1]['iql_updates']) == 3    # IQL ran past the stop
        assert whole.iql_updates == resumed.iql_updates == 3    # none after the last update
    if domain == 'driving':
        assert float(rows(tmp_path / 'b')[-1]['ce_p_turn']) != 0.1   # the sampler moved p
    if domain == 'lunar_lander':
        assert [r['neutral_only'] for r in rows(tmp_path / 'b')] == ['1'] * 3 + ['0'] * 3


def test_a_pretrained_pi_neutral_learns_first_alone_then_stays_fixed(tmp_path):
    import torch
    values = {**LUNAR_DQN, 'max_updates': 5, 'run_dir': str(tmp_path)}
    run = LocalTrainer(load_experiment('lunar_lander', values), ENV_HOOKS, log=lambda line: None)
    adjustable = {k: v.clone() for k, v in run.policy.state_dict().items()
                  if not k.startswith('neutral')}
    for _ in range(3):
        run.step()
    # pi_adj and w as they started; pi_neutral is DQN's softmax(Q / T) after its 3rd update
    assert all(torch.equal(v, run.policy.state_dict()[k]) for k, v in adjustable.items())
    assert run.learner.updates == 0 and run.iql_updates == 3
    obs = torch.randn(20, 8)
    with torch.no_grad():
        assert torch.allclose(run.policy.neutral.log_probs(obs),
                              torch.log_softmax(run.iql.q_net.net(obs), dim=-1), atol=1e-6)
    neutral = {k: v.clone() for k, v in run.policy.state_dict().items() if k.startswith('neutral')}
    while not run.done:
        run.step()
    run.finish()
    assert run.learner.updates == 2 and run.iql_updates == 3
    assert all(torch.equal(v, run.policy.state_dict()[k]) for k, v in neutral.items())
    assert any(not torch.equal(v, run.policy.state_dict()[k]) for k, v in adjustable.items())
    got = rows(tmp_path)
    assert [int(r['iql_updates']) for r in got] == [0, 1, 2, 3, 3]
    assert [int(r['neutral_only']) for r in got] == [1, 1, 1, 0, 0]
    assert all(float(r['grad_norm']) > 0 for r in got)    # computed, applied from update 4


def test_a_resume_may_extend_the_budget_but_not_change_the_run(tmp_path):
    values = {**MAZE, 'run_dir': str(tmp_path), 'max_updates': 3}
    first = LocalTrainer(load_experiment('maze', values), ENV_HOOKS, log=lambda line: None)
    while not first.done:
        first.step()
    first.finish()
    with pytest.raises(CheckpointError, match=r'seed is 1 here, 0 in the run'):
        LocalTrainer(load_experiment('maze', {**values, 'seed': 1}), ENV_HOOKS, resume=True)
    longer = LocalTrainer(load_experiment('maze', {**values, 'max_updates': 5}), ENV_HOOKS,
                          log=lambda line: None, resume=True)
    assert longer.updates == 3 and not longer.done
    while not longer.done:
        longer.step()
    longer.finish()
    assert [int(r['update']) for r in rows(tmp_path)] == [1, 2, 3, 4, 5]


def test_evaluation_episodes_are_recorded_and_change_nothing_learned(tmp_path):
    """MIX with eval_every: eval.csv rows for the mixture and each component, same metrics."""
    import csv

    from mixcvar_ros.core.experiment import load_experiment

    def train(name, **extra):
        cfg = load_experiment('inverted_pendulum', {
            'max_updates': 4, 'batch_size': 4, 'hidden_sizes': [16, 16], 'iql_every': 2,
            'iql_transitions': 512, 'run_dir': str(tmp_path / name), **extra})
        trainer = LocalTrainer(cfg, ENV_HOOKS, log=lambda _: None)
        while not trainer.done:
            trainer.step()
        trainer.finish()
        with (tmp_path / name / 'metrics.csv').open() as fh:
            return [{k: v for k, v in r.items() if k != 'wall_time_s'}
                    for r in csv.DictReader(fh)]
    plain = train('plain')
    evaluated = train('evaluated', eval_every=2, eval_episodes=3)
    assert plain == evaluated
    with (tmp_path / 'evaluated' / 'eval.csv').open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r['update'], r['policy']) for r in rows] == [
        (u, p) for u in ('2', '4')
        for p in ('mixture', 'mixture_greedy', 'neutral', 'adjustable')]
    assert all(r['eval_episodes'] == '3' and float(r['mean_length']) >= 1 for r in rows)
    assert (tmp_path / 'evaluated' / 'plots' / 'evaluation.png').stat().st_size > 0


def driving(tmp_path, name='run', **values):
    """Return a LocalTrainer of the Driving Game with small batches."""
    return LocalTrainer(load_experiment('driving', {
        'algorithm': 'cvar_pg', 'batch_size': 10, 'max_updates': 4,
        'run_dir': str(tmp_path / name), **values}), ENV_HOOKS, log=lambda line: None)


def test_cesor_requests_reference_and_sampled_episodes_and_weighs_them(tmp_path):
    from mixcvar_ros.core.runs.episodic import REFERENCE_TAG
    trainer = driving(tmp_path, risk_schedule='soft', episode_sampler='cross_entropy')
    p0 = list(trainer.sampler.probs)
    trainer.step()
    p = trainer.sampler.probs
    assert not np.allclose(p, p0)
    contexts = trainer.contexts()
    # int(0.2 * 10) = 2 reference episodes from p0 (tagged), then 8 from the sampler's p.
    assert [c['tag'] for c in contexts] == [REFERENCE_TAG] * 2 + [0] * 8
    assert all(np.allclose(c['leader_probs'], p0) for c in contexts[:2])
    assert all(np.allclose(c['leader_probs'], p) for c in contexts[2:])
    # A partial request asks only for what the episodes present do not cover.
    batch = trainer.collector.collect(10, trainer.updates, contexts)
    reference = [e for e in batch if e.info['context_tag'] == REFERENCE_TAG]
    sampled = [e for e in batch if e.info['context_tag'] != REFERENCE_TAG]
    assert len(reference) == 2 and len(sampled) == 8
    rest = trainer.contexts(3, present=[reference[0], sampled[0]])
    assert [c['tag'] for c in rest] == [REFERENCE_TAG, 0, 0]
    ordered, risk, _ = trainer.risk_batch(batch)
    assert [e.info['context_tag'] for e in ordered[:2]] == [REFERENCE_TAG] * 2
    assert risk.n_reference == 2 and risk.weights[:2].tolist() == [1.0, 1.0]
    from mixcvar_ros.core.algorithms.cesor import counts_from_infos, importance_weight
    expected = importance_weight(counts_from_infos([e.info for e in ordered[2:]]), p0, p, 5.0)
    np.testing.assert_allclose(risk.weights[2:], expected)
    assert risk.alpha == pytest.approx(1.0 - 1 / (0.8 * 4) * 0.95)    # SoR after 1 update
    row = trainer.update(batch)
    assert row['risk_alpha'] == risk.alpha and row['is_weight_mean'] == pytest.approx(
        risk.weights.mean())
    trainer.finish()


def test_without_the_sampler_contexts_only_for_the_curriculum(tmp_path):
    assert driving(tmp_path, 'plain').contexts() is None
    trainer = driving(tmp_path, 'curriculum', episode_len_curriculum='cesor', max_updates=10)
    assert {c['episode_len'] for c in trainer.contexts()} == {6.0}
    batch = trainer.collector.collect(10, 0, trainer.contexts())
    assert max(e.length for e in batch) <= 12                     # 6 s = 12 decisions
    trainer.episodes = 50                                          # half of 10 x 10 episodes
    assert {c['episode_len'] for c in trainer.contexts()} == {30.0}
    assert {c['tag'] for c in trainer.contexts()} == {0}


def test_the_test_set_is_the_same_episodes_for_every_rollout_and_seed(tmp_path):
    from mixcvar_ros.core.runs.episodic import TestSet
    trainer = driving(tmp_path, 'a')
    test = TestSet(trainer.cfg, ENV_HOOKS, 7, chunk=3)
    assert [env.num_envs for env in test.envs] == [3, 3, 1]
    first, again = test.rollout(trainer.policy, seed=1), test.rollout(trainer.policy, seed=1)
    assert [e.total_reward for e in first] == [e.total_reward for e in again]
    other_run = TestSet(driving(tmp_path, 'b', seed=5).cfg, ENV_HOOKS, 7, chunk=3)
    starts = sorted(e.observations[0].tolist() for e in other_run.rollout(trainer.policy))
    assert starts == sorted(e.observations[0].tolist() for e in first)   # same worlds
    greedy = test.rollout(trainer.policy, deterministic=True)
    assert len(greedy) == 7 and [e.total_reward for e in greedy] != [
        e.total_reward for e in first]
    test.close()
    other_run.close()


def test_cesor_code_options_lr_decay_and_best_policy(tmp_path):
    from mixcvar_ros.experiments.evaluate import evaluate_run
    from mixcvar_ros.experiments.runner import RunSpec
    values = {'lr_decay_every': 2, 'eval_every': 2, 'eval_episodes': 5,
              'keep_best': 'eval_cvar'}
    trainer = driving(tmp_path, **values)
    while not trainer.done:
        trainer.step()
    trainer.finish()
    assert [float(r['lr']) for r in rows(tmp_path / 'run')] == [0.01, 0.01, 0.005, 0.005]
    best = tmp_path / 'run' / 'checkpoints' / 'best_policy.safetensors'
    assert best.stat().st_size > 0
    spec = RunSpec('driving', 'cvar_pg', 0, tmp_path / 'run',
                   tuple((k, str(v)) for k, v in values.items()))
    result = evaluate_run(spec, 6)
    assert result['checkpoint'] == 'best_policy.safetensors' and result['episodes'] == 6
    assert np.isfinite(result['greedy_cvar_return'])


@pytest.mark.parametrize('values, words', [
    ({'experiment': 'maze', 'episode_sampler': 'cross_entropy'}, 'only the driving domain'),
    ({'experiment': 'maze', 'episode_len_curriculum': 'cesor'}, 'only the driving domain'),
    ({'keep_best': 'eval_cvar'}, 'set eval_every'),
    ({'algorithm': 'sac', 'risk_schedule': 'soft'}, 'not sac'),
    ({'algorithm': 'reinforce', 'episode_sampler': 'cross_entropy'}, 'not reinforce'),
    ({'risk_schedule': 'soft', 'soft_risk_start': 0.01}, 'must be >= alpha'),
    ({'experiment': 'half_cheetah', 'neutral_source': 'dqn'}, 'not half_cheetah'),
    ({'experiment': 'maze', 'neutral_source': 'dqn'}, 'not maze'),
    ({'algorithm': 'cvar_pg', 'neutral_pretrain_episodes': 30}, 'got cvar_pg'),
    ({'neutral_source': 'checkpoint', 'neutral_checkpoint': 'x.safetensors',
      'neutral_pretrain_episodes': 30}, 'got mix, checkpoint'),
])
def test_driving_options_that_cannot_apply_are_refused(values, words):
    from mixcvar_ros.core.errors import CoreInputError
    experiment = values.pop('experiment', 'driving')
    with pytest.raises(CoreInputError, match=words):
        load_experiment(experiment, values)


def test_metrics_rows_carry_the_exploration_of_plain_gaussian_policies(tmp_path):
    cfg = load_experiment('inverted_pendulum', {
        'algorithm': 'cvar_pg', 'alpha': 0.5, 'max_updates': 2, 'batch_size': 10,
        'hidden_sizes': [16, 16],
        'init_log_std': -1.0, 'run_dir': str(tmp_path)})
    trainer = LocalTrainer(cfg, ENV_HOOKS, log=lambda _: None)
    while not trainer.done:
        trainer.step()
    trainer.finish()
    first, second = rows(tmp_path)
    # The first batch was drawn at the initial log-std; the update then moved it.
    assert float(first['log_std_mean']) == float(first['log_std_max']) == -1.0
    assert float(first['entropy_policy']) == pytest.approx(-1 + 0.5 * (1 + np.log(2 * np.pi)))
    assert float(first['log_std_step']) > 0
    assert float(second['log_std_mean']) == pytest.approx(-1.0, abs=float(first['log_std_step']))


@pytest.mark.skipif(__import__('torch').cuda.is_available(), reason='this machine has CUDA')
def test_device_cuda_without_cuda_is_refused_before_the_run_dir_is_written(tmp_path):
    from mixcvar_ros.core.errors import CoreInputError
    cfg = load_experiment('inverted_pendulum', {**PENDULUM, 'device': 'cuda',
                                                'run_dir': str(tmp_path / 'run')})
    with pytest.raises(CoreInputError, match=r"device is 'cuda' but torch\.cuda\.is_available"):
        LocalTrainer(cfg, ENV_HOOKS, log=lambda line: None)
    assert not (tmp_path / 'run').exists()


def test_pi_neutral_trains_on_the_device_and_the_acting_policy_stays_on_the_cpu(tmp_path):
    run = LocalTrainer(load_experiment('inverted_pendulum', {**PENDULUM, 'run_dir': str(
        tmp_path)}), ENV_HOOKS, log=lambda line: None)
    try:
        device = run.cfg.torch_device()
        trained = [t for m in (run.iql.actor, run.iql.q_nets, run.iql.q_target, run.iql.value)
                   for t in [*m.parameters(), *m.buffers()]]
        assert run.iql.device == device and all(t.device == device for t in trained)
        assert all(t.device.type == 'cpu' for t in run.policy.state_dict().values())
    finally:
        run.finish()


def test_a_checkpoint_written_on_another_device_resumes_here(tmp_path):
    # A run trained with device cuda saved CPU tensors and device 'cuda': it resumes here.
    from mixcvar_ros.core.runs.runstate import load_state, node_state_path, save_state
    values = {**MAZE, 'run_dir': str(tmp_path), 'max_updates': 3}
    first = LocalTrainer(load_experiment('maze', values), ENV_HOOKS, log=lambda line: None)
    while not first.done:
        first.step()
    first.finish()
    path = node_state_path(tmp_path, 3, 'local')
    state = load_state(path, 'local')
    state['run']['config']['device'] = 'cuda'
    save_state(path, 'local', state)
    longer = LocalTrainer(load_experiment('maze', {**values, 'max_updates': 4}), ENV_HOOKS,
                          log=lambda line: None, resume=True)
    assert longer.updates == 3
    longer.step()
    longer.finish()
    assert [int(r['update']) for r in rows(tmp_path)] == [1, 2, 3, 4]
