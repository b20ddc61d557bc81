"""Grids, the selection rule and the campaign on the local pool (the ROS-free engine here)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from test_aggregate import fake_run

from mixcvar_ros.core.runs.metrics import read_metrics
from mixcvar_ros.experiments.__main__ import main
from mixcvar_ros.experiments.grid import GridError, grid_points, parse_grid, point_label
from mixcvar_ros.experiments.runner import plan, read_record
from mixcvar_ros.experiments.selection import (Criterion, parse_criterion, select,
                                               SelectionError)

REPO = Path(__file__).resolve().parents[3]


def test_axes_points_and_labels():
    axes = parse_grid(['lr=0.01,1e-3', 'hidden_sizes=[64, 64],[32]'])
    assert axes == (('lr', ('0.01', '0.001')), ('hidden_sizes', ('[64, 64]', '[32]')))
    points = grid_points(axes)
    assert len(points) == 4 and points[1] == (('lr', '0.01'), ('hidden_sizes', '[32]'))
    assert point_label(points[0]) == 'lr=0.01,hidden_sizes=[64,64]'
    assert grid_points(()) == [()] and point_label(()) == ''


@pytest.mark.parametrize('items, fixed, message', [
    (['lr'], (), 'expects NAME=V1,V2'),
    (['lr=0.1,'], (), 'expects NAME=V1,V2'),
    (['lr=0.1,abc'], (), "--grid lr=abc: lr must be of type float"),
    (['nonsense=1,2'], (), 'no such parameter'),
    (['seed=1,2'], (), 'the runner sets'),
    (['lr=0.1,1e-1'], (), 'a value is listed twice'),
    (['lr=0.1', 'lr=0.2'], (), 'given twice'),
    (['lr=0.1,0.2'], ('lr',), 'also given with --set'),
])
def test_bad_axes_are_refused(items, fixed, message):
    with pytest.raises(GridError, match='--grid') as caught:
        parse_grid(items, fixed)
    assert message in str(caught.value)


def test_plan_puts_each_point_in_its_folder(tmp_path):
    points = grid_points(parse_grid(['lr=0.01,0.1']))
    specs = plan('maze', ['mix', 'cvar_pg'], [0, 1], tmp_path, (('max_updates', '5'),),
                 points=points)
    assert [s.label for s in specs[:4]] == ['lr=0.01/mix-seed0', 'lr=0.01/cvar_pg-seed0',
                                            'lr=0.1/mix-seed0', 'lr=0.1/cvar_pg-seed0']
    assert specs[2].run_dir == tmp_path / 'lr=0.1' / 'mix-seed0'
    command = specs[2].command('python')
    assert command.index('lr:=0.1') > command.index('max_updates:=5')
    assert specs[2].config().lr == 0.1
    assert plan('maze', ['mix'], [0], tmp_path)[0].run_dir == tmp_path / 'mix-seed0'


def test_selection_by_final_and_by_auc(tmp_path):
    specs = plan('maze', ['mix'], [0, 1], tmp_path,
                 points=grid_points(parse_grid(['lr=0.01,0.1,0.001'])))
    by = {s.label: s for s in specs}
    # lr=0.01 ends highest; lr=0.1 is higher on average over the curve; lr=0.001 diverged.
    curves = {'lr=0.01': ([0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.2, 0.8]),
              'lr=0.1': ([0.7, 0.7, 0.7, 0.7], [0.6, 0.6, 0.6, 0.6]),
              'lr=0.001': ([0.9, 0.9, 0.9, math.nan], [math.nan] * 4)}
    for point, per_seed in curves.items():
        for seed, rates in enumerate(per_seed):
            fake_run(by[f'{point}/mix-seed{seed}'], rates, [1.0] * 4, [1.0] * 4)
    final = select(specs, Criterion('risk_averse_rate', 'final', final_window=1))['mix']
    assert final.chosen == 'lr=0.01' and final.chosen_values == {'lr': '0.01'}
    scores = {p.point: p for p in final.points}
    assert scores['lr=0.01'].scores == [1.0, 0.8] and scores['lr=0.01'].mean == pytest.approx(0.9)
    assert scores['lr=0.01'].se == pytest.approx(0.1)
    assert math.isnan(scores['lr=0.001'].mean)                  # never chosen
    auc = select(specs, Criterion('risk_averse_rate', 'auc'))['mix']
    assert auc.chosen == 'lr=0.1'
    assert {p.point: p.mean for p in auc.points}['lr=0.01'] == pytest.approx((0.25 + 0.25) / 2)


def test_a_tie_goes_to_the_first_point_and_unfinished_runs_block_the_choice(tmp_path):
    specs = plan('maze', ['mix'], [0], tmp_path, points=grid_points(parse_grid(['lr=0.1,0.2'])))
    fake_run(specs[0], [0.5], [1.0], [1.0])
    fake_run(specs[1], [0.5], [1.0], [1.0], status='failed')
    waiting = select(specs, parse_criterion('risk_averse_rate'))['mix']
    assert waiting.chosen is None and 'lr=0.2 seeds [0]' in waiting.reason
    record = json.loads((specs[1].run_dir / 'run.json').read_text())
    (specs[1].run_dir / 'run.json').write_text(json.dumps({**record, 'status': 'done'}))
    assert select(specs, parse_criterion('risk_averse_rate'))['mix'].chosen == 'lr=0.1'
    for bad, message in (('grad_norm', 'the metric must be one of'),
                         ('cvar_return:best', 'after the colon comes one of')):
        with pytest.raises(SelectionError, match=message):
            parse_criterion(bad)


def experiments(tmp_path, *args):
    return subprocess.run([sys.executable, '-m', 'mixcvar_ros.experiments', 'maze',
                           '--out', str(tmp_path / 'maze'), *args], cwd=REPO,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize('args, message', [
    (['--cpus-per-run', '2'], '--cpus-per-run: only with --backend ray'),
    (['--no-shared-fs', '--address', 'x:1'], '--address, --no-shared-fs: only with'),
    (['--backend', 'ray', '--jobs', '2'], '--jobs is the local pool'),
    (['--backend', 'ray', '--collect-bags'], '--collect-bags only with --no-shared-fs'),
    (['--grid', 'lr=0.1,0.2', '--then-seeds', '2'], '--then-seeds needs --select'),
    (['--select', 'cvar_return'], '--select needs --grid'),
    (['--grid', 'lr=0.1,0.2', '--select', 'grad_norm'], 'the metric must be one of'),
    (['--grid', 'lr=x,0.2'], '--grid lr=x: lr must be of type float'),
])
def test_bad_campaign_options_exit_2_before_any_run(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as caught:
        main(['maze', '--out', str(tmp_path / 'maze'), *args])
    stderr = capsys.readouterr().err
    assert caught.value.code == 2 and message in stderr, stderr
    assert not (tmp_path / 'maze').exists()


def test_a_grid_campaign_on_the_local_pool_selects_then_runs_more_seeds(tmp_path):
    args = ['--engine', 'local', '--methods', 'mix', '--seeds', '2', '--jobs', '2',
            '--grid', 'lr=0.01,0.5', '--set', 'max_updates=4', '--set', 'batch_size=10',
            '--select', 'mean_return:auc', '--then-seeds', '1', '--no-tensorboard']
    first = experiments(tmp_path, *args)
    assert first.returncode == 0, first.stdout + first.stderr
    out = tmp_path / 'maze'
    selection = json.loads((out / 'aggregate' / 'selection.json').read_text())['mix']
    scores = {p['point']: p for p in selection['points']}
    assert scores.keys() == {'lr=0.01', 'lr=0.5'} and selection['criterion'] == 'mean_return:auc'
    for point, score in scores.items():            # the numbers that decided it, per seed
        assert score['seeds'] == [0, 1]
        assert score['scores'] == pytest.approx([
            sum(r['mean_return'] for r in read_metrics(out / point / f'mix-seed{s}' /
                                                       'metrics.csv')) / 4 for s in (0, 1)])
    best = max(scores.values(), key=lambda p: p['mean'])['point']
    assert selection['chosen'] == best
    then = out / best / 'mix-seed2'                          # the further seed, at the choice
    assert read_record(then).status == 'done' and read_record(then).overrides['lr'] == \
        best.split('=')[1]
    assert not any((out / p / 'mix-seed2').exists() for p in scores if p != best)
    summary = (out / 'aggregate' / 'summary.md').read_text()
    for heading in ('## Grid point lr=0.01 (seeds 0, 1)', '## Grid point lr=0.5 (seeds 0, 1)',
                    '## Selection', '## Each method at its chosen point (seeds 2)'):
        assert heading in summary
    assert json.loads((out / 'aggregate' / 'selected' / 'summary.json').read_text())[
        'methods'][0]['seeds'] == [2]
    again = experiments(tmp_path, *args)                   # everything done: all skipped
    assert again.returncode == 0, again.stdout + again.stderr
    assert '4 of 4 runs already done: skipped' in again.stdout
    assert '1 of 1 runs already done: skipped' in again.stdout


def test_the_local_backend_does_not_import_ray(tmp_path):
    code = ('import sys; from mixcvar_ros.experiments.__main__ import main; '
            f'main(["maze", "--aggregate-only", "--out", {str(tmp_path)!r}]); '
            'print(sorted(m for m in sys.modules if m.split(".")[0] == "ray"))')
    result = subprocess.run([sys.executable, '-c', code], cwd=REPO, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == '[]'
