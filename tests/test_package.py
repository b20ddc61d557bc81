"""The package as ROS 2 sees it: colcon build, the `ros2 run` lookup, and `python -m`."""

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from mixcvar_ros.executables import EXECUTABLES

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# Left out of the workspace copy: the checkout's build trees and run outputs (top level only:
# mixcvar_ros/core/runs is a package), and caches anywhere.
TOP_LEVEL_SKIP = ('.venv', '.git', 'build', 'install', 'log', 'runs')
CACHES = ('__pycache__', '.pytest_cache')


def skipped(folder, names):
    """Return the names in folder that the workspace copy leaves out."""
    top = Path(folder).resolve() == REPO
    return {n for n in names if n in CACHES or (top and n in TOP_LEVEL_SKIP)}


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    """Build a copy of the package with real `colcon build` in a fresh workspace."""
    if not (BIN / 'colcon').exists():
        pytest.fail(f'colcon is not installed next to {sys.executable} (the [test] extra)')
    ws = tmp_path_factory.mktemp('ws')
    shutil.copytree(REPO, ws / 'src' / 'mixcvar_ros', ignore=skipped)
    env = {k: v for k, v in os.environ.items() if k not in ('AMENT_PREFIX_PATH',)}
    env['PATH'] = f'{BIN}{os.pathsep}{env["PATH"]}'
    result = subprocess.run([str(BIN / 'colcon'), 'build', '--event-handlers', 'console_direct-'],
                            cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return ws


def in_workspace(ws, command):
    """Run a shell command after sourcing the workspace's install/setup.sh."""
    env = {k: v for k, v in os.environ.items() if k not in ('AMENT_PREFIX_PATH', 'PYTHONPATH')}
    script = f'. "{ws}/install/setup.sh" && {command}'
    return subprocess.run(['bash', '-c', script], cwd=ws, env=env, capture_output=True,
                          text=True, timeout=120)


def test_colcon_install_has_the_ament_layout(workspace):
    share = workspace / 'install' / 'mixcvar_ros' / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'mixcvar_ros').is_file()
    assert (share / 'mixcvar_ros' / 'package.xml').is_file()
    configs = sorted(p.name for p in (share / 'mixcvar_ros' / 'config').glob('*.yaml'))
    assert configs == sorted(p.name for p in (REPO / 'config').glob('*.yaml'))


@pytest.mark.parametrize('name', sorted(EXECUTABLES))
def test_ros2_run_lookup_resolves_and_runs_help(workspace, name):
    # ros2 run: get_package_prefix(pkg) / lib / pkg / executable.
    lookup = in_workspace(workspace, (
        f'"{sys.executable}" -c "from ament_index_python.packages import get_package_prefix; '
        f"print(get_package_prefix('mixcvar_ros'))\""))
    assert lookup.returncode == 0, lookup.stderr
    prefix = Path(lookup.stdout.strip())
    assert prefix == workspace / 'install' / 'mixcvar_ros'
    exe = prefix / 'lib' / 'mixcvar_ros' / name
    assert exe.is_file() and os.access(exe, os.X_OK)
    run = in_workspace(workspace, f'"{exe}" --help')
    assert run.returncode == 0, run.stderr
    assert 'usage' in run.stdout
    # The installed executable imports the installed package, not this checkout.
    where = in_workspace(workspace, f'"{sys.executable}" -c "import mixcvar_ros; '
                                    f'print(mixcvar_ros.__file__)"')
    assert str(workspace / 'install') in where.stdout


@pytest.mark.parametrize('name', sorted(EXECUTABLES))
def test_python_dash_m_runs_the_same_entry_point(name):
    run = subprocess.run([sys.executable, '-m', 'mixcvar_ros', name, '--help'], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert 'usage' in run.stdout


def test_python_dash_m_refuses_unknown_executables():
    run = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'no_such_node'], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and 'no_such_node' in run.stderr


