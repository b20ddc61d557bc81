"""Run states: nested state through safetensors and back, exactly; run directories guarded."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.runs.metrics import MetricsWriter, read_metrics
from mixcvar_ros.core.algorithms.optim import make_optimizer
from mixcvar_ros.core.runs.runstate import (RunDirError, check_new_run_dir, generator_state,
                                            load_state, pack, restore_generator, save_state,
                                            unpack)


def test_a_tree_comes_back_with_its_types():
    rng = np.random.default_rng(3)
    tree = {'counts': {0: 1, 7: (2, 3.5)}, 'name': 'x', 'none': None, 'nan': math.nan,
            'flags': np.array([True, False]), 'u8': np.arange(5, dtype=np.uint8),
            'weights': torch.randn(3, 2), 'rng': generator_state(rng), 'list': [1, [2.5]]}
    arrays, skeleton = pack(tree)
    back = unpack(arrays, skeleton)
    assert back['counts'] == {0: 1, 7: (2, 3.5)}                 # int keys and tuples kept
    assert back['name'] == 'x' and back['none'] is None and math.isnan(back['nan'])
    assert back['flags'].dtype == bool and back['u8'].dtype == np.uint8
    assert torch.equal(back['weights'], tree['weights']) and isinstance(back['weights'],
                                                                        torch.Tensor)
    other = np.random.default_rng(0)
    restore_generator(other, back['rng'])                         # 128-bit PCG64 state
    assert other.integers(0, 2**62, 5).tolist() == rng.integers(0, 2**62, 5).tolist()
    with pytest.raises(CheckpointError, match='cannot store a set'):
        pack({'bad': {1, 2}})


def test_an_optimizer_continues_exactly(tmp_path):
    torch.manual_seed(0)
    net = torch.nn.Linear(4, 2)
    optimizer = make_optimizer('adam', list(net.parameters()), 1e-2)

    def step(model, opt):
        opt.zero_grad()
        model(torch.ones(8, 4)).pow(2).sum().backward()
        opt.step()

    for _ in range(3):
        step(net, optimizer)
    path = save_state(tmp_path / 'state.safetensors', 'test',
                      {'net': net.state_dict(), 'opt': optimizer.state_dict()})
    assert set(load_file(str(path))) and path.read_bytes()[:8]      # a safetensors file
    step(net, optimizer)
    ahead = [p.detach().clone() for p in net.parameters()]

    state = load_state(path, 'test')
    fresh = torch.nn.Linear(4, 2)
    fresh_opt = make_optimizer('adam', list(fresh.parameters()), 1.0)
    fresh.load_state_dict(state['net'])
    fresh_opt.load_state_dict(state['opt'])
    step(fresh, fresh_opt)
    assert all(torch.equal(a, b) for a, b in zip(ahead, fresh.parameters()))
    with pytest.raises(CheckpointError, match='holds .test., expected .other.'):
        load_state(path, 'other')
    (tmp_path / 'junk').write_bytes(b'\x00' * 40)
    with pytest.raises(CheckpointError, match='junk: not a run-state file'):
        load_state(tmp_path / 'junk', 'test')


def test_a_run_dir_holding_a_run_is_refused_unless_resuming(tmp_path):
    run = tmp_path / 'run'
    check_new_run_dir(run, resume=False)                  # new: created, nothing else
    assert run.is_dir() and not any(run.iterdir())
    (run / 'run.json').write_text('{}')                   # what the runner writes first
    (run / 'learner.log').write_text('')
    check_new_run_dir(run, resume=False)
    (run / 'metrics.csv').write_text('update\n1\n')
    with pytest.raises(RunDirError, match=r'already holds a run \(metrics.csv\).*resume:=true'):
        check_new_run_dir(run, resume=False)
    check_new_run_dir(run, resume=True)
    with pytest.raises(RunDirError, match='is a file'):
        check_new_run_dir(run / 'metrics.csv', resume=False)
    with pytest.raises(RunDirError, match='is not a directory'):
        check_new_run_dir(run / 'metrics.csv' / 'sub', resume=False)


def test_metrics_continue_after_the_checkpoint_and_never_truncate_by_opening(tmp_path):
    writer = MetricsWriter(tmp_path)
    for update in range(1, 6):
        writer.write({'update': update, 'episodes': 10 * update, 'mean_return': 0.5})
    writer.close()
    with (tmp_path / 'metrics.csv').open('a') as fh:
        fh.write('6,60,0.')                                  # a row cut by a crash
    with pytest.raises(FileExistsError):
        MetricsWriter(tmp_path)                              # never 'w' over a run's rows
    assert len(read_metrics(tmp_path / 'metrics.csv')) == 6
    writer = MetricsWriter(tmp_path, keep_until=3)
    writer.write({'update': 4, 'episodes': 41})
    writer.close()
    rows = read_metrics(tmp_path / 'metrics.csv')
    assert [r['update'] for r in rows] == [1, 2, 3, 4] and rows[-1]['episodes'] == 41
    lines = (tmp_path / 'metrics.jsonl').read_text().splitlines()
    assert [line.count('"update"') for line in lines] == [1, 1, 1, 1]


SAVER = '''
import sys, numpy as np
from mixcvar_ros.core.runs.runstate import save_state
for i in range(10 ** 9):
    save_state(sys.argv[1], 'test', {'i': i, 'big': np.full(500_000, float(i))})
    if i == 0:
        print('saved', flush=True)
'''


def test_a_state_file_killed_while_written_is_the_old_or_the_new_one(tmp_path):
    import random
    import signal
    import subprocess
    import sys
    import time
    path = tmp_path / 'state.safetensors'
    rng = random.Random(0)
    for _ in range(4):
        process = subprocess.Popen([sys.executable, '-c', SAVER, str(path)],
                                   stdout=subprocess.PIPE, text=True)
        assert process.stdout.readline().strip() == 'saved'
        time.sleep(rng.uniform(0.0, 0.2))            # somewhere inside a write, or between
        process.send_signal(signal.SIGKILL)
        process.wait()
        state = load_state(path, 'test')             # never torn: a whole earlier version
        assert state['big'].shape == (500_000,) and np.all(state['big'] == state['i'])


def test_a_run_with_rows_but_no_checkpoint_is_refused_without_pointing_at_resume(tmp_path):
    from mixcvar_ros.core.experiment import load_experiment
    from mixcvar_ros.core.runs.local import LocalTrainer
    from sim_bridge.hooks import ENV_HOOKS
    run = tmp_path / 'run'
    (run / 'checkpoints').mkdir(parents=True)
    (run / 'metrics.csv').write_text('update\n1\n2\n')
    cfg = load_experiment('maze', {'run_dir': str(run), 'batch_size': 4})
    with pytest.raises(RunDirError) as refused:
        LocalTrainer(cfg, ENV_HOOKS, log=lambda line: None, resume=True)
    assert str(refused.value) == (f'run_dir {run} holds a run (2 metrics rows) but no complete '
                                  f'checkpoint to resume from; choose a new run_dir')
    (run / 'metrics.csv').write_text('update\n')          # a header only: never started
    with pytest.raises(RunDirError, match='never wrote a metrics row.*resume:=true starts it'):
        check_new_run_dir(run, resume=False)
    said = []
    trainer = LocalTrainer(cfg, ENV_HOOKS, log=said.append, resume=True)
    trainer.step()
    trainer.finish()
    assert said[0].endswith('starting it afresh (kept metrics.csv.attempt1, '
                            'checkpoints.attempt1)')
    assert (run / 'metrics.csv.attempt1').read_text() == 'update\n'
