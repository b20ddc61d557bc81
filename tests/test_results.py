"""docs/results.md's protocol tables are what `--aggregate-only` rebuilds from the kept data."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / 'docs' / 'results' / 'data'
RESULTS = (REPO / 'docs' / 'results.md').read_text()


def seeds_and_methods(campaign: Path, only: str | None = None) -> tuple[list[str], int]:
    """Return the methods kept for a campaign (in the runner's order) and the seed count."""
    runs = [re.fullmatch(r'(\w+)-seed(\d+)', p.name) for p in campaign.iterdir() if p.is_dir()]
    runs = [m for m in runs if m and only in (None, m[1])]
    methods = sorted({m[1] for m in runs}, key=['mix', 'cvar_pg', 'reinforce'].index)
    return methods, 1 + max(int(m[2]) for m in runs)


def table_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith('| ') and '---' not in line]


@pytest.mark.parametrize('domain, campaign, only, evaluate, settings', [
    ('inverted_pendulum', 'inverted_pendulum', None, 100, []),
    ('driving', 'driving_diagnosis', None, 1000, []),
    # A chosen cell on all its seeds (the grid's two and the further ones), for the chosen method.
    ('lunar_lander', 'lunar_lander/lr=0.0007', None, 100, ['--set', 'lr=7e-4']),
    ('lunar_lander', 'lunar_lander_reinforce', None, 100, []),
    ('half_cheetah', 'half_cheetah/lr=0.0003,init_log_std=-1.0', 'mix', 100,
     ['--set', 'lr=3e-4', '--set', 'init_log_std=-1']),
    ('half_cheetah', 'half_cheetah/lr=0.0001,init_log_std=-1.0', 'cvar_pg', 100,
     ['--set', 'lr=1e-4', '--set', 'init_log_std=-1']),
])
def test_the_tables_rebuild_from_the_kept_data(tmp_path, domain, campaign, only, evaluate,
                                               settings):
    kept = DATA / campaign
    if not kept.is_dir():
        pytest.skip(f'no kept data for {campaign} yet')
    out = tmp_path / 'campaign'
    shutil.copytree(kept, out, ignore=shutil.ignore_patterns('aggregate'))
    methods, seeds = seeds_and_methods(out, only)
    done = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros.experiments', domain, '--methods', *methods,
         '--seeds', str(seeds), *settings, '--out', str(out), '--aggregate-only',
         '--evaluate', str(evaluate)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    for name in ('summary.md', 'evaluation.md'):
        lines = table_lines((out / 'aggregate' / name).read_text())
        assert len(lines) == 1 + len(methods), name            # the header and one per method
        missing = [line for line in lines if line not in RESULTS]
        assert not missing, f'docs/results.md lacks these rows of {name}:\n' + '\n'.join(missing)


@pytest.mark.parametrize('domain, methods, grid', [
    ('lunar_lander', ['mix'], ['--grid', 'lr=1e-3,7e-4,3e-4,1e-4']),
    ('half_cheetah', ['mix', 'cvar_pg'],
     ['--grid', 'lr=7e-4,3e-4,1e-4', '--grid', 'init_log_std=0,-1']),
])
def test_the_grid_selection_rebuilds_from_the_kept_data(tmp_path, domain, methods, grid):
    """A grid's selection table, the chosen cells' further seeds included once run."""
    kept = DATA / domain
    if not kept.is_dir():
        pytest.skip(f'no kept data for {domain} yet')
    # A copy as --keep-data, and an empty --out: the aggregate restores every kept run first,
    # the chosen cells' further seeds included.
    data = tmp_path / 'kept'
    shutil.copytree(kept, data, ignore=shutil.ignore_patterns('aggregate'))
    out = tmp_path / domain
    points = sorted(p for p in data.iterdir() if p.is_dir())
    # Every cell has seeds 0-1; the chosen ones also have the --then-seeds ones, once run.
    further = max(seeds_and_methods(point)[1] for point in points) - 2
    done = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros.experiments', domain, '--methods', *methods,
         '--seeds', '2', *grid, '--select', 'cvar_return:final',
         *(['--then-seeds', str(further)] if further else []), '--evaluate', '100',
         '--out', str(out), '--keep-data', str(data), '--aggregate-only'],
        cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    grid_runs = 2 * len(methods) * len(points)
    assert f'{grid_runs} done runs restored from' in done.stdout     # every cell's two seeds
    further_runs = sum(1 for point in points for run in point.iterdir()
                       if re.fullmatch(r'\w+-seed([2-9]|\d\d+)', run.name))
    if further_runs:
        assert f'{further_runs} done runs restored from' in done.stdout
    lines = table_lines((out / 'aggregate' / 'selection.md').read_text())
    assert len(lines) == 1 + len(methods) * len(points)     # the header, one per method and cell
    missing = [line for line in lines if line not in RESULTS]
    assert not missing, 'docs/results.md lacks these rows of selection.md:\n' + '\n'.join(missing)
