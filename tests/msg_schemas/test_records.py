"""The records import without ROS; the codec and QoS names load lazily from the package."""

from __future__ import annotations

import subprocess
import sys

CHECK = """
import sys
class BlockRos:
    def find_spec(self, name, path=None, target=None):
        if name == 'rclpy' or name.startswith(('rclpy.', 'std_msgs')):
            raise ImportError(f'blocked: {name}')
sys.meta_path.insert(0, BlockRos())
import msg_schemas
from msg_schemas import StateBatch, INFO_FIELDS
from msg_schemas.records import EpisodeRecord
try:
    msg_schemas.decode_state
except ImportError as exc:
    print('lazy', exc)
print('rclpy' in sys.modules, 'std_msgs' in sys.modules)
"""


def test_records_import_without_ros():
    run = subprocess.run([sys.executable, '-c', CHECK], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stderr
    assert 'lazy blocked: std_msgs' in run.stdout
    assert run.stdout.strip().endswith('False False')


def test_package_exports_the_public_api():
    import msg_schemas
    from msg_schemas import codec, qos
    assert msg_schemas.decode_state is codec.decode_state
    assert msg_schemas.qos_for is qos.qos_for
    assert msg_schemas.SchemaError is codec.SchemaError
    assert set(msg_schemas.__all__) <= set(dir(msg_schemas))
    for name in msg_schemas.__all__:
        assert getattr(msg_schemas, name) is not None
