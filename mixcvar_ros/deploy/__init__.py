"""Deploying a trained policy on a robot, without torch.

`policy` runs an exported ONNX graph (onnxruntime) and reads its layout; `maps` turns standard
ROS messages into the policy's observation and its action into commands; `watchdog` decides
when the controller must send its safe action. Nothing here imports torch, gymnasium or rclpy:
`pip install mixcvar_ros[deploy]` is enough (docs/deploy.md).
"""
