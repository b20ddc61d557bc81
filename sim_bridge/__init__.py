"""The paper's risk-modified environments (gymnasium ids mixcvar/Risky*-v0) and their bridge.

Importing the package registers the environment ids with gymnasium.
"""

from sim_bridge import envs  # noqa: F401  (registers the ids)
