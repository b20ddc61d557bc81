"""Observation and action maps: standard messages in, named faults, commands out."""

from __future__ import annotations

import array
import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from mixcvar_ros.deploy.maps import ActionMap, MapError, ObservationMap
from mixcvar_ros.deploy.policy import Layout

PENDULUM = Layout(('slider.position', 'hinge.position', 'slider.velocity', 'hinge.velocity'),
                  ('slide',), (-3.0,), (3.0,))
JOINTS = {'joints': ('joint_states', 'sensor_msgs/JointState')}
FIELDS = ['joints:slider.position', 'joints:hinge.position', 'joints:slider.velocity',
          'joints:hinge.velocity']


def joint_state(names, position, velocity=None):
    msg = JointState()
    msg.name = list(names)
    msg.position = array.array('d', position)
    msg.velocity = array.array('d', velocity if velocity is not None else [])
    return msg


def read(obs_map, name, msg):
    return obs_map.readers[name].read(msg)


def test_joint_state_by_names_in_any_order_with_scale_and_offset():
    obs_map = ObservationMap.from_params(JOINTS, FIELDS, [1.0, 2.0, 1.0, 1.0],
                                         [0.5, 0.0, 0.0, -1.0])
    assert obs_map.check(PENDULUM) == []
    msg = joint_state(['gripper', 'hinge', 'slider'], [9.0, 0.1, 0.2], [0.0, 0.3, 0.4])
    values, fault = read(obs_map, 'joints', msg)
    assert fault is None
    obs = obs_map.assemble({'joints': values})
    np.testing.assert_allclose(obs, [0.2 + 0.5, 0.2, 0.4, 0.3 - 1.0])


@pytest.mark.parametrize('msg, fault', [
    (joint_state(['slider', 'hinge'], [0.1]), 'wrong-length JointState (position has 1 values '
                                              'for 2 names)'),
    (joint_state(['slider', 'hinge'], [0.1, 0.2], [0.0]), 'velocity has 1 values'),
    (joint_state(['slider', 'hinge_typo'], [0.1, 0.2], [0.0, 0.0]),
     "unknown joint 'hinge_typo' in the JointState (missing joints: hinge)"),
    (joint_state(['slider'], [0.1], [0.0]), 'JointState is missing joints hinge'),
    (joint_state(['slider', 'hinge'], [0.1, math.nan], [0.0, 0.0]),
     'non-finite value of joints:hinge.position'),
    (joint_state(['slider', 'hinge'], [0.1, 0.2]), 'JointState has no velocity values'),
    (joint_state(['slider', 'slider'], [0.1, 0.2], [0.0, 0.0]), 'names a joint twice'),
])
def test_unusable_joint_states_are_named(msg, fault):
    obs_map = ObservationMap.from_params(JOINTS, FIELDS)
    values, got = read(obs_map, 'joints', msg)
    assert values is None and fault in got and got.startswith('joints: ')


def test_a_good_message_after_a_bad_one_reads_again():
    obs_map = ObservationMap.from_params(JOINTS, FIELDS)
    assert read(obs_map, 'joints', joint_state(['a', 'b'], [0.0, 0.0]))[1] is not None
    values, fault = read(obs_map, 'joints', joint_state(['slider', 'hinge'], [1, 2], [3, 4]))
    assert fault is None and list(values) == [1.0, 2.0, 3.0, 4.0]


def test_odometry_pose_and_twist_fields_and_euler_angles():
    sources = {'odom': ('odom', 'nav_msgs/Odometry'),
               'pose': ('pose', 'geometry_msgs/PoseStamped'),
               'twist': ('twist', 'geometry_msgs/TwistStamped'),
               'array': ('extra', 'std_msgs/Float64MultiArray')}
    fields = ['odom:pose.pose.position.x', 'odom:pose.pose.orientation.yaw',
              'odom:twist.twist.angular.z', 'pose:pose.position.z', 'pose:pose.orientation.pitch',
              'twist:twist.linear.y', 'array:data[2]']
    obs_map = ObservationMap.from_params(sources, fields)
    odom = Odometry()
    odom.pose.pose.position.x = 1.5
    yaw = 0.7       # a rotation about z: q = (cos(yaw/2), 0, 0, sin(yaw/2))
    odom.pose.pose.orientation.w, odom.pose.pose.orientation.z = math.cos(yaw / 2), \
        math.sin(yaw / 2)
    odom.twist.twist.angular.z = -0.25
    pose = PoseStamped()
    pose.pose.position.z = 0.3
    pitch = -0.4
    pose.pose.orientation.w, pose.pose.orientation.y = math.cos(pitch / 2), math.sin(pitch / 2)
    twist = TwistStamped()
    twist.twist.linear.y = 2.0
    extra = Float64MultiArray(data=array.array('d', [7.0, 8.0, 9.0]))
    values = {name: read(obs_map, name, msg)[0] for name, msg in
              (('odom', odom), ('pose', pose), ('twist', twist), ('array', extra))}
    np.testing.assert_allclose(obs_map.assemble(values),
                               [1.5, yaw, -0.25, 0.3, pitch, 2.0, 9.0], atol=1e-12)
    short = Float64MultiArray(data=array.array('d', [7.0]))
    assert 'Float64MultiArray has 1 values, the map reads data[2]' in read(
        obs_map, 'array', short)[1]


