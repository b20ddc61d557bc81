# The controller on an InvertedPendulum (robot_sim's, or a cart-pole with the same joints):
#   python -m mixcvar_ros robot_sim --ros-args -p env:=mixcvar/RiskyInvertedPendulum-v0
#   python -m mixcvar_ros controller --ros-args --params-file config/deploy/inverted_pendulum.yaml \
#       -p policy:=pendulum.onnx -p autostart:=true
# The policy observes [cart X, pole angle, their velocities] (gymnasium's InvertedPendulum-v5)
# and commands the cart's force, in [-3, 3]. docs/deploy.md explains every key.
controller:
  ros__parameters:
    policy: ""                  # the exported .onnx (python -m mixcvar_ros export ...)
    control_hz: 50.0            # the env steps every 0.04 s: two ticks per step
    deterministic: true
    max_obs_age_s: 0.1          # 2.5 sensor periods at 25 Hz
    safe_action: zero           # zero | hold | neutral (pi_neutral's mean)
    observation:
      sources: [joints]
      joints:
        topic: joint_states
        type: sensor_msgs/JointState
      fields: ["joints:slider.position", "joints:hinge.position",
               "joints:slider.velocity", "joints:hinge.velocity"]
      scale: [1.0, 1.0, 1.0, 1.0]
      offset: [0.0, 0.0, 0.0, 0.0]
    command:
      topic: commands           # a ros2_control forward_command_controller's topic, say
      type: std_msgs/Float64MultiArray
      order: [slide]
      scale: [1.0]
