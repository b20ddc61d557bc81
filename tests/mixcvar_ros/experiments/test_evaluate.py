"""Evaluating final policies: outcome fractions, hand-made maze checkpoints, the CLI."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mixcvar_ros.core.runs.checkpoint import save_checkpoint
from mixcvar_ros.core.data.episodes import Episode
from mixcvar_ros.core.models.policies import TabularSoftmaxPolicy
from mixcvar_ros.experiments.evaluate import evaluate, evaluate_run, outcomes
from mixcvar_ros.experiments.runner import RunRecord, plan, write_record
from sim_bridge.envs import risk_neutral_policy

REPO = Path(__file__).resolve().parents[3]


def episode(terminated, **info):
    return Episode(np.zeros((2, 8)), np.zeros(2, dtype=np.int64), np.ones(2), np.zeros(8),
                   terminated, info=info)


def test_lunar_outcomes_count_touchdowns_by_side_and_hovering():
    batch = [episode(True, landing_side='left'), episode(True, landing_side='right'),
             episode(True, landing_side='right'), episode(False),       # hovered to the horizon
             episode(False, landing_side='left')]                        # touched, took off
    got = outcomes('lunar_lander', batch)
    assert got == pytest.approx({'terminated': 0.6, 'truncated': 0.4, 'landed': 0.8,
                                 'landed_left': 0.4, 'landed_right': 0.4,
                                 'left_of_landed': 0.5, 'no_touchdown': 0.2,
                                 # still obs, no engine: a terminal step pays its reward,
                                 # every other reward is left over as noise
                                 'return_shaping': 0.0, 'return_fuel': 0.0,
                                 'return_terminal': 0.6, 'return_noise': 1.4})
    assert math.isnan(outcomes('lunar_lander', [episode(False)])['left_of_landed'])
    cheetah = outcomes('half_cheetah', [episode(False, final_x=2.0), episode(False, final_x=-1.0)])
    assert cheetah == {'terminated': 0.0, 'truncated': 1.0, 'final_x': 0.5}


def finished_maze_run(tmp_path, name, probs):
    """Return a finished REINFORCE maze run whose final policy is softmax(log probs)."""
    spec = plan('maze', ['reinforce'], [0], tmp_path / name)[0]
    spec.run_dir.mkdir(parents=True)
    policy = TabularSoftmaxPolicy(36, 4)
    with torch.no_grad():
        policy.theta.copy_(torch.log(torch.as_tensor(probs, dtype=torch.float64)))
    save_checkpoint(spec.run_dir / 'checkpoints' / 'policy.safetensors', policy, 'policy', 7)
    write_record(spec.run_dir, RunRecord(spec.name, [], {}, 0, status='done'))
    return spec


def test_evaluation_rolls_out_the_checkpoint_it_finds(tmp_path):
    neutral = finished_maze_run(tmp_path, 'neutral', risk_neutral_policy(0.01))
    uniform = finished_maze_run(tmp_path, 'uniform', np.full((36, 4), 0.25))
    greedy = evaluate_run(neutral, 40, seed=5)
    assert greedy['policy_version'] == 7 and greedy['episodes'] == 40
    # The risk-neutral policy takes the short path to G every time: never the long path.
    assert greedy['risk_averse_rate'] == 0.0
    assert greedy['outcomes']['terminated'] == 1.0
    assert greedy['mean_length'] < 12
    wandering = evaluate_run(uniform, 40, seed=5)
    assert wandering['mean_length'] > 2 * greedy['mean_length']
    assert wandering['mean_return'] < greedy['mean_return']
    assert evaluate_run(neutral, 40, seed=5) == greedy            # seeded: reproducible


def test_evaluation_is_cached_and_summarised(tmp_path):
    spec = finished_maze_run(tmp_path, 'exp', risk_neutral_policy(0.01))
    results = evaluate([spec], 20, tmp_path / 'agg', seed=3, print_fn=lambda _: None)
    assert len(results) == 1
    written = (spec.run_dir / 'evaluation.json').stat().st_mtime_ns
    assert evaluate([spec], 20, tmp_path / 'agg', seed=3, print_fn=lambda _: None) == results
    assert (spec.run_dir / 'evaluation.json').stat().st_mtime_ns == written   # reused
    table = json.loads((tmp_path / 'agg' / 'evaluation.json').read_text())
    assert table['reinforce']['seeds'] == [0]
    assert table['reinforce']['risk_averse_rate'] == [0.0, None]   # no SE from one seed
    assert '| reinforce | 1 |' in (tmp_path / 'agg' / 'evaluation.md').read_text()


def test_cli_evaluates_finished_runs_only(tmp_path):
    finished_maze_run(tmp_path, 'exp', risk_neutral_policy(0.01))
    unfinished = plan('maze', ['reinforce'], [1], tmp_path / 'exp')[0]
    unfinished.run_dir.mkdir()
    write_record(unfinished.run_dir, RunRecord(unfinished.name, [], {}, 0, status='failed'))
    result = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros.experiments', 'maze', '--methods', 'reinforce',
         '--seeds', '2', '--out', str(tmp_path / 'exp'), '--aggregate-only', '--evaluate', '10'],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert 'reinforce-seed0 left out: cannot read its metrics.csv' in result.stderr
    assert 'evaluated reinforce-seed0' in result.stdout
    assert 'reinforce-seed1' not in result.stdout
    assert not (unfinished.run_dir / 'evaluation.json').exists()
    bad = subprocess.run([sys.executable, '-m', 'mixcvar_ros.experiments', 'maze',
                          '--evaluate', '-1', '--out', str(tmp_path)], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and '--evaluate' in bad.stderr


def test_evaluate_command_on_a_saved_checkpoint(tmp_path):
    from mixcvar_ros.experiments.local import main as local_main
    run = tmp_path / 'run'
    assert local_main(['experiment:=maze', 'max_updates:=40', 'batch_size:=20',
                       'num_envs:=8', f'run_dir:={run}']) == 0
    result = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros', 'evaluate', '--checkpoint', str(run),
         '--episodes', '60', '--deterministic', '--video', str(tmp_path / 'maze.gif'),
         '--video-episodes', '2', '--json', str(tmp_path / 'e.json')],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    numbers = json.loads((tmp_path / 'e.json').read_text())
    assert numbers['episodes'] == 60 and numbers['deterministic'] is True
    assert numbers['experiment'] == 'maze' and numbers['policy_version'] == 40
    # A deterministic tabular policy takes one path (the maze's moves are deterministic):
    # every episode is, or none is, the long path, and all have one length.
    assert numbers['risk_averse_rate'] in (0.0, 1.0)
    assert numbers['mean_length'] == int(numbers['mean_length'])
    assert 'long-path rate' in result.stdout and 'video:' in result.stdout
    import imageio.v2 as imageio
    frames = imageio.mimread(tmp_path / 'maze.gif')
    assert len(frames) >= 2 * 10 and frames[0].shape == (192, 192, 3)
    sampled = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros', 'evaluate', '--checkpoint',
         str(run / 'checkpoints' / 'policy.safetensors'), '--episodes', '60'],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert sampled.returncode == 0 and 'sampled actions' in sampled.stdout
    missing = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'evaluate', '--checkpoint',
                              str(tmp_path / 'nothing')], cwd=REPO, capture_output=True,
                             text=True, timeout=60)
    assert missing.returncode == 2 and 'no policy.safetensors' in missing.stderr


def test_a_pi_neutral_checkpoint_is_rolled_out_alone(tmp_path, capsys):
    from mixcvar_ros.core.models.networks import CategoricalActor
    from mixcvar_ros.experiments.evaluate import main
    torch.manual_seed(0)
    actor = CategoricalActor(8, 4, (128, 128))
    with torch.no_grad():                   # a pi_neutral that always fires the main engine
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.copy_(torch.tensor([-50.0, -50.0, 50.0, -50.0]))
    path = tmp_path / 'checkpoints' / 'pi_neutral.safetensors'
    path.parent.mkdir()
    save_checkpoint(path, actor, 'pi_neutral', 7)
    json_path = tmp_path / 'e.json'
    assert main(['--checkpoint', str(path), '--experiment', 'lunar_lander', '--algorithm',
                 'mix', '--episodes', '4', '--json', str(json_path)]) == 0
    numbers = json.loads(json_path.read_text())
    assert numbers['policy_version'] == 7 and 'version 7' in capsys.readouterr().out
    # every frame on the main engine: -0.3 fuel per paying step, and up out of view
    length = numbers['mean_length']
    assert numbers['outcomes']['return_fuel'] == pytest.approx(-0.3 * (length - 1), abs=1e-6)
    assert main(['--checkpoint', str(path), '--experiment', 'lunar_lander', '--algorithm',
                 'cvar_pg', '--episodes', '4']) == 2
    assert 'holds a pi_neutral: evaluate it with --algorithm mix' in capsys.readouterr().err


@pytest.mark.parametrize('damage', ['garbage', 'empty', 'truncated'])
def test_unreadable_checkpoints_are_named_by_evaluate_and_export(tmp_path, capsys, damage):
    from mixcvar_ros.experiments.evaluate import main
    from mixcvar_ros.experiments.export import main as export_main
    path = tmp_path / 'checkpoints' / 'policy.safetensors'
    save_checkpoint(path, TabularSoftmaxPolicy(36, 4), 'policy', 3)
    data = path.read_bytes()
    path.write_bytes({'garbage': b'\x93' * 100, 'empty': b'',
                      'truncated': data[:len(data) // 2]}[damage])
    given = ['--checkpoint', str(tmp_path), '--experiment', 'maze', '--algorithm', 'reinforce']
    assert main([*given, '--episodes', '2']) == 2
    assert export_main([*given, '--out', str(tmp_path / 'p.onnx')]) == 2
    evaluated, exported = capsys.readouterr().err.splitlines()
    assert evaluated.startswith(f'evaluate: {path}: ')
    assert exported.startswith(f'export: {path}: ')
