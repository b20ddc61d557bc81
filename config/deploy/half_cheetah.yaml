# The controller on a HalfCheetah (robot_sim's): the torso's X and height from the odometry,
# the pitch and the six leg joints from the joint states, every velocity from the joint
# states (gymnasium's HalfCheetah-v5 observation with X kept: qpos then qvel).
#   python -m mixcvar_ros robot_sim --ros-args -p env:=mixcvar/RiskyHalfCheetah-v0
#   python -m mixcvar_ros controller --ros-args --params-file config/deploy/half_cheetah.yaml \
#       -p policy:=cheetah.onnx -p autostart:=true
controller:
  ros__parameters:
    policy: ""
    control_hz: 100.0           # the env steps every 0.05 s
    deterministic: true
    max_obs_age_s: 0.12         # 2.4 sensor periods at 20 Hz
    safe_action: zero
    observation:
      sources: [odom, joints]
      odom:
        topic: odom
        type: nav_msgs/Odometry
      joints:
        topic: joint_states
        type: sensor_msgs/JointState
      fields: ["odom:pose.pose.position.x", "odom:pose.pose.position.z",
               "joints:rooty.position", "joints:bthigh.position", "joints:bshin.position",
               "joints:bfoot.position", "joints:fthigh.position", "joints:fshin.position",
               "joints:ffoot.position",
               "joints:rootx.velocity", "joints:rootz.velocity", "joints:rooty.velocity",
               "joints:bthigh.velocity", "joints:bshin.velocity", "joints:bfoot.velocity",
               "joints:fthigh.velocity", "joints:fshin.velocity", "joints:ffoot.velocity"]
      # The torso's origin stands 0.7 above the rootz joint's zero: rootz = z - 0.7.
      offset: [0.0, -0.7, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
               0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    command:
      topic: commands
      type: std_msgs/Float64MultiArray
      order: [bthigh, bshin, bfoot, fthigh, fshin, ffoot]
