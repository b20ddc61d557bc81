"""msg_schemas/README.md is right: its hand-built message decodes, its plain script reads ours."""

from __future__ import annotations

import array
import json
import re
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import save as st_save
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, UInt8MultiArray

from msg_schemas import codec
from msg_schemas.records import EpisodeRecord, INFO_FIELDS, RewardBatch, StateBatch

README = Path(__file__).resolve().parents[2] / 'msg_schemas' / 'README.md'


def python_block(marker: str) -> str:
    """Return the README's python code block that contains marker."""
    blocks = re.findall(r'```python\n(.*?)```', README.read_text(), flags=re.S)
    matches = [block for block in blocks if marker in block]
    assert len(matches) == 1, f'{len(matches)} python blocks contain {marker!r}'
    return matches[0]


@pytest.fixture(scope='module')
def peek() -> dict:
    """Namespace of the README's plain rclpy script (imported, main() not run)."""
    source = python_block('def read_table')
    imports = [line for line in source.splitlines() if line.startswith(('import ', 'from '))]
    assert imports and not any('msg_schemas' in line or 'mixcvar_ros' in line
                               for line in imports)
    namespace: dict = {'__name__': 'readme_peek'}
    exec(compile(source, str(README), 'exec'), namespace)
    return namespace


def test_hand_built_state_of_the_readme_decodes():
    namespace: dict = {}
    exec(compile(python_block('msg = Float64MultiArray()'), str(README), 'exec'), namespace)
    got = codec.decode_state(namespace['msg'])
    assert got.seq == 42 and got.neutral_version == 3
    np.testing.assert_array_equal(got.active, [True, False])
    np.testing.assert_array_equal(got.episode, [5, -1])
    np.testing.assert_array_equal(got.step, [17, 0])
    np.testing.assert_array_equal(got.version, [2, -1])
    np.testing.assert_array_equal(got.obs, [[0.1, -0.2, 0.3], [0.0, 0.0, 0.0]])


def test_readme_script_reads_state(peek):
    rng = np.random.default_rng(7)
    record = StateBatch(9, np.array([True, False, True]), np.array([0, -1, 4]),
                        np.array([3, 0, 1]), np.array([1, -1, 1]), 2, rng.normal(size=(3, 5)))
    header, columns = peek['read_table'](codec.encode_state(record))
    assert header == {'seq': 9, 'neutral_version': 2}
    np.testing.assert_array_equal(columns['active'] == 1.0, record.active)
    np.testing.assert_array_equal(columns['episode'], record.episode)
    np.testing.assert_array_equal(columns['obs'], record.obs)


def test_readme_script_reads_reward_and_action_too(peek):
    rng = np.random.default_rng(8)
    info = rng.normal(size=(2, len(INFO_FIELDS)))
    record = RewardBatch(4, np.array([True, True]), np.array([1.5, -2.0]),
                         np.array([False, True]), np.array([False, False]),
                         rng.normal(size=(2, 1)), info)
    header, columns = peek['read_table'](codec.encode_reward(record))
    assert header == {'seq': 4}
    assert columns['next_obs'].shape == (2, 1)          # a vector field stays 2-D
    np.testing.assert_array_equal(columns['reward'], record.reward)
    np.testing.assert_array_equal(columns['info.landing_side'], info[:, 3])


def test_readme_script_reads_episodes(peek):
    rng = np.random.default_rng(9)
    record = EpisodeRecord(3, 11, 2, 1, rng.normal(size=(6, 4)), rng.normal(size=(6, 1)),
                           rng.normal(size=6), rng.normal(size=4), True,
                           {'risk_averse': False, 'landing_side': 1, 'final_x': -0.5})
    meta, info, tensors = peek['read_episode'](codec.encode_episode(record))
    assert (meta['slot'], meta['episode'], meta['version']) == ('3', '11', '2')
    assert meta['terminated'] == 'true' and info == record.info
    np.testing.assert_array_equal(tensors['observations'], record.observations)
    np.testing.assert_array_equal(tensors['rewards'], record.rewards)


def test_hand_built_reward_collect_and_episode_decode():
    """Build each kind by hand from the README's description alone."""
    msg = Float64MultiArray()
    label = ('seq|stepped,terminated,truncated,reward,next_obs[2],info.in_noisy_region,'
             'info.x_position,info.risk_averse,info.landing_side')
    msg.layout.dim = [MultiArrayDimension(label='slot', size=2, stride=20),
                      MultiArrayDimension(label=label, size=10, stride=10)]
    msg.layout.data_offset = 1
    nan = float('nan')
    msg.data = array.array('d', [7.0,
                                 1.0, 1.0, 0.0, -3.5, 0.5, 0.6, 1.0, 0.04, nan, -1.0,
                                 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, nan, nan, nan, nan])
    got = codec.decode_reward(msg)
    assert got.seq == 7 and got.terminated.tolist() == [True, False]
    assert got.reward.tolist() == [-3.5, 0.0] and got.info[0, 3] == -1.0
    assert np.isnan(got.info[1]).all()

    msg = Int64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='request_id,version,neutral_version,episodes',
                                          size=4, stride=4)]
    msg.data = array.array('q', [12, 3, 1, 16])
    assert tuple(codec.decode_collect(msg)) == (12, 3, 1, 16, 0, 0, None)   # older layout

    tensors = {'observations': np.zeros((2, 3)), 'actions': np.ones((2, 1)),
               'rewards': np.array([1.0, 2.0]), 'final_observation': np.zeros(3)}
    metadata = {'schema': 'mixcvar_ros/EpisodeRecord/1', 'slot': '0', 'episode': '4',
                'version': '2', 'neutral_version': '-1', 'terminated': 'false',
                'info': json.dumps({'final_x': 1.25, 'noisy_steps': 0})}
    blob = st_save(tensors, metadata=metadata)
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='safetensors', size=len(blob), stride=len(blob))]
    msg.data = array.array('B', blob)
    got = codec.decode_episode(msg)
    assert (got.slot, got.episode, got.version, got.neutral_version) == (0, 4, 2, -1)
    assert got.terminated is False and got.info == {'final_x': 1.25, 'noisy_steps': 0}


def test_readme_labels_match_the_codec():
    text = README.read_text()
    for topic, widths in (('state', (17,)), ('action', (6,)), ('reward', (17,))):
        assert codec.field_label(topic, *widths).replace('|', '\\|') in text
    assert offered_qos_block() in text


def offered_qos_block() -> str:
    """Return the state topic's offered_qos YAML as the README shows it."""
    from msg_schemas.qos import offered_qos_yaml
    return '```yaml\n' + offered_qos_yaml('state') + '\n```'
