"""The Ray backend on a simulated 2-worker cluster inside this test's own network namespace.

Ray, DDS and the learners all live on the namespace's loopback (`unshare --net`, `lo` up);
without root or unshare these tests skip, they never run outside a namespace. One cluster
serves every test; the campaigns are maze runs of 20 updates of 10 episodes.
"""

import csv
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip('ray', reason='the Ray backend needs the cluster extra '
                    '(pip install mixcvar_ros[cluster])')

from ray_cluster import namespace_problem, SimulatedCluster  # noqa: E402

from mixcvar_ros.core.runs.runstate import checkpoint_updates  # noqa: E402
from mixcvar_ros.experiments import domains  # noqa: E402
from mixcvar_ros.experiments.ray_backend import CANCEL_WAIT_S  # noqa: E402
from mixcvar_ros.experiments.runner import read_record  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
UPDATES = 20
SETTINGS = ['--set', f'max_updates={UPDATES}', '--set', 'batch_size=10',
            '--set', 'checkpoint_every=4']
GRID = ['--grid', 'lr=0.01,0.1']
LABELS = [f'lr={lr}/{m}-seed{s}' for s in (0, 1) for lr in ('0.01', '0.1')
          for m in ('mix', 'cvar_pg')]


@pytest.fixture(scope='module')
def cluster():
    problem = namespace_problem()
    if problem:
        pytest.skip(f'no network namespace for the Ray tests: {problem}')
    import os
    simulated = SimulatedCluster(workers=2, cpus=1.0,
                                 env=dict(os.environ, PYTHONPATH=str(REPO)))
    yield simulated
    simulated.close()


def experiments(cluster, *args, backend=True):
    """Return the runner's command line inside the cluster's namespace."""
    ray = ['--backend', 'ray', '--address', cluster.address] if backend else []
    return cluster.inside([sys.executable, '-m', 'mixcvar_ros.experiments', 'maze', *ray,
                           *args])


def run(cluster, *args, backend=True, timeout=900):
    return subprocess.run(experiments(cluster, *args, backend=backend), cwd=REPO,
                          env=cluster.env, capture_output=True, text=True, timeout=timeout)


def rows(run_dir):
    """Return metrics.csv as rows of strings without the wall-clock column."""
    text = (run_dir / 'metrics.csv').read_text()
    return [{k: v for k, v in row.items() if k != 'wall_time_s'}
            for row in csv.DictReader(io.StringIO(text))]


def without_wall_time(value):
    """Return a summary.json tree without its wall times."""
    if isinstance(value, dict):
        return {k: without_wall_time(v) for k, v in value.items() if k != 'wall_time_s'}
    if isinstance(value, list):
        return [without_wall_time(v) for v in value]
    return value


