"""robot_sim: one of our MuJoCo envs played as a robot, in real time, on standard messages.

It steps the env at real_time_factor / dt steps per second with the latest command
(std_msgs/Float64MultiArray, one value per actuator, clipped to the action box), and publishes
sensor_msgs/JointState (the MJCF's slide and hinge joints: position, velocity, actuator force)
after every step; a locomotion env (a `torso` body) also gets nav_msgs/Odometry of its torso
(pose in the world, twist in the torso's frame). The step reward and each episode's return go out
as std_msgs/Float64. The first episode from `seed` is the first episode that
`python -m mixcvar_ros evaluate --seed <seed>` plays (slot 0's seed).
"""

from __future__ import annotations

import array
import sys
import time
import numpy as np
import yaml
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from mixcvar_ros.deploy.watchdog import RateMeter
from mixcvar_ros.nodes.standalone import Param, spin_until_signal, standalone_main

PARAMETERS = (
    Param('env', 'mixcvar/RiskyInvertedPendulum-v0', 'the environment id (a MuJoCo one)'),
    Param('env_kwargs', '{}', 'the environment\'s arguments, a YAML mapping; quoted on a '
          'command line: -p \'env_kwargs:="{noise_mode: per_step}"\''),
    Param('seed', 0, 'seed of the episodes: the first is evaluate\'s first episode from it',
          0, 2 ** 31 - 1),
    Param('real_time_factor', 1.0, 'simulated seconds per wall-clock second (1: real time)',
          0.01, 100.0),
    Param('episodes', 0, 'stop after this many episodes (0: run until stopped)', 0, 10 ** 9),
    Param('start_on_command', True, 'hold each episode\'s first state until a command has '
          'arrived (so a controller that starts later sees it first)'),
    Param('joint_states_topic', 'joint_states', 'topic of the sensor_msgs/JointState'),
    Param('odom_topic', 'odom', 'topic of the nav_msgs/Odometry (locomotion envs)'),
    Param('odom_body', '', 'the body whose odometry is published ("": torso if the model '
          'has one, else none)'),
    Param('command_topic', 'commands', 'topic of the std_msgs/Float64MultiArray commands'),
    Param('reward_topic', 'reward', 'topic of each step\'s reward (std_msgs/Float64)'),
    Param('return_topic', 'episode_return', 'topic of each episode\'s return'),
)