def test_the_installed_api_works_from_any_directory(tmp_path):
    """The pip-installed package finds its params YAMLs without AMENT_PREFIX_PATH."""
    env = {k: v for k, v in os.environ.items() if k not in ('AMENT_PREFIX_PATH', 'PYTHONPATH')}
    script = ('import mixcvar_ros, sys\n'
              'from mixcvar_ros.core.experiment import config_dir, load_experiment\n'
              'print(mixcvar_ros.__file__)\n'
              'print(config_dir())\n'
              'print(load_experiment("inverted_pendulum").batch_size)\n')
    result = subprocess.run([sys.executable, '-c', script], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    package, config, batch = result.stdout.split()
    assert not package.startswith(str(REPO / 'mixcvar_ros'))    # installed, not this checkout
    assert Path(config).parts[-3:] == ('share', 'mixcvar_ros', 'config')
    assert batch == '30'


@pytest.fixture(scope='module')
def wheel_venv(tmp_path_factory):
    """Return the python of a fresh venv with only the package's wheel installed in it.

    The wheel is built from a copy of the checkout; its dependencies come from this venv's
    site-packages, appended after the wheel's (a path line in a .pth).
    """
    root = tmp_path_factory.mktemp('wheel')
    shutil.copytree(REPO, root / 'src', ignore=skipped)
    built = subprocess.run([sys.executable, 'setup.py', '-q', 'bdist_wheel', '-d', str(root)],
                           cwd=root / 'src', capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    subprocess.run([sys.executable, '-m', 'venv', '--without-pip', str(root / 'venv')],
                   check=True, timeout=120)
    (site,) = (root / 'venv' / 'lib').glob('python*/site-packages')
    (wheel,) = root.glob('mixcvar_ros-*.whl')
    zipfile.ZipFile(wheel).extractall(site)
    for data in site.glob('mixcvar_ros-*.data/data'):      # share/: what pip puts in the prefix
        shutil.copytree(data, root / 'venv', dirs_exist_ok=True)
        shutil.rmtree(data.parent)
    # This venv's site-packages as a site dir: its .pth files set up the ROS wheels.
    (site / 'zz_dependencies.pth').write_text(
        f'import site; site.addsitedir({sysconfig.get_paths()["purelib"]!r})\n')
    return root / 'venv' / 'bin' / 'python'


def test_gymnasium_makes_our_ids_after_install_with_nothing_imported(wheel_venv, tmp_path):
    """`gymnasium.make('mixcvar/...')` in a program that imports only gymnasium."""
    env = {k: v for k, v in os.environ.items() if k not in ('PYTHONPATH',)}
    script = ('import sys, gymnasium\n'
              'env = gymnasium.make("mixcvar/RiskyHalfCheetah-v0")\n'
              'obs, _ = env.reset(seed=0)\n'
              'print(env.spec.id, obs.shape[0], sys.modules["sim_bridge"].__file__)\n')
    run = subprocess.run([str(wheel_venv), '-W', 'error', '-c', script], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    env_id, dim, source = run.stdout.split()
    assert env_id == 'mixcvar/RiskyHalfCheetah-v0' and dim == '18'
    assert source.startswith(str(wheel_venv.parents[1]))        # the installed copy
    # sim_bridge imported first still registers once (no import cycle), and the switch works.
    first = subprocess.run([str(wheel_venv), '-W', 'error', '-c', 'import sim_bridge, gymnasium; '
                            'gymnasium.make("mixcvar/RiskyMaze-v0")'], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr
    off = subprocess.run([str(wheel_venv), '-c', script], cwd=tmp_path, capture_output=True,
                         text=True, timeout=120, env={**env, 'MIXCVAR_GYMNASIUM_PLUGIN': '0'})
    assert off.returncode == 1 and 'Namespace mixcvar not found' in off.stderr


def test_a_bare_params_file_name_is_the_installed_copy(wheel_venv, tmp_path):
    """--params-file lunar_lander.yaml (or config/...) from any directory: share/'s copy."""
    env = {k: v for k, v in os.environ.items() if k not in ('PYTHONPATH', 'AMENT_PREFIX_PATH')}
    script = ('from mixcvar_ros.nodes.cli import check_command_line\n'
              'for name in ("lunar_lander.yaml", "config/lunar_lander.yaml",\n'
              '             "config/nope.yaml"):\n'
              '    try:\n'
              '        print(check_command_line("learner", ["learner", "--ros-args",\n'
              '                                             "--params-file", name])[-1])\n'
              '    except ValueError as exc:\n'
              '        print(exc)\n')
    run = subprocess.run([str(wheel_venv), '-c', script], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    bare, in_config, missing = run.stdout.splitlines()
    share = wheel_venv.parents[1] / 'share' / 'mixcvar_ros' / 'config'
    assert bare == in_config == str(share / 'lunar_lander.yaml')
    assert missing == (f'cannot read the params file config/nope.yaml: no such file (looked in '
                       f'{tmp_path / "config" / "nope.yaml"}, {share / "nope.yaml"})')
