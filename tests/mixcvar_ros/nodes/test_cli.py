"""Command lines: unknown names refused with close matches, integers for floats, full --help."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mixcvar_ros.nodes.cli import check_command_line, help_text

REPO = Path(__file__).resolve().parents[3]


def run(executable: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run `python -m mixcvar_ros <executable> <args>`."""
    return subprocess.run([sys.executable, '-m', 'mixcvar_ros', executable, *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout, env=dict(os.environ))


@pytest.mark.parametrize('args, message', [
    (['-p', 'max_update:=2'], "no parameter 'max_update'; did you mean max_updates?"),
    (['-p', 'store_split_episode:=100'], 'did you mean store_split_episodes'),
])
def test_unknown_parameters_are_refused(args, message):
    with pytest.raises(ValueError, match='did you mean') as caught:
        check_command_line('learner', ['learner', '--ros-args', *args])
    assert message in str(caught.value)


def test_a_parameter_of_another_process_is_named_but_allowed():
    """One ARGS for all five processes (the README's layout) gives each some of others'."""
    warnings = []
    check_command_line('learner', ['learner', '--ros-args', '-p', 'lanes:=2',   # hosted here
                                   '-p', 'use_sim_time:=true'], warn=warnings.append)
    assert warnings == []
    check_command_line('learner', ['learner', '--ros-args', '-p', 'nodes:=[]',
                                   '-p', 'lanes:=2'], warn=warnings.append)
    assert warnings == ['learner: -p lanes is not a parameter of the nodes this process runs '
                        '(learner): it has no effect here']
    warnings.clear()              # experiment fields are for every node (the /** section)
    check_command_line('policy', ['policy', '--ros-args', '-p', 'experiment:=ant',
                                  '-p', 'run_dir:=runs/x', '-p', 'checkpoint:=p.safetensors'],
                       warn=warnings.append)
    assert warnings == []


def test_arguments_outside_ros_args_are_refused():
    with pytest.raises(ValueError, match="unexpected argument '-p': parameters go after "
                                         '--ros-args'):
        check_command_line('learner', ['learner', '-p', 'max_updates:=2'])


def test_an_integer_for_a_float_becomes_a_float():
    argv = check_command_line('learner', ['learner', '--ros-args', '-p', 'lr:=1',
                                          '-p', 'max_updates:=3', '-p', 'learner:alpha:=1'])
    assert argv[3] == 'lr:=1.0' and argv[5] == 'max_updates:=3'
    assert argv[7] == 'learner:alpha:=1.0'
    assert check_command_line('replay', ['replay', '--ros-args', '-p', 'rate:=0'])[3] == \
        'rate:=0.0'


def test_params_files_are_checked_key_by_key(tmp_path):
    good = tmp_path / 'good.yaml'
    good.write_text('/**:\n  ros__parameters:\n    alpha: 0.2\n    lanes: 2\n'
                    'iql:\n  ros__parameters:\n    iql_lr: 0.001\n')
    check_command_line('sim_bridge', ['sim_bridge', '--ros-args', '--params-file', str(good)])
    cases = {
        'typo.yaml': ('/**:\n  ros__parameters:\n    alhpa: 0.2\n', "no parameter 'alhpa'; "
                      'did you mean alpha'),
        'section.yaml': ('lerner:\n  ros__parameters:\n    alpha: 0.2\n',
                         "no node section 'lerner'; did you mean learner?"),
        'int.yaml': ('learner:\n  ros__parameters:\n    lr: 1\n', 'lr is a floating-point '
                     'parameter: write 1.0, not 1'),
        'flat.yaml': ('alpha: 0.2\n', 'must map node names'),
    }
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError) as caught:
            check_command_line('learner', ['learner', '--ros-args', '--params-file',
                                           str(tmp_path / name)])
        assert message in str(caught.value), name


def test_learner_help_lists_the_hosted_nodes_with_the_experiments_values():
    text = help_text('learner', 'doc', ['learner', '--ros-args', '-p', 'experiment:=maze'])
    assert 'max_updates = 600 [1, 1000000000] [live]' in text    # config/maze.yaml, not 200
    for hosted in ('sim_bridge (hosted):', 'rollout (hosted):', 'iql (hosted):'):
        assert hosted in text
    for name in ('lanes = 1 [1, 64]', "store_compression = 'zstd'", 'record = True',
                 'store_split_episodes = 0', 'peer_timeout = 0.0', 'resume = False'):
        assert name in text, name
    pendulum = help_text('learner', 'doc', ['learner', '--ros-args', '-p',
                                            'experiment:=inverted_pendulum', '-p', 'nodes:=[]'])
    assert 'batch_size = 30' in pendulum and "neutral_source = 'iql'" in pendulum
    assert 'sim_bridge (hosted)' not in pendulum
    given = help_text('learner', 'doc', ['learner', '--ros-args', '-p', 'lr:=0.05'])
    assert "lr = '0.05' (given)" in given


@pytest.mark.parametrize('executable, names', [
    ('sim_bridge', ['action_timeout', 'autostart', 'require_recorder', 'lanes', 'num_envs']),
    ('policy', ['checkpoint', 'algorithm', 'hidden_sizes']),
    ('rollout', ['store_compression', 'store_split_mb', 'store_max_mb', 'record']),
    ('iql', ['offline', 'bag', 'offline_updates', 'iql_expectile']),
    ('replay', ['bag', 'rate', 'topics', 'remap_namespace', 'wait_for_subscribers', 'loop']),
])
def test_every_executable_lists_its_parameters(executable, names):
    result = run(executable, '--help')
    assert result.returncode == 0, result.stderr
    for name in names:
        assert f'  {name} = ' in result.stdout, name


def test_the_command_lines_of_a_user_who_trips(tmp_path):
    typo = run('learner', '--ros-args', '-p', 'max_update:=2', '-p', f'run_dir:={tmp_path}')
    assert typo.returncode == 2 and 'did you mean max_updates?' in typo.stderr
    assert not any(tmp_path.iterdir())                     # refused before anything started
    forgot = run('learner', '-p', 'max_updates:=2')
    assert forgot.returncode == 2 and 'parameters go after --ros-args' in forgot.stderr
    integer = run('learner', '--ros-args', '-p', 'lr:=1', '-p', 'max_updates:=1',
                  '-p', f'run_dir:={tmp_path / "lr"}')
    assert integer.returncode == 0, integer.stderr
    with (tmp_path / 'lr' / 'metrics.csv').open() as fh:
        assert float(next(csv.DictReader(fh))['lr']) == 1.0


def test_an_explicit_p_wins_over_a_params_files_node_section(tmp_path):
    """Without the fix rcl keeps the file's `learner:` value over a later bare -p."""
    import rclpy
    from rclpy.context import Context
    params = tmp_path / 'p.yaml'
    params.write_text('learner:\n  ros__parameters:\n    max_updates: 1000\n    lr: 0.1\n')
    argv = check_command_line('learner', ['learner', '--ros-args', '--params-file', str(params),
                                          '-p', 'max_updates:=2', '-p', 'batch_size:=7'])
    assert argv[-3:] == ['--ros-args', '-p', 'learner:max_updates:=2']    # only what the file sets
    context = Context()
    rclpy.init(args=argv, context=context)
    try:
        node = rclpy.create_node('learner', context=context)
        values = [node.declare_parameter(name, default).value
                  for name, default in (('max_updates', 0), ('batch_size', 0), ('lr', 0.0))]
        assert values == [2, 7, 0.1]
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