class RobotSimNode(Node):
    """A MuJoCo env stepped in real time with the latest command; standard messages out."""

    def __init__(self, **kwargs):
        super().__init__('robot_sim', **kwargs)
        for param in PARAMETERS:
            self.declare_parameter(param.name, param.default, param.descriptor())
        value = lambda name: self.get_parameter(name).value   # noqa: E731
        import sim_bridge.envs
        from sim_bridge.vector import slot_seed

        kwargs_text = value('env_kwargs')
        env_kwargs = yaml.safe_load(kwargs_text) or {}
        if not isinstance(env_kwargs, dict):
            raise ValueError(f'env_kwargs must be a YAML mapping, got {kwargs_text!r}')
        self.env = sim_bridge.envs.make(value('env'), **env_kwargs)
        base = self.env.unwrapped
        if not hasattr(base, 'model'):
            raise ValueError(f'{value("env")} is not a MuJoCo environment (no model)')
        self.model, self.data = base.model, base.data
        self.dt = float(base.dt)
        self.first_seed = slot_seed(value('seed'), 0)
        self.episodes_wanted = value('episodes')
        self.start_on_command = value('start_on_command')
        # JointState: every slide and hinge joint (a free root goes in the odometry).
        import mujoco
        moving = (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE))
        joints = [j for j in range(self.model.njnt) if int(self.model.jnt_type[j]) in moving]
        self.joint_names = [self.model.joint(j).name for j in joints]
        self.qpos_index = np.array([self.model.jnt_qposadr[j] for j in joints], dtype=np.int64)
        self.dof_index = np.array([self.model.jnt_dofadr[j] for j in joints], dtype=np.int64)
        body = value('odom_body')
        names = [self.model.body(b).name for b in range(self.model.nbody)]
        if not body and 'torso' in names:
            body = 'torso'
        if body and body not in names:
            raise ValueError(f'odom_body {body!r} is not a body of the model ({", ".join(names)})')
        self.odom_body = names.index(body) if body else None
        self.act_space = self.env.action_space
        self.act_width = int(np.prod(self.act_space.shape))
        sensor = qos_profile_sensor_data
        self.joint_pub = self.create_publisher(JointState, value('joint_states_topic'), sensor)
        self.odom_pub = (self.create_publisher(Odometry, value('odom_topic'), sensor)
                         if self.odom_body is not None and value('odom_topic') else None)
        self.reward_pub = self.create_publisher(Float64, value('reward_topic'), 10)
        self.return_pub = self.create_publisher(Float64, value('return_topic'), 10)
        self.create_subscription(Float64MultiArray, value('command_topic'), self.on_command,
                                 QoSProfile(depth=10))
        self.command = np.zeros(self.act_width)
        self.commands = self.dropped = 0
        self.commanded = False         # a command arrived since this episode's reset
        self.returns: list[float] = []
        self.episode_return = 0.0
        self.episode_steps = 0
        self.steps = 0
        self.finished = False
        self.rate = RateMeter(int(10 / self.dt) + 2)
        self.reset(self.first_seed)
        hz = value('real_time_factor') / self.dt
        self.timer = self.create_timer(1.0 / hz, self.tick)
        self.get_logger().info(
            f'{value("env")}: {self.act_width} actuators, joints {", ".join(self.joint_names)}'
            f'{f", odometry of {body}" if self.odom_pub else ""}; stepping at {hz:g} Hz '
            f'(dt {self.dt:g} s, real-time factor {value("real_time_factor"):g})')

    def reset(self, seed: int | None) -> None:
        """Start an episode and publish its first state."""
        self.obs, _ = self.env.reset(seed=seed)
        self.episode_return, self.episode_steps = 0.0, 0
        self.commanded = False
        self.publish_state()

    def on_command(self, msg: Float64MultiArray) -> None:
        """Take a command: one finite value per actuator, else dropped and counted."""
        values = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)
        if len(values) != self.act_width or not np.all(np.isfinite(values)):
            self.dropped += 1
            self.get_logger().warning(
                f'dropped a command of {len(values)} values (needs {self.act_width} finite '
                f'ones); {self.dropped} dropped so far', throttle_duration_sec=5.0)
            return
        self.command = values.copy()
        self.commands += 1
        self.commanded = True

    def tick(self) -> None:
        """Step the env once with the latest command; publish; start the next episode."""
        if self.finished or (self.start_on_command and not self.commanded):
            if not self.finished:
                self.publish_state()     # the first state again, for a late controller
            return
        self.rate.tick(time.monotonic())
        # core.data.collect.env_action's rule (clip into the box, the space's dtype), without
        # the torch that its module imports: a robot has no torch.
        action = np.clip(self.command.reshape(self.act_space.shape), self.act_space.low,
                         self.act_space.high).astype(self.act_space.dtype)
        self.obs, reward, terminated, truncated, _ = self.env.step(action)
        self.steps += 1
        self.episode_steps += 1
        self.episode_return += float(reward)
        self.reward_pub.publish(Float64(data=float(reward)))
        self.publish_state()
        if terminated or truncated:
            self.returns.append(self.episode_return)
            self.return_pub.publish(Float64(data=self.episode_return))
            self.get_logger().info(f'episode {len(self.returns)}: return '
                                   f'{self.episode_return:.2f} in {self.episode_steps} steps')
            if self.episodes_wanted and len(self.returns) >= self.episodes_wanted:
                self.finished = True
                return
            self.reset(None)

    def publish_state(self) -> None:
        """Publish JointState (and Odometry) of the current simulator state."""
        import mujoco

        stamp = self.last_stamp = self.get_clock().now().to_msg()
        msg = JointState()
        msg.header.stamp = stamp
        msg.name = self.joint_names
        msg.position = array.array('d', self.data.qpos[self.qpos_index].tobytes())
        msg.velocity = array.array('d', self.data.qvel[self.dof_index].tobytes())
        msg.effort = array.array('d', self.data.qfrc_actuator[self.dof_index].tobytes())
        self.joint_pub.publish(msg)
        if self.odom_pub is None:
            return
        # After mj_step the body poses and velocities are those before its integration:
        # recompute them from the state (derived quantities only; the next step redoes them).
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_comVel(self.model, self.data)
        b = self.odom_body
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = 'odom'
        odom.child_frame_id = self.model.body(b).name
        p, q = self.data.xpos[b], self.data.xquat[b]       # MuJoCo quaternions are w, x, y, z
        odom.pose.pose.position.x, odom.pose.pose.position.y, odom.pose.pose.position.z = (
            float(v) for v in p)
        o = odom.pose.pose.orientation
        o.w, o.x, o.y, o.z = (float(v) for v in q)
        velocity = np.zeros(6)         # [angular, linear] in the body's frame (flg_local 1)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_XBODY, b, velocity, 1)
        t = odom.twist.twist
        t.angular.x, t.angular.y, t.angular.z = (float(v) for v in velocity[:3])
        t.linear.x, t.linear.y, t.linear.z = (float(v) for v in velocity[3:])
        self.odom_pub.publish(odom)

    def destroy_node(self) -> None:
        """Close the env, then the node."""
        self.env.close()
        super().destroy_node()


def run_robot_sim(node: RobotSimNode) -> int:
    """Spin until SIGINT / SIGTERM or until its episodes are done."""
    spin_until_signal(node, until=lambda: node.finished)
    return 0


def main(args: list[str] | None = None) -> int:
    """Run robot_sim until SIGINT / SIGTERM (or its episodes are done); 2 on bad parameters."""
    return standalone_main('robot_sim', __doc__, PARAMETERS, RobotSimNode, run_robot_sim, args)


if __name__ == '__main__':
    sys.exit(main())