@pytest.fixture(scope='module')
def local_campaign(cluster, tmp_path_factory):
    """Run the campaign on the local pool (inside the namespace too: its DDS stays there)."""
    out = tmp_path_factory.mktemp('local') / 'maze'
    result = run(cluster, '--methods', 'mix', 'cvar_pg', '--seeds', '2', *GRID, *SETTINGS,
                 '--select', 'cvar_return:final', '--jobs', '2', '--domain-base', '20',
                 '--out', str(out), backend=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return out


def test_the_namespace_has_only_loopback(cluster):
    links = subprocess.run(cluster.inside(['ip', '-o', 'link']), capture_output=True,
                           text=True, check=True).stdout.splitlines()
    assert [line.split(':')[1].strip() for line in links] == ['lo']
    addresses = subprocess.run(cluster.inside(['ip', '-o', 'addr']), capture_output=True,
                               text=True, check=True).stdout
    assert '127.0.0.1/8' in addresses and 'inet ' not in addresses.replace('inet 127.', '')
    assert cluster.address.startswith('127.0.0.1:')


def test_a_run_that_fails_for_its_own_reason_is_reported_once(cluster, tmp_path):
    out = tmp_path / 'bad'
    result = run(cluster, '--methods', 'mix', '--seeds', '1', '--set', 'env=mixcvar/Nope-v0',
                 '--out', str(out), timeout=300)
    assert result.returncode == 1, result.stdout + result.stderr
    assert result.stdout.count('failed mix-seed0: exit 2; its log ends:') == 1
    assert "unknown environment id 'mixcvar/Nope-v0'" in result.stdout   # the log's tail
    assert 'retried' not in result.stderr                                # Ray did not retry
    log = (out / 'mix-seed0' / 'learner.log').read_text()
    assert log.count('cannot start') == 1
    record = read_record(out / 'mix-seed0')
    assert (record.status, record.returncode, record.resumed) == ('failed', 2, 0)


def test_a_grid_campaign_equals_the_local_backends(cluster, local_campaign, tmp_path):
    """8 runs as Ray tasks, two at a time on each 1-CPU node: the local pool's numbers."""
    out = tmp_path / 'maze'
    result = run(cluster, '--methods', 'mix', 'cvar_pg', '--seeds', '2', *GRID, *SETTINGS,
                 '--select', 'cvar_return:final', '--cpus-per-run', '0.5', '--out', str(out),
                 '--progress-every', '2')
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert result.stdout.count('done lr=') == 8
    # Off a terminal, the live view is a line every --progress-every seconds.
    progress = re.findall(r'^\[(\d)/8 done, (\d) running, 0 failed, (\d) pending, ETA \S+\] '
                          r'running: lr=\S+ \d+/20', result.stdout, re.MULTILINE)
    assert progress and all(sum(map(int, p)) == 8 for p in progress)
    records = {}
    for label in LABELS:
        assert rows(out / label) == rows(local_campaign / label), label
        records[label] = read_record(out / label)
        assert records[label].status == 'done' and records[label].node in cluster.workers
    local = local_campaign / 'aggregate'
    assert (out / 'aggregate' / 'selection.json').read_text() == \
        (local / 'selection.json').read_text()
    for point in ('lr=0.01', 'lr=0.1'):
        assert (out / 'aggregate' / point / 'curves.csv').read_text() == \
            (local / point / 'curves.csv').read_text()
        assert without_wall_time(json.loads((out / 'aggregate' / point / 'summary.json')
                                            .read_text())) == \
            without_wall_time(json.loads((local / point / 'summary.json').read_text()))
    # Two runs on one node at the same time never share a ROS domain id (here the pool is
    # the host's, so no two concurrent runs anywhere do); and there were such pairs.
    overlapping = 0
    for a in LABELS:
        for b in LABELS:
            ra, rb = records[a], records[b]
            if a < b and ra.start_time < rb.end_time and rb.start_time < ra.end_time:
                overlapping += ra.node == rb.node
                assert ra.ros_domain_id != rb.ros_domain_id, (a, b)
    assert overlapping >= 2
    assert most_at_once(list(records.values())) == 2        # 1 CPU, 0.5 per run: never more
    assert domains.held_ids(0, domains.LAST_DOMAIN_ID,
                            Path(cluster.env['MIXCVAR_ROS_DOMAIN_POOL'])) == []


def files_of(run_dir):
    """Return a run directory's files as path tuples, event files and checkpoints by kind.

    Their names hold a host, a time, or the update that a resume happened to keep.
    """
    out = set()
    for path in run_dir.rglob('*'):
        if path.is_file():
            parts = path.relative_to(run_dir).parts
            if parts[0] == 'tb':
                parts = ('tb', 'events')
            elif parts[:2] == ('checkpoints', 'run') and len(parts) > 3:
                parts = ('checkpoints', 'run', 'u*', parts[-1])
            out.add(parts)
    return out


def most_at_once(records):
    """Return the most runs that ran at the same time on one node."""
    most = 0
    for r in records:
        most = max(most, sum(o.node == r.node and o.start_time <= r.start_time < o.end_time
                             for o in records))
    return most


def wait_for(condition, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = condition()
        if found:
            return found
        time.sleep(0.1)
    raise AssertionError(f'timed out waiting for {what}')


def learners():
    """Yield (pid, run_dir, resuming) of every learner process of the runner on this host."""
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            words = (entry / 'cmdline').read_bytes().decode().split('\0')
        except (OSError, ValueError):
            continue
        run_dir = next((w.partition(':=')[2] for w in words if w.startswith('run_dir:=')), None)
        if 'learner' in words and run_dir:
            yield int(entry.name), Path(run_dir), 'resume:=true' in words


def past_update_0(run_dir):
    """Return whether a run directory holds a checkpoint after its first update."""
    return max(checkpoint_updates(run_dir) or [0]) > 0


def parent_pid(pid):
    """Return a process's parent pid."""
    status = Path(f'/proc/{pid}/status').read_text()
    return int(re.search(r'^PPid:\s+(\d+)', status, flags=re.M).group(1))


def alive(pid):
    """Return whether a process exists and is not a zombie."""
    try:
        return not re.search(r'^State:\s+Z', Path(f'/proc/{pid}/status').read_text(), flags=re.M)
    except OSError:
        return False


def signal_pending(pid, sig):
    """Return whether a signal waits for a process (one that SIGSTOP holds, say)."""
    try:
        status = Path(f'/proc/{pid}/status').read_text()
    except OSError:
        return False
    masks = re.findall(r'^(?:ShdPnd|SigPnd):\s+([0-9a-f]+)', status, flags=re.M)
    return any(int(mask, 16) >> (sig - 1) & 1 for mask in masks)


def learner_pid(label, resuming=False):
    """Return the pid of a learner process running the run `label` (resuming it), or None."""
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            words = (entry / 'cmdline').read_bytes().split(b'\0')
        except (OSError, ValueError):
            continue
        if (b'learner' in words and any(label.encode() in w for w in words)
                and (not resuming or b'resume:=true' in words)):
            return int(entry.name)
    return None


def test_a_lost_node_and_ctrl_c_without_a_shared_filesystem(cluster, local_campaign, tmp_path):
    """Lose a node, then Ctrl-C, then run the same command: the local numbers.

    The removed node's runs resume elsewhere from their archived checkpoints; Ctrl-C leaves
    every run resumable, and the same command finishes them.
    """
    out = tmp_path / 'maze'
    args = ['--methods', 'mix', 'cvar_pg', '--seeds', '1', *GRID, *SETTINGS, '--no-shared-fs',
            '--out', str(out)]           # args[:-3]: the same campaign's options, local
    labels = [label for label in LABELS if label.endswith('seed0')]
    victim = cluster.workers[1]
    driver_log = tmp_path / 'driver.log'
    driver = subprocess.Popen(experiments(cluster, *args), cwd=REPO, env=cluster.env,
                              stdout=driver_log.open('w'), stderr=subprocess.STDOUT, text=True)
    try:
        # Freeze each learner once it has a checkpoint, so none can finish before its
        # machine is gone however fast this one is, until the victim's run has sent that
        # checkpoint to the driver; what ran on the lost machine then dies with it.
        frozen = {}

        def on_victim():
            for pid, run_dir, _ in list(learners()):
                label = '/'.join(run_dir.parts[-2:])          # <scratch>/<point>/<run>
                if pid not in frozen and label in labels and past_update_0(run_dir):
                    os.kill(pid, signal.SIGSTOP)
                    frozen[pid] = label
            for pid, label in frozen.items():
                record = read_record(out / label)
                if record and record.node == victim and past_update_0(out / label):
                    return pid, label
        victim_pid, lost = wait_for(on_victim, 300, 'a checkpoint from the node to remove')
        supervisor = parent_pid(victim_pid)         # the lost node's Ray worker
        assert cluster.send(f'remove {victim}') == {'removed': victim}
        # As on a lost machine, the task's worker is gone before the learner dies: a worker
        # that saw its learner killed would report the run failed, not lost.
        wait_for(lambda: not alive(supervisor), 120, "the lost node's worker to die")
        os.kill(victim_pid, signal.SIGKILL)
        for pid in frozen:
            if pid != victim_pid:
                os.kill(pid, signal.SIGCONT)

        # Its retry resumes it on another node; hold that learner until Ctrl-C's SIGTERM
        # waits for it, so the interruption finds it mid-run however fast the machine and
        # however slowly the cancel travels (a quiet one ends the run before the driver sees
        # it resumed; a loaded one delivered the cancel after the run had ended).
        learner = wait_for(lambda: learner_pid(lost, resuming=True), 300,
                           f'{lost} resuming on the other node')
        os.kill(learner, signal.SIGSTOP)
        # The driver's copy counts the resume before the learner starts: a cancel that has to
        # be forced (no final archive) then still leaves the right count for the next resume.
        assert read_record(out / lost).resumed == 1
        try:
            assert 'added' in cluster.send('add')           # a machine takes its place
            driver.send_signal(signal.SIGINT)
            # A cancel that does not arrive (seen under load) is forced after CANCEL_WAIT_S:
            # the worker dies and the learner gets its parent-death SIGTERM instead.
            wait_for(lambda: signal_pending(learner, signal.SIGTERM) or not alive(learner),
                     CANCEL_WAIT_S + 60, "Ctrl-C's SIGTERM to reach the resumed learner")
        finally:
            os.kill(learner, signal.SIGCONT)
        driver.wait(timeout=300)
    except AssertionError as exc:       # say what the campaign printed meanwhile
        raise AssertionError(f'{exc}; the campaign printed:\n'
                             + driver_log.read_text()[-3000:]) from None
    finally:
        if driver.poll() is None:
            driver.kill()
        while len(cluster.workers) < 2:
            cluster.send('add')
    output = driver_log.read_text()
    assert driver.returncode == 1, output[-3000:]
    assert 'interrupted' in output
    started = [label for label in labels if read_record(out / label) is not None]
    assert lost in started
    for label in started:   # each done, resumable, or stopped before its first update
        record = read_record(out / label)
        assert (record.status == 'done' or checkpoint_updates(out / label)
                or record.updates == 0), (label, output[-3000:])
    done_before = sum(read_record(out / label).status == 'done' for label in started)
    assert done_before < len(labels)

    again = run(cluster, *args)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    if done_before:
        assert f'{done_before} of 4 runs already done: skipped' in again.stdout
    for label in labels:
        assert rows(out / label) == rows(local_campaign / label), label
        assert [int(r['update']) for r in rows(out / label)] == list(range(1, UPDATES + 1))
        log = (out / label / 'learner.log').read_text()
        assert log.count('budget reached') == 1, label        # run to the end once
        local_files = files_of(local_campaign / label)
        # A run stopped before its first row was started afresh: its leftovers are kept aside.
        kept = {p for p in files_of(out / label) if '.attempt' not in p[0]}
        assert kept == {p for p in local_files if p[0] != 'bag'}, label
    assert read_record(out / lost).resumed >= 2          # the lost node, then Ctrl-C
    assert most_at_once([read_record(out / label) for label in labels]) == 1   # 1 CPU each
    # The lost node's learners and the cancelled ones gave their domain ids back.
    assert domains.held_ids(0, domains.LAST_DOMAIN_ID,
                            Path(cluster.env['MIXCVAR_ROS_DOMAIN_POOL'])) == []
    # The aggregate from the archives equals that of the local runs of the same seed.
    mirror = tmp_path / 'local-seed0'
    for label in labels:
        shutil.copytree(local_campaign / label, mirror / label)
    local = run(cluster, *args[:-3], '--out', str(mirror), '--aggregate-only', backend=False)
    assert local.returncode == 0, local.stderr[-3000:]
    for point in ('lr=0.01', 'lr=0.1'):
        assert (out / 'aggregate' / point / 'curves.csv').read_text() == \
            (mirror / 'aggregate' / point / 'curves.csv').read_text()
        assert without_wall_time(json.loads((out / 'aggregate' / point / 'summary.json')
                                            .read_text())) == \
            without_wall_time(json.loads((mirror / 'aggregate' / point / 'summary.json')
                                         .read_text()))
