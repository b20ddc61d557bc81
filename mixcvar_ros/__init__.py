"""mixcvar_ros: risk-averse CVaR policy gradient with mixture policies on ROS 2."""
