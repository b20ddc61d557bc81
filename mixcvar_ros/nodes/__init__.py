"""The ROS 2 nodes of mixcvar_ros: thin adapters around the ROS-free core."""
