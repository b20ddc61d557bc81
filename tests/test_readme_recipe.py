"""The README's offline recipe, run as written: record, offline IQL, a fixed pi_neutral, replay."""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from mixcvar_ros.core.runs.checkpoint import read_info
from mixcvar_ros.core.runs.metrics import read_metrics
from mixcvar_ros.store import BagReader
from mixcvar_ros.store.transitions import TransitionIndex

REPO = Path(__file__).resolve().parents[1]
README = REPO / 'README.md'
# What the README says a quick try adds ("give each learner here ... and the offline iql").
QUICK = {'learner': ['-p', 'max_updates:=3', '-p', 'batch_size:=10'],
         'iql': ['-p', 'offline_updates:=2']}


def shell_block(after: str) -> list[str]:
    """Return the commands of the first bash block after a sentence: continuations joined."""
    text = README.read_text()
    assert after in text, f'the README no longer says {after!r}'
    block = re.search(r'```bash\n(.*?)```', text[text.index(after):], flags=re.S).group(1)
    joined = re.sub(r'\\\n\s*', ' ', block)
    return [line.strip() for line in joined.splitlines()
            if line.strip() and not line.lstrip().startswith('#')]


def as_run(command: str) -> tuple[list[str], bool]:
    """Return (argv with this interpreter and the quick-try overrides, in the background?)."""
    background = command.endswith('&')
    argv = shlex.split(command.rstrip('&'))
    assert argv[:3] == ['python', '-m', 'mixcvar_ros'], command
    argv[0] = sys.executable
    return argv + QUICK.get(argv[3], []), background


def test_the_offline_recipe_runs_as_written(tmp_path):
    commands = shell_block('The whole offline recipe')
    env = {**os.environ, 'PYTHONPATH': str(REPO)}
    assert [shlex.split(c)[3] for c in commands] == ['learner', 'iql', 'learner', 'rollout',
                                                     'replay']
    background = []
    for command in commands:
        argv, in_background = as_run(command)
        if in_background:
            log = (tmp_path / f'{argv[3]}.log').open('w')
            background.append((subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=log,
                                                stderr=subprocess.STDOUT, text=True), log))
            continue
        done = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, f'{command}\n{done.stderr[-3000:]}'
    # Ctrl-C ends the rollout: within 2 s, its bag closed complete.
    (rollout, log), = background
    asked = time.monotonic()
    rollout.send_signal(signal.SIGINT)
    assert rollout.wait(timeout=30) == 0
    stopped_in = time.monotonic() - asked
    log.close()
    said = (tmp_path / 'rollout.log').read_text()

    runs = tmp_path / 'runs'
    assert [r['update'] for r in read_metrics(runs / 'll1' / 'metrics.csv')] == [1, 2, 3]
    info, _ = read_info((runs / 'll1' / 'pi_neutral.safetensors').read_bytes())
    assert (info.component, info.version) == ('pi_neutral', 2)
    assert [r['update'] for r in read_metrics(runs / 'll1-fixed' / 'metrics.csv')] == [1, 2, 3]
    # The replayed bag, recorded again in /other: every step, every episode from its start.
    with BagReader(runs / 'll1' / 'bag', warn=False) as first, \
            BagReader(runs / 'other' / 'bag', warn=False) as again:
        recorded = [(m.topic, m.data) for m in first]
        rerecorded = [(m.topic.removeprefix('/other'), m.data) for m in again]
    assert sorted(rerecorded) == sorted(recorded)
    with TransitionIndex(runs / 'll1' / 'bag') as a, TransitionIndex(runs / 'other' / 'bag') as b:
        a.refresh()
        b.refresh()
        assert (len(b), b.episodes_ended) == (len(a), a.episodes_ended) and a.episodes_ended >= 30
    assert 'episodes dropped' not in said, said
    assert stopped_in < 2.0, stopped_in

    # Offline IQL stops on SIGTERM after the gradient step under way (it used to run all its
    # updates): the checkpoint holds the updates done.
    checkpoint = tmp_path / 'stopped.safetensors'
    offline = subprocess.Popen(
        [sys.executable, '-m', 'mixcvar_ros', 'iql', '--ros-args',
         '-p', 'experiment:=lunar_lander', '-p', 'offline:=true',
         '-p', f'bag:={runs / "ll1" / "bag"}', '-p', 'offline_updates:=500',
         '-p', f'checkpoint:={checkpoint}'], cwd=tmp_path, env=env, stderr=subprocess.PIPE,
        text=True)
    for line in offline.stderr:
        if 'IQL update 1 on' in line:          # training, well past the start
            break
    asked = time.monotonic()
    offline.send_signal(signal.SIGTERM)
    rest = offline.communicate(timeout=60)[1]
    stopped_in = time.monotonic() - asked
    assert offline.returncode == 0, rest
    assert 'stopped by signal after' in rest and stopped_in < 2.0, (stopped_in, rest)
    info, _ = read_info(checkpoint.read_bytes())
    assert 1 <= info.version < 500


def test_the_python_api_example_runs_as_written(tmp_path):
    """The README's Python API block, with 3 updates of 10 episodes instead of 100 updates."""
    text = README.read_text()
    after = text[text.index('## Python API'):]
    block = re.search(r'```python\n(.*?)```', after, flags=re.S).group(1)
    quick = block.replace("{'max_updates': 100,", "{'max_updates': 3, 'batch_size': 10,")
    assert quick != block, 'the README example no longer sets max_updates to 100'
    env = {**os.environ, 'PYTHONPATH': str(REPO)}
    done = subprocess.run([sys.executable, '-c', quick], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = read_metrics(tmp_path / 'runs' / 'api-maze' / 'metrics.csv')
    assert [row['update'] for row in rows] == [1, 2, 3]
