"""OffPolicyRun and OffPolicyActor: step accounting, rows, budgets, checkpoints, acting rules."""

import csv
import dataclasses

import gymnasium
import numpy as np
import pytest
import torch

from mixcvar_ros.core.runs.checkpoint import read_info
from mixcvar_ros.core.data.episodes import Episode
from mixcvar_ros.core.errors import CheckpointError, CoreInputError
from mixcvar_ros.core.experiment import load_experiment
from mixcvar_ros.core.models.actor import OffPolicyActor
from mixcvar_ros.core.runs.build import check_supported, supported_algorithms
from mixcvar_ros.core.runs.offpolicy import OffPolicyRun

PENDULUM = (gymnasium.spaces.Box(-np.inf, np.inf, (4,)), gymnasium.spaces.Box(-3.0, 3.0, (1,)))
LANDER = (gymnasium.spaces.Box(-10.0, 10.0, (8,)), gymnasium.spaces.Discrete(4))
SMALL = {'learning_starts': 20, 'log_every_steps': 25, 'replay_batch_size': 8,
         'hidden_sizes': [16, 16], 'n_quantiles': 8}


def config(experiment, algorithm, **overrides):
    """Return a small config of a domain and algorithm."""
    return load_experiment(experiment, {'algorithm': algorithm, **SMALL, **overrides})


def at(cfg, run_dir):
    """Return the config with its run_dir set."""
    return dataclasses.replace(cfg, run_dir=str(run_dir))


def feed(run, steps, width=1, rng=None, k=False, discrete=False):
    """Give the run `steps` vector steps of random transitions, `width` slots each."""
    rng = rng or np.random.default_rng(0)
    obs_dim = run.buffer.obs_dim
    for _ in range(steps):
        actions = (rng.integers(0, 4, (width, 1)).astype(float) if discrete
                   else rng.uniform(-3, 3, (width, 1)))
        version = np.full(width, run.weights_version if run.env_steps >= 20 else -1)
        run.add_steps(rng.normal(size=(width, obs_dim)), actions, rng.normal(size=width),
                      rng.normal(size=(width, obs_dim)), rng.random(width) < 0.05,
                      rng.normal(size=width) if k else None, version)


def rows(run_dir):
    """Return metrics.csv as dicts."""
    with (run_dir / 'metrics.csv').open() as fh:
        return list(csv.DictReader(fh))


def test_what_each_kind_of_space_supports():
    assert supported_algorithms(*PENDULUM)[-3:] == ('sac', 'drl_mkv', 'drl_lim')
    assert 'sac' not in supported_algorithms(*LANDER)
    maze = (gymnasium.spaces.Discrete(36), gymnasium.spaces.Discrete(4))
    assert supported_algorithms(*maze) == ('mix', 'cvar_pg', 'reinforce')
    with pytest.raises(CoreInputError, match="'sac' cannot run on lunar_lander .* it supports "
                                             "mix, cvar_pg, reinforce, drl_mkv, drl_lim"):
        check_supported(config('lunar_lander', 'sac'), *LANDER)


def test_rows_updates_and_the_budget_follow_env_steps(tmp_path):
    run = OffPolicyRun(config('inverted_pendulum', 'sac', max_env_steps=110,
                              run_dir=str(tmp_path / 'run')), *PENDULUM, log=lambda _: None)
    feed(run, 60)
    assert run.updates == 40 and len(run.buffer) == 60 and not run.done
    episode = Episode(np.zeros((3, 4)), np.zeros((3, 1)), np.array([1.0, 2.0, 3.0]),
                      np.zeros(4), True, info={'noisy_steps': 1})
    run.add_episodes([episode, Episode(np.zeros((3, 4)), np.zeros((3, 1)),
                                       np.array([-4.0, 0, 0]), np.zeros(4), True,
                                       info={'noisy_steps': 0})])
    feed(run, 50)
    assert run.done and run.env_steps == 110 and run.updates == 90
    run.finish()
    table = rows(tmp_path / 'run')
    # A row at 25, 50, 75, 100 env steps and the budget's last one at 110.
    assert [int(r['env_steps']) for r in table] == [25, 50, 75, 100, 110]
    assert [int(r['update']) for r in table] == [5, 30, 55, 80, 90]
    # The two episodes ended between the rows at 50 and 75: only that row reports them.
    assert table[2]['episodes'] == '2' and float(table[2]['mean_return']) == 1.0
    assert float(table[2]['risk_averse_rate']) == pytest.approx(1 - 1 / 6)
    assert table[1]['mean_return'] == 'nan' and table[3]['mean_return'] == 'nan'
    assert int(table[-1]['policy_version']) == 110 and table[-1]['mean_w'] == 'nan'


