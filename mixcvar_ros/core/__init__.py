"""The ROS-free core of mixcvar_ros: risk measures, CVaR-PG, mixture policies, IQL, checkpoints.

Nothing here imports rclpy; the nodes are thin adapters around these pieces.
"""
