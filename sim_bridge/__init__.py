"""The paper's risk-modified environments (gymnasium ids mixcvar/Risky*-v0) and vector stepping.

Pure gymnasium, no ROS: importing the package registers the environment ids with gymnasium;
sim_bridge.vector steps B of them at once. The ROS node that serves them to the graph is
mixcvar_ros.nodes.sim_bridge.
"""

from sim_bridge import envs  # noqa: F401  (registers the ids)
