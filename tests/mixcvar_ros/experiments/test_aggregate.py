"""Aggregation over seeds, on run directories with known metrics (no learner runs here)."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mixcvar_ros.core.runs.metrics import COLUMNS
from mixcvar_ros.experiments.aggregate import aggregate, episodes_to_pass, smooth
from mixcvar_ros.experiments.stats import mean_se
from mixcvar_ros.experiments.runner import RunRecord, plan, write_record


def fake_run(spec, rates, returns, grads, status='done', n=50):
    spec.run_dir.mkdir(parents=True)
    with (spec.run_dir / 'metrics.csv').open('w', newline='') as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        for i, (rate, ret, grad) in enumerate(zip(rates, returns, grads)):
            writer.writerow({'update': i + 1, 'episodes': (i + 1) * n,
                             'env_steps': (i + 1) * n * 20, 'mean_return': ret,
                             'cvar_return': ret - 10, 'risk_averse_rate': rate,
                             'grad_norm': grad, 'mean_w': 0.5, 'final_x': ''})
    write_record(spec.run_dir, RunRecord(spec.name, ['learner'], {}, 0, status=status,
                                         wall_time_s=12.0 + spec.seed))


def test_smooth_is_a_trailing_mean():
    assert np.allclose(smooth(np.array([0.0, 1.0, 2.0, 3.0]), 2), [0.0, 0.5, 1.5, 2.5])
    assert np.allclose(smooth(np.array([1.0, math.nan, 3.0]), 3), [1.0, 1.0, 2.0])


def test_mean_se_over_seeds():
    m, se = mean_se([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5
    assert se == pytest.approx(np.std([1, 2, 3, 4], ddof=1) / 2)
    m, se = mean_se([5.0])
    assert m == 5.0 and math.isnan(se)                      # no SE from one seed
    assert all(math.isnan(v) for v in mean_se([math.nan]))


def test_episodes_to_pass_threshold():
    episodes = np.array([50, 100, 150, 200])
    assert episodes_to_pass(episodes, np.array([0.1, 0.6, 0.4, 0.95]), 0.5) == 100
    assert episodes_to_pass(episodes, np.array([0.1, 0.6, 0.4, 0.95]), 0.9) == 200
    assert episodes_to_pass(episodes, np.array([0.1, 0.2, 0.3, 0.4]), 0.5) is None


def test_aggregate_numbers_and_files(tmp_path):
    specs = plan('maze', ['mix', 'cvar_pg'], [0, 1], tmp_path)
    by = {s.name: s for s in specs}
    fake_run(by['mix-seed0'], [0.0, 0.4, 1.0, 1.0], [1, 2, 3, 4], [1.0, 0.5, 0.2, 0.1])
    fake_run(by['mix-seed1'], [0.0, 0.2, 0.6, 1.0], [3, 4, 5, 6], [1.0, 0.5, 0.2, 0.1])
    fake_run(by['cvar_pg-seed0'], [0, 0, 0, 0], [-90] * 4, [0.0, 0.0, 0.0, 0.3])
    fake_run(by['cvar_pg-seed1'], [0, 0, 0, 0], [-80] * 4, [0.0, 0.0, 0.0, 0.0],
             status='failed')                      # unfinished runs are left out
    summaries = {s.method: s for s in aggregate(specs, tmp_path / 'aggregate', window=1,
                                                final_window=2)}
    mix, cvar = summaries['mix'], summaries['cvar_pg']
    assert mix.seeds == [0, 1] and cvar.seeds == [0]
    # final = mean of the last 2 updates per seed, then over seeds: (3.5, 5.5) -> 4.5 +- 1.0
    assert mix.final_return == pytest.approx((4.5, 1.0))
    assert mix.final_risk_averse_rate == pytest.approx((0.9, 0.1))
    assert mix.episodes_to_rate == {'0.5': [150.0, 150.0], '0.9': [150.0, 200.0]}
    assert cvar.zero_grad_fraction[0] == pytest.approx(0.75)
    assert math.isnan(cvar.zero_grad_fraction[1])              # one seed: no SE
    assert mix.wall_time_s == [12.0, 13.0]
    out = tmp_path / 'aggregate'
    with (out / 'curves.csv').open() as fh:
        rows = [r for r in csv.DictReader(fh) if r['method'] == 'mix']
    assert [float(r['risk_averse_rate_mean']) for r in rows] == pytest.approx(
        [0.0, 0.3, 0.8, 1.0])
    assert float(rows[1]['risk_averse_rate_se']) == pytest.approx(0.1)
    assert json.loads((out / 'summary.json').read_text())['methods'][0]['method'] == 'mix'
    summary = (out / 'summary.md').read_text()
    assert '| mix | 2 | 200 | 4.50 ± 1.00 |' in summary
    assert '| cvar_pg | 1 | 200 | -90.00 | -100.00 |' in summary       # no '± 0.00'
    json.loads((out / 'summary.json').read_text(), parse_constant=pytest.fail)   # no NaN
    for name in ('learning_curves.png', 'grad_norm.png', 'quantile_function.png'):
        assert (out / name).stat().st_size > 10_000


def test_off_policy_runs_alone_get_no_gradient_figure(tmp_path, recwarn):
    """SAC logs no policy-gradient norm: no empty grad_norm.png, and no matplotlib warning."""
    specs = plan('inverted_pendulum', ['sac'], [0, 1], tmp_path)
    for spec in specs:
        fake_run(spec, [0.1, 0.2, 0.3], [1, 2, 3], [float('nan')] * 3)
    aggregate(specs, tmp_path / 'aggregate', window=1, final_window=2)
    assert (tmp_path / 'aggregate' / 'learning_curves.png').stat().st_size > 10_000
    assert not (tmp_path / 'aggregate' / 'grad_norm.png').exists()
    assert not [w for w in recwarn if 'legend' in str(w.message)]


def test_the_quantile_function_is_sampled_once_per_setting(tmp_path, monkeypatch):
    """Fig. 2c does not depend on the runs: its returns are kept and reused while they fit."""
    from mixcvar_ros.experiments import figures

    calls = []
    real = figures.initial_returns

    def counting(*args):
        calls.append(args)
        return real(*args)
    monkeypatch.setattr(figures, 'initial_returns', counting)
    path = tmp_path / 'quantile_function.png'
    figures.maze_quantile_function(path, episodes=60)
    first = path.with_suffix('.json').read_text()
    figures.maze_quantile_function(path, episodes=60)
    assert len(calls) == 2 and path.with_suffix('.json').read_text() == first  # reused
    figures.maze_quantile_function(path, episodes=80)
    assert len(calls) == 4 and path.is_file()                                  # resampled
    returns = json.loads(path.with_suffix('.json').read_text())['returns']
    assert [len(r) for r in returns.values()] == [80, 80]
    assert all(r == sorted(r) for r in returns.values())


def test_every_panel_of_every_figure_says_what_its_y_axis_is(tmp_path, monkeypatch):
    """Learning curves (aggregate and per run), test-set and evaluation panels: a y label each."""
    from matplotlib.figure import Figure

    from mixcvar_ros.core.runs.plots import plot_evaluations, plot_run
    from mixcvar_ros.experiments.figures import test_set_figure

    drawn = {}
    real = Figure.savefig

    def savefig(fig, path, *args, **kwargs):
        drawn[Path(path).name] = [ax for ax in fig.axes if ax.has_data()
                                  and ax.get_label() != '<colorbar>']
        return real(fig, path, *args, **kwargs)
    monkeypatch.setattr(Figure, 'savefig', savefig)
    specs = plan('inverted_pendulum', ['mix', 'sac'], [0], tmp_path)
    for spec in specs:
        fake_run(spec, [0.1, 0.2, 0.3], [1, 2, 3], [0.5, 0.4, 0.3])
    aggregate(specs, tmp_path / 'aggregate', window=1, final_window=2)
    curves = {'episodes': np.array([10, 20])} | {
        key: np.array([[1.0, 2.0], [2.0, 3.0]]) for key in (
            'sampled_mean_return', 'sampled_cvar_return', 'greedy_mean_return',
            'greedy_cvar_return')}
    test_set_figure('driving', {'mix': curves}, tmp_path / 'test_set.png')
    plot_run(specs[0].run_dir, 'title', 'final X > 0 rate')
    (specs[0].run_dir / 'eval.csv').write_text(
        'update,episodes,policy,mean_return,cvar_return,risk_averse_rate,final_x\n'
        '1,50,sampled,1.0,0.5,0.2,\n2,100,sampled,2.0,1.0,0.4,\n')
    plot_evaluations(specs[0].run_dir, 'title')
    assert {'learning_curves.png', 'grad_norm.png', 'test_set.png', 'evaluation.png'} <= set(
        drawn)
    for name, axes in drawn.items():
        assert axes and all(ax.get_ylabel().strip() for ax in axes), name