def test_updates_per_step_and_slots_multiply_updates(tmp_path):
    run = OffPolicyRun(config('inverted_pendulum', 'drl_mkv', max_env_steps=400,
                              updates_per_step=2, run_dir=str(tmp_path / 'run')), *PENDULUM,
                       log=lambda _: None)
    feed(run, 10, width=4)          # 40 env steps: 20 past learning_starts, 2 updates each
    assert run.env_steps == 40 and run.updates == 40


def test_the_weights_version_and_the_lag_seen(tmp_path):
    run = OffPolicyRun(config('inverted_pendulum', 'sac', max_env_steps=100,
                              weights_every_steps=4, run_dir=str(tmp_path / 'run')), *PENDULUM,
                       log=lambda _: None)
    changed = [run.add_steps(np.zeros((1, 4)), np.zeros((1, 1)), np.zeros(1), np.zeros((1, 4)),
                             np.zeros(1, bool), None, np.array([run.weights_version]))
               for _ in range(8)]
    assert changed == [False, False, False, True] * 2 and run.weights_version == 2
    # Actions of version 0 taken after 8 env steps: 8 steps behind.
    run.add_steps(np.zeros((1, 4)), np.zeros((1, 1)), np.zeros(1), np.zeros((1, 4)),
                  np.zeros(1, bool), None, np.array([0]))
    assert run.max_lag == 8
    info, _ = read_info(run.policy_blob())
    assert (info.component, info.version) == ('sac_actor', 2)


def test_checkpoints_hold_every_network_and_deploy(tmp_path):
    cfg = config('lunar_lander', 'drl_lim', max_env_steps=50)
    run = OffPolicyRun(at(cfg, tmp_path / 'run'), *LANDER, log=lambda _: None)
    feed(run, 50, k=True, discrete=True)
    run.finish()
    folder = tmp_path / 'run' / 'checkpoints'
    names = {p.name for p in folder.glob('*.safetensors')}
    assert {'policy.safetensors', 'drl_lim_critic.safetensors',
            'drl_lim_critic_target.safetensors'} <= names
    actor = OffPolicyActor(cfg, *LANDER)
    assert actor.load_file(str(folder / 'policy.safetensors')).version == 50
    obs = np.random.default_rng(1).normal(size=(5, 8)).astype(np.float32)
    k = actor.initial_k(obs)
    assert k.shape == (5,) and np.all(np.isfinite(k))
    greedy = actor.act(obs, k, 50, True, torch.Generator().manual_seed(0))
    again = actor.act(obs, k, 50, True, torch.Generator().manual_seed(9))
    assert greedy.shape == (5, 1) and np.array_equal(greedy, again)


def test_uniform_actions_before_learning_starts_are_seeded_and_in_the_box():
    actor = OffPolicyActor(config('inverted_pendulum', 'sac'), *PENDULUM)
    first = actor.act(np.zeros((500, 4)), None, -1, False, torch.Generator().manual_seed(3))
    again = actor.act(np.zeros((500, 4)), None, -1, False, torch.Generator().manual_seed(3))
    assert np.array_equal(first, again) and first.shape == (500, 1)
    assert -3.0 <= first.min() < -2.5 and 2.5 < first.max() <= 3.0
    lander = OffPolicyActor(config('lunar_lander', 'drl_mkv'), *LANDER)
    picks = lander.act(np.zeros((400, 8)), None, -1, False, torch.Generator().manual_seed(3))
    assert set(np.unique(picks).tolist()) == {0.0, 1.0, 2.0, 3.0}


def test_budgets_default_to_the_paper():
    assert config('lunar_lander', 'drl_mkv').env_step_budget == 2_000_000
    assert config('half_cheetah', 'sac').env_step_budget == 1_000_000
    assert config('maze', 'mix').env_step_budget == 0


