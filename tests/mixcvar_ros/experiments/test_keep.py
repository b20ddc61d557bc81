"""--keep-data: small outputs committed as runs finish, and the tables rebuilt from them."""

import gzip
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def experiments(*args, cwd=REPO):
    """Run the experiment runner; return the finished process."""
    return subprocess.run([sys.executable, '-m', 'mixcvar_ros.experiments', *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


def git_repo(path):
    """Return a new git repository at path, with a committer, for --commit-data."""
    path.mkdir(parents=True)
    for step in (['init', '--quiet'], ['config', 'user.email', 'ci@example.org'],
                 ['config', 'user.name', 'ci']):
        subprocess.run(['git', '-C', str(path), *step], check=True)
    return path


def test_finished_runs_are_kept_and_committed_and_the_tables_rebuild_from_them(tmp_path):
    data_repo = git_repo(tmp_path / 'repo')
    data = data_repo / 'results' / 'maze-keep'
    data.mkdir(parents=True)
    out = tmp_path / 'runs'
    common = ['maze', '--methods', 'mix', 'cvar_pg', '--seeds', '1', '--jobs', '2',
              '--set', 'max_updates=3', '--set', 'batch_size=10', '--no-tensorboard']
    ran = experiments(*common, '--out', str(out), '--keep-data', str(data), '--commit-data')
    assert ran.returncode == 0, ran.stdout + ran.stderr
    for run in ('mix-seed0', 'cvar_pg-seed0'):
        kept = data / run
        assert sorted(p.name for p in kept.iterdir()) == ['metrics.csv.gz', 'run.json']
        assert gzip.decompress((kept / 'metrics.csv.gz').read_bytes()) == \
            (out / run / 'metrics.csv').read_bytes()
    log = subprocess.run(['git', '-C', str(data_repo), 'log', '--format=%s'],
                         capture_output=True, text=True, check=True).stdout.splitlines()
    assert sorted(log) == ['results data: maze cvar_pg-seed0', 'results data: maze mix-seed0']
    # Keeping again (the same command: both runs are done) changes no byte: nothing to commit.
    again = experiments(*common, '--out', str(out), '--keep-data', str(data), '--commit-data')
    assert again.returncode == 0 and 'keep-data' not in again.stdout + again.stderr
    status = subprocess.run(['git', '-C', str(data_repo), 'status', '--porcelain'],
                            capture_output=True, text=True, check=True).stdout
    assert status == ''
    # The machine is gone: the aggregate is rebuilt from the kept data alone.
    rebuilt = experiments(*common, '--out', str(data), '--aggregate-only')
    assert rebuilt.returncode == 0, rebuilt.stderr
    assert (data / 'aggregate' / 'summary.md').read_text() == \
        (out / 'aggregate' / 'summary.md').read_text()
    # ... or into an empty --out, from --keep-data, which restores the kept runs there first.
    redrawn = experiments(*common, '--out', str(tmp_path / 'redrawn'), '--keep-data', str(data),
                          '--aggregate-only')
    assert redrawn.returncode == 0, redrawn.stderr
    assert '2 done runs restored from' in redrawn.stdout
    assert (tmp_path / 'redrawn' / 'aggregate' / 'summary.md').read_text() == \
        (out / 'aggregate' / 'summary.md').read_text()
    # The same command on a fresh machine (no output folder): the kept runs are restored as
    # done and skipped, nothing trains, and the aggregate is the one of the original runs.
    fresh = tmp_path / 'fresh'
    restarted = experiments(*common, '--out', str(fresh), '--keep-data', str(data),
                            '--commit-data')
    assert restarted.returncode == 0, restarted.stdout + restarted.stderr
    assert '2 done runs restored from' in restarted.stdout
    assert '2 of 2 runs already done: skipped' in restarted.stdout
    for run in ('mix-seed0', 'cvar_pg-seed0'):
        assert not (fresh / run / 'learner.log').exists()
        assert (fresh / run / 'metrics.csv').read_bytes() == \
            (out / run / 'metrics.csv').read_bytes()
    assert (fresh / 'aggregate' / 'summary.md').read_text() == \
        (out / 'aggregate' / 'summary.md').read_text()
    # (the rebuilt aggregate above is the only untracked thing there)
    assert subprocess.run(['git', '-C', str(data_repo), 'status', '--porcelain',
                           '--untracked-files=no'],
                          capture_output=True, text=True, check=True).stdout == ''
    # Its weights did not come back: another evaluation says so and goes on.
    evaluated = experiments(*common, '--out', str(fresh), '--aggregate-only', '--evaluate', '3')
    assert evaluated.returncode == 0, evaluated.stderr
    assert 'not evaluated mix-seed0: no checkpoints/policy.safetensors and no evaluation.json ' \
        'of 3 episodes' in evaluated.stdout
    # Other settings are another run: nothing is restored for them.
    other = experiments(*common[:-1], '--set', 'lr=0.5', '--no-tensorboard', '--out',
                        str(tmp_path / 'other'), '--keep-data', str(tmp_path / 'other-data'))
    assert other.returncode == 0 and 'restored' not in other.stdout


def test_with_evaluate_each_run_is_evaluated_and_kept_as_it_finishes(tmp_path):
    data_repo = git_repo(tmp_path / 'repo')
    data = data_repo / 'maze-eval'
    data.mkdir(parents=True)
    out = tmp_path / 'runs'
    ran = experiments('maze', '--methods', 'mix', '--seeds', '2', '--jobs', '1', '--set',
                      'max_updates=2', '--set', 'batch_size=10', '--no-tensorboard',
                      '--evaluate', '4', '--out', str(out), '--keep-data', str(data),
                      '--commit-data')
    assert ran.returncode == 0, ran.stdout + ran.stderr
    # Seed 0 was evaluated before seed 1 started, and its commit holds the evaluation: a
    # machine lost after it keeps what the verdicts need.
    assert ran.stdout.index('evaluated mix-seed0') < ran.stdout.index('start mix-seed1')
    for run in ('mix-seed0', 'mix-seed1'):
        files = subprocess.run(['git', '-C', str(data_repo), 'log', '--format=', '--name-only',
                                '--grep', f'maze {run}$'], capture_output=True, text=True,
                               check=True).stdout.split()
        names = sorted(Path(f).name for f in files)
        assert names == ['evaluation.json', 'metrics.csv.gz', 'run.json'], run
        kept = json.loads((data / run / 'evaluation.json').read_text())
        assert kept == json.loads((out / run / 'evaluation.json').read_text())
        assert kept['episodes'] == 4 and kept['policy_version'] == 2
    # The campaign's end reused them: nothing changed, so nothing more was committed.
    log = subprocess.run(['git', '-C', str(data_repo), 'log', '--format=%s'],
                         capture_output=True, text=True, check=True).stdout.splitlines()
    assert sorted(log) == ['results data: maze mix-seed0', 'results data: maze mix-seed1']
