"""The local engine resumes exactly: a run stopped after a checkpoint ends as one that was not."""

from __future__ import annotations

import csv

import pytest

from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.experiment import load_experiment
from mixcvar_ros.core.runstate import RunDirError
from mixcvar_ros.core.trainer import LocalTrainer

PENDULUM = {'batch_size': 6, 'iql_every': 2, 'iql_transitions': 512, 'iql_batch_size': 32,
            'hidden_sizes': [32, 32], 'checkpoint_every': 3, 'max_updates': 8}
MAZE = {'batch_size': 10, 'num_envs': 4, 'checkpoint_every': 3, 'max_updates': 8}


def rows(run_dir):
    """Return metrics.csv without the wall-clock column."""
    with (run_dir / 'metrics.csv').open() as fh:
        return [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in csv.DictReader(fh)]


@pytest.mark.parametrize('domain, values', [('maze', MAZE), ('inverted_pendulum', PENDULUM)])
def test_a_stopped_run_resumes_exactly(tmp_path, domain, values):
    whole = LocalTrainer(load_experiment(domain, {**values, 'run_dir': str(tmp_path / 'a')}),
                         log=lambda line: None)
    while not whole.done:
        whole.step()
    whole.finish()
    stopped = LocalTrainer(load_experiment(domain, {**values, 'run_dir': str(tmp_path / 'b')}),
                           log=lambda line: None)
    for _ in range(5):                 # past the checkpoint at 3, then gone without finishing
        stopped.step()
    stopped.env.close()
    with pytest.raises(RunDirError, match='already holds a run'):
        LocalTrainer(load_experiment(domain, {**values, 'run_dir': str(tmp_path / 'b')}))
    resumed = LocalTrainer(load_experiment(domain, {**values, 'run_dir': str(tmp_path / 'b')}),
                           log=lambda line: None, resume=True)
    assert resumed.updates == 3 and len(rows(tmp_path / 'b')) == 3
    while not resumed.done:
        resumed.step()
    resumed.finish()
    assert rows(tmp_path / 'b') == rows(tmp_path / 'a')
    if domain == 'inverted_pendulum':
        assert int(rows(tmp_path / 'b')[-1]['iql_updates']) == 3    # IQL ran past the stop


def test_a_resume_may_extend_the_budget_but_not_change_the_run(tmp_path):
    values = {**MAZE, 'run_dir': str(tmp_path), 'max_updates': 3}
    first = LocalTrainer(load_experiment('maze', values), log=lambda line: None)
    while not first.done:
        first.step()
    first.finish()
    with pytest.raises(CheckpointError, match=r'seed is 1 here, 0 in the run'):
        LocalTrainer(load_experiment('maze', {**values, 'seed': 1}), resume=True)
    longer = LocalTrainer(load_experiment('maze', {**values, 'max_updates': 5}),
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
    from mixcvar_ros.core.trainer import LocalTrainer

    def train(name, **extra):
        cfg = load_experiment('inverted_pendulum', {
            'max_updates': 4, 'batch_size': 4, 'hidden_sizes': [16, 16], 'iql_every': 2,
            'iql_transitions': 512, 'run_dir': str(tmp_path / name), **extra})
        trainer = LocalTrainer(cfg, log=lambda _: None)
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