@pytest.mark.parametrize('sources, fields, error', [
    (JOINTS, ['joints:hinge'], 'a JointState field is <joint name>.position|velocity|effort'),
    (JOINTS, ['hinge.position'], "observation.fields[0] is 'hinge.position'; write "
                                 '<source>:<field>'),
    (JOINTS, ['imu:hinge.position'], "no source 'imu'"),
    ({'odom': ('odom', 'nav_msgs/Odometry')}, ['odom:pose.position.x'],
     "nav_msgs/Odometry has no field 'pose.position.x' (it has pose.pose.position.x"),
    ({'j': ('j', 'sensor_msgs/Imu')}, ['j:a.position'],
     'it must be one of sensor_msgs/JointState'),
    ({**JOINTS, 'odom': ('odom', 'nav_msgs/Odometry')}, FIELDS, "source 'odom' has no entry"),
    ({'a': ('x', 'std_msgs/Float64MultiArray')}, ['a:data[x]'], 'data[<index>]'),
])
def test_maps_that_cannot_work_are_refused_by_name(sources, fields, error):
    with pytest.raises(MapError) as caught:
        ObservationMap.from_params(sources, fields)
    assert error in str(caught.value)


def test_a_size_mismatch_lists_both_sides():
    obs_map = ObservationMap.from_params(JOINTS, FIELDS[:3])
    with pytest.raises(MapError) as caught:
        obs_map.check(PENDULUM)
    text = str(caught.value)
    assert 'the observation map gives 3 values, the policy takes 4' in text
    assert '3: hinge.velocity <- (none)' in text
    assert '0: slider.position <- joints:slider.position' in text
    with pytest.raises(MapError, match='has 2 values for 4 fields'):
        ObservationMap.from_params(JOINTS, FIELDS, [1.0, 1.0])


def test_names_that_differ_from_the_training_layout_are_noted():
    renamed = ['joints:cart.position', 'joints:pole.position', 'joints:cart.velocity',
               'joints:pole.velocity']
    notes = ObservationMap.from_params(JOINTS, renamed).check(PENDULUM)
    assert len(notes) == 4 and "trained on 'slider.position', the map reads " \
        "'joints:cart.position'" in notes[0]


def test_action_map_orders_scales_and_clips_to_the_box():
    layout = Layout(('o',), ('a', 'b', 'c'), (-1.0, -1.0, 0.0), (1.0, 1.0, 2.0))
    action_map = ActionMap(layout, order=['c', 'a'], scale=[10.0, -1.0], offset=[0.0, 0.5])
    np.testing.assert_allclose(action_map.command([5.0, -0.2, 3.0]), [20.0, -0.5])
    np.testing.assert_allclose(action_map.zero(), [0.0, 0.0, 0.0])
    twist = ActionMap(layout, 'geometry_msgs/Twist', ['0', '1'], fields=['linear.x',
                                                                         'angular.z'])
    assert twist.size == 2 and twist.index == [0, 1]
    with pytest.raises(MapError, match="names 'd'; the policy's actions are a, b, c"):
        ActionMap(layout, order=['d'])
    with pytest.raises(MapError, match='each must be one of linear.x'):
        ActionMap(layout, 'geometry_msgs/Twist', ['a'], fields=['linear.w'])
    with pytest.raises(MapError, match='has 1 values for 3 command entries'):
        ActionMap(layout, scale=[1.0])
    discrete = ActionMap(Layout(('o',), ('action',), n_actions=4))
    assert discrete.command(np.array([7])).tolist() == [3.0]
