"""The campaign desk's bookkeeping, as a plain object (Ray runs it as an actor)."""

from __future__ import annotations

import json

import pytest

from mixcvar_ros.experiments.desk import CampaignDesk


def test_a_resumed_attempt_s_record_replaces_the_driver_s_run_json(tmp_path):
    run_dir = tmp_path / 'lr=0.1' / 'mix-seed0'
    run_dir.mkdir(parents=True)
    (run_dir / 'run.json').write_text(json.dumps({'status': 'running', 'resumed': 0}))
    desk = CampaignDesk(str(tmp_path))
    desk.begin('lr=0.1/mix-seed0', 'first', 'node-a')
    desk.begin('lr=0.1/mix-seed0', 'retry', 'node-b')          # the first node was lost

    assert not desk.record('lr=0.1/mix-seed0', 'first', json.dumps({'resumed': 9}))
    assert desk.record('lr=0.1/mix-seed0', 'retry',
                       json.dumps({'status': 'running', 'resumed': 1}))
    assert json.loads((run_dir / 'run.json').read_text())['resumed'] == 1
    assert not (run_dir / 'run.json.tmp').exists()
    # A run the driver holds nothing of yet gets no record (a resume needs its archive).
    desk.begin('lr=0.1/mix-seed1', 'only', 'node-b')
    assert not desk.record('lr=0.1/mix-seed1', 'only', json.dumps({'resumed': 1}))
    assert not (tmp_path / 'lr=0.1' / 'mix-seed1').exists()


def test_a_broken_record_leaves_the_readable_one(tmp_path):
    run_dir = tmp_path / 'mix-seed0'
    run_dir.mkdir()
    (run_dir / 'run.json').write_text('{"resumed": 1}')
    desk = CampaignDesk(str(tmp_path))
    desk.begin('mix-seed0', 'a', 'node-a')
    with pytest.raises(ValueError):
        desk.record('mix-seed0', 'a', '{"resumed": 2')
    assert json.loads((run_dir / 'run.json').read_text()) == {'resumed': 1}