def feed_steps(run, start, stop):
    """Give the run env steps [start, stop), each a function of its index alone."""
    for step in range(start, stop):
        rng = np.random.default_rng(step)
        run.add_steps(rng.normal(size=(1, 4)), rng.uniform(-3, 3, (1, 1)), rng.normal(size=1),
                      rng.normal(size=(1, 4)), rng.random(1) < 0.05, rng.normal(size=1),
                      np.array([step if step >= 20 else -1]))


@pytest.mark.parametrize('algorithm', ['sac', 'drl_lim'])
def test_a_resumed_run_continues_exactly_from_its_state(tmp_path, algorithm):
    cfg = config('inverted_pendulum', algorithm, max_env_steps=110, state_every_steps=50,
                 replay_size=80)
    # The same transitions to a run that never stops and to one stopped at 75 and resumed.
    whole = OffPolicyRun(at(cfg, tmp_path / 'whole'), *PENDULUM, log=lambda _: None)
    feed_steps(whole, 0, 110)
    whole.finish()
    stopped = OffPolicyRun(at(cfg, tmp_path / 'run'), *PENDULUM, log=lambda _: None)
    feed_steps(stopped, 0, 75)      # a row at 75; the state is that of the row at 50
    stopped.metrics.close()         # the process dies here
    with pytest.raises(Exception, match='holds a run'):
        OffPolicyRun(at(cfg, tmp_path / 'run'), *PENDULUM, log=lambda _: None)
    resumed = OffPolicyRun(at(cfg, tmp_path / 'run'), *PENDULUM, log=lambda _: None,
                           resume=True)
    assert (resumed.env_steps, resumed.updates, len(resumed.buffer)) == (50, 30, 50)
    assert [int(r['env_steps']) for r in rows(tmp_path / 'run')] == [25, 50]
    feed_steps(resumed, 50, 110)    # past the ring's 80: the oldest rows are overwritten
    resumed.finish()

    def table(name):
        return [{k: v for k, v in r.items() if k != 'wall_time_s'}
                for r in rows(tmp_path / name)]
    assert table('run') == table('whole')
    assert [int(r['env_steps']) for r in table('run')] == [25, 50, 75, 100, 110]
    for name, tensor in resumed.acting.state_dict().items():
        assert torch.equal(tensor, whole.acting.state_dict()[name]), name


def test_resume_refuses_other_settings(tmp_path):
    run = OffPolicyRun(config('inverted_pendulum', 'sac', max_env_steps=60,
                              run_dir=str(tmp_path / 'run')), *PENDULUM, log=lambda _: None)
    feed_steps(run, 0, 30)
    run.finish()
    with pytest.raises(CheckpointError, match='sac_lr is 0.001 here, 0.0003 in the run'):
        OffPolicyRun(config('inverted_pendulum', 'sac', max_env_steps=60, sac_lr=1e-3,
                            run_dir=str(tmp_path / 'run')), *PENDULUM, log=lambda _: None,
                     resume=True)


def test_rollout_actor_runs_whole_episodes_with_k(tmp_path):
    from mixcvar_ros.core.data.collect import rollout_actor
    from sim_bridge.vector import VectorEnv
    cfg = config('lunar_lander', 'drl_lim', max_env_steps=30)
    run = OffPolicyRun(at(cfg, tmp_path / 'run'), *LANDER, log=lambda _: None)
    feed(run, 30, k=True, discrete=True)
    run.finish()
    env = VectorEnv(cfg.env_id, 3, 7, cfg.env_kwargs())
    try:
        actor = OffPolicyActor(cfg, env.single_observation_space, env.single_action_space)
        actor.load_file(str(tmp_path / 'run' / 'checkpoints' / 'policy.safetensors'))
        episodes = rollout_actor(actor, env, 4, 30, seed=1)
    finally:
        env.close()
    assert len(episodes) == 4
    assert all(e.length == len(e.observations) == len(e.actions) > 0 for e in episodes)
    assert all(set(np.unique(e.actions).tolist()) <= {0.0, 1.0, 2.0, 3.0} for e in episodes)


