"""core.runs.metrics: a run's TensorBoard events (scalars of every column, w(s), IQL's losses)."""

from __future__ import annotations

import math

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from mixcvar_ros.core.experiment import load_experiment
from mixcvar_ros.core.runs.metrics import read_metrics
from mixcvar_ros.core.runs.local import LocalTrainer
from sim_bridge.hooks import ENV_HOOKS


def events(folder):
    """Load every scalar and histogram of the event files in folder."""
    found = EventAccumulator(str(folder), size_guidance={'scalars': 0, 'histograms': 0})
    found.Reload()
    return found


def train(tmp_path, domain, values, **kwargs):
    run = LocalTrainer(load_experiment(domain, {**values, 'run_dir': str(tmp_path)}), ENV_HOOKS,
                       log=lambda line: None, tensorboard=True, **kwargs)
    while not run.done:
        run.step()
    run.finish()
    return read_metrics(tmp_path / 'metrics.csv')


def test_every_metrics_column_is_a_scalar_and_w_a_histogram(tmp_path):
    rows = train(tmp_path, 'maze', {'batch_size': 10, 'num_envs': 4, 'max_updates': 3})
    found = events(tmp_path / 'tb')
    tags = set(found.Tags()['scalars'])
    numeric = [k for k, v in rows[-1].items() if k != 'update' and math.isfinite(v)]
    assert {f'metrics/{k}' for k in numeric} <= tags
    for column in ('cvar_return', 'mean_return', 'mean_w', 'env_steps'):
        points = found.Scalars(f'metrics/{column}')
        assert [p.step for p in points] == [1, 2, 3]
        assert [p.value for p in points] == pytest.approx([r[column] for r in rows], rel=1e-6)
    histograms = found.Histograms('w')
    assert [h.step for h in histograms] == [1, 2, 3]
    for h, row in zip(histograms, rows):
        value = h.histogram_value
        assert 0.0 <= value.min <= value.max <= 1.0
        # The histogram is over the batch's states; its mean is the row's mean_w.
        assert value.sum / value.num == pytest.approx(row['mean_w'], abs=1e-5)


def test_iql_losses_and_a_resume_that_hides_what_the_stopped_run_logged(tmp_path):
    values = {'batch_size': 6, 'iql_every': 2, 'iql_transitions': 512, 'iql_batch_size': 32,
              'hidden_sizes': [32, 32], 'checkpoint_every': 2, 'max_updates': 5}
    stopped = LocalTrainer(load_experiment('inverted_pendulum', {**values,
                                                                 'run_dir': str(tmp_path)}),
                           ENV_HOOKS, log=lambda line: None, tensorboard=True)
    for _ in range(3):                  # past the checkpoint at 2, then gone without finishing
        stopped.step()
    stopped.tensorboard.close()
    stopped.env.close()
    train(tmp_path, 'inverted_pendulum', values, resume=True)
    found = events(tmp_path / 'tb')
    # purge_step: TensorBoard drops the stopped run's update 3, which the resumed run redid.
    assert [p.step for p in found.Scalars('metrics/cvar_return')] == [1, 2, 3, 4, 5]
    losses = found.Scalars('iql/q_loss')
    assert [p.step for p in losses] == [1, 2]             # after updates 2 and 4, not after 5
    assert all(math.isfinite(p.value) and p.value >= 0 for p in losses)
    assert {'iql/v_loss', 'iql/actor_loss'} <= set(found.Tags()['scalars'])
