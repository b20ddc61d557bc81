"""The core and the environments import and work without rclpy."""

import subprocess
import sys

CHECK = """
import sys
class BlockRos:
    def find_spec(self, name, path=None, target=None):
        if name == 'rclpy' or name.startswith(('rclpy.', 'rcl_interfaces', 'std_msgs')):
            raise ImportError(f'blocked: {name}')
sys.meta_path.insert(0, BlockRos())
import mixcvar_ros.core.runs.local, mixcvar_ros.core.algorithms.iql
import sim_bridge.envs, sim_bridge.vector
from mixcvar_ros.core.experiment import load_experiment
from mixcvar_ros.core.runs.local import LocalTrainer
from sim_bridge.hooks import ENV_HOOKS
trainer = LocalTrainer(load_experiment('maze', {'max_updates': 1, 'run_dir': sys.argv[1]}),
                       ENV_HOOKS)
trainer.step()
print('rclpy' in sys.modules)
"""


def test_core_runs_with_rclpy_blocked(tmp_path):
    run = subprocess.run([sys.executable, '-c', CHECK, str(tmp_path)], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().endswith('False')