def test_a_non_finite_update_is_skipped_and_the_run_goes_on(tmp_path):
    from mixcvar_ros.core.errors import NonFiniteUpdateError
    said = []
    run = OffPolicyRun(config('inverted_pendulum', 'sac', max_env_steps=40,
                              run_dir=str(tmp_path / 'run')), *PENDULUM, log=said.append)
    update, calls = run.agent.update, []

    def sometimes_nan(batch):
        calls.append(1)
        if len(calls) == 3:
            raise NonFiniteUpdateError('SAC update 2: non-finite q_loss (nan)')
        return update(batch)
    run.agent.update = sometimes_nan
    feed(run, 40)
    assert run.updates == 20 and run.skipped_updates == 1 and run.agent.updates == 19
    assert any('non-finite q_loss' in line for line in said)


@pytest.mark.skipif(torch.cuda.is_available(), reason='this machine has CUDA')
def test_device_cuda_without_cuda_is_refused_before_the_run_dir_is_written(tmp_path):
    with pytest.raises(CoreInputError, match=r"device is 'cuda' but torch\.cuda\.is_available"):
        OffPolicyRun(config('inverted_pendulum', 'sac', max_env_steps=60, device='cuda',
                            run_dir=str(tmp_path / 'run')), *PENDULUM, log=lambda _: None)
    assert not (tmp_path / 'run').exists()


def tree_tensors(tree):
    """Yield every tensor of a nested state tree."""
    if isinstance(tree, torch.Tensor):
        yield tree
    elif isinstance(tree, dict):
        for value in tree.values():
            yield from tree_tensors(value)
    elif isinstance(tree, (list, tuple)):
        for value in tree:
            yield from tree_tensors(value)


@pytest.mark.parametrize('algorithm', ['sac', 'drl_lim'])
def test_the_networks_train_on_the_device_and_leave_it_as_cpu_tensors(tmp_path, algorithm):
    from mixcvar_ros.core.runs.offpolicy import resume_state_path
    from mixcvar_ros.core.runs.runstate import load_state
    cfg = config('inverted_pendulum', algorithm, max_env_steps=60, run_dir=str(tmp_path))
    run = OffPolicyRun(cfg, *PENDULUM, log=lambda _: None)
    feed_steps(run, 0, 60)
    run.finish()
    device = cfg.torch_device()
    assert cfg.device == 'cpu' and run.agent.device == device
    trained = [t for module in run.agent.modules().values()
               for t in [*module.parameters(), *module.buffers()]]
    moments = [t for name in ('q_optimizer', 'actor_optimizer', 'critic_optimizer')
               for s in getattr(getattr(run.agent, name, None), 'state', {}).values()
               for t in s.values()]
    assert trained and moments and all(t.device == device for t in trained + moments)
    files = sorted((tmp_path / 'checkpoints').glob('*.safetensors'))
    blobs = [read_info(run.policy_blob())[1]] + [read_info(p.read_bytes())[1] for p in files]
    assert len(files) == len(run.agent.modules()) + 1
    assert all(t.device.type == 'cpu' for blob in blobs for t in blob.values())
    state = load_state(resume_state_path(tmp_path), 'offpolicy')
    assert all(t.device.type == 'cpu' for t in tree_tensors(state['agent']))


def test_a_state_written_on_another_device_resumes_here(tmp_path):
    # A run trained with device cuda wrote CPU tensors and device 'cuda' into its state: it
    # resumes on the cpu (and a cpu one on cuda) where any other read-only setting is refused.
    from mixcvar_ros.core.runs.offpolicy import resume_state_path
    from mixcvar_ros.core.runs.runstate import load_state, save_state
    cfg = config('inverted_pendulum', 'sac', max_env_steps=110, state_every_steps=50,
                 run_dir=str(tmp_path / 'run'))
    whole = OffPolicyRun(at(cfg, tmp_path / 'whole'), *PENDULUM, log=lambda _: None)
    feed_steps(whole, 0, 110)
    whole.finish()
    stopped = OffPolicyRun(cfg, *PENDULUM, log=lambda _: None)
    feed_steps(stopped, 0, 75)
    stopped.metrics.close()
    path = resume_state_path(tmp_path / 'run')
    state = load_state(path, 'offpolicy')
    assert state['config']['device'] == 'cpu'
    state['config']['device'] = 'cuda'
    save_state(path, 'offpolicy', state)
    resumed = OffPolicyRun(cfg, *PENDULUM, log=lambda _: None, resume=True)
    feed_steps(resumed, 50, 110)
    resumed.finish()
    for name, tensor in resumed.acting.state_dict().items():
        assert torch.equal(tensor, whole.acting.state_dict()[name]), name
